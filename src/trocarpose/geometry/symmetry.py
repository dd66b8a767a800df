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

from ..errors import TrocarposeError, is_finite_number
from .errors import angle_between_deg, rotation_error_deg
from .transforms import project_to_SO3


@dataclass(frozen=True, eq=False)
class Symmetry:
    """An object's symmetry group as listed: ``rotations`` (S,3,3) and ``offsets`` (S,3) [mm], the
    identity first and no element twice; ``continuous_z``: symmetric about the model z axis."""

    rotations: np.ndarray
    offsets: np.ndarray
    continuous_z: bool
    closed: bool = True  # False: a listed set that composes into no finite group, used as listed
    size_mm: float | None = None  # the object's diameter, where known: what the tolerances scale with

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
            if self.size_mm is not None:  # (read back, the same tolerances apply)
                d["diameter"] = float(self.size_mm)
        return d

    def tol_mm(self) -> float:
        """How far two offsets of this object may differ and be one [mm]: CLOSE_REL of its size."""
        return _tol_mm(self.size_mm)


NONE = Symmetry(np.eye(3)[None], np.zeros((1, 3)), False)
ABOUT_Z = Symmetry(np.eye(3)[None], np.zeros((1, 3)), True)


def _flat(R: np.ndarray, t: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return [round(float(v), 9) + 0.0 for v in T.reshape(16)]


MAX_GROUP = 48  # elements a listed symmetry may close to (a 24-fold part turned over)
TOL_DEG, TOL_MM = 1e-3, 1e-3  # two listed elements this close are one (BOP rounds its matrices)
# A product of listed elements this close to a kept one is that one.  BOP's own files were fitted,
# not built: LM's eggbox's twice-applied half turn moves 0.15 mm (absorbed); its glue's 178.5°
# "half turn" does not compose into a finite set at all (kept as listed, with a note).
CLOSE_DEG, CLOSE_REL = 0.5, 2e-3  # [deg], [x the object's size]: above rounding summed over a 24-fold word


def _tol_mm(size_mm: float | None) -> float:
    return max(CLOSE_REL * float(size_mm or 1.0), TOL_MM)


def _dedupe(Rs, ts, tol_deg: float, tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(K,3,3), (K,3): the identity first, then each element not within tolerance of an earlier one."""
    keep_R, keep_t = [np.eye(3)], [np.zeros(3)]
    for R, t in zip(Rs, ts):
        if not np.any(_near(R, t, np.array(keep_R), np.array(keep_t), tol_deg, tol_mm)):
            keep_R.append(R)
            keep_t.append(t)
    return np.array(keep_R), np.array(keep_t)


def _near(R: np.ndarray, t: np.ndarray, Rs: np.ndarray, ts: np.ndarray, tol_deg: float, tol_mm: float) -> np.ndarray:
    """(K,) whether (R, t) is within tolerance of each of Rs (K,3,3), ts (K,3)."""
    return (rotation_error_deg(Rs, R[None]) < tol_deg) & (np.linalg.norm(ts - t, axis=1) < tol_mm)


def make_symmetry(rotations=(), offsets=None, continuous_z: bool = False, size_mm: float | None = None) -> Symmetry:
    """A :class:`Symmetry` from the non-identity elements (K,3,3) and their offsets (K,3) [mm]:
    the identity first, repeats dropped, and the set closed under composition ((A, a) then
    (B, b) is (A B, A b + a)), so that a file listing only a 4-fold turn's generator gets its
    180° and 270° turns too.  Products within CLOSE_DEG and CLOSE_REL x ``size_mm`` (the object's
    diameter) of a kept element are that element.  A set that does not close within MAX_GROUP
    elements (a measured, not exact, symmetry; a turn that never comes back) is kept as listed,
    as BOP's toolkit uses it: ``Symmetry.closed`` is then False."""
    Rs = project_to_SO3(np.asarray(rotations, float).reshape(-1, 3, 3))  # (rounded ones composed drift)
    ts = np.zeros((len(Rs), 3)) if offsets is None else np.asarray(offsets, float).reshape(-1, 3)
    tol_mm = _tol_mm(size_mm)
    # (a real group's elements are 7.5° apart or more: closer listed ones are one, rounded twice)
    listed_R, listed_t = _dedupe(Rs, ts, CLOSE_DEG, tol_mm)
    keep_R, keep_t = list(listed_R), list(listed_t)
    # breadth first over words in the listed elements (each kept element times one listed one):
    # every element is reached by a shortest word, so rounding errors add up along the word
    # only (products of products would double them at every level)
    queue = list(zip(listed_R, listed_t))
    while queue:
        X, x = queue.pop(0)
        for G, g in zip(listed_R[1:], listed_t[1:]):
            R, t = project_to_SO3(X @ G), X @ g + x
            if np.any(_near(R, t, np.array(keep_R), np.array(keep_t), CLOSE_DEG, tol_mm)):
                continue
            keep_R.append(R)
            keep_t.append(t)
            if len(keep_R) > MAX_GROUP:
                return Symmetry(listed_R, listed_t, bool(continuous_z), closed=False, size_mm=size_mm)
            queue.append((R, t))
    return Symmetry(np.array(keep_R), np.array(keep_t), bool(continuous_z), size_mm=size_mm)


def symmetry_from_info(info: dict | None, where: str = "models_info.json") -> Symmetry:
    """The symmetry of one models_info.json entry (``{"diameter", ..., "symmetries_discrete": [...],
    "symmetries_continuous": [...]}``); None or an entry without either key: no symmetry.

    Raises TrocarposeError naming ``where`` for entries that are not 16 finite numbers of a proper
    rotation and offset over [0, 0, 0, 1] (to 1e-3, as BOP's files round them; re-orthonormalised
    by :func:`make_symmetry`), for a translation without a turn, and for a continuous symmetry
    about another line than the model z axis; a set that closes into no finite group is used as
    listed, with a note."""
    if info is None:
        return NONE
    if not isinstance(info, dict):
        raise TrocarposeError(f"{where}: a model's entry must be an object (got {type(info).__name__})")
    cont = info.get("symmetries_continuous") or []
    disc = info.get("symmetries_discrete") or []
    if not isinstance(cont, list) or not isinstance(disc, list):
        raise TrocarposeError(f"{where}: symmetries_continuous and symmetries_discrete must be lists")
    scale = max(float(info["diameter"]) if is_finite_number(info.get("diameter")) else 1.0, 1.0)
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
        if np.linalg.norm(np.cross(axis / n, [0, 0, 1])) > 1e-3 or np.hypot(off[0], off[1]) > 1e-3 * scale:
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
        if not np.all(np.isfinite(T)):
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}] holds a value that is not a finite number")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}] is not a rotation and offset (its 3x3 "
                                  "part must be orthonormal with determinant +1)")
        if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}]: its last row must be 0 0 0 1 "
                                  f"(got {T[3].tolist()})")
        if rotation_error_deg(np.eye(3), R) < TOL_DEG and np.linalg.norm(T[:3, 3]) >= TOL_MM:
            raise TrocarposeError(f"{where}: symmetries_discrete[{k}] moves the object by {T[:3, 3].tolist()} mm "
                                  "without turning it: no finite object looks the same there")
        Rs.append(R)
        ts.append(T[:3, 3])
    sym = make_symmetry(Rs, ts, continuous_z, size_mm=scale if is_finite_number(info.get("diameter")) else None)
    if not sym.closed:
        from ..errors import tell

        tell(f"{where}: the listed symmetries_discrete do not compose into a finite set of poses (within "
             f"{CLOSE_DEG:g}° and {sym.tol_mm():.3g} mm): used as listed, {len(sym.rotations)} poses")
    return sym


