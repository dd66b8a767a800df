"""Optional smoothing of a trocar's 5-DoF state (position and axis) and jump detection.

The filter is an exponential moving average — the steady state of a Kalman filter on a
random-walk state (Brown, *Smoothing, Forecasting and Prediction*, 1963) — on the position and
on the axis (normalised linear blend, i.e. a small-step slerp).  It is off by default: with a
moving camera the trocar moves in the camera frame, and any smoothing lags.

A jump is never hidden: when the raw measurement moves more than ``jump_mm`` or turns more than
``jump_deg`` from the previous raw measurement, the frame is flagged (``"jump": true`` in the
JSON) and the filter restarts at the measurement instead of averaging it away.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import angle_between_deg


def is_jump(prev_pos: np.ndarray | None, prev_axis: np.ndarray | None, pos: np.ndarray, axis: np.ndarray,
            jump_mm: float, jump_deg: float) -> bool:
    """True when (pos, axis) differs from the previous raw measurement by > jump_mm [mm] or > jump_deg [deg]."""
    if prev_pos is None or prev_axis is None:
        return False
    return bool(np.linalg.norm(np.asarray(pos) - prev_pos) > jump_mm
                or float(angle_between_deg(prev_axis, axis)) > jump_deg)


@dataclass
class PoseSmoother:
    """EMA on (position [mm], unit axis).  alpha: weight of the previous state (0 = no smoothing)."""

    alpha: float = 0.5
    position: np.ndarray | None = None
    axis: np.ndarray | None = None

    def __post_init__(self):
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {self.alpha}")

    def update(self, position: np.ndarray, axis: np.ndarray, reset: bool = False) -> tuple[np.ndarray, np.ndarray]:
        position = np.asarray(position, dtype=float)
        axis = np.asarray(axis, dtype=float)
        if reset or self.position is None:
            self.position, self.axis = position.copy(), axis / np.linalg.norm(axis)
        else:
            a = self.alpha
            self.position = a * self.position + (1.0 - a) * position
            m = a * self.axis + (1.0 - a) * axis
            n = np.linalg.norm(m)
            self.axis = m / n if n > 1e-9 else axis / np.linalg.norm(axis)
        return self.position.copy(), self.axis.copy()
