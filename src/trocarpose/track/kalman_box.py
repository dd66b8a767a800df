"""Constant-velocity Kalman filter on an image box, one per tracked trocar (SORT's motion model).

State x = [u, v, w, h, u', v', w', h'] (box centre and size [px] and their rates [px/frame]),
measurement z = [u, v, w, h].  Bewley et al. (SORT, ICIP 2016, reference ``sort.py``) use
[u, v, s, r] (area and a constant aspect ratio); a trocar box is nearly square and only 15-30 px
wide, so the linear width/height state is as good, keeps the model linear, and lets the noise be
set in pixels.  The equations are the textbook discrete Kalman filter (Kalman 1960; Bar-Shalom,
Li & Kirubarajan, *Estimation with Applications to Tracking and Navigation*, 2001, §6.3.2 for the
white-noise-acceleration process noise):

    predict:  x⁻ = F x,   P⁻ = F P Fᵀ + Q,   F = [[I, dt I], [0, I]],
              Q = σ_a² [[dt⁴/4 I, dt³/2 I], [dt³/2 I, dt² I]]   (per coordinate)
    update:   y = z - H x⁻,  S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹,  x = x⁻ + K y,  P = (I - K H) P⁻

Noise is scaled with the box size (a larger box moves more pixels for the same camera motion)
plus a floor in pixels, because a camera moving over a 20 px trocar easily shifts it by more
than its own size between frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_H = np.hstack([np.eye(4), np.zeros((4, 4))])


@dataclass
class KalmanBoxParams:
    """Noise model [px, px/frame, px/frame²]; each std = floor + fraction x box size (max(w, h))."""

    acc_center_px: float = 3.0  # σ of the centre's acceleration (camera shake, hand motion)
    acc_center_frac: float = 0.10
    acc_size_px: float = 0.3  # σ of the size's acceleration (zoom)
    acc_size_frac: float = 0.02
    meas_center_px: float = 0.7  # σ of a detector's box centre
    meas_center_frac: float = 0.05
    meas_size_px: float = 1.0
    meas_size_frac: float = 0.10
    init_vel_center_px: float = 15.0  # σ of the unknown initial centre velocity
    init_vel_size_px: float = 1.0
    min_size_px: float = 2.0  # a predicted box never shrinks below this


def xywh_to_z(box: np.ndarray) -> np.ndarray:
    """(x, y, w, h) top-left box (...,4) -> (u, v, w, h) centre box (...,4)."""
    b = np.asarray(box, dtype=float)
    return np.concatenate([b[..., :2] + b[..., 2:] / 2.0, b[..., 2:]], axis=-1)


def z_to_xywh(z: np.ndarray) -> np.ndarray:
    """(u, v, w, h) centre box (...,4) -> (x, y, w, h) top-left box (...,4)."""
    z = np.asarray(z, dtype=float)
    return np.concatenate([z[..., :2] - z[..., 2:] / 2.0, z[..., 2:]], axis=-1)


def transition(dt: float) -> np.ndarray:
    """F (8,8) of the constant-velocity model for a step of ``dt`` frames."""
    F = np.eye(8)
    F[:4, 4:] = dt * np.eye(4)
    return F


def process_noise(dt: float, sigma_acc: np.ndarray) -> np.ndarray:
    """Q (8,8) for white-noise acceleration with per-coordinate std ``sigma_acc`` (4,) [px/frame²]."""
    q = np.asarray(sigma_acc, dtype=float) ** 2
    Q = np.zeros((8, 8))
    idx = np.arange(4)
    Q[idx, idx] = q * dt**4 / 4.0
    Q[idx, idx + 4] = Q[idx + 4, idx] = q * dt**3 / 2.0
    Q[idx + 4, idx + 4] = q * dt**2
    return Q


class KalmanBox:
    """Kalman filter of one box; ``box`` properties give (x, y, w, h) in full-image pixels."""

    def __init__(self, box_xywh: np.ndarray, params: KalmanBoxParams | None = None):
        self.params = params or KalmanBoxParams()
        z = xywh_to_z(box_xywh)
        if not np.all(np.isfinite(z)) or z[2] <= 0 or z[3] <= 0:
            raise ValueError(f"invalid box {np.asarray(box_xywh).tolist()}")
        self.x = np.concatenate([z, np.zeros(4)])
        p = self.params
        R = self.measurement_noise(z)
        vel = np.array([p.init_vel_center_px] * 2 + [p.init_vel_size_px] * 2)
        self.P = np.diag(np.concatenate([np.diag(R), vel**2]))

    # -- noise ---------------------------------------------------------------------------
    def _size(self, z: np.ndarray | None = None) -> float:
        z = self.x if z is None else z
        return float(max(z[2], z[3]))

    def measurement_noise(self, z: np.ndarray) -> np.ndarray:
        p, s = self.params, self._size(z)
        c = p.meas_center_px + p.meas_center_frac * s
        w = p.meas_size_px + p.meas_size_frac * s
        return np.diag([c * c, c * c, w * w, w * w])

    def acceleration_std(self) -> np.ndarray:
        p, s = self.params, self._size()
        c = p.acc_center_px + p.acc_center_frac * s
        w = p.acc_size_px + p.acc_size_frac * s
        return np.array([c, c, w, w])

    # -- filter --------------------------------------------------------------------------
    def predict(self, dt: float = 1.0) -> np.ndarray:
        """Advance by ``dt`` frames; returns the predicted (x, y, w, h)."""
        F = transition(dt)
        Q = process_noise(dt, self.acceleration_std())
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q
        m = self.params.min_size_px
        for i in (2, 3):  # SORT zeroes a shrinking area rate before it turns negative; same idea
            if self.x[i] < m:
                self.x[i] = m
                self.x[i + 4] = max(self.x[i + 4], 0.0)
        return self.box

    def update(self, box_xywh: np.ndarray) -> np.ndarray:
        """Fuse a measured box (x, y, w, h); returns the corrected box."""
        z = xywh_to_z(box_xywh)
        R = self.measurement_noise(z)
        y = z - _H @ self.x
        S = _H @ self.P @ _H.T + R
        K = np.linalg.solve(S, _H @ self.P).T  # P Hᵀ S⁻¹ with S, P symmetric
        self.x = self.x + K @ y
        IKH = np.eye(8) - K @ _H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric positive definite
        return self.box

    @property
    def box(self) -> np.ndarray:
        """Current (x, y, w, h) [px]."""
        return z_to_xywh(self.x[:4])

    @property
    def center(self) -> np.ndarray:
        return self.x[:2].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Centre velocity (u', v') [px/frame]."""
        return self.x[4:6].copy()