def reading_indices(sym: Symmetry, mode: str) -> np.ndarray:
    """(S,) the elements (indices into ``sym.rotations``, 0 the identity first) a codebook of
    ``mode`` tells apart: every one for "so3" (unless the roll cannot be seen: a continuous
    symmetry about z); for "s2" (an axis alone), or an so3 model of such an object, the identity
    and one half turn that puts the axis upside down, if the object has one.  A turn that takes
    the axis elsewhere (a cube's quarter turn about x) has no meaning for an axis without its
    roll, so an axis-only reading ignores it (:func:`axis_only_ignored`)."""
    if mode == "so3" and not sym.continuous_z:
        return np.arange(len(sym.rotations))
    flips = np.flatnonzero(sym.rotations[:, 2, 2] < -1 + 1e-6)
    return np.array([0, int(flips[0])]) if len(flips) else np.array([0])


def readings(sym: Symmetry, mode: str) -> np.ndarray:
    """(S,3,3) the rotations of :func:`reading_indices`."""
    return sym.rotations[reading_indices(sym, mode)]


def axis_only_ignored(sym: Symmetry) -> int:
    """How many of the listed elements take the model z axis to another direction than +-z
    (what an axis-only reading cannot use)."""
    return int(np.sum(np.abs(sym.rotations[:, 2, 2]) < 1 - 1e-6))


