"""Error tables of the marker-based localisation paper: MBE, MAD, RMSE per axis and Euclidean.

With e = estimate − truth: MBE = mean(e) (mean bias error), MAD = mean(|e|) (mean absolute
deviation from the truth), RMSE = sqrt(mean(e²)).  For the Euclidean row e = ‖estimate − truth‖,
so MBE = MAD there.  ``within_1p4mm``: fraction of samples with a Euclidean error ≤ 1.4 mm, the
clinical margin quoted in the paper.
"""

from __future__ import annotations

import numpy as np

CLINICAL_MARGIN_MM = 1.4


def _stats(e: np.ndarray) -> dict:
    if e.size == 0:
        return {"mbe": None, "mad": None, "rmse": None}
    return {"mbe": float(np.mean(e)), "mad": float(np.mean(np.abs(e))), "rmse": float(np.sqrt(np.mean(e**2)))}


def error_table(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """estimate, truth: (N,3) [mm], rows paired.  Rows with a NaN on either side are excluded
    and counted in ``n_nan``.  Returns {"n", "x", "y", "z", "euclidean", "within_1p4mm", "n_nan"}
    (the share within the clinical margin, CLINICAL_MARGIN_MM)."""
    est = np.asarray(estimate, dtype=float).reshape(-1, 3)
    gt = np.asarray(truth, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(gt), axis=1)
    d = est[ok] - gt[ok]
    eu = np.linalg.norm(d, axis=1)
    out = {"n": int(ok.sum())}
    for k, ax in enumerate("xyz"):
        out[ax] = _stats(d[:, k])
    out["euclidean"] = _stats(eu)
    out["within_1p4mm"] = float(np.mean(eu <= CLINICAL_MARGIN_MM)) if eu.size else None
    out["n_nan"] = int((~ok).sum())
    return out


def format_table(report: dict, title: str = "") -> str:
    """A fixed-width text table of an :func:`error_table` result (mm)."""
    def f(v):
        return "     -" if v is None else f"{v:7.3f}"

    lines = [title] if title else []
    lines.append(f"{'':10s} {'MBE':>7s} {'MAD':>7s} {'RMSE':>7s}   [mm]")
    for ax in ("x", "y", "z", "euclidean"):
        s = report[ax]
        lines.append(f"{ax:10s} {f(s['mbe'])} {f(s['mad'])} {f(s['rmse'])}")
    w = report.get("within_1p4mm")
    lines.append(f"n = {report['n']}, within {CLINICAL_MARGIN_MM} mm: {'-' if w is None else f'{100 * w:.1f} %'}")
    return "\n".join(lines)
