"""The trocar detector network: a tiny CenterNet in plain PyTorch (training and export only).

Design (see detector_card.md for the numbers):

* Input: the camera image downscaled by 2 (1280x960 -> 640x480).  A 23G trocar hub (2.4 mm)
  spans 15-30 px at full resolution 100-200 mm away, so 7-15 px at the input, and at output
  stride 4 it covers 2-4 heatmap cells: enough for a clean peak and a sub-pixel offset, while
  the stride-4 output (160x120 cells) is cheap.  Full resolution would cost 4x the time for no
  gain in recall; a downscale by 4 would leave the smallest trocars at 1 heatmap cell.
* Encoder to stride 16 (receptive field ~100 input px, a few trocar diameters: enough context
  to tell a trocar from a dark vein or a marker corner), then a two-level FPN-style decoder back
  to stride 4, and one shared 3x3 head that outputs the 7 channels described in
  :mod:`trocarpose.detect.heatmap`.
* About 0.13 M parameters; ~9 ms per 640x480 frame in ONNX Runtime on 2 CPU cores, leaving
  the rest of a 33 ms (30 fps) frame budget to the pose network and tracker.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .heatmap import N_OUT


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class Residual(nn.Module):
    """3x3 conv-BN-ReLU with an identity shortcut (He et al., CVPR 2016)."""

    def __init__(self, c: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x):
        return F.relu(x + self.conv(x))


class CenterNetTiny(nn.Module):
    """Input (B,3,H,W) normalised image, H and W multiples of 16; output (B,7,H/4,W/4).

    ``forward`` returns raw logits for channels 0, 5, 6; :meth:`postprocess` applies the
    sigmoids (the exported ONNX graph includes them).
    """

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 48, 64), head: int = 32):
        super().__init__()
        c1, c2, c3, c4 = widths
        self.stem = _cbr(3, c1, 2)  # /2
        self.s4 = nn.Sequential(_cbr(c1, c2, 2), Residual(c2), Residual(c2))  # /4: small trocars vs clutter
        self.s8 = nn.Sequential(_cbr(c2, c3, 2), Residual(c3))  # /8
        self.s16 = nn.Sequential(_cbr(c3, c4, 2), Residual(c4))  # /16
        self.lat16 = nn.Conv2d(c4, c3, 1)
        self.lat8 = nn.Conv2d(c3, c2, 1)
        self.fuse8 = _cbr(c3, c3)
        self.head = nn.Sequential(_cbr(c2, head), nn.Conv2d(head, N_OUT, 1))
        # CenterNet's prior: background probability ~0.99 at the start keeps the focal loss stable.
        nn.init.constant_(self.head[-1].bias, 0.0)
        with torch.no_grad():
            self.head[-1].bias[0] = -math.log((1 - 0.01) / 0.01)
            self.head[-1].bias[1:5] = math.log(6.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f4 = self.s4(self.stem(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        p8 = self.fuse8(f8 + F.interpolate(self.lat16(f16), scale_factor=2.0, mode="nearest"))
        p4 = f4 + F.interpolate(self.lat8(p8), scale_factor=2.0, mode="nearest")
        return self.head(p4)

    @staticmethod
    def postprocess(raw: torch.Tensor) -> torch.Tensor:
        """Raw output -> the decoded layout of :mod:`trocarpose.detect.heatmap` (sigmoid heat/offset)."""
        return torch.cat([torch.sigmoid(raw[:, :1]), raw[:, 1:5], torch.sigmoid(raw[:, 5:7])], 1)


class ExportWrapper(nn.Module):
    """What goes into the ONNX file: the network followed by its sigmoids."""

    def __init__(self, net: CenterNetTiny):
        super().__init__()
        self.net = net

    def forward(self, x):
        return CenterNetTiny.postprocess(self.net(x))


def focal_loss(logits: torch.Tensor, target: torch.Tensor, ignore: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (Zhou et al. 2019, eq. 1; alpha=2, beta=4).

    logits, target, ignore: (B,1,h,w); normalised by the number of object centres.
    """
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    logp, log1mp = F.logsigmoid(logits), F.logsigmoid(-logits)
    pos = (target >= 1.0).float()
    keep = 1.0 - ignore
    pos_loss = -((1 - p) ** 2 * logp * pos)
    neg_loss = -((1 - target) ** 4 * p**2 * log1mp * (1 - pos) * keep)
    n = pos.sum().clamp(min=1.0)
    return (pos_loss.sum() + neg_loss.sum()) / n


def regression_loss(raw: torch.Tensor, reg: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """L1 losses at object centres: (log-ltrb loss, offset loss); raw (B,7,h,w), reg (B,6,h,w)."""
    n = mask.sum().clamp(min=1.0)
    l_box = (torch.abs(raw[:, 1:5] - reg[:, :4]) * mask).sum() / (4 * n)
    l_off = (torch.abs(torch.sigmoid(raw[:, 5:7]) - reg[:, 4:]) * mask).sum() / (2 * n)
    return l_box, l_off


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
