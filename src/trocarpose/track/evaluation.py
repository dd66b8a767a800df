"""Tracking errors against ground truth: axis and per-axis translation errors, id switches.

Per frame, reported tracks are matched one-to-one to the visible ground-truth trocars by the
distance between the track's box centre and the projected model box centre (Hungarian, gated at
``gate`` x the ground-truth box size).  Errors follow the Colibri5 paper (axis angle error,
per-axis absolute translation error) and CLEAR-MOT for identities (Bernardin & Stiefelhagen,
2008: an id switch is a matched id that differs from the id that trocar last had).

The gate is wider than ``trocarpose eval``'s (0.5 x the box): a track a box width off is scored
as that trocar's, with its large error, not as a false track (CLEAR-MOT's distance threshold),
so the error figures keep the frames where tracking drifted.  A trocar in a track line whose
axis or position is null (strict JSON's NaN) is left out of that frame's scores and ids.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry import angle_between_deg


def load_jsonl(path: str | Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def match_frame(gt: list[dict], trocars: list[dict], gate: float = 1.5) -> list[tuple[int, int]]:
    """(gt index, trocar index) pairs for one frame; only visible ground truth takes part."""
    vis = [i for i, g in enumerate(gt) if g.get("visible", True)]
    if not vis or not trocars:
        return []
    gb = np.array([gt[i]["bbox_obj"] for i in vis], float)
    tb = np.array([t["bbox"] for t in trocars], float)
    gc, tc = gb[:, :2] + gb[:, 2:] / 2, tb[:, :2] + tb[:, 2:] / 2
    d = np.linalg.norm(gc[:, None] - tc[None], axis=-1)
    lim = gate * np.maximum(gb[:, 2:].max(axis=1), 4.0)[:, None]
    cost = np.where(d <= lim, d, 1e6)
    r, c = linear_sum_assignment(cost)
    return [(vis[i], int(j)) for i, j in zip(r, c) if cost[i, j] < 1e6]


def evaluate_tracks(poses: list[dict], truth: list[dict], gate: float = 1.5) -> dict:
    """Report (JSON-ready) plus per-frame series for plotting under key "series".

    poses: ``trocarpose track`` lines; truth: lines {"frame", "trocars": [{"trocar", "position_mm",
    "axis", "bbox_obj", "visible"}]}.
    """
    by_frame = {p["frame"]: p for p in poses}
    names = sorted({g["trocar"] for f in truth for g in f["trocars"]})
    series = {n: {"frame": [], "axis_err": [], "dx": [], "dy": [], "dz": [], "track_id": [], "status": []} for n in names}
    visible = {n: 0 for n in names}
    false_tracks = 0
    reported = 0
    error_frames = 0
    for f in truth:
        p = by_frame.get(f["frame"], {"trocars": []})
        if "error" in p:
            error_frames += 1
        trs = p.get("trocars", [])
        reported += len(trs)
        for g in f["trocars"]:
            visible[g["trocar"]] += bool(g.get("visible", True))
        m = match_frame(f["trocars"], trs, gate)
        false_tracks += len(trs) - len(m)
        for gi, ti in m:
            g, t = f["trocars"][gi], trs[ti]
            if not (_finite(t.get("axis"), 3) and _finite(t.get("position_mm"), 3)):
                continue  # a track line with null numbers (strict JSON's NaN) has no pose to score
            s = series[g["trocar"]]
            s["frame"].append(f["frame"])
            s["axis_err"].append(float(angle_between_deg(np.asarray(g["axis"]), np.asarray(t["axis"]))))
            d = np.asarray(t["position_mm"], float) - np.asarray(g["position_mm"], float)
            s["dx"].append(float(d[0]))
            s["dy"].append(float(d[1]))
            s["dz"].append(float(d[2]))
            s["track_id"].append(int(t["track_id"]))
            s["status"].append(t["status"])

    per = {}
    all_err, all_d, all_sw, measured_all = [], [], 0, []
    for n in names:
        s = series[n]
        ids = s["track_id"]
        switches = sum(1 for a, b in zip(ids, ids[1:]) if a != b)
        all_sw += switches
        meas = [i for i, st in enumerate(s["status"]) if st != "predicted"]
        e = np.array([s["axis_err"][i] for i in meas])
        d = np.array([[s["dx"][i], s["dy"][i], s["dz"][i]] for i in meas]).reshape(-1, 3)
        all_err.extend(e.tolist())
        all_d.extend(d.tolist())
        measured_all.extend(meas)
        per[str(n)] = {
            "frames_visible": visible[n],
            "frames_tracked": len(ids),
            "frames_measured": len(meas),
            "coverage": len(ids) / visible[n] if visible[n] else None,
            "track_ids": sorted(set(ids)),
            "id_switches": switches,
            **_error_stats(e, d),
        }
    E, D = np.array(all_err), np.array(all_d).reshape(-1, 3)
    report = {
        "frames": len(truth),
        "error_frames": error_frames,
        "trocars": per,
        "id_switches": all_sw,
        "false_tracks": false_tracks,
        "reported_tracks": reported,
        "overall": _error_stats(E, D),
        "series": {str(n): series[n] for n in names},
    }
    return report


def _finite(v, n: int) -> bool:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return False
    return a.size == n and bool(np.all(np.isfinite(a)))


def _error_stats(e: np.ndarray, d: np.ndarray) -> dict:
    if len(e) == 0:
        return {"axis_err_deg": None, "trans_abs_err_mm": None, "trans_err_mm_euclid": None}
    a = np.abs(d)
    eu = np.linalg.norm(d, axis=1)
    return {
        "axis_err_deg": {"mean": float(e.mean()), "std": float(e.std()), "median": float(np.median(e)),
                         "p90": float(np.percentile(e, 90)), "lt_5deg": float(np.mean(e < 5)), "lt_10deg": float(np.mean(e < 10))},
        "trans_abs_err_mm": {k: {"mean": float(a[:, i].mean()), "std": float(a[:, i].std())} for i, k in enumerate("xyz")},
        "trans_err_mm_euclid": {"mean": float(eu.mean()), "rmse": float(np.sqrt(np.mean(eu**2)))},
    }


def format_table(report: dict) -> str:
    """A printed table: one row per ground-truth trocar and one overall ("track ids": every id the
    tracker gave that trocar; "idsw": how often its id changed from one frame to the next)."""
    head = f"{'trocar':>7} {'track ids':>9} {'idsw':>5} {'cover':>6} {'axis mean':>10} {'median':>7} {'<5°':>6} {'|x| mm':>7} {'|y| mm':>7} {'|z| mm':>7} {'eucl':>6}"
    rows = [head, "-" * len(head)]

    def fmt(name, r, ids="", sw="", cov=""):
        a, t, eu = r.get("axis_err_deg"), r.get("trans_abs_err_mm"), r.get("trans_err_mm_euclid")
        if not a:
            return f"{name:>7} {ids:>9} {sw:>5} {cov:>6} {'-':>10}"
        return (f"{name:>7} {ids:>9} {sw:>5} {cov:>6} {a['mean']:>9.2f}° {a['median']:>6.2f}° {100 * a['lt_5deg']:>5.0f}% "
                f"{t['x']['mean']:>7.2f} {t['y']['mean']:>7.2f} {t['z']['mean']:>7.2f} {eu['mean']:>6.2f}")

    for n, r in report["trocars"].items():
        cov = f"{100 * r['coverage']:.0f}%" if r["coverage"] is not None else "-"
        rows.append(fmt(n, r, ",".join(map(str, r["track_ids"])) or "-", str(r["id_switches"]), cov))
    rows.append(fmt("all", report["overall"], "", str(report["id_switches"]), ""))
    rows.append(f"false tracks (reported, matching no trocar): {report['false_tracks']} in {report['frames']} frames")
    return "\n".join(rows)


def plot_report(report: dict, path: str | Path) -> None:
    """PNG: axis error, translation error and track id over time, per ground-truth trocar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 8.5), sharex=True)
    for n, s in report["series"].items():
        f = np.asarray(s["frame"])
        if len(f) == 0:
            continue
        pred = np.array([st == "predicted" for st in s["status"]])
        l, = ax[0].plot(f, s["axis_err"], ".-", ms=3, lw=0.8, label=f"trocar {n}")
        if pred.any():
            ax[0].plot(f[pred], np.asarray(s["axis_err"])[pred], "x", color=l.get_color(), ms=4)
        eu = np.linalg.norm(np.column_stack([s["dx"], s["dy"], s["dz"]]), axis=1)
        ax[1].plot(f, eu, "-", color=l.get_color(), lw=1.0, label=f"trocar {n} |Δ|")
        for key, style in (("dx", ":"), ("dy", "--"), ("dz", "-.")):
            ax[1].plot(f, s[key], style, color=l.get_color(), lw=0.7, alpha=0.7, label=f"trocar {n} {key}")
        ax[2].step(f, s["track_id"], where="post", color=l.get_color(), label=f"trocar {n}")
    ax[0].set_ylabel("axis error [°]")
    _legend(ax[0], fontsize=8)
    ax[0].set_title("tracking errors against ground truth (x = predicted, not measured)")
    ax[1].set_ylabel("translation error [mm]")
    ax[1].axhline(0, color="k", lw=0.5)
    _legend(ax[1], fontsize=7, ncol=4)
    ax[2].set_ylabel("track id")
    ax[2].set_xlabel("frame")
    ax[2].yaxis.get_major_locator().set_params(integer=True)
    _legend(ax[2], fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _legend(ax, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", **kw)
