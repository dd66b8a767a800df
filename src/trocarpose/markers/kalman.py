"""Constant-velocity Kalman filter for the trocar position, with gating and a lost state.

State x = [p (3), v (3)] in mm and mm/s.  Process model: white-noise acceleration with spectral
density q = accel_sigma² (Bar-Shalom, Li & Kirubarajan, "Estimation with Applications to Tracking
and Navigation", 2001, §6.2.2: Q = q [[dt³/3, dt²/2], [dt²/2, dt]] ⊗ I₃).  Measurement noise is the
per-frame PnP covariance (floored), so a well-conditioned two-marker fit pulls harder than a
single oblique marker.  Measurements whose Mahalanobis distance exceeds the gate are treated as
outliers (an unresolved planar flip, a misdetection); ``max_rejects`` rejections in a row mean the
filter, not the measurements, is wrong, and it restarts from the next measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import TrocarposeError

STATUS_MEASURED, STATUS_PREDICTED, STATUS_LOST = "measured", "predicted", "lost"


def is_time(t) -> bool:
    """A timestamp the filter can step to: a finite real number of seconds (not a bool or None)."""
    return isinstance(t, (int, float, np.floating, np.integer)) and not isinstance(t, bool) and bool(np.isfinite(t))


@dataclass
class FilterOutput:
    """position_mm: (3,) or None when lost; cov_mm: (3,3) or None; status: measured|predicted|lost;
    rejected: a measurement was offered but gated out."""

    position_mm: np.ndarray | None
    cov_mm: np.ndarray | None
    status: str
    rejected: bool = False


class ConstantVelocityKalman:
    """accel_sigma: white-acceleration noise density [mm/s^1.5] (q = accel_sigma²; 50 keeps the
    predicted σ close to the actual prediction error of a hand-held pivoting camera);
    max_predict: frames predicted without a measurement before the track is lost;
    max_predict_sigma_mm: the track is also lost once the predicted 1-σ radius sqrt(tr P_pos)
    exceeds this (a prediction that uncertain is no longer a position); gate_chi2: 3-dof χ² gate (16.27 = 99.9 %);
    min_meas_sigma_mm: floor on the measurement σ per axis (the PnP covariance ignores
    calibration and model errors)."""

    def __init__(
        self,
        accel_sigma: float = 50.0,
        max_predict: int = 15,
        max_predict_sigma_mm: float = 2.0,
        gate_chi2: float = 16.27,
        max_rejects: int = 3,
        min_meas_sigma_mm: float = 0.03,
        init_vel_sigma: float = 50.0,
    ):
        self.q = float(accel_sigma) ** 2
        self.max_predict = int(max_predict)
        self.max_predict_sigma = float(max_predict_sigma_mm)
        self.gate = float(gate_chi2)
        self.max_rejects = int(max_rejects)
        self.min_var = float(min_meas_sigma_mm) ** 2
        self.init_vel_var = float(init_vel_sigma) ** 2
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self.misses = 0
        self.rejects = 0

    @property
    def initialized(self) -> bool:
        return self.x is not None

    def predicted_position(self, t: float) -> np.ndarray | None:
        """Where the filter expects the trocar at time t [s] (state not changed); None if not tracking."""
        if self.x is None:
            return None
        return self.x[:3] + max(float(t - self.t), 0.0) * self.x[3:]

    def _predict_to(self, t: float) -> None:
        dt = float(t - self.t)
        if not dt > 0.0:  # a late sample is fused at the filter's time; the clock never runs back
            return
        self.t = float(t)
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        I3 = np.eye(3)
        Q = self.q * np.block([[dt**3 / 3 * I3, dt**2 / 2 * I3], [dt**2 / 2 * I3, dt * I3]])
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def _meas_cov(self, R: np.ndarray | None) -> np.ndarray:
        R = np.eye(3) * self.min_var if R is None else np.asarray(R, dtype=float)
        if not np.all(np.isfinite(R)):
            R = np.eye(3) * 1e6
        w, V = np.linalg.eigh(0.5 * (R + R.T))
        return (V * np.maximum(w, self.min_var)) @ V.T

    def step(self, t: float, z: np.ndarray | None = None, R: np.ndarray | None = None) -> FilterOutput:
        """Advance to time t [s] and fuse measurement z (3,) [mm] with covariance R (3,3) if given."""
        if not is_time(t):
            raise TrocarposeError(f"Kalman step: time must be a finite number of seconds, got {t!r}")  # state untouched
        if z is not None and not np.all(np.isfinite(z)):
            z = None
        if not self.initialized:
            if z is None:
                return FilterOutput(None, None, STATUS_LOST)
            Rm = self._meas_cov(R)
            self.x = np.concatenate([np.asarray(z, float), np.zeros(3)])
            self.P = np.block([[Rm, np.zeros((3, 3))], [np.zeros((3, 3)), self.init_vel_var * np.eye(3)]])
            self.t, self.misses, self.rejects = float(t), 0, 0
            return FilterOutput(self.x[:3].copy(), self.P[:3, :3].copy(), STATUS_MEASURED)
        self._predict_to(t)
        rejected = False
        if z is not None:
            Rm = self._meas_cov(R)
            y = np.asarray(z, float) - self.x[:3]
            S = self.P[:3, :3] + Rm
            d2 = float(y @ np.linalg.solve(S, y))
            if d2 <= self.gate:
                K = self.P[:, :3] @ np.linalg.inv(S)
                self.x = self.x + K @ y
                I_KH = np.eye(6)
                I_KH[:, :3] -= K
                # Joseph form keeps P symmetric positive definite.
                self.P = I_KH @ self.P @ I_KH.T + K @ Rm @ K.T
                self.misses, self.rejects = 0, 0
                return FilterOutput(self.x[:3].copy(), self.P[:3, :3].copy(), STATUS_MEASURED)
            rejected = True
            self.rejects += 1
            if self.rejects >= self.max_rejects:
                self.reset()
                return self.step(t, z, R)
        self.misses += 1
        if self.misses > self.max_predict or np.sqrt(np.trace(self.P[:3, :3])) > self.max_predict_sigma:
            self.reset()
            return FilterOutput(None, None, STATUS_LOST, rejected)
        return FilterOutput(self.x[:3].copy(), self.P[:3, :3].copy(), STATUS_PREDICTED, rejected)
