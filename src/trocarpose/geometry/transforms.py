"""Rigid transforms: 4x4 matrices, (R, t) pairs and OpenCV rotation vectors.

Functions whose shapes say ``...`` accept batches (leading dimensions broadcast);
:func:`transform_points` takes one (4,4) transform and (N,3) points.  Translations are in
millimetres.  A transform ``T_a_b`` maps points expressed in frame b into frame a
(``p_a = T_a_b @ p_b``), so ``T_cam_model`` is the BOP pose (R_m2c, t_m2c).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def Rt_to_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack a rotation (...,3,3) and translation (...,3) [mm] into a homogeneous transform (...,4,4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float).reshape(R.shape[:-2] + (3,))
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def T_to_Rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a transform (...,4,4) into R (...,3,3) and t (...,3) [mm]."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (...,4,4), using R^T instead of a general matrix inverse."""
    R, t = T_to_Rt(T)
    Rt = np.swapaxes(R, -1, -2)
    return Rt_to_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Chain transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c`` (...,4,4)."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4,4) to points (N,3) [mm] -> (N,3) [mm]."""
    T = np.asarray(T, dtype=float)
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def rvec_to_R(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector (...,3) [rad] -> rotation matrix (...,3,3).

    Same convention as ``cv2.Rodrigues`` (the vector's direction is the axis, its norm the angle).
    R = I + sin(θ) [k]x + (1 - cos(θ)) [k]x², with a Taylor expansion near θ = 0.
    """
    rvec = np.asarray(rvec, dtype=float)
    theta = np.linalg.norm(rvec, axis=-1)[..., None, None]
    K = skew(rvec)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    return np.eye(3) + a * K + b * (K @ K)


def R_to_rvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (...,3,3) -> rotation vector (...,3) [rad], inverse of :func:`rvec_to_R`.

    Goes through the unit quaternion (Shepperd's method, stable for every angle including π).
    """
    q = R_to_quat(R)
    w = np.clip(q[..., 3], -1.0, 1.0)
    xyz = q[..., :3]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return xyz * scale[..., None]


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (...,3,3) -> unit quaternion (...,4) in scalar-last (x, y, z, w) order, w >= 0.

    Shepperd (1978), "Quaternion from rotation matrix", J. Guidance and Control 1(3): picks the
    largest of the four diagonal combinations to avoid cancellation.
    """
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    cand = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    i = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    for n in range(m.shape[0]):
        a = m[n]
        if i[n] == 3:
            w = np.sqrt(1.0 + tr[n]) / 2.0
            q[n] = [(a[2, 1] - a[1, 2]) / (4 * w), (a[0, 2] - a[2, 0]) / (4 * w), (a[1, 0] - a[0, 1]) / (4 * w), w]
        else:
            j, k = (i[n] + 1) % 3, (i[n] + 2) % 3
            v = np.sqrt(max(1.0 + a[i[n], i[n]] - a[j, j] - a[k, k], 0.0)) / 2.0
            qq = np.empty(4)
            qq[i[n]] = v
            qq[j] = (a[j, i[n]] + a[i[n], j]) / (4 * v)
            qq[k] = (a[k, i[n]] + a[i[n], k]) / (4 * v)
            qq[3] = (a[k, j] - a[j, k]) / (4 * v)
            q[n] = qq
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (...,4), scalar-last (x, y, z, w) -> rotation matrix (...,3,3).

    A non-unit quaternion is normalised first; a zero-length or non-finite one is a ValueError.
    """
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"a quaternion has 4 components (x, y, z, w); got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("cannot make a rotation from a zero-length or non-finite quaternion")
    q = q / n
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]x (...,3,3) of vectors (...,3): ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z], axis=-1
    ).reshape(v.shape[:-1] + (3, 3))


def project_to_SO3(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius norm) to a 3x3 matrix (...,3,3), via SVD with a determinant fix."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = d
    return (U * D[..., None, :]) @ Vt
