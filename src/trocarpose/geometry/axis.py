"""5-DoF poses of rotationally symmetric objects: a position and a unit axis.

The trocar is symmetric about its model z-axis, so only the z column of R_m2c is observable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .transforms import Rt_to_T, skew


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; raises ValueError on zero-length or non-finite input."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero-length or non-finite vector")
    return v / n


def axis_from_R(R: np.ndarray) -> np.ndarray:
    """Symmetry axis in the camera frame (...,3): the z column of R_m2c (...,3,3)."""
    return np.asarray(R, dtype=float)[..., :, 2].copy()


def R_from_axis(axis: np.ndarray) -> np.ndarray:
    """Canonical rotation (...,3,3) whose z column is ``axis`` (...,3).

    The minimal rotation taking e_z to the axis (rotation about e_z x axis by the angle between
    them), so the unobservable in-plane angle is fixed deterministically.  For axis = -e_z the
    rotation is π about the x-axis.
    """
    a = normalize(axis)
    z = np.array([0.0, 0.0, 1.0])
    c = a[..., 2]  # cos(angle) = a . e_z
    v = np.cross(np.broadcast_to(z, a.shape), a)  # sin(angle) * k
    K = skew(v)
    # 1 + c cancels near -e_z; sin² / (1 - c) is the same number without the cancellation, so
    # only the pole itself (sin = 0) needs the special case.
    sin2 = a[..., 0] ** 2 + a[..., 1] ** 2
    anti = (c < 0) & (sin2 < 1e-300)
    one_plus_c = np.where(c < 0, sin2 / (1.0 - np.minimum(c, 0.0)), 1.0 + c)
    denom = np.where(anti, 1.0, one_plus_c)[..., None, None]
    R = np.eye(3) + K + (K @ K) / denom  # Rodrigues with (1-cos)/sin² = 1/(1+cos)
    R = np.where(anti[..., None, None], np.diag([1.0, -1.0, -1.0]), R)
    return R


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation (3,3) taking the direction of ``a`` (3,) onto that of ``b`` (3,): about
    a x b by the angle between them (Möller and Hughes, "Efficiently building a matrix to rotate
    one vector to another", J. Graphics Tools 4(4), 1999).  Used to move a full rotation's z column
    onto a smoothed axis while keeping its roll.  For b = -a: π about an axis perpendicular to a.
    """
    a, b = normalize(np.asarray(a, dtype=float).reshape(3)), normalize(np.asarray(b, dtype=float).reshape(3))
    v, c = np.cross(a, b), float(a @ b)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        p = p / np.linalg.norm(p)
        return 2.0 * np.outer(p, p) - np.eye(3)
    # Rodrigues about the unit axis, the angle from atan2: no 1/(1 + c), which cancels near -a.
    # Near -a the cross product's rounding (~1e-16 / s) tilts the axis towards a: removed.
    u = v / s
    u = u - (u @ a) * a
    K = skew(u / np.linalg.norm(u))
    theta = np.arctan2(s, c)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def R_facing_axis(axis: np.ndarray) -> np.ndarray:
    """A rotation (3,3) whose z column is ``axis`` (3,), with a roll that turns smoothly with the
    axis wherever it faces the camera (a trocar seen from outside the eye): the minimal rotation
    from -e_z to the axis (:func:`rotation_between`) applied to diag(1, -1, -1), which takes e_z to
    -e_z.  Singular only at axis = +e_z, pointing away from the camera, where no hub is seen.

    :func:`R_from_axis` (the minimal rotation from +e_z) is singular at -e_z, the trocar seen
    end-on: there a 0.8° change of axis turned its 4x4 pose 180° about the axis, which a
    controller aligning a tool frame with it would follow.  Poses handed out as 4x4 matrices
    therefore use this one; the unobservable roll stays a convention either way."""
    return rotation_between(np.array([0.0, 0.0, -1.0]), axis) @ np.diag([1.0, -1.0, -1.0])


@dataclass
class Pose5D:
    """A trocar's observable pose: entry point and axis, both in the camera frame.

    position_mm: (3,) model origin in the camera frame [mm].
    axis: (3,) unit symmetry axis (model +z) in the camera frame.
    """

    position_mm: np.ndarray
    axis: np.ndarray

    @classmethod
    def from_Rt(cls, R: np.ndarray, t: np.ndarray) -> "Pose5D":
        return cls(np.asarray(t, dtype=float).reshape(3).copy(), axis_from_R(R))

    def to_Rt(self) -> tuple[np.ndarray, np.ndarray]:
        """A full pose (R (3,3), t (3,) [mm]) whose roll about the axis is a convention that turns
        smoothly with every axis facing the camera (:func:`R_facing_axis`)."""
        return R_facing_axis(self.axis), np.asarray(self.position_mm, dtype=float).copy()

    def to_T(self) -> np.ndarray:
        return Rt_to_T(*self.to_Rt())
