"""Optional smoothing of a trocar's 5-DoF state (position and axis; an so3 model's whole rotation
too) and jump detection.

The filter is an exponential moving average — the steady state of a Kalman filter on a
random-walk state (Brown, *Smoothing, Forecasting and Prediction*, 1963) — on the position and
on the axis (normalised linear blend, i.e. a small-step slerp).  It is off by default: with a
moving camera the trocar moves in the camera frame, and any smoothing lags.

A jump is never hidden: when the raw measurement moves more than ``jump_mm`` across the viewing
ray, more than ``jump_depth_mm`` along it, or turns more than ``jump_deg`` from the previous raw
measurement, the frame is flagged (``"jump": true`` in the JSON) and the filter restarts at the
measurement instead of averaging it away.  Two distances because a monocular pose is an order of
magnitude less certain in depth than across the image (demo scene: 0.06 mm median lateral and
0.63 mm median depth change between frames): one 3-D threshold either fires on depth noise or
lets a lateral jump of many times the lateral noise through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import angle_between_deg, project_to_SO3, rotation_between, rotation_error_deg


def split_along_ray(step: np.ndarray, position: np.ndarray) -> tuple[float, float]:
    """(lateral, depth) [mm]: the length of a 3-D step (3,) [mm] across and along the camera's
    viewing ray through ``position`` (3,) [mm, camera frame]; depth is signed (+: away)."""
    step, position = np.asarray(step, dtype=float), np.asarray(position, dtype=float)
    n = float(np.linalg.norm(position))
    ray = position / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
    along = float(step @ ray)
    return float(np.linalg.norm(step - along * ray)), along


def is_jump(prev_pos: np.ndarray | None, prev_axis: np.ndarray | None, pos: np.ndarray, axis: np.ndarray,
            jump_mm: float, jump_deg: float, jump_depth_mm: float | None = None,
            prev_rotation: np.ndarray | None = None, rotation: np.ndarray | None = None) -> bool:
    """True when (pos, axis) differs from the previous raw measurement by > jump_mm [mm] across the
    viewing ray, > jump_depth_mm [mm] along it (None: jump_mm as well), or > jump_deg [deg] in
    axis, or, with both whole rotations (3,3) given (an so3 model), in the whole rotation (a
    turn about the axis alone, e.g. a near-symmetric object's mode switch, counts too)."""
    if prev_pos is None or prev_axis is None:
        return False
    lateral, depth = split_along_ray(np.asarray(pos, dtype=float) - prev_pos, pos)
    turn = float(angle_between_deg(prev_axis, axis))
    if prev_rotation is not None and rotation is not None:
        turn = max(turn, float(rotation_error_deg(prev_rotation, rotation)))
    return bool(lateral > jump_mm or abs(depth) > (jump_mm if jump_depth_mm is None else jump_depth_mm)
                or turn > jump_deg)


@dataclass
class PoseSmoother:
    """EMA on (position [mm], unit axis).  alpha: weight of the previous state (0 = no smoothing)."""

    alpha: float = 0.5
    position: np.ndarray | None = None
    axis: np.ndarray | None = None
    rotation: np.ndarray | None = None  # an so3 model's whole rotation, averaged alike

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

    def update_rotation(self, rotation: np.ndarray, axis: np.ndarray, reset: bool = False) -> np.ndarray:
        """The same average of whole rotations (3,3) (the chordal mean, projected back onto SO(3):
        Hartley et al., "Rotation averaging", IJCV 2013, sec. 5.3), turned so that its z column is
        ``axis`` (the smoothed axis of :meth:`update`) with the least rotation."""
        rotation = np.asarray(rotation, dtype=float).reshape(3, 3)
        if reset or self.rotation is None:
            self.rotation = rotation.copy()
        else:
            self.rotation = project_to_SO3(self.alpha * self.rotation + (1.0 - self.alpha) * rotation)
        return rotation_between(self.rotation[:, 2], axis) @ self.rotation
