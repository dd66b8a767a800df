"""Translation as (δx, δy, δz) relative to a crop (CDPN/SC6D "scale-invariant translation").

δx, δy: offset of the projected model origin from the crop centre, in units of the crop side
(so they do not depend on the crop's resolution); δz: zoom-invariant depth,
log(t_z / (f_crop · DZ0)), where f_crop = sqrt(fx fy) · N / S is the focal length of the resized
crop camera.  t_z / f_crop is the depth divided by the crop zoom (Li et al., "CDPN", ICCV 2019,
eq. 3: δz = t_z / r with r the zoom ratio), made independent of the camera's focal length too, so
one network serves cameras with different f.  The log makes an error in δz a relative depth error,
and DZ0 [mm per crop px] centres it near 0 for the default crop.
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera
from .crop import CropBox

DZ0 = 0.076  # ≈ 2.43 mm hub diameter over 32 crop px: a trocar filling half a 64-px crop


def crop_focal(camera: Camera, box: CropBox) -> float:
    """Focal length [crop px] of the resized crop camera."""
    return float(np.sqrt(camera.fx * camera.fy) * box.scale)


def encode_translation(t_mm: np.ndarray, camera: Camera, box: CropBox, dz0: float = DZ0) -> np.ndarray:
    """Model origin t (3,) [mm, camera frame] -> (δx, δy, δz) (3,) for this crop."""
    t = np.asarray(t_mm, dtype=float).reshape(3)
    uv = camera.project(t[None])[0]
    dxy = (uv - np.array([box.cu, box.cv])) / box.side
    dz = np.log(t[2] / (crop_focal(camera, box) * dz0))
    return np.array([dxy[0], dxy[1], dz])


def decode_translation(delta: np.ndarray, camera: Camera, box: CropBox, dz0: float = DZ0) -> np.ndarray:
    """(δx, δy, δz) (3,) -> model origin t (3,) [mm, camera frame]; exact inverse of encode."""
    d = np.asarray(delta, dtype=float).reshape(3)
    uv = np.array([box.cu, box.cv]) + box.side * d[:2]
    z = np.exp(d[2]) * crop_focal(camera, box) * dz0
    return camera.unproject(uv[None], z)[0]


def translation_sigma(delta_sigma: np.ndarray, t_mm: np.ndarray, camera: Camera, box: CropBox) -> np.ndarray:
    """1-sigma position uncertainty (3,) [mm, camera frame] from (δx, δy, δz) uncertainties (3,).

    First-order propagation (the delta method) through :func:`decode_translation` for independent
    δ errors: with X = (u - cx) z / fx, u = cu + S δx and z ∝ exp(δz), ∂X/∂δx = S z / fx,
    ∂X/∂δz = X, ∂Z/∂δz = Z (and likewise for Y); lens distortion and skew are ignored (a crop is
    small; OpenCV calibrations have zero skew).
    ``t_mm``: the decoded position (3,); δx, δy in crop-side units, δz in log depth.
    """
    sx, sy, sz = (float(v) for v in np.asarray(delta_sigma, dtype=float).reshape(3))
    X, Y, Z = (float(v) for v in np.asarray(t_mm, dtype=float).reshape(3))
    return np.array([np.hypot(box.side * Z / camera.fx * sx, X * sz),
                     np.hypot(box.side * Z / camera.fy * sy, Y * sz),
                     abs(Z) * sz])


# The network's visible fraction below which a hub counts as partly hidden (the evaluation's
# 0.9 bin edge), and the floor that keeps the uncertainty of an almost hidden hub finite.
PARTLY_VISIBLE = 0.9
VISIBLE_FLOOR = 0.25


def visible_fraction(visible_prob: np.ndarray, full_prob: np.ndarray) -> float:
    """The network's estimate of a hub's visible fraction: the sum of its visible-mask
    probabilities over that of its amodal (full) mask, in [0, 1] (the estimate of BOP's
    ``visib_fract``; 0.84 correlation with it on the acceptance set).

    visible_prob, full_prob: (N, N) per-pixel probabilities of one crop."""
    return float(np.clip(float(np.sum(visible_prob)) / max(float(np.sum(full_prob)), 1e-6), 0.0, 1.0))


def visibility_factor(visible: float | np.ndarray, power: float) -> float | np.ndarray:
    """max(visible, VISIBLE_FLOOR)^-power: how much a partly hidden hub's position sigma grows
    (``power`` calibrated at export, :func:`trocarpose.pose.export.calibrate_position_sigma`)."""
    return np.maximum(visible, VISIBLE_FLOOR) ** -float(power)
