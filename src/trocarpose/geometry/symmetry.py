"""An object's symmetries as BOP's models_info.json states them, and pose errors that respect them.

BOP (Hodaň et al., "BOP: Benchmark for 6D Object Pose Estimation", ECCV 2018; bop_toolkit
``misc.get_symmetry_transformations``) lists two kinds per model:

* ``symmetries_discrete``: 4x4 transforms S = [S_R | S_t] of the model frame (row-major, 16
  numbers, t in mm) under which the object looks the same: pose (R, t) and (R S_R, R S_t + t)
  give the same image;
* ``symmetries_continuous``: {"axis", "offset"}: any rotation about that line.  The trocar has
  one, about its model z through the origin, which is what the axis error and the S² codebook
  assume; no other continuous symmetry is supported.

A pose error of a symmetric object is the smallest error over the ground truth's equivalent poses
(BOP's MSSD/MSPD take the same minimum over the same set).  With a continuous symmetry about z,
only the discrete symmetries that turn the axis over (a spool with equal ends) change the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import TrocarposeError
from .errors import angle_between_deg, rotation_error_deg
from .transforms import project_to_SO3


@dataclass(frozen=True, eq=False)
class Symmetry:
    """An object's symmetry group as listed: ``rotations`` (S,3,3) and ``offsets`` (S,3) [mm], the
    identity first and no element twice; ``continuous_z``: symmetric about the model z axis."""

    rotations: np.ndarray
    offsets: np.ndarray
    continuous_z: bool

    @property
    def discrete(self) -> bool:
        """Whether any element besides the identity is listed."""
        return len(self.rotations) > 1

    def to_json(self) -> dict:
        """models_info.json's keys for this symmetry (the identity is not written, as in BOP)."""
        d: dict = {}
        if self.continuous_z:
            d["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
        if self.discrete:
            d["symmetries_discrete"] = [_flat(R, t) for R, t in zip(self.rotations[1:], self.offsets[1:])]
        return d


NONE = Symmetry(np.eye(3)[None], np.zeros((1, 3)), False)
ABOUT_Z = Symmetry(np.eye(3)[None], np.zeros((1, 3)), True)


def _flat(R: np.ndarray, t: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return [round(float(v), 9) + 0.0 for v in T.reshape(16)]


def make_symmetry(rotations=(), offsets=None, continuous_z: bool = False) -> Symmetry:
    """A :class:`Symmetry` from the non-identity elements (K,3,3) and their offsets (K,3) [mm]:
    the identity is put first and repeats (within 1e-4° and 1e-4 mm) are dropped."""
    Rs = np.asarray(rotations, float).reshape(-1, 3, 3)
    ts = np.zeros((len(Rs), 3)) if offsets is None else np.asarray(offsets, float).reshape(-1, 3)
    keep_R, keep_t = [np.eye(3)], [np.zeros(3)]
    for R, t in zip(Rs, ts):
        if any(rotation_error_deg(A, R) < 1e-4 and np.linalg.norm(b - t) < 1e-4 for A, b in zip(keep_R, keep_t)):
            continue
        keep_R.append(R)
        keep_t.append(t)
    return Symmetry(np.array(keep_R), np.array(keep_t), bool(continuous_z))


def symmetry_from_info(info: dict | None, where: str = "models_info.json") -> Symmetry:
    """The symmetry of one models_info.json entry (``{"diameter", ..., "symmetries_discrete": [...],
    "symmetries_continuous": [...]}``); None or an entry without either key: no symmetry.

    Raises TrocarposeError naming ``where`` for entries that are not 16 finite numbers of a proper
    rotation (to 1e-3, as BOP's files round them; re-orthonormalised here), and for a continuous
    symmetry about another line than the model z axis."""
    if info is None:
        return NONE
    if not isinstance(info, dict):
        raise TrocarposeError(f"{where}: a model's entry must be an object (got {type(info).__name__})")
    cont = info.get("symmetries_continuous") or []
    disc = info.get("symmetries_discrete") or []
    if not isinstance(cont, list) or not isinstance(disc, list):
        raise TrocarposeError(f"{where}: symmetries_continuous and symmetries_discrete must be lists")
    continuous_z = False
    for c in cont:
        try:
            axis = np.asarray(c["axis"], float).reshape(3)
            off = np.asarray(c.get("offset", [0, 0, 0]), float).reshape(3)
        except (TypeError, KeyError, ValueError):
            raise TrocarposeError(f"{where}: a continuous symmetry must be {{\"axis\": [x, y, z], \"offset\": "
                                  f"[x, y, z]}} (got {c!r})") from None
        n = np.linalg.norm(axis)
        if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(off)) and n > 0):
            raise TrocarposeError(f"{where}: continuous symmetry axis {axis.tolist()} is not a direction")
        # the offset may lie anywhere on the axis line: only its distance from the z axis matters
        if np.linalg.norm(np.cross(axis / n, [0, 0, 1])) > 1e-6 or np.hypot(off[0], off[1]) > 1e-6:
            raise TrocarposeError(f"{where}: a continuous symmetry about axis {axis.tolist()} through "
                                  f"{off.tolist()} mm is not supported: only one about the model z axis")
        continuous_z = True
    Rs, ts = [], []
    for k, s in enumerate(disc):
        try:
            T = np.asarray(s, float).reshape(4, 4)
        except (TypeError, ValueError):
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}] must be 16 numbers (a row-major 4x4 "
                                  "transform)") from None
        R = T[:3, :3]
        if not np.all(np.isfinite(T)) or np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}] is not a rotation and offset (its 3x3 "
                                  "part must be orthonormal with determinant +1)")
        Rs.append(project_to_SO3(R))
        ts.append(T[:3, 3])
    return make_symmetry(Rs, ts, continuous_z)


