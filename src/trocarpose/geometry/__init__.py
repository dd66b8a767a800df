"""Geometry core: rigid transforms, 5-DoF axis poses, symmetry-aware errors, S²/SO(3) grids."""

from .axis import Pose5D, R_facing_axis, R_from_axis, axis_from_R, normalize, rotation_between
from .errors import (
    angle_between_deg,
    axis_error_deg,
    roll_error_deg,
    rotation_error_deg,
    translation_abs_error,
    translation_error_euclid,
)
from .sampling import RotationKNN, SphereKNN, fibonacci_sphere, so3_knn, spacing_stats_deg, super_fibonacci_so3
from .transforms import (
    R_to_quat,
    R_to_rvec,
    Rt_to_T,
    T_to_Rt,
    compose,
    invert,
    project_to_SO3,
    quat_to_R,
    rvec_to_R,
    skew,
    transform_points,
)

__all__ = [
    "Pose5D", "R_facing_axis", "R_from_axis", "axis_from_R", "normalize", "rotation_between",
    "angle_between_deg", "axis_error_deg", "roll_error_deg", "rotation_error_deg", "translation_abs_error",
    "translation_error_euclid",
    "RotationKNN", "SphereKNN", "fibonacci_sphere", "so3_knn", "spacing_stats_deg", "super_fibonacci_so3",
    "R_to_quat", "R_to_rvec", "Rt_to_T", "T_to_Rt", "compose", "invert", "project_to_SO3",
    "quat_to_R", "rvec_to_R", "skew", "transform_points",
]
