"""Camera ⇄ EM tracker registration: Horn's closed-form quaternion absolute orientation, robust
per-fiducial centroids (scaled-MAD outlier rejection, medians), fiducial registration error.

Horn, "Closed-form solution of absolute orientation using unit quaternions", JOSA A 4(4), 1987:
with centred point sets r_s, r_t and M = Σ r_s r_tᵀ, the rotation is the unit quaternion
eigenvector of the largest eigenvalue of the symmetric 4x4 matrix N built from M (eq. 31 ff.);
the scale is Horn's symmetric one, s = sqrt(Σ|r_t|² / Σ|r_s|²) (§2.D), which does not depend on
which set is called source; t = c_t − s R c_s.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from ..geometry import quat_to_R
from ..io.text import read_csv_text
from .signals import cut_last_row

MAD_SCALE = 1.4826  # makes the MAD a consistent estimator of σ for Gaussian data


def _finite_list(x: np.ndarray | None) -> list | None:
    """JSON has no NaN: a value that could not be computed is null."""
    return None if x is None else [float(v) if np.isfinite(v) else None for v in x]


@dataclass
class Registration:
    """T: (4,4) maps source points to target (includes scale and any handedness flip);
    R (3,3), t (3,) [mm], scale; fre_mm: RMS fiducial registration error [mm];
    residuals_mm: (K,) per fiducial; ids: fiducial ids used; inliers/outliers: rows kept/rejected
    over both files, of the ids used."""

    T: np.ndarray
    R: np.ndarray
    t: np.ndarray
    scale: float
    fre_mm: float
    residuals_mm: np.ndarray
    ids: list[int]
    inliers: int = 0
    outliers: int = 0
    flip_source_z: bool = False
    # Checks a user needs to trust the transform: the two point sets' size ratio (Horn's symmetric
    # scale, whether or not the scale was fitted: ~1000 for files in m and mm), each fiducial's
    # leave-one-out error [mm] (its distance from where the others' registration puts it) and the
    # FRE of that registration of the others [mm] (both None with fewer than 4 fiducials; NaN
    # where the others alone are collinear), the parameters fitted (6, 7 with the scale), and the
    # ids with fewer than 3 rows in a file (no MAD check was possible).
    spread_ratio: float = 1.0
    loo_mm: np.ndarray | None = None
    few_rows: dict = field(default_factory=dict)
    loo_fre_mm: np.ndarray | None = None
    n_params: int = 6

    def apply(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return p @ self.T[:3, :3].T + self.T[:3, 3]

    def to_dict(self) -> dict:
        return {
            "T": self.T.tolist(),
            "scale": float(self.scale),
            "fre_mm": float(self.fre_mm),
            "inliers": int(self.inliers),
            "outliers": int(self.outliers),
            "fiducials": [int(i) for i in self.ids],
            "residuals_mm": [float(r) for r in self.residuals_mm],
            "flip_source_z": bool(self.flip_source_z),
            "spread_ratio": float(self.spread_ratio),
            "leave_one_out_mm": _finite_list(self.loo_mm),
            "leave_one_out_fre_mm": _finite_list(self.loo_fre_mm),
            "fewer_than_3_rows": {k: [int(i) for i in v] for k, v in self.few_rows.items()},
        }

    def suspect_fiducials(self, alpha: float = 1e-3, floor_mm: float = 1.0) -> list[int]:
        """Ids whose removal lowers the squared residual sum by far more than the others' own
        noise explains, and that lie over ``floor_mm`` from where the others put them.

        One bad centroid (a mis-touched pointer, a marker read once and wrong) is in every other
        leave-one-out fit and inflates them all, so its own leave-one-out error does not stand
        apart (10 mm off among 6: 9.8 mm against the others' 0.5-3.8 mm, 3x their median); what
        does is the fit without it, whose FRE falls to the noise (3.05 -> 0.14 mm, 3.0-3.3 mm
        without any other).  The drop is scored against
        that noise as an F statistic, (RSS − RSS_k)/3 over RSS_k/(3(K−1) − p), with p = 6 (7
        with the scale) parameters, above its 1 − alpha/K quantile (Bonferroni over the K
        fiducials).  With 4 fiducials the other 3 leave 3 degrees of freedom (their side
        lengths), so only a grossly wrong one passes (10 mm against 0.1-mm noise: 97 % of the
        time, 3 mm: 24 %; with the scale fitted 2, and 10 mm is found 28 % of the time); with 3 none can be singled out (the other 2 fix no rotation) and the
        list is empty, though the FRE still shows that something is wrong.
        """
        from scipy.stats import f as f_dist

        if self.loo_fre_mm is None:
            return []
        K = len(self.ids)
        dof = 3 * (K - 1) - self.n_params
        if dof < 1:
            return []
        stat = loo_f_statistic(self.fre_mm, self.loo_fre_mm, K, self.n_params)
        lim = float(f_dist.ppf(1.0 - alpha / K, 3, dof))
        bad = np.isfinite(stat) & (stat > lim) & (np.nan_to_num(self.loo_mm, nan=0.0) > floor_mm)
        return [int(i) for i, b in zip(self.ids, bad) if b]


def loo_f_statistic(fre_mm: float, loo_fre_mm: np.ndarray, k: int, n_params: int = 6) -> np.ndarray:
    """(K,) F statistic of leaving each of ``k`` fiducials out: the drop in the residual sum of
    squares, RSS = K·FRE² [mm²] to RSS_k = (K−1)·FRE_k², per its 3 coordinates, over RSS_k per
    its 3(K−1) − n_params degrees of freedom.  NaN where the fit without it was impossible."""
    rss = k * float(fre_mm) ** 2
    rss_k = (k - 1) * np.asarray(loo_fre_mm, float) ** 2
    dof = 3 * (k - 1) - n_params
    with np.errstate(invalid="ignore", divide="ignore"):
        # noise-free points leave RSS_k at rounding level; the floor in suspect_fiducials then decides
        return np.maximum(rss - rss_k, 0.0) / 3.0 / np.maximum(rss_k / dof, 1e-300)


def leave_one_out(A: np.ndarray, B: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Each of K paired points (K,3) left out of the registration in turn: (distance of the point
    from where the others' registration puts it (K,) [mm], RMS residual (FRE) of that
    registration over the others (K,) [mm]).  NaN for both where the others are collinear."""
    K = len(A)
    err, fre = np.full(K, np.nan), np.full(K, np.nan)
    for k in range(K):
        keep = np.arange(K) != k
        try:
            Rk, tk, sk = horn_absolute_orientation(A[keep], B[keep], with_scale)
        except TrocarposeError:  # the others alone are collinear (or 2): no test for this one
            continue
        err[k] = float(np.linalg.norm(sk * Rk @ A[k] + tk - B[k]))
        fre[k] = float(np.sqrt(np.mean(np.sum((A[keep] @ (sk * Rk).T + tk - B[keep]) ** 2, axis=1))))
    return err, fre


def horn_absolute_orientation(source: np.ndarray, target: np.ndarray, with_scale: bool = False):
    """Similarity target ≈ s R source + t for paired points (N,3), N ≥ 3: the least-squares
    rotation, Horn's symmetric scale (not the least-squares one, which depends on which set is
    the source; see the module docstring) and t = c_t − s R c_s.

    Returns (R (3,3), t (3,), s).  Raises TrocarposeError for fewer than 3 points or collinear ones.
    """
    A, B = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    for name, X in (("source", A), ("target", B)):
        if X.ndim != 2 or X.shape[1] != 3:
            raise TrocarposeError(f"registration: {name} points must be an (N,3) array, got shape {X.shape}")
        bad = np.flatnonzero(~np.all(np.isfinite(X), axis=1))
        if bad.size:
            raise TrocarposeError(f"registration: {name} point {bad[0]} is not finite ({X[bad[0]].tolist()})")
    if len(A) != len(B):
        raise TrocarposeError(f"registration needs paired points, got {len(A)} and {len(B)}")
    if len(A) < 3:
        raise TrocarposeError(f"registration needs at least 3 fiducials, got {len(A)}")
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    ra, rb = A - ca, B - cb
    # The rotation about a line through (nearly) collinear points is fixed only by their spread
    # across it: 0.05 mm of noise on a 100-mm line turns it by tens of degrees with a tiny FRE.
    for name, r in (("source", ra), ("target", rb)):
        sv = np.linalg.svd(r, compute_uv=False)
        if sv[0] <= 1e-9 or sv[1] < 0.01 * sv[0]:
            raise TrocarposeError(f"registration {name} fiducials are (nearly) collinear or coincide: the rotation "
                                  "is undetermined; use fiducials spread in two directions")
    M = ra.T @ rb  # S_ab = Σ a_a b_b
    Sxx, Sxy, Sxz = M[0]
    Syx, Syy, Syz = M[1]
    Szx, Szy, Szz = M[2]
    N = np.array([
        [Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx],
        [Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz],
        [Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy],
        [Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz],
    ])
    w, V = np.linalg.eigh(N)
    q = V[:, np.argmax(w)]  # (w, x, y, z)
    R = quat_to_R(np.array([q[1], q[2], q[3], q[0]]))
    s = float(np.sqrt((rb**2).sum() / (ra**2).sum())) if with_scale else 1.0
    t = cb - s * R @ ca
    return R, t, s


def mad_inliers(points: np.ndarray, threshold: float = 3.5, min_scale_mm: float = 1e-3) -> np.ndarray:
    """Rows of repeated measurements (N,3) [mm] of one fiducial that are not outliers.

    Robust z-score per axis |x − median| / (1.4826 · MAD) (Iglewicz & Hoaglin, "How to detect and
    handle outliers", 1993; Leys et al., JESP 49, 2013); a row is an outlier when any axis
    exceeds ``threshold``.  ``min_scale_mm`` keeps identical repeats from making the MAD zero.
    Returns a (N,) bool mask.
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(P), axis=1)  # a NaN repeat is an outlier, and must not poison the others
    if ok.sum() < 3:
        return ok
    med = np.median(P[ok], axis=0)
    mad = MAD_SCALE * np.median(np.abs(P[ok] - med), axis=0)
    z = np.abs(P - med) / np.maximum(mad, min_scale_mm)
    return ok & np.all(np.nan_to_num(z, nan=np.inf) <= threshold, axis=1)


def read_fiducials(path: str | Path) -> dict[int, np.ndarray]:
    """``id,x_mm,y_mm,z_mm`` CSV, repeated rows per id allowed -> {id: (n,3)} [mm].  Rows with
    NaNs are skipped (:func:`read_fiducials_counted` also returns how many)."""
    return read_fiducials_counted(path)[0]


def read_fiducials_counted(path: str | Path) -> tuple[dict[int, np.ndarray], int]:
    """As :func:`read_fiducials`, also returning the number of rows skipped for NaNs."""
    path = Path(path)
    text = read_csv_text(path)
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if not rows:
        raise TrocarposeError(f"{path}: empty file")
    if cut_last_row(text, rows):  # a cut number reads as another point; a cut row as a NaN one
        raise TrocarposeError(f"{path}: line {len(text.splitlines())}: the file ends in the middle of a row (cut short?)")
    head = [c.strip() for c in rows[0]]
    need = ["id", "x_mm", "y_mm", "z_mm"]
    if any(c not in head for c in need):
        raise TrocarposeError(f"{path}: expected columns id,x_mm,y_mm,z_mm (header: {','.join(head)})")
    ix = [head.index(c) for c in need]
    out: dict[int, list] = {}
    nan_rows = 0
    for ln, r in enumerate(rows[1:], start=2):
        if len(r) > len(head):  # e.g. decimal commas ("0,52"): the numbers would be read shifted
            raise TrocarposeError(f"{path}: line {ln}: {len(r)} fields, the header has {len(head)} "
                                  "(decimal commas? use '.' for decimals)")
        r = r + [""] * (len(head) - len(r))
        try:
            fid_f = float(r[ix[0]])
            p = [float(r[i]) if r[i].strip() else np.nan for i in ix[1:]]
        except ValueError:
            raise TrocarposeError(f"{path}: line {ln}: expected an integer id and 3 numbers") from None
        if not (np.isfinite(fid_f) and fid_f == int(fid_f)):  # 2.7 would be merged into fiducial 2
            raise TrocarposeError(f"{path}: line {ln}: fiducial id {r[ix[0]].strip()!r} is not a whole number")
        fid = int(fid_f)
        if not np.all(np.isfinite(p)):
            nan_rows += 1
            continue
        out.setdefault(fid, []).append(p)
    if not out:
        raise TrocarposeError(f"{path}: no valid fiducial rows")
    return {k: np.asarray(v) for k, v in sorted(out.items())}, nan_rows


def robust_centroids(fids: dict[int, np.ndarray], threshold: float) -> tuple[dict[int, np.ndarray], int, int]:
    """Median centroid of each fiducial's MAD inliers: ({id: (3,)}, inlier rows, outlier rows)."""
    if not (np.isfinite(threshold) and threshold > 0):
        raise TrocarposeError(f"MAD threshold must be a positive number (scaled MADs, e.g. 2.5), got {threshold}")
    cents, n_in, n_out = {}, 0, 0
    for k, P in fids.items():
        m = mad_inliers(P, threshold)
        if not m.any():
            raise TrocarposeError(f"fiducial {k}: the MAD threshold {threshold:g} rejects all {len(P)} of its "
                                  "rows; use a larger threshold")
        n_in += int(m.sum())
        n_out += int((~m).sum())
        cents[k] = np.median(P[m], axis=0)
    return cents, n_in, n_out


def register_fiducials(
    source: dict[int, np.ndarray],
    target: dict[int, np.ndarray],
    with_scale: bool = False,
    source_threshold: float = 2.5,
    target_threshold: float = 3.5,
    flip_source_z: bool = False,
) -> Registration:
    """Register repeated fiducial measurements: MAD rejection, median centroids, Horn.

    Defaults follow the paper: 2.5 for camera (source) data, 3.5 for pointer (target) data.
    flip_source_z: negate source z first (a left-handed source frame); T then includes the flip.
    """
    ids = sorted(set(source) & set(target))
    if len(ids) < 3:
        raise TrocarposeError(
            f"registration needs at least 3 fiducial ids present in both files, got {len(ids)} "
            f"(source ids {sorted(source)}, target ids {sorted(target)})"
        )
    # Only the paired fiducials: the rows kept / rejected then count what the registration used.
    cs, in_s, out_s = robust_centroids({i: source[i] for i in ids}, source_threshold)
    ct, in_t, out_t = robust_centroids({i: target[i] for i in ids}, target_threshold)
    F = np.diag([1.0, 1.0, -1.0 if flip_source_z else 1.0])
    A = np.stack([cs[i] for i in ids]) @ F.T
    B = np.stack([ct[i] for i in ids])
    R, t, s = horn_absolute_orientation(A, B, with_scale)
    T = np.eye(4)
    T[:3, :3] = s * R @ F
    T[:3, 3] = t
    res = np.linalg.norm(A @ (s * R).T + t - B, axis=1)
    ra, rb = A - A.mean(axis=0), B - B.mean(axis=0)
    spread = float(np.sqrt((rb**2).sum() / max((ra**2).sum(), 1e-300)))
    loo, loo_fre = leave_one_out(A, B, with_scale) if len(ids) >= 4 else (None, None)
    few = {name: [i for i in ids if int(np.all(np.isfinite(f[i]), axis=1).sum()) < 3]
           for name, f in (("source", source), ("target", target))}
    return Registration(T, R, t, s, float(np.sqrt(np.mean(res**2))), res, ids, in_s + in_t, out_s + out_t,
                        flip_source_z, spread, loo, {k: v for k, v in few.items() if v}, loo_fre,
                        7 if with_scale else 6)


def load_transform(path: str | Path) -> np.ndarray:
    """A 4x4 transform from a JSON file with a "T" key (what `markers register` writes)."""
    import json

    path = Path(path)
    if not path.exists():
        raise TrocarposeError(f"{path}: transform file not found")
    try:
        d = json.loads(path.read_text())
        T = np.asarray(d["T"] if isinstance(d, dict) else d, dtype=float).reshape(4, 4)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise TrocarposeError(f"{path}: expected JSON with a 4x4 matrix under \"T\"") from None
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise TrocarposeError(f"{path}: \"T\" is not a finite homogeneous 4x4 transform")
    # Horn's transform is a rotation (a reflection for a left-handed source), maybe scaled: its
    # block must be s Q with Q orthogonal; anything else (an all-zero block) maps every point to one.
    A = T[:3, :3]
    s2 = np.trace(A.T @ A) / 3.0
    if s2 <= 1e-12 or np.abs(A.T @ A / s2 - np.eye(3)).max() > 1e-3:
        raise TrocarposeError(f"{path}: the 3x3 block of \"T\" is not a (scaled) rotation")
    return T