def anchor_point(sym: Symmetry) -> np.ndarray:
    """(3,) [mm] the model point every element keeps in place (S_R p + S_t = p), the one nearest
    the origin: where a symmetric object's position is the same in every look-alike pose, so
    what a network can learn to find.  The origin for the trocar and for turns about z; the
    middle of the height for a part that turns over.  A finite group of rigid motions always
    keeps one (the centre of any orbit); a measured set (BOP's) keeps one to its own accuracy, so
    only a point off by more than CLOSE_REL of the offsets' size is an error."""
    if not sym.discrete:
        return np.zeros(3)
    A = np.concatenate([R - np.eye(3) for R in sym.rotations[1:]])
    b = np.concatenate([-t for t in sym.offsets[1:]])
    p, *_ = np.linalg.lstsq(A, b, rcond=None)
    # (BOP's measured half turns are slight screws: 0.075 mm along the axis for LM's eggbox)
    if np.abs(A @ p - b).max() > max(10 * TOL_MM, sym.tol_mm()):
        raise TrocarposeError("the listed symmetries keep no model point in place: no finite object has them")
    return np.where(np.abs(p) < 1e-9, 0.0, p)


def describe(sym: Symmetry) -> str:
    """A symmetry in a few words, for a message."""
    words = "round about z" if sym.continuous_z else "not round"
    return f"{words}, {len(sym.rotations)} equivalent pose(s), offsets up to {float(np.abs(sym.offsets).max()):.3g} mm"


def same_symmetry(a: Symmetry, b: Symmetry, tol_deg: float = 2.0, tol_mm: float | None = None) -> bool:
    """Whether two symmetries hold the same elements (in any order, to ``tol_deg`` and ``tol_mm``,
    by default 0.01 mm or CLOSE_REL of the object's size: the same object listed by two tools,
    one rounding or fitting differently from the other)."""
    if tol_mm is None:
        tol_mm = max(0.01, a.tol_mm(), b.tol_mm())
    if a.continuous_z != b.continuous_z or len(a.rotations) != len(b.rotations):
        return False
    return all(np.any(_near(R, t, b.rotations, b.offsets, tol_deg, tol_mm)) for R, t in zip(a.rotations, a.offsets))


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


def nearest_truth(R_true: np.ndarray, t_true: np.ndarray, sym: Symmetry, rotation: np.ndarray | None = None,
                  axis: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth's equivalent pose (R (3,3), t (3,) [mm]) an estimate is scored against
    (BOP: the nearest of all the object looks the same in): nearest its whole ``rotation`` (3,3)
    where it has one and the object's roll can be seen, else nearest its ``axis`` (3,) (a roll
    about a continuous symmetry means nothing, so it must not choose).  Every error of that
    estimate (axis, rotation, roll, position) is then taken against this one pose."""
    if not sym.discrete:
        return np.asarray(R_true, float), np.asarray(t_true, float).reshape(3)
    if rotation is not None and not sym.continuous_z:
        k = symmetric_rotation_error_deg(R_true, rotation, sym)[1]
    elif axis is not None or rotation is not None:
        k = symmetric_axis_error_deg(R_true, axis if axis is not None else np.asarray(rotation)[:, 2], sym)[1]
    else:
        raise ValueError("nearest_truth: give the estimate's rotation or its axis")
    Rs, ts = equivalent_poses(R_true, t_true, sym)
    return Rs[k], ts[k]


def nearest_reading(sym: Symmetry, axis: np.ndarray, position: np.ndarray, rotation: np.ndarray | None = None,
                    ref_axis: np.ndarray | None = None, ref_rotation: np.ndarray | None = None):
    """Of an estimate's look-alike readings (axis (3,), position (3,) [mm], rotation (3,3) or
    None; those :func:`readings` tells apart), the one nearest a reference (the track's last: its
    whole rotation where both have one and the roll can be seen, else its axis); returns (axis,
    position, rotation).  Without a reference or a discrete symmetry the estimate comes back as
    it is.  For an axis alone the pose is completed by R_from_axis: the half turn's axis and
    offset (on z, as :func:`anchor_point` has it for such parts) do not depend on its roll."""
    from .axis import R_from_axis

    if not sym.discrete or (ref_axis is None and ref_rotation is None):
        return axis, position, rotation
    whole = rotation is not None and ref_rotation is not None and not sym.continuous_z
    use = reading_indices(sym, "so3" if rotation is not None else "s2")
    if len(use) < 2:
        return axis, position, rotation
    R = np.asarray(rotation, float) if rotation is not None else R_from_axis(np.asarray(axis, float))
    Rs, ts = R @ sym.rotations[use], sym.offsets[use] @ R.T + np.asarray(position, float).reshape(3)
    if whole:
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
