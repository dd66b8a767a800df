"""Allocentric <-> egocentric orientation.

Under a pinhole camera an object translated sideways (same orientation in the camera frame) looks
rotated in the crop, because it is seen along a different ray.  What a crop shows depends on the
*allocentric* orientation: the orientation relative to the ray through the crop centre.  With
R_ray the minimal rotation taking the camera z-axis to that ray,

    R_allo = R_rayᵀ R_ego,      a_allo = R_rayᵀ a_ego

(Kundu et al., "3D-RCNN", CVPR 2018, §3.2; Li et al., "CDPN", ICCV 2019; SC6D §3.2 uses the same
trick).  The codebook lives in the allocentric frame; predictions are rotated back with R_ray.
"""

from __future__ import annotations

import numpy as np

from ..geometry import R_from_axis


def ray_rotation(ray: np.ndarray) -> np.ndarray:
    """R_ray (...,3,3): the minimal rotation taking e_z to the unit ray (...,3)."""
    return R_from_axis(ray)


def ego_to_allo_axis(axis_ego: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Axis (...,3) in the camera frame -> the crop's ray-aligned frame."""
    Rr = ray_rotation(ray)
    return np.einsum("...ji,...j->...i", Rr, np.asarray(axis_ego, dtype=float))


def allo_to_ego_axis(axis_allo: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Axis (...,3) in the ray-aligned frame -> the camera frame."""
    Rr = ray_rotation(ray)
    return np.einsum("...ij,...j->...i", Rr, np.asarray(axis_allo, dtype=float))


def ego_to_allo_R(R_ego: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Full rotation (...,3,3) in the camera frame -> ray-aligned frame (for non-symmetric objects)."""
    Rr = ray_rotation(ray)
    return np.swapaxes(Rr, -1, -2) @ np.asarray(R_ego, dtype=float)


def allo_to_ego_R(R_allo: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Full rotation (...,3,3) in the ray-aligned frame -> camera frame."""
    return ray_rotation(ray) @ np.asarray(R_allo, dtype=float)
