"""Camera and lighting effects applied to a composed frame: spotlight, vignette, white balance,
saturation and hue, exposure, defocus or motion blur, sensor noise, JPEG quality.

Everything is a handful of full-frame OpenCV calls on uint8 images (cv2.multiply, cv2.transform,
cv2.LUT, one blur, cv2.addWeighted): about 10 ms at 1280x960.  Parameters are drawn first
(:func:`sample_photometric`) so they can be logged or reused, then applied
(:func:`apply_photometric`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LUMA = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass
class Photometric:
    """Drawn effect parameters for one image (RGB order).

    spot_center: (u, v) [px] of the spotlight; spot_sigma: its radius [fraction of the diagonal];
    spot_floor: brightness far from the spot (0..1); vignette: darkening at the corners (0..1);
    tint: (3,) light colour gains; gain: exposure gain; gamma: tone curve exponent;
    saturation, hue_deg: colour jitter; blur: ("none"|"defocus"|"motion", size, angle_deg);
    noise_sigma: sensor noise std [grey levels]; jpeg_quality: 0..100 for the written file.
    """

    spot_center: tuple[float, float]
    spot_sigma: float
    spot_floor: float
    vignette: float
    tint: tuple[float, float, float]
    gain: float
    gamma: float
    saturation: float
    hue_deg: float
    blur: tuple[str, float, float]
    noise_sigma: float
    jpeg_quality: int


def sample_photometric(rng: np.random.Generator, width: int, height: int, focus: tuple[float, float] | None,
                       tint: tuple[float, float, float]) -> Photometric:
    """Draw effects; the spotlight points near ``focus`` (u, v) (the trocars/eye) when given."""
    if focus is not None and rng.random() < 0.8:
        c = (focus[0] + rng.normal(0, 0.15 * width), focus[1] + rng.normal(0, 0.15 * height))
    else:
        c = (rng.uniform(0, width), rng.uniform(0, height))
    r = rng.random()
    if r < 0.55:
        blur = ("defocus", float(rng.uniform(0.3, 1.3)), 0.0)
    elif r < 0.7:
        blur = ("motion", float(rng.integers(3, 10)), float(rng.uniform(0, 180)))
    elif r < 0.8:
        blur = ("defocus", float(rng.uniform(1.3, 2.5)), 0.0)
    else:
        blur = ("none", 0.0, 0.0)
    return Photometric(
        spot_center=(float(c[0]), float(c[1])),
        spot_sigma=float(rng.uniform(0.25, 0.9)),
        spot_floor=float(rng.uniform(0.25, 0.9)),
        vignette=float(rng.uniform(0.0, 0.45)),
        tint=tuple(float(x) for x in tint),
        gain=float(np.exp(rng.normal(0.05, 0.25))),
        gamma=float(np.exp(rng.normal(0.0, 0.15))),
        saturation=float(rng.uniform(0.6, 1.35)),
        hue_deg=float(rng.normal(0, 5)),
        blur=blur,
        noise_sigma=float(rng.uniform(1.0, 7.0)),
        jpeg_quality=int(rng.integers(70, 96)),
    )


def gain_map(p: Photometric, width: int, height: int) -> np.ndarray:
    """(H,W,3) uint8 light gain, 128 = x1: warm spotlight falloff x vignette x exposure."""
    gw, gh = 64, max(2, int(round(64 * height / width)))
    sx, sy = width / gw, height / gh
    x = (np.arange(gw, dtype=np.float32) + 0.5) * sx
    y = (np.arange(gh, dtype=np.float32) + 0.5) * sy
    X, Y = np.meshgrid(x, y)
    diag = float(np.hypot(width, height))
    d2 = ((X - p.spot_center[0]) ** 2 + (Y - p.spot_center[1]) ** 2) / (p.spot_sigma * diag) ** 2
    spot = p.spot_floor + (1 - p.spot_floor) * np.exp(-0.5 * d2)
    r2 = ((X - width / 2) ** 2 + (Y - height / 2) ** 2) / (0.5 * diag) ** 2
    vig = 1 - p.vignette * r2 * r2
    g = (spot * vig * p.gain / max(spot.max(), 1e-3) * 1.1)[..., None] * np.asarray(p.tint, np.float32)
    small = np.clip(g * 128.0, 0, 255).astype(np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


def color_matrix(p: Photometric) -> np.ndarray:
    """3x3 RGB matrix: saturation about the luma axis, then a hue rotation about the grey axis."""
    s = p.saturation
    S = s * np.eye(3, dtype=np.float32) + (1 - s) * np.ones((3, 1), np.float32) * LUMA[None, :]
    a = np.radians(p.hue_deg)
    k = np.ones(3, np.float32) / np.sqrt(3)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], np.float32)
    Rh = np.eye(3, dtype=np.float32) + np.sin(a) * Kx + (1 - np.cos(a)) * (Kx @ Kx)
    return (Rh @ S).astype(np.float32)


def tone_lut(p: Photometric) -> np.ndarray:
    x = np.arange(256, dtype=np.float32) / 255.0
    y = np.clip(x, 0, 1) ** p.gamma
    return np.clip(y * 255.0 + 0.5, 0, 255).astype(np.uint8)


def motion_kernel(length: float, angle_deg: float) -> np.ndarray:
    n = int(length) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    a = np.radians(angle_deg)
    dx, dy = np.cos(a) * c, np.sin(a) * c
    cv2.line(k, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1, cv2.LINE_AA)
    return k / k.sum()


def make_noise_tile(seed: int, width: int, height: int) -> np.ndarray:
    """(H+64, W+64, 3) uint8 Gaussian noise, mean 128, std 32, made once per worker."""
    rng = np.random.default_rng([int(seed), 0x6E6F6973])  # "nois"
    n = rng.standard_normal((height + 64, width + 64, 3), dtype=np.float32)
    return np.clip(n * 32.0 + 128.0, 0, 255).astype(np.uint8)


def apply_photometric(img: np.ndarray, p: Photometric, noise_tile: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Apply the effects to an RGB uint8 frame (H,W,3); returns a new array."""
    h, w = img.shape[:2]
    out = cv2.multiply(img, gain_map(p, w, h), scale=1.0 / 128.0)
    out = cv2.transform(out, color_matrix(p))
    out = cv2.LUT(out, tone_lut(p))
    kind, size, angle = p.blur
    if kind == "defocus" and size > 0:
        out = cv2.GaussianBlur(out, (0, 0), size)
    elif kind == "motion":
        out = cv2.filter2D(out, -1, motion_kernel(size, angle))
    if p.noise_sigma > 0:
        y0, x0 = int(rng.integers(0, 64)), int(rng.integers(0, 64))
        a = p.noise_sigma / 32.0
        out = cv2.addWeighted(out, 1.0, noise_tile[y0:y0 + h, x0:x0 + w], a, -128.0 * a)
    return out
