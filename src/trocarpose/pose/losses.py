"""Training losses of the pose network (PyTorch)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def positives_mask(target: torch.Tensor, entries: torch.Tensor, radius_deg: float, mode: str = "s2",
                   nearest: bool = True) -> torch.Tensor:
    """(B,n) bool: codebook entries within ``radius_deg`` of each target; the nearest always counts
    (unless ``nearest`` is False: a target outside the codebook's cap then has none).

    s2: target (B,3) axes, entries (n,3); so3: target (B,3,3), entries (n,3,3) by geodesic angle.
    """
    if mode == "s2":
        cos = target @ entries.T
        thr = torch.cos(torch.deg2rad(torch.tensor(radius_deg, dtype=cos.dtype)))
    else:  # cos of the geodesic angle = (tr(Aᵀ B) - 1) / 2
        cos = (torch.einsum("bij,nij->bn", target, entries) - 1.0) / 2.0
        thr = torch.cos(torch.deg2rad(torch.tensor(radius_deg, dtype=cos.dtype)))
    pos = cos >= thr
    if nearest:
        pos[torch.arange(len(pos)), cos.argmax(dim=1)] = True
    return pos


def symmetric_positives(R: torch.Tensor, symmetries: torch.Tensor, entries: torch.Tensor, radius_deg: float,
                        mode: str = "s2") -> torch.Tensor:
    """(B,n) bool: :func:`positives_mask` of every pose the object looks the same in, OR'ed: the
    entries near R S for each symmetry S (``symmetries`` (S,3,3), the identity first; BOP's
    symmetries_discrete).  R (B,3,3) allocentric rotations; s2 compares their z columns.  Of the
    entries nearest each reading only the nearest of all always counts: a reading outside an s2
    codebook's cap (the axis upside down) has its nearest entry on the rim, far from both."""
    pos, best, best_cos = None, None, None
    for S in symmetries:
        Rs = R @ S
        target = Rs[:, :, 2] if mode == "s2" else Rs
        pos_k = positives_mask(target, entries, radius_deg, mode, nearest=False)
        cos = target @ entries.T if mode == "s2" else torch.einsum("bij,nij->bn", target, entries)
        top, idx = cos.max(dim=1)
        if pos is None:
            pos, best, best_cos = pos_k, idx, top
        else:
            pos = pos | pos_k
            better = top > best_cos
            best, best_cos = torch.where(better, idx, best), torch.where(better, top, best_cos)
    pos[torch.arange(len(pos)), best] = True
    return pos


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