def same_symmetry(a: Symmetry, b: Symmetry, tol_deg: float = 1e-3, tol_mm: float = 1e-3) -> bool:
    """Whether two symmetries list the same elements (in any order, to ``tol_deg`` and ``tol_mm``)."""
    if a.continuous_z != b.continuous_z or len(a.rotations) != len(b.rotations):
        return False
    return all(np.any((rotation_error_deg(R[None], b.rotations) < tol_deg)
                      & (np.linalg.norm(b.offsets - t, axis=1) < tol_mm))
               for R, t in zip(a.rotations, a.offsets))


def equivalent_poses(R: np.ndarray, t: np.ndarray, sym: Symmetry) -> tuple[np.ndarray, np.ndarray]:
    """The poses (R, t) (3,3), (3,) [mm] looks the same in: (S,3,3) R S_R and (S,3) R S_t + t."""
    R, t = np.asarray(R, float), np.asarray(t, float).reshape(3)
    return R @ sym.rotations, sym.offsets @ R.T + t


def symmetric_rotation_error_deg(R_true: np.ndarray, R_est: np.ndarray, sym: Symmetry) -> tuple[float, int]:
    """Geodesic error [deg] of R_est (3,3) against the nearest of R_true's (3,3) equivalents, and
    which element S (an index into ``sym.rotations``) that is: min_S angle(R_true S_R, R_est)."""
    e = rotation_error_deg(np.asarray(R_true, float) @ sym.rotations, np.asarray(R_est, float)[None])
    k = int(np.nanargmin(e)) if np.any(np.isfinite(e)) else 0
    return float(e[k]), k


def symmetric_axis_error_deg(R_true: np.ndarray, axis_est: np.ndarray, sym: Symmetry) -> tuple[float, int]:
    """Axis error [deg] of axis_est (3,) against the nearest of the ground truth's equivalent axes
    (R_true S_R e_z, R_true (3,3)), and the element S that gives it."""
    axes = sym.rotations[:, :, 2] @ np.asarray(R_true, float).T
    e = np.asarray(angle_between_deg(axes, np.asarray(axis_est, float).reshape(1, 3))).reshape(-1)
    k = int(np.nanargmin(e)) if np.any(np.isfinite(e)) else 0
    return float(e[k]), k


