"""Pose errors that respect the trocar's continuous symmetry about z.

Shapes broadcast; angles are returned in degrees, distances in the input's unit (mm).
"""

from __future__ import annotations

import numpy as np


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors a and b (...,3) in degrees.

    The paper's R_error = arccos(a·b / |a||b|) loses precision near 0° and 180°; the equivalent
    atan2(|a×b|, a·b) is stable everywhere (Kahan, "How futile are mindless assessments of
    roundoff in floating-point computation?", 2006, §12).

    A zero-length vector has no direction, so its angle is NaN (atan2(0, 0) would say 0°, a
    perfect score for a missing axis).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))
    zero = (np.linalg.norm(a, axis=-1) < 1e-12) | (np.linalg.norm(b, axis=-1) < 1e-12)
    return np.where(zero, np.nan, ang)


def axis_error_deg(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Symmetry-aware rotation error: angle between the z-axes of two rotations (...,3,3) [deg]."""
    return angle_between_deg(np.asarray(R_true)[..., :, 2], np.asarray(R_est)[..., :, 2])


def rotation_error_deg(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Full geodesic rotation error (...,3,3) -> (...) [deg], for non-symmetric objects.

    θ = arccos((tr(R_trueᵀ R_est) - 1) / 2), computed via the rotation vector for stability.
    """
    from .transforms import R_to_rvec

    D = np.swapaxes(np.asarray(R_true, dtype=float), -1, -2) @ np.asarray(R_est, dtype=float)
    return np.degrees(np.linalg.norm(R_to_rvec(D), axis=-1))


def roll_error_deg(R_true: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Error about the model z-axis alone (...,3,3) -> (...) [deg, 0-180]: the twist of
    D = R_trueᵀ R_est in its swing-twist decomposition D = swing · Rz(twist), for an object that
    is *not* symmetric about z (the axis error measures the swing's part).

    The twist quaternion is (0, 0, q_z, q_w) of D normalised, so twist = 2 atan2(q_z, q_w); with
    4 q_w q_z = D₁₀ - D₀₁ and 4 q_w² = 1 + tr D (Shepperd 1978) this is
    2 atan2(D₁₀ - D₀₁, 1 + tr D), which needs no quaternion and no division (swing-twist:
    Dobrowolski, "Swing-twist decomposition in Clifford algebra", arXiv:1506.05481, 2015).  At a
    swing of exactly 180° the twist is undefined; this gives 0° there.
    """
    D = np.swapaxes(np.asarray(R_true, dtype=float), -1, -2) @ np.asarray(R_est, dtype=float)
    tw = 2.0 * np.arctan2(D[..., 1, 0] - D[..., 0, 1], 1.0 + np.trace(D, axis1=-2, axis2=-1))
    return np.abs(np.degrees(np.arctan2(np.sin(tw), np.cos(tw))))


def translation_abs_error(t_true: np.ndarray, t_est: np.ndarray) -> np.ndarray:
    """Per-axis absolute translation error |t_est - t_true| (...,3) [mm], as in the paper's Table 2."""
    return np.abs(np.asarray(t_est, dtype=float) - np.asarray(t_true, dtype=float))


def translation_error_euclid(t_true: np.ndarray, t_est: np.ndarray) -> np.ndarray:
    """Euclidean translation error ||t_est - t_true|| (...) [mm]."""
    return np.linalg.norm(np.asarray(t_est, dtype=float) - np.asarray(t_true, dtype=float), axis=-1)
