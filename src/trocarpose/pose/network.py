"""The SC6D-style pose network and the codebook embedding MLP (PyTorch; training and export only).

PoseNet: a small U-Net (Ronneberger et al., MICCAI 2015) on a 64x64 crop + 2 positional-encoding
channels.  The decoder predicts two mask channels (at stride 2, upsampled to the crop) — the visible mask and the
amodal (full-silhouette) mask, which the geometric refinement aligns with — and a pose head on
the stride-2 decoder features (+ mask probabilities + positional encoding, as in SC6D §3.1)
outputs a unit rotation embedding and (δx, δy, δz).

CodebookMLP: embeds a codebook orientation (axis or 6-D rotation) through random-free Fourier
features (Tancik et al., NeurIPS 2020) and an MLP, so nearby orientations get nearby embeddings
while the embedding can still separate orientations ~2° apart.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Up(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int, n_conv: int = 2):
        super().__init__()
        layers = [_cbr(cin + cskip, cout)] + [_cbr(cout, cout) for _ in range(n_conv - 1)]
        self.conv = nn.Sequential(*layers)

    def forward(self, x, skip):
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class PoseNet(nn.Module):
    """(B, 5, N, N) [BGR normalised + 2 PE] -> mask_logits (B,2,N,N), embedding (B,D) unit, delta (B,3),
    axis (B,3): a directly regressed allocentric axis (auxiliary: it gives the encoder a dense
    orientation signal early in training, when the contrastive loss is still near chance)."""

    def __init__(self, widths=(16, 32, 64, 96), emb_dim: int = 64, in_ch: int = 5, crop_size: int = 64):
        super().__init__()
        w1, w2, w3, w4 = widths
        # One conv at full resolution, and the decoder stops at stride 2 (mask logits upsampled
        # bilinearly): full-resolution decoder convs were 40 % of the FLOPs on 2 CPU cores.
        self.enc1 = _cbr(in_ch, w1)
        self.enc2 = nn.Sequential(_cbr(w1, w2, 2), _cbr(w2, w2))
        self.enc3 = nn.Sequential(_cbr(w2, w3, 2), _cbr(w3, w3))
        self.enc4 = nn.Sequential(_cbr(w3, w4, 2), _cbr(w4, w4))
        self.dec3 = _Up(w4, w3, w3, n_conv=1)
        self.dec2 = _Up(w3, w2, w2, n_conv=1)
        self.mask_head = nn.Conv2d(w2, 2, 1)
        self.head = nn.Sequential(_cbr(w2 + 4, w3, 2), _cbr(w3, w4, 2), _cbr(w4, w4, 2))
        side = crop_size // 16
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(w4 * side * side, 256), nn.ReLU(inplace=True),
                                nn.Linear(256, emb_dim + 6))
        self.emb_dim = emb_dim

    def forward(self, x):
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        e4 = self.enc4(e3)
        d3 = self.dec3(e4, e3)
        d2 = self.dec2(d3, e2)
        mask2 = self.mask_head(d2)
        aux = torch.cat([torch.sigmoid(mask2), F.avg_pool2d(x[:, 3:5], 2)], dim=1)
        h = self.fc(self.head(torch.cat([d2, aux], dim=1)))
        mask = F.interpolate(mask2, scale_factor=2.0, mode="bilinear", align_corners=False)
        emb = F.normalize(h[:, : self.emb_dim], dim=1)
        axis = F.normalize(h[:, self.emb_dim + 3:], dim=1)
        return mask, emb, h[:, self.emb_dim: self.emb_dim + 3], axis


class CodebookMLP(nn.Module):
    """Orientation (B, in_dim) -> unit embedding (B, D) through Fourier features + MLP."""

    def __init__(self, in_dim: int = 3, emb_dim: int = 64, n_freq: int = 5, hidden: int = 256):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(n_freq, dtype=torch.float32)) * math.pi, persistent=False)
        feat = in_dim * (1 + 2 * n_freq)
        self.mlp = nn.Sequential(nn.Linear(feat, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                                 nn.ReLU(inplace=True), nn.Linear(hidden, emb_dim))

    def forward(self, r):
        a = r[..., None] * self.freqs
        f = torch.cat([r, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], dim=-1)
        return F.normalize(self.mlp(f), dim=-1)


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
