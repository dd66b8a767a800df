"""Training losses of the pose network (PyTorch)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _cosines(target: torch.Tensor, entries: torch.Tensor, mode: str) -> torch.Tensor:
    """(B,n) cos of the angle of each target to each entry: axis angle (s2), geodesic (so3:
    (tr(Aᵀ B) - 1) / 2)."""
    if mode == "s2":
        return target @ entries.T
    return (torch.einsum("bij,nij->bn", target, entries) - 1.0) / 2.0


def _within(cos: torch.Tensor, radius_deg: float) -> torch.Tensor:
    """(B,n) bool: cos above that of ``radius_deg``, and each row's nearest entry."""
    pos = cos >= torch.cos(torch.deg2rad(torch.tensor(radius_deg, dtype=cos.dtype)))
    pos[torch.arange(len(pos)), cos.argmax(dim=1)] = True
    return pos


def positives_mask(target: torch.Tensor, entries: torch.Tensor, radius_deg: float, mode: str = "s2") -> torch.Tensor:
    """(B,n) bool: codebook entries within ``radius_deg`` of each target; the nearest always counts.

    s2: target (B,3) axes, entries (n,3); so3: target (B,3,3), entries (n,3,3) by geodesic angle.
    """
    return _within(_cosines(target, entries, mode), radius_deg)


def symmetric_positives(R: torch.Tensor, symmetries: torch.Tensor, entries: torch.Tensor, radius_deg: float,
                        mode: str = "s2") -> torch.Tensor:
    """(B,n) bool: :func:`positives_mask` against the nearest of every pose the object looks the
    same in, R S for each symmetry S (``symmetries`` (S,3,3); BOP's symmetries_discrete).  R (B,3,3)
    allocentric rotations; s2 compares their z columns.  Only the entry nearest any reading is
    forced: a reading outside an s2 codebook's cap (the axis upside down) has its own nearest
    entry on the rim, far from both."""
    cos = torch.stack([_cosines((R @ S)[:, :, 2] if mode == "s2" else R @ S, entries, mode)
                       for S in symmetries]).amax(dim=0)
    return _within(cos, radius_deg)


def multi_positive_infonce(emb: torch.Tensor, code_emb: torch.Tensor, pos: torch.Tensor,
                           temperature: float = 0.07) -> torch.Tensor:
    """Multi-positive InfoNCE: -log Σ_pos exp(s/τ) / Σ_all exp(s/τ), averaged over the batch.

    emb (B,D) and code_emb (n,D) are unit vectors, pos (B,n) bool.  The supervised-contrastive
    "L_out" form of Khosla et al. (NeurIPS 2020) collapses to this when all positives share one
    softmax; it rewards putting mass anywhere near the true orientation, which the neighbour-
    weighted mean at inference then interpolates.
    """
    logits = emb @ code_emb.T / temperature
    lse_all = torch.logsumexp(logits, dim=1)
    lse_pos = torch.logsumexp(logits.masked_fill(~pos, float("-inf")), dim=1)
    return (lse_all - lse_pos).mean()


def mask_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE + soft Dice (Milletari et al., V-Net, 2016) over the mask channels (B,C,N,N)."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(2, 3))
    dice = 1.0 - (2 * inter + 1.0) / (p.sum(dim=(2, 3)) + target.sum(dim=(2, 3)) + 1.0)
    return bce + dice.mean()


def translation_loss(delta: torch.Tensor, target: torch.Tensor, xy_scale: float = 0.01,
                     z_scale: float = 0.01) -> torch.Tensor:
    """Smooth-L1 on (δx, δy) in units of ``xy_scale`` crop sides and on δz in units of ``z_scale``
    (a relative depth error), so 1 ≈ 0.6 crop px / 1 % depth."""
    lxy = F.smooth_l1_loss(delta[:, :2] / xy_scale, target[:, :2] / xy_scale)
    lz = F.smooth_l1_loss(delta[:, 2] / z_scale, target[:, 2] / z_scale)
    return lxy + lz
