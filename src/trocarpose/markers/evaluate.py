"""Evaluate a marker track against camera-frame ground truth or against an EM tracker stream."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from .metrics import error_table
from .signals import (TimeSeries, drop_nan, estimate_clock_drift, estimate_clock_offset, median_spacing, overlap_s,
                      require_numbers, resample, savgol, sort_unique, synchronise)


STATUSES = ("measured", "predicted", "lost")  # what `markers track` writes
MIN_SYNC_CORRELATION = 0.8  # below it the found clock offset is more likely noise than the true lag
SHORT_SYNC_OVERLAP = 0.5  # a found overlap under this fraction of the shorter stream is said to be short
LARGE_DRIFT_PPM = 500.0  # crystals differ by tens to a few hundred ppm: beyond this, a unit or a rate is wrong


def _status(est: TimeSeries) -> np.ndarray:
    if "status" in est.extra:
        s = np.array([str(s).strip().lower() or "measured" for s in est.extra["status"]], dtype=object)
        bad = sorted(set(s) - set(STATUSES))
        if bad:
            raise TrocarposeError(f"{est.name or 'estimate'}: unknown status {', '.join(map(repr, bad))} (expected "
                                  f"{', '.join(STATUSES)})")
        return s
    return np.array(["measured"] * len(est), dtype=object)


def _frames(ts: TimeSeries) -> np.ndarray | None:
    if "frame" not in ts.extra:
        return None
    try:
        f = np.array([float(v) for v in ts.extra["frame"]])
    except ValueError:
        raise TrocarposeError(f"{ts.name}: 'frame' column must hold integers") from None
    if not np.all(np.isfinite(f) & (f == np.round(f))):
        raise TrocarposeError(f"{ts.name}: 'frame' column must hold integers")
    f = f.astype(int)
    u, c = np.unique(f, return_counts=True)
    if np.any(c > 1):  # pairing by frame would take one of them at random
        raise TrocarposeError(f"{ts.name}: frame {u[c > 1][0]} appears {c[c > 1][0]} times "
                              f"({int((c > 1).sum())} repeated frame number(s))")
    return f


def unit_warnings(est_xyz: np.ndarray, ref_xyz: np.ndarray, ref_name: str, where: str = "") -> list[str]:
    """A warning when the two position sets (N,3), (M,3) [mm], in one frame, differ in their
    median distance from its origin by about 1000x (one in metres); ``where`` names the frame."""
    a = np.linalg.norm(np.asarray(est_xyz, float).reshape(-1, 3), axis=1)
    b = np.linalg.norm(np.asarray(ref_xyz, float).reshape(-1, 3), axis=1)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if not len(a) or not len(b) or min(np.median(a), np.median(b)) <= 0:
        return []
    r = float(np.median(a) / np.median(b))
    if 0.01 <= r <= 100.0:
        return []
    return [f"the estimate's positions are {r:.3g}x the {ref_name}'s in size{where}: are they in different units "
            "(mm vs m)? Every file here is in millimetres"]


def em_unit_warnings(cam_xyz: np.ndarray, em_xyz: np.ndarray, T: np.ndarray) -> list[str]:
    """:func:`unit_warnings` for camera-frame estimates (N,3) and an EM stream (M,3) [mm] with T
    (4,4) mapping camera to tracker: each file is compared in its own frame, against the other
    mapped there.  A position mapped across picks up T's translation (~200 mm), which swamps
    its own size: an estimate in metres, mapped into the tracker frame, is as far from the field
    generator as the EM stream, and is told apart only in the camera frame (0.04 against
    40 mm from the camera); an EM stream in metres only in the tracker frame."""
    T = np.asarray(T, float)
    cam = np.asarray(cam_xyz, float).reshape(-1, 3)
    em = np.asarray(em_xyz, float).reshape(-1, 3)
    em_in_cam = (em - T[:3, 3]) @ np.linalg.inv(T[:3, :3]).T
    return (unit_warnings(cam, em_in_cam, "EM stream", " (in the camera frame)")
            or unit_warnings(cam @ T[:3, :3].T + T[:3, 3], em, "EM stream", " (in the tracker frame)"))


def in_time_order(ts: TimeSeries) -> TimeSeries:
    """The rows by frame number (or timestamp without one): smoothing runs along the rows, so a
    shuffled file would be smoothed across unrelated samples."""
    f = _frames(ts)
    order = np.argsort(f if f is not None else ts.t, kind="stable")
    return ts.subset(order)


def frame_time_warnings(t_est: np.ndarray, t_ref: np.ndarray) -> list[str]:
    """Warnings when rows paired by frame number have timestamps that tell another story.

    t_est (N,), t_ref (N,) [s]: the two files' times of each paired row.  Times that drift apart
    by more than half a frame mean the frames are not numbered alike (another start, a dropped
    frame renumbered); a constant offset of a whole number of frames means the same, if both
    files share one clock (as `markers simulate` and a recording session write them)."""
    t_est, t_ref = np.asarray(t_est, float).reshape(-1), np.asarray(t_ref, float).reshape(-1)
    ok = np.isfinite(t_est) & np.isfinite(t_ref)
    if ok.sum() < 2:
        return []
    d = t_ref[ok] - t_est[ok]
    steps = np.diff(np.sort(t_est[ok]))
    step = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
    if step <= 0:
        return []
    spread = float(d.max() - d.min())
    if spread > 0.5 * step:
        return [f"rows paired by frame number have timestamps whose difference varies by {spread:.3g} s "
                f"(more than half a frame, {step:.3g} s): are the frames numbered alike in both files?"]
    k = float(np.median(d)) / step
    if 0.5 < abs(k) < 5.5 and abs(k - round(k)) < 0.05:
        return [f"rows paired by frame number are {abs(round(k))} frame(s) apart in time "
                f"({float(np.median(d)):+.3g} s): if both files use one clock, their frame numbers are offset"]
    return []


def evaluate_truth(est: TimeSeries, truth: TimeSeries, max_gap_s: float | None = None) -> tuple[dict, dict]:
    """Pair estimate rows with the truth (by ``frame`` when both have it, else by interpolating the
    truth at the estimate's timestamps, across gaps up to ``max_gap_s``; None: 3 of the truth's
    sample spacings, at least 0.1 s) and build the error report.

    Returns (report, series) where series holds the paired arrays for plotting.  Every row not
    used is counted: lost (``n_lost``), no estimate (``n_nan``), no truth row (``n_unmatched``)
    or a truth row without a finite position (``n_truth_nan``); predicted rows are used and also
    reported on their own.
    """
    status = _status(est)
    fe, ft = _frames(est), _frames(truth)
    no_truth = False
    if fe is not None and ft is not None:
        index = {f: i for i, f in enumerate(ft)}
        j = np.array([index.get(f, -1) for f in fe])
        gt = np.full((len(est), 3), np.nan)
        gt[j >= 0] = truth.xyz[j[j >= 0]]
        unmatched = int((j < 0).sum())
        truth_missing = int(len(set(ft) - set(fe)))
        paired_by = "frame"
        t_ref = np.full(len(est), np.nan)
        t_ref[j >= 0] = truth.t[j[j >= 0]]
        time_warnings = frame_time_warnings(est.t, t_ref)
    else:
        # a 7.5-Hz truth is interpolated between its samples, not dropped as all gaps
        spacing = median_spacing(truth)
        if max_gap_s is None:
            max_gap_s = max(0.1, 3.0 * spacing) if np.isfinite(spacing) else 0.1
        gt = resample(truth, est.t, max_gap_s=max_gap_s)
        j = None
        no_truth = not np.isfinite(spacing)  # under 2 truth rows with a position: nothing to pair with
        unmatched = 0 if no_truth else int((~np.all(np.isfinite(gt), axis=1)).sum())
        truth_missing = 0
        paired_by = "timestamp"
        time_warnings = []
    lost = status == "lost"
    has_gt = np.all(np.isfinite(gt), axis=1)
    has_est = np.all(np.isfinite(est.xyz), axis=1)
    use = ~lost & has_gt & has_est
    n_nan = int((~lost & has_gt & ~has_est).sum())
    # paired by frame, but that truth row holds NaN (a dropped-out reference): not used, counted
    if no_truth:
        truth_nan = int((~lost).sum())
    else:
        truth_nan = 0 if j is None else int((~lost & (j >= 0) & ~has_gt).sum())
    rep = error_table(est.xyz[use], gt[use])
    rep.pop("n_nan", None)
    rep.update({
        "n_lost": int(lost.sum()),
        "n_predicted": int((use & (status == "predicted")).sum()),
        "n_measured": int((use & (status == "measured")).sum()),
        "n_nan": n_nan,
        "n_unmatched": unmatched,
        "n_truth_missing": truth_missing,
        "n_truth_nan": truth_nan,
        "paired_by": paired_by,
        **({} if paired_by == "frame" else {"max_gap_s": float(max_gap_s)}),
        "warnings": unit_warnings(est.xyz, truth.xyz, "ground truth") + time_warnings,
    })
    for st in ("measured", "predicted"):
        m = use & (status == st)
        if m.any():
            r = error_table(est.xyz[m], gt[m])
            r.pop("n_nan", None)
            rep[st] = r
    if "markers_used" in est.extra:
        used = np.array([str(u) for u in est.extra["markers_used"]], dtype=object)
        by = {}
        for key in sorted(set(used[use & (status == "measured")])):
            m = use & (status == "measured") & (used == key)
            r = error_table(est.xyz[m], gt[m])
            by[key] = {"n": r["n"], "rmse": r["euclidean"]["rmse"], "within_1p4mm": r["within_1p4mm"]}
        rep["by_markers_used"] = by
    series = {"t": est.t, "est": est.xyz, "truth": gt, "status": status, "use": use, "label": "ground truth (camera frame)"}
    return rep, series


def evaluate_em(
    est: TimeSeries,
    em: TimeSeries,
    T_tracker_from_camera: np.ndarray,
    offset_s: float | None = None,
    dt: float = 0.01,
    savgol_window: int = 11,
    max_offset_s: float | None = None,
    sync_signal: str = "position",
    drift: bool = True,
) -> tuple[dict, dict]:
    """The paper's experiment: camera estimates mapped into the tracker frame, NaNs removed,
    clock offset found (unless given), both resampled on a common ``dt`` grid and optionally
    Savitzky–Golay smoothed, then the error table.  EM clock = camera clock + offset, or, with
    ``drift`` and no ``offset_s`` given, where the recording tells one (:func:`estimate_clock_drift`),
    EM clock = camera clock + offset + d (camera clock - the camera's first sample): the report's
    ``clock_drift_ppm`` (d·1e6, None when not estimated) and ``clock_drift_sigma_ppm``,
    ``clock_offset_s`` then holding at camera time ``clock_reference_s``."""
    status = _status(est)
    lost = status == "lost"
    cam = est.subset(~lost)
    require_numbers(cam)  # an estimate lost in every row is said below, as a count
    require_numbers(em)
    cam, n_est_nan = drop_nan(cam)
    n_em = len(em)
    em, n_em_nan = drop_nan(em)
    if len(cam) < 10 or len(em) < 10:
        raise TrocarposeError(f"too few valid samples to compare ({len(cam)} estimate, {len(em)} EM)")
    # repeated times are refused here, naming the file and the user's own (camera-frame) numbers
    cam, em = sort_unique(cam), sort_unique(em)
    T = np.asarray(T_tracker_from_camera, float)
    mapped = TimeSeries(cam.t, cam.xyz @ T[:3, :3].T + T[:3, 3], name="estimate (tracker frame)")
    warnings = em_unit_warnings(cam.xyz, em.xyz, T)
    corr = None
    clock = None
    if offset_s is None:
        offset_s, corr = estimate_clock_offset(mapped, em, signal=sync_signal, dt=dt, max_offset_s=max_offset_s)
        if corr < MIN_SYNC_CORRELATION:
            warnings.append(f"the clock offset {offset_s:.3f} s fits poorly (correlation {corr:.2f} < "
                            f"{MIN_SYNC_CORRELATION}): the streams may not overlap within --max-offset, or not "
                            "show the same motion; check it, or give --offset")
        shared, shorter = overlap_s(mapped, em, offset_s), min(np.ptp(mapped.t), np.ptp(em.t))
        if shared < SHORT_SYNC_OVERLAP * shorter:
            # the search takes overlaps down to MIN_SYNC_OVERLAP_S, where a wrong lag can match well by chance
            warnings.append(f"the clock offset {offset_s:.3f} s makes the streams overlap by only {shared:.3g} s "
                            f"({100 * shared / shorter:.0f} % of the shorter): a short overlap can match well at a "
                            "wrong lag; check it, or give --offset")
        if max_offset_s is not None and abs(abs(offset_s) - max_offset_s) < 2 * dt:
            warnings.append(f"the clock offset {offset_s:.3f} s lies at the --max-offset bound; widen it")
        if drift:
            # the positions are compared in the tracker frame whatever --sync-signal found the offset
            clock = estimate_clock_drift(mapped, em, offset_s, dt=dt)
    constant_offset = float(offset_s)
    has_drift = clock is not None and clock["drift"] is not None
    d, ref = (clock["drift"], clock["reference_s"]) if has_drift else (0.0, 0.0)
    # Warned only where an unmeasured drift can cost accuracy: not for a recording too short for
    # it to add up (200 ppm, a poor crystal, over MIN_DRIFT_SPAN_S: 12 ms) nor a still one
    # (no motion, no timing error); the summary's clock line says why either way.
    if clock is not None and not has_drift and clock.get("why") in ("few", "scatter"):
        warnings.append(f"clock drift not estimated ({clock['reason']}): the clock offset is taken as constant")
    elif has_drift:
        offset_s = clock["offset_s"]
        if abs(d) * 1e6 > LARGE_DRIFT_PPM:
            warnings.append(f"the EM clock runs {d * 1e6:+.0f} ± {clock['sigma'] * 1e6:.0f} ppm against the camera's, "
                            f"more than the {LARGE_DRIFT_PPM:g} ppm that clocks drift: is a timestamp column in other "
                            "units, or a stream's rate wrong? Check it (--no-drift takes the offset as constant)")
    # Interpolation bridges gaps of up to 3 sample spacings of the sparser stream (at least 0.1 s),
    # so an 8-Hz tracker is resampled, not dropped as all gaps.
    max_gap = max(0.1, 3.0 * max(median_spacing(mapped), median_spacing(em)))
    grid, a, b = synchronise(mapped, em, offset_s, dt=dt, max_gap_s=max_gap, drift=d, reference_s=ref)
    if savgol_window and savgol_window > 2:
        if savgol_window > len(grid):
            raise TrocarposeError(f"--savgol {savgol_window}: longer than the {len(grid)} samples of the common "
                                  f"{dt:g}-s grid; use a shorter window (or 0)")
        a, b = savgol(a, savgol_window, 2), savgol(b, savgol_window, 2)
    rep = error_table(a, b)
    rep.update({
        "n_lost": int(lost.sum()),
        "n_estimate_nan": int(n_est_nan),
        "n_em": int(n_em),
        "n_em_nan": int(n_em_nan),
        "clock_offset_s": float(offset_s),
        "sync_correlation": None if corr is None else float(corr),
        # the drift: None when not estimated, and then why (given --offset, --no-drift, or the
        # recording's reason); clock_offset_s holds at camera time clock_reference_s
        "clock_drift_ppm": float(d * 1e6) if has_drift else None,
        "clock_drift_sigma_ppm": float(clock["sigma"] * 1e6) if has_drift else None,
        "clock_drift_windows": None if clock is None else [int(clock["used"]), int(clock["windows"])],
        "clock_drift_note": ("--offset given" if clock is None and corr is None else "--no-drift" if clock is None
                             else clock["reason"]),
        "clock_reference_s": float(ref) if has_drift else None,
        "clock_offset_constant_s": constant_offset,
        "grid_dt_s": float(dt),
        "savgol_window": int(savgol_window or 0),
        "max_gap_s": float(max_gap),
        "warnings": warnings,
    })
    series = {"t": grid, "est": a, "truth": b, "status": np.array(["measured"] * len(grid), dtype=object),
              "use": np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1), "label": "EM tracker (tracker frame)"}
    return rep, series


def plot_report(series: dict, report: dict, path: str | Path, title: str = "") -> None:
    """Estimate vs reference per axis and the Euclidean error over time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, est, ref, status, use = series["t"], series["est"], series["truth"], series["status"], series["use"]
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    for k, ax in enumerate(axes[:3]):
        ax.plot(t, ref[:, k], color="0.3", lw=1.2, label=series["label"])
        for st, c in (("measured", "tab:green"), ("predicted", "tab:orange")):
            m = status == st
            if m.any():
                ax.plot(t[m], est[m, k], ".", ms=2.5, color=c, label=f"estimate ({st})")
        lost = status == "lost"
        for tl in t[lost]:
            ax.axvline(tl, color="tab:red", alpha=0.15, lw=0.8)
        ax.set_ylabel(f"{'xyz'[k]} [mm]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    err = np.linalg.norm(est - ref, axis=1)
    axes[3].plot(t[use], err[use], ".", ms=2.5, color="tab:blue")
    axes[3].axhline(1.4, color="tab:red", ls="--", lw=1, label="1.4 mm clinical margin")
    axes[3].set_ylabel("error [mm]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend(loc="upper right", fontsize=8)
    e = report["euclidean"]
    fig.suptitle((title + "\n" if title else "") + (
        f"n={report['n']}  Euclidean RMSE {e['rmse']:.3f} mm, MAD {e['mad']:.3f} mm, "
        f"within 1.4 mm {100 * report['within_1p4mm']:.1f} %" if e["rmse"] is not None else "no paired samples"))
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
