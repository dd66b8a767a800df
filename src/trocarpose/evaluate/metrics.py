"""The figures of ``metrics.json``: detection recall/precision and the paper's pose errors.

Pose errors follow the Colibri5 paper (Table 2 and Figs. 7-9): the symmetry-aware axis error
(angle between true and estimated z-axes, :func:`trocarpose.geometry.angle_between_deg`), the
accuracy below 5/10/15°, per-axis absolute translation errors (mean, std) and the Euclidean
error (mean, RMSE).  They are computed over detected (matched) ground truth only; missed
trocars count against recall instead.
"""

from __future__ import annotations

import numpy as np

from ..geometry import angle_between_deg, translation_abs_error, translation_error_euclid

METRIC_KEYS = ("n_gt", "n_pred", "detection_recall", "detection_precision", "rot_err_deg", "acc_lt_5deg",
               "acc_lt_10deg", "acc_lt_15deg", "trans_abs_err_mm", "trans_err_mm_euclid", "ms_per_image")


def _f(x) -> float | None:
    """A JSON number, or None (null) where the statistic is undefined (no samples)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _stats(x: np.ndarray, *names: str) -> dict:
    x = np.asarray(x, float)
    if x.size == 0:
        return {n: None for n in names}
    fn = {"mean": np.mean, "std": np.std, "median": np.median, "rmse": lambda v: np.sqrt(np.mean(v**2))}
    return {n: _f(fn[n](x)) for n in names}


def pose_errors(axis_true: np.ndarray, axis_est: np.ndarray, t_true: np.ndarray, t_est: np.ndarray) -> dict:
    """Per-sample errors of M matched trocars.

    axis_true, axis_est: (M,3) unit axes; t_true, t_est: (M,3) [mm].  Returns ``axis_deg`` (M,),
    ``t_signed`` (M,3) = t_est - t_true [mm], ``t_abs`` (M,3), ``t_euclid`` (M,) [mm].
    """
    axis_true, axis_est = np.asarray(axis_true, float).reshape(-1, 3), np.asarray(axis_est, float).reshape(-1, 3)
    t_true, t_est = np.asarray(t_true, float).reshape(-1, 3), np.asarray(t_est, float).reshape(-1, 3)
    return {
        "axis_deg": angle_between_deg(axis_true, axis_est),
        "t_signed": t_est - t_true,
        "t_abs": translation_abs_error(t_true, t_est),
        "t_euclid": translation_error_euclid(t_true, t_est),
    }


def finite_pose_rows(axis_deg: np.ndarray, t_signed: np.ndarray) -> np.ndarray:
    """(M,) True where a matched trocar's axis error and all three translation errors are finite:
    the rows every pose figure (metrics.json, the intervals, the binned tables) is computed on,
    so that one NaN coordinate neither nulls a figure nor makes the figures disagree on n."""
    a = np.asarray(axis_deg, float).reshape(-1)
    t = np.asarray(t_signed, float).reshape(-1, 3)
    return np.isfinite(a) & np.all(np.isfinite(t), axis=1)


def rotation_metrics(rotation_deg: np.ndarray, roll_deg: np.ndarray) -> dict:
    """metrics.json's extra keys for a pose model with an so3 codebook (an object without the
    trocar's symmetry): ``full_rotation_err_deg`` (geodesic) and ``roll_err_deg`` (about the model
    z), each {"mean", "std", "median"}, over the matched poses that carry a whole rotation, plus
    ``acc_lt_5deg_full`` / ``acc_lt_10deg_full``; {} when none does (the trocar: no roll to score).
    rotation_deg, roll_deg: (M,) [deg], NaN where a pose had only an axis."""
    r, q = np.asarray(rotation_deg, float).reshape(-1), np.asarray(roll_deg, float).reshape(-1)
    ok = np.isfinite(r) & np.isfinite(q)
    if not ok.any():
        return {}
    return {"full_rotation_err_deg": _stats(r[ok], "mean", "std", "median"),
            "roll_err_deg": _stats(q[ok], "mean", "std", "median"),
            "acc_lt_5deg_full": _f(np.mean(r[ok] < 5.0)), "acc_lt_10deg_full": _f(np.mean(r[ok] < 10.0)),
            "n_full_rotation": int(ok.sum())}


def compute_metrics(n_gt: int, n_pred: int, n_tp: int, axis_deg: np.ndarray, t_signed: np.ndarray,
                    ms_detect: np.ndarray, ms_pose: np.ndarray) -> dict:
    """metrics.json content, exactly the keys of issue 3 (null where undefined).

    n_gt: counted ground truth; n_pred: predictions (less those matched to uncounted ground
    truth); n_tp: matched pairs; axis_deg (M,), t_signed (M,3) over matched pairs with a pose
    (M <= n_tp); ms_detect, ms_pose (N,) per-image times [ms].
    """
    axis_deg = np.asarray(axis_deg, float).reshape(-1)
    t_signed = np.asarray(t_signed, float).reshape(-1, 3)
    ok = finite_pose_rows(axis_deg, t_signed)
    ms_detect, ms_pose = np.asarray(ms_detect, float), np.asarray(ms_pose, float)
    m = {
        "n_gt": int(n_gt),
        "n_pred": int(n_pred),
        "detection_recall": _f(n_tp / n_gt) if n_gt else None,
        "detection_precision": _f(n_tp / n_pred) if n_pred else None,
        "rot_err_deg": _stats(axis_deg[ok], "mean", "std", "median"),
        "acc_lt_5deg": _f(np.mean(axis_deg[ok] < 5.0)) if ok.any() else None,
        "acc_lt_10deg": _f(np.mean(axis_deg[ok] < 10.0)) if ok.any() else None,
        "acc_lt_15deg": _f(np.mean(axis_deg[ok] < 15.0)) if ok.any() else None,
        "trans_abs_err_mm": {k: _stats(np.abs(t_signed[ok, i]), "mean", "std") for i, k in enumerate("xyz")},
        "trans_err_mm_euclid": _stats(np.linalg.norm(t_signed[ok], axis=1), "mean", "rmse"),
        "ms_per_image": {
            "detect": _f(np.mean(ms_detect)) if ms_detect.size else None,
            "pose": _f(np.mean(ms_pose)) if ms_pose.size else None,
            "total": _f(np.mean(ms_detect + ms_pose)) if ms_detect.size else None,
        },
    }
    assert tuple(m) == METRIC_KEYS
    return m


VISIB_EDGES = (0.0, 0.1, 0.5, 0.9, 1.0)


def counts_by_visibility(visib: np.ndarray, detected: np.ndarray, min_visib: float = 0.1) -> list[dict]:
    """Ground-truth and detected counts per visible-fraction bin (for details.json).

    The bins are 0-0.1-0.5-0.9-1 split at min_visib, so that no bin mixes trocars that count
    (visib_fract >= min_visib) with those that do not; each bin says which it holds."""
    visib, detected = np.asarray(visib, float), np.asarray(detected, bool)
    edges = sorted(set(VISIB_EDGES) | {float(min_visib)})
    bins = list(zip(edges[:-1], edges[1:]))
    if min_visib >= 1.0:  # only the fully visible count: they get a bin of their own
        bins.append((1.0, 1.0))
    out = []
    for (lo, hi), sel in zip(bins, bin_masks(visib, bins)):
        n = int(sel.sum())
        k = int(detected[sel].sum())
        out.append({"visib_fract": [lo, hi], "counted": bool(lo >= min_visib), "n_gt": n, "n_detected": k,
                    "recall": (k / n) if n else None})
    return out


# Depth bins [mm]: the judged photographs lie at 110-190 mm; synthetic sets span 40-200 mm.
DEPTH_BINS_MM = ((0.0, 100.0), (100.0, 150.0), (150.0, 200.0), (200.0, float("inf")))


def bin_masks(values: np.ndarray, bins) -> list[np.ndarray]:
    """Boolean masks (M,) per bin [(lo, hi), ...]: half-open [lo, hi), the last one closed [lo, hi]
    (so that a visible fraction of exactly 1 falls in the last bin)."""
    v = np.asarray(values, float).reshape(-1)
    last = len(bins) - 1
    return [(v >= lo) & ((v < hi) | ((k == last) & (v == hi))) for k, (lo, hi) in enumerate(bins)]


def visibility_bins(min_visib: float) -> list[tuple[float, float]]:
    """Visible-fraction bins of the counted trocars (visib_fract >= min_visib): from min_visib
    to 0.5, 0.5-0.9 and 0.9-1 (those above min_visib)."""
    edges = [float(min_visib)] + [e for e in (0.5, 0.9) if e > min_visib] + [1.0]
    return list(zip(edges[:-1], edges[1:])) if len(edges) > 1 else [(1.0, 1.0)]


def pose_figures_by_bin(values: np.ndarray, bins, axis_deg: np.ndarray, t_signed: np.ndarray) -> list[dict]:
    """The main pose figures of matched trocars grouped by a ground-truth condition.

    values: (M,) the condition per matched trocar (e.g. its visible fraction, or its depth [mm]);
    bins: [(lo, hi), ...] as in :func:`bin_masks`; axis_deg: (M,) [deg]; t_signed: (M,3) [mm].  Per bin:
    ``range``, ``n``, axis error mean / median and the share below 5° and 10°, mean |x|, |y|, |z|
    [mm] (None where the bin is empty), so that e.g. fully visible trocars at the working distance
    can be read apart from the hard cases that dominate a mean.
    """
    e = np.asarray(axis_deg, float).reshape(-1)
    t = np.abs(np.asarray(t_signed, float).reshape(-1, 3))
    ok = finite_pose_rows(e, t)
    out = []
    for (lo, hi), sel in zip(bins, bin_masks(values, bins)):
        sel = sel & ok
        es, ts = e[sel], t[sel]
        row = {"range": [lo, hi if np.isfinite(hi) else None], "n": int(sel.sum())}
        row.update({"axis_mean_deg": _stats(es, "mean")["mean"], "axis_median_deg": _stats(es, "median")["median"],
                    "acc_lt_5deg": _f(np.mean(es < 5.0)) if es.size else None,
                    "acc_lt_10deg": _f(np.mean(es < 10.0)) if es.size else None})
        row.update({f"abs_{k}_mm": (_f(ts[:, i].mean()) if len(ts) else None) for i, k in enumerate("xyz")})
        out.append(row)
    return out


def finite_error_sigma(t_signed: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(|error| (m,3), sigma (m,3)) [mm] of the rows whose error and sigma are finite, sigma > 0."""
    e = np.asarray(t_signed, dtype=float).reshape(-1, 3)
    s = np.asarray(sigma, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(s), axis=1) & np.all(s > 0, axis=1)
    return np.abs(e[ok]), s[ok]


def uncertainty_calibration(t_signed: np.ndarray, sigma: np.ndarray) -> dict | None:
    """How well reported 1-sigma position uncertainties (n,3) [mm] describe signed errors (n,3) [mm].

    Per camera axis: the fraction of errors within 1 and 2 sigma (0.683 and 0.954 for a calibrated
    Gaussian) and Spearman's rank correlation of |error| with sigma (does a larger uncertainty
    mark a larger error?).  Rows with a non-finite sigma or error are left out; None when none remain.
    """
    from scipy.stats import spearmanr

    e, s = finite_error_sigma(t_signed, sigma)
    if not len(e):
        return None
    axes = ("x", "y", "z")
    rho = {a: (_f(spearmanr(s[:, i], e[:, i])[0]) if len(e) > 2 else None) for i, a in enumerate(axes)}
    return {"n": int(len(e)),
            "within_1sigma": {a: float(np.mean(e[:, i] <= s[:, i])) for i, a in enumerate(axes)},
            "within_2sigma": {a: float(np.mean(e[:, i] <= 2 * s[:, i])) for i, a in enumerate(axes)},
            "spearman_abs_err_vs_sigma": rho,
            "sigma_mean_mm": {a: float(s[:, i].mean()) for i, a in enumerate(axes)}}