def nearest_equivalent(R_ref: np.ndarray, R: np.ndarray, sym: Symmetry) -> np.ndarray:
    """Of R's (3,3) equivalent rotations R S_R, the one nearest R_ref (3,3): how a stream keeps
    one of a symmetric object's look-alike answers from frame to frame instead of hopping."""
    cand = np.asarray(R, float) @ sym.rotations
    e = rotation_error_deg(np.asarray(R_ref, float)[None], cand)
    return cand[int(np.nanargmin(e))] if np.any(np.isfinite(e)) else cand[0]


def axis_changing(sym: Symmetry) -> np.ndarray:
    """(A,3,3) one element of the symmetry per distinct direction it turns the model z axis to
    (S_R e_z), the identity first: the elements an axis-only reading can tell apart."""
    keep: list[np.ndarray] = []
    for R in sym.rotations:
        if not any(np.dot(R[:, 2], K[:, 2]) > 1 - 1e-9 for K in keep):
            keep.append(R)
    return np.array(keep)


def axis_equivalents(sym: Symmetry) -> np.ndarray:
    """(A,3) the distinct model-frame directions the model z axis is mapped to (S_R e_z): one row,
    (0, 0, 1), unless a symmetry turns the axis over."""
    return axis_changing(sym)[:, :, 2]


def nearest_truth(R_true: np.ndarray, t_true: np.ndarray, sym: Symmetry, rotation: np.ndarray | None = None,
                  axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth's equivalent pose (R (3,3), t (3,) [mm]) an estimate is scored against: the
    one nearest its whole ``rotation`` (3,3) where it has one, else nearest its ``axis`` (3,).
    Every error of that estimate (axis, rotation, roll, position) is then taken against this one
    pose, so that they describe one reading of the object."""
    if not sym.discrete:
        return np.asarray(R_true, float), np.asarray(t_true, float).reshape(3)
    if rotation is not None:
        k = symmetric_rotation_error_deg(R_true, rotation, sym)[1]
    elif axis is not None:
        k = symmetric_axis_error_deg(R_true, axis, sym)[1]
    else:
        raise ValueError("nearest_truth: give the estimate's rotation or its axis")
    Rs, ts = equivalent_poses(R_true, t_true, sym)
    return Rs[k], ts[k]


def nearest_reading(sym: Symmetry, axis: np.ndarray, position: np.ndarray, rotation: np.ndarray | None = None,
                    ref_axis: np.ndarray | None = None, ref_rotation: np.ndarray | None = None):
    """Of an estimate's equivalent readings (axis (3,), position (3,) [mm], rotation (3,3) or None),
    the one nearest a reference (the track's last: its whole rotation where both have one, else
    its axis); returns (axis, position, rotation).  Without a reference or a discrete symmetry the
    estimate comes back as it is.  For an axis alone the pose is completed by R_from_axis, which is
    exact for the position where the symmetries' offsets lie along z (they do where the object is
    also symmetric about z)."""
    from .axis import R_from_axis

    if not sym.discrete or (ref_axis is None and ref_rotation is None):
        return axis, position, rotation
    R = np.asarray(rotation, float) if rotation is not None else R_from_axis(np.asarray(axis, float))
    Rs, ts = equivalent_poses(R, position, sym)
    if rotation is not None and ref_rotation is not None:
        e = rotation_error_deg(np.asarray(ref_rotation, float)[None], Rs)
    elif ref_axis is not None:
        e = angle_between_deg(Rs[:, :, 2], np.asarray(ref_axis, float)[None])
    else:
        return axis, position, rotation
    if not np.any(np.isfinite(e)):
        return axis, position, rotation
    k = int(np.nanargmin(e))
    if k == 0:  # the estimate itself (exactly, not as re-derived through R_from_axis)
        return axis, position, rotation
    return Rs[k][:, 2].copy(), ts[k].copy(), (Rs[k].copy() if rotation is not None else None)
