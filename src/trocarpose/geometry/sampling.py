"""Uniform grids on the sphere S² (axis directions) and on SO(3), with nearest-neighbour look-up.

Choice for S²: the Fibonacci (golden-spiral) lattice.  It gives any number of points (not only
HEALPix's 12·4^k), is deterministic, needs no extra dependency and its cells have nearly equal
area (González, "Measurement of areas on a sphere using Fibonacci and latitude-longitude
lattices", Math. Geosci. 42, 2010).  Its nearest-neighbour spacing is about sqrt(4π/n) rad over the full sphere: for n = 4000 the
mean spacing is 3.11° and the max 3.20° (see :func:`spacing_stats_deg`; tested in
tests/test_geometry.py).

Choice for SO(3): Super-Fibonacci spirals (Alexa, "Super-Fibonacci Spirals: Fast,
Low-Discrepancy Sampling of SO(3)", CVPR 2022), the SO(3) analogue of the Fibonacci lattice.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .transforms import quat_to_R

_GOLDEN = (1.0 + 5.0**0.5) / 2.0


def fibonacci_sphere(n: int, min_z: float = -1.0) -> np.ndarray:
    """n unit vectors (n,3) spread uniformly over the part of S² with z >= min_z.

    ``min_z = -1`` covers the whole sphere; ``min_z = 0`` the hemisphere z >= 0; a trocar seen by
    a camera has its axis pointing towards the camera (z < 0 in the camera frame), so callers
    may pass a cap.  Points are equal-area in z (z uniform in [min_z, 1]), golden-angle in azimuth.
    """
    if n < 1:
        raise ValueError(f"fibonacci_sphere needs n >= 1, got {n}")
    i = np.arange(n, dtype=float) + 0.5
    z = 1.0 - (1.0 - min_z) * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = 2.0 * np.pi * i / _GOLDEN
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def super_fibonacci_so3(n: int) -> np.ndarray:
    """n rotations (n,3,3) spread uniformly over SO(3) (Alexa 2022, Algorithm 1)."""
    if n < 1:
        raise ValueError(f"super_fibonacci_so3 needs n >= 1, got {n}")
    phi = np.sqrt(2.0)
    psi = 1.533751168755204288118041  # root of ψ⁴ = ψ + 4
    i = np.arange(n, dtype=float)
    s = i + 0.5
    r = np.sqrt(s / n)
    R = np.sqrt(1.0 - s / n)
    alpha = 2.0 * np.pi * s / phi
    beta = 2.0 * np.pi * s / psi
    q = np.stack([r * np.sin(alpha), r * np.cos(alpha), R * np.sin(beta), R * np.cos(beta)], axis=1)
    return quat_to_R(q)


def spacing_stats_deg(points: np.ndarray) -> tuple[float, float]:
    """Mean and max nearest-neighbour angle [deg] of unit vectors (n,3)."""
    tree = cKDTree(points)
    d, _ = tree.query(points, k=2)
    ang = np.degrees(2.0 * np.arcsin(np.clip(d[:, 1] / 2.0, 0.0, 1.0)))
    return float(ang.mean()), float(ang.max())


class SphereKNN:
    """k-nearest-neighbour look-up on a set of unit vectors (n,3).

    The chord length |a - b| = 2 sin(θ/2) grows monotonically with the angle θ, so a Euclidean
    k-d tree answers angular queries exactly.
    """

    def __init__(self, points: np.ndarray):
        self.points = np.asarray(points, dtype=float)
        self._tree = cKDTree(self.points)

    def query(self, directions: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Return (angles_deg, indices), each (m,k) for directions (m,3) (or (k,) for one (3,))."""
        d = np.asarray(directions, dtype=float)
        single = d.ndim == 1
        d = np.atleast_2d(d)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        dist, idx = self._tree.query(d, k=k)
        dist = np.asarray(dist).reshape(len(d), -1)
        idx = np.asarray(idx).reshape(len(d), -1)
        ang = np.degrees(2.0 * np.arcsin(np.clip(dist / 2.0, 0.0, 1.0)))
        return (ang[0], idx[0]) if single else (ang, idx)

    def within(self, direction: np.ndarray, max_angle_deg: float) -> np.ndarray:
        """Indices of all grid points within ``max_angle_deg`` of one direction (3,)."""
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        chord = 2.0 * np.sin(np.radians(max_angle_deg) / 2.0)
        return np.asarray(self._tree.query_ball_point(d, chord), dtype=int)


class RotationKNN:
    """k-nearest-neighbour look-up on a set of rotations (n,3,3) by geodesic angle.

    Unit quaternions q and -q are one rotation, and |q1·q2| = cos(θ/2) (Hartley et al., IJCV 2013,
    §2.4).  Both copies of every rotation go into a Euclidean k-d tree: the nearer copy's chord
    |q1 - q2| = sqrt(2 - 2 cos(θ/2)) grows monotonically with θ and is at most sqrt(2), the other
    copy's at least sqrt(2), so the tree's nearest points are the geodesically nearest rotations.
    """

    def __init__(self, rotations: np.ndarray):
        from .transforms import R_to_quat

        self.quats = R_to_quat(np.asarray(rotations, dtype=float)).reshape(-1, 4)
        self.n = len(self.quats)
        self._tree = cKDTree(np.concatenate([self.quats, -self.quats]))

    def _q(self, rotations: np.ndarray) -> np.ndarray:
        from .transforms import R_to_quat

        return R_to_quat(np.asarray(rotations, dtype=float)).reshape(-1, 4)

    def query(self, rotations: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(angles_deg, indices), each (m,k) for rotations (m,3,3) (or (k,) for one (3,3))."""
        single = np.ndim(rotations) == 2
        q = self._q(rotations)
        k = int(min(max(k, 1), self.n))
        dist, idx = self._tree.query(q, k=k)
        dist = np.asarray(dist).reshape(len(q), -1)
        idx = np.asarray(idx).reshape(len(q), -1) % self.n
        ang = np.degrees(4.0 * np.arcsin(np.clip(dist / 2.0, 0.0, np.sqrt(0.5))))
        return (ang[0], idx[0]) if single else (ang, idx)

    def within(self, rotation: np.ndarray, max_angle_deg: float) -> np.ndarray:
        """Indices of all rotations within ``max_angle_deg`` (geodesic) of one rotation (3,3)."""
        theta = np.radians(min(float(max_angle_deg), 180.0))
        chord = np.sqrt(max(0.0, 2.0 - 2.0 * np.cos(theta / 2.0)))
        idx = np.asarray(self._tree.query_ball_point(self._q(rotation)[0], chord), dtype=int) % self.n
        return np.unique(idx)


def so3_knn(rotations: np.ndarray, query: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """k nearest rotations of a grid (n,3,3) to one rotation (3,3) by geodesic angle.

    Returns (angles_deg (k,), indices (k,)). Uses |q1·q2| = cos(θ/2) on unit quaternions.
    """
    from .transforms import R_to_quat

    qg = R_to_quat(rotations)
    qq = R_to_quat(np.asarray(query, dtype=float))
    dots = np.clip(np.abs(qg @ qq), 0.0, 1.0)
    idx = np.argsort(-dots)[:k]
    return np.degrees(2.0 * np.arccos(dots[idx])), idx
