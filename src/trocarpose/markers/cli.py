"""``trocarpose markers ...``: simulate, track, evaluate, register, board."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from ..cli.options import BAG_CAMERA_HELP, POSITIVE, RENDER_PX, SEED, bounded
from ..errors import TrocarposeError, stop_word

DPI = bounded(int, 1, 2400)  # a board printed at more dots per inch than this is a typo (and gigabytes)


def _eprint(*a):
    print(*a, file=sys.stderr)


def register(subparsers) -> None:
    p = subparsers.add_parser("markers", help="marker-based trocar localisation (ArUco, Horn registration, error tables)",
                              description="Marker-based trocar localisation: a camera on the instrument sees small ArUco "
                                          "markers beside the trocar.")
    sub = p.add_subparsers(dest="markers_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    s = sub.add_parser("simulate", help="render a synthetic marker sequence with ground truth, EM stream and fiducials")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=SEED, default=0, help="random seed (default 0)")
    s.add_argument("--frames", type=bounded(int, hi=10_000_000), default=300, help="frames to render (default 300)")
    s.add_argument("--motion", choices=["static", "pivot"], default="pivot",
                   help="the instrument held still, or pivoting about the trocar (default pivot)")
    s.add_argument("--fps", type=POSITIVE, default=30.0, help="camera frame rate [Hz] (default 30)")
    s.add_argument("--width", type=RENDER_PX, default=640, help="image width [px] (default 640)")
    s.add_argument("--height", type=RENDER_PX, default=480, help="image height [px] (default 480)")
    s.add_argument("--focal", type=bounded(float, 0.0, 1e6, lo_open=True), default=400.0, help="focal length [px] at 640 px width (default 400: 77° HFOV)")
    s.add_argument("--layout", help="marker layout JSON (default: ids 2, 3, 3 mm, at x = ∓4 mm)")
    s.add_argument("--em-rate", type=POSITIVE, default=40.0, help="EM tracker sample rate [Hz] (default 40)")
    s.add_argument("--em-noise", type=float, default=0.48,
                   help="EM tracker position noise, RMS over the 3 axes [mm] (default 0.48)")
    s.add_argument("--clock-drift-ppm", type=bounded(float, -1e5, 1e5), default=0.0,
                   help="the EM clock runs at (1 + P·1e-6) x the camera's: t_em = (1 + d) t_cam + offset "
                        "(default 0; written to T_tracker_from_camera.json as clock_drift_ppm)")
    _add_error_options(s)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate, out_is_folder=True)

    t = sub.add_parser("track", help="localise the trocar in every frame")
    t.add_argument("source", help="image folder, video file, live camera (index, /dev/videoN or rtsp:// URL) or BAG:TOPIC")
    t.add_argument("--camera", required=True, help="camera calibration (JSON/YAML) " + BAG_CAMERA_HELP)
    t.add_argument("--layout", required=True, help="marker layout JSON")
    t.add_argument("--out", required=True, help="output CSV: frame,timestamp_s,x_mm,y_mm,z_mm,markers_used,status")
    t.add_argument("--method", choices=["joint", "midpoint"], default="joint",
                   help="joint PnP over all visible markers (default) or the published marker midpoint")
    t.add_argument("--dictionary", help="override the layout's ArUco dictionary")
    t.add_argument("--fps", type=POSITIVE, help="frame rate of a folder without timestamps.csv (default 30) or of a video "
                        "(instead of its container's timing)")
    t.add_argument("--every-frame", action="store_true",
                   help="live cameras: process every frame even when falling behind (default: the newest frame)")
    t.add_argument("--no-filter", action="store_true", help="raw per-frame measurements, no Kalman filter")
    t.add_argument("--max-predict", type=int, default=15, help="frames predicted without markers before 'lost' (default 15)")
    t.add_argument("--max-predict-sigma", type=POSITIVE, default=2.0,
                   help="stop predicting ('lost') once the predicted 1-σ radius exceeds this [mm] (default 2)")
    t.add_argument("--accel-sigma", type=POSITIVE, default=50.0, help="Kalman white-acceleration noise density [mm/s^1.5] (default 50)")
    t.add_argument("--diagnostics", action="store_true", help="append axis, reprojection error, σ, raw position, note columns")
    t.add_argument("--overlay", help="also write annotated frames (.mp4/.avi video or a folder of PNGs)")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_track)

    e = sub.add_parser("evaluate", help="error table (MBE, MAD, RMSE) against ground truth or an EM tracker stream")
    e.add_argument("--estimate", required=True, help="CSV from `markers track`")
    e.add_argument("--truth", help="ground_truth.csv (camera frame), or a ROS bag's pose topic BAG:TOPIC")
    e.add_argument("--em", help="EM tracker CSV (tracker frame, own clock), or a ROS bag's pose topic BAG:TOPIC "
                               "(PoseStamped, TransformStamped, ...; m -> mm); needs --transform")
    e.add_argument("--transform", help="T.json mapping camera to tracker (from `markers register`)")
    # any finite value: a camera stamped in ROS epoch time against a tracker's own clock is 1.7e9 s
    e.add_argument("--offset", type=bounded(float), help="EM clock − camera clock [s] (default: estimated)")
    e.add_argument("--max-offset", type=POSITIVE, help="largest clock offset searched [s]")
    e.add_argument("--sync-signal", choices=["position", "speed", "magnitude"], default="position",
                   help="what the clock offset to the EM stream is found from (default position)")
    e.add_argument("--no-drift", action="store_true",
                   help="take the clock offset as constant, as the published method does (default: also estimate "
                        "the EM clock's rate drift [ppm] where the recording is long enough, 60 s or more)")
    e.add_argument("--dt", type=bounded(float, 1e-4, 10.0), default=0.01, help="resampling step [s] for --em (default 0.01)")
    e.add_argument("--savgol", type=int, help="Savitzky–Golay window (order 2), odd, or 0 for off: with --em in samples of "
                   "the common --dt grid, applied after resampling (default 11: 0.11 s at 0.01 s); with --truth in "
                   "the estimate's rows (default off)")
    e.add_argument("--out", help="report JSON (a PNG plot is written next to it)")
    e.add_argument("--plot", help="plot PNG path (default: next to --out)")
    e.add_argument("--no-plot", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    r = sub.add_parser("register", help="camera ⇄ tracker registration from repeated fiducial measurements (Horn)")
    r.add_argument("--source", required=True, help="CSV id,x_mm,y_mm,z_mm in the source frame (e.g. camera)")
    r.add_argument("--target", required=True, help="CSV id,x_mm,y_mm,z_mm in the target frame (e.g. tracker)")
    r.add_argument("--out", required=True, help="T.json")
    r.add_argument("--scale", action="store_true", help="also estimate a scale factor")
    r.add_argument("--source-mad", type=float, default=2.5, help="scaled-MAD threshold for source rows (default 2.5, camera)")
    r.add_argument("--target-mad", type=float, default=3.5, help="scaled-MAD threshold for target rows (default 3.5, pointer)")
    r.add_argument("--flip-source-z", action="store_true", help="negate source z first (left-handed source frame)")
    r.add_argument("--truth", help="true transform JSON, to report how far the mapped fiducials are from the truth")
    r.set_defaults(func=cmd_register)

    b = sub.add_parser("board", help="printable PDF/PNG of a marker layout at true scale")
    b.add_argument("--layout", required=True, help="marker layout JSON (ids, sizes, places)")
    b.add_argument("--out", required=True, help="board.pdf | board.png | board.svg")
    b.add_argument("--dpi", type=DPI, default=600, help="resolution of a .png board (default 600)")
    b.set_defaults(func=cmd_board, out_writes_media=True)


def _add_error_options(s) -> None:
    """A real rig's error sources for `simulate` (default none: the outputs stay as they were)."""
    g = s.add_argument_group("rig errors", "each 0 by default; drawn from --seed (a stream of its own, the same "
                             "whichever are on) and written to simulated_errors.json")
    g.add_argument("--errors", choices=["none", "typical"], default="none",
                   help="preset: typical = --calib-error-pct 0.75 --distortion -0.02 --print-scale-pct 1 "
                        "--placement-mm 0.25 --placement-deg 2 (an option given as well overrides its value)")
    g.add_argument("--calib-error-pct", type=bounded(float, 0.0, 20.0), metavar="P",
                   help="camera.json's fx, fy off the rendering camera's by P %% (sign drawn), cx, cy by P %% of f")
    g.add_argument("--distortion", type=bounded(float, -0.1, 0.1), metavar="K1",
                   help="render through a lens of radial k1 (r = 1 at the image corner) that camera.json ignores")
    g.add_argument("--distortion-known", action="store_true",
                   help="write the --distortion k1 into camera.json too (a calibrated lens)")
    g.add_argument("--print-scale-pct", type=bounded(float, -20.0, 20.0), metavar="S",
                   help="markers printed S %% larger (negative: smaller) than layout.json says, at its centres")
    g.add_argument("--placement-mm", type=bounded(float, 0.0, 2.0), metavar="M",
                   help="each marker stuck M mm off its layout centre (direction drawn)")
    g.add_argument("--placement-deg", type=bounded(float, 0.0, 30.0), metavar="D",
                   help="each marker stuck turned ±D degrees about the sclera normal (sign drawn)")


def _sim_errors(args):
    """The rig errors asked for: the preset's, with each option given in its place."""
    from dataclasses import replace

    from .simulate import ERROR_PRESETS

    err = ERROR_PRESETS[args.errors]
    given = {"calib_pct": args.calib_error_pct, "distortion_k1": args.distortion,
             "print_scale_pct": args.print_scale_pct, "placement_mm": args.placement_mm,
             "placement_deg": args.placement_deg}
    err = replace(err, **{k: v for k, v in given.items() if v is not None})
    if args.distortion_known:
        if not err.distortion_k1:
            raise TrocarposeError("--distortion-known needs a --distortion K1 (or a preset with one)")
        err = replace(err, distortion_known=True)
    return err


# ---------------------------------------------------------------------------------------------
def cmd_simulate(args) -> int:
    from .layout import MarkerLayout, load_layout
    from .simulate import SimConfig, simulate

    layout = load_layout(args.layout) if args.layout else MarkerLayout.default()
    if args.width < 64 or args.height < 48:
        raise TrocarposeError(f"image size {args.width}x{args.height} is too small")
    cfg = SimConfig(frames=args.frames, fps=args.fps, motion=args.motion, width=args.width, height=args.height,
                    focal_px=args.focal, seed=args.seed, layout=layout, em_rate_hz=args.em_rate,
                    em_noise_rms_mm=args.em_noise, clock_drift_ppm=args.clock_drift_ppm, errors=_sim_errors(args))
    info = simulate(args.out, cfg, progress=not args.no_progress)
    every = "both markers" if len(layout.ids) == 2 else f"all {len(layout.ids)} markers"
    print(f"wrote {info['frames']} frames to {Path(args.out) / 'frames'} (times in timestamps.csv): {every} in view "
          f"{info['all_visible']}, some {info['one_visible']}, none {info['none_visible']}, instrument passing "
          f"{info['occluded_frames']}")
    if info["errors"]:
        print(f"rig errors: {Path(args.out) / 'simulated_errors.json'}")
    if info["interrupted"]:
        _eprint(f"trocarpose markers simulate: {stop_word()} after {info['frames']} of {args.frames} frames; "
                "the ground truth, EM stream and fiducials cover those")
        return 130
    return 0


def cmd_track(args) -> int:
    from ..camera import load_camera
    from ..io import open_camera_source, open_writer
    from .layout import load_layout
    from .track import MarkerTrocarTracker, summarize, track_source, write_track_csv

    camera = load_camera(args.camera)
    layout = load_layout(args.layout)
    if args.max_predict < 0:
        raise TrocarposeError(f"--max-predict must be >= 0, got {args.max_predict}")
    tracker = MarkerTrocarTracker(layout, camera, method=args.method, dictionary=args.dictionary,
                                  filter=not args.no_filter, max_predict=args.max_predict, accel_sigma=args.accel_sigma,
                                  max_predict_sigma_mm=args.max_predict_sigma)
    rows, interrupted = [], False
    # a video or bag topic of another size than the camera's is refused now, not after every frame
    # (and before the overlay is made: a refused source left an empty overlay folder)
    with open_camera_source(args.source, camera, fps=args.fps, latest=not args.every_frame) as source:
        overlay = open_writer(args.overlay, fps=args.fps or 30.0) if args.overlay else None
        try:
            track_source(source, tracker, progress=not args.no_progress, overlay=overlay, rows=rows)
        except KeyboardInterrupt:  # Ctrl-C is how a live camera is stopped: keep the frames done
            if not rows:
                raise
            interrupted = True
        finally:
            if overlay is not None:
                overlay.close()
    if rows and tracker.unreadable == len(rows):
        raise TrocarposeError(f"no frame of {args.source} could be processed ({rows[0].note})")
    write_track_csv(rows, args.out, diagnostics=args.diagnostics)
    s = summarize(rows)
    print(f"{args.out}: {s['frames']} frames, measured {s['measured']} ({s['single_marker']} from one marker), "
          f"predicted {s['predicted']}, lost {s['lost']}")
    for r in rows:
        if r.note.startswith("cannot"):
            _eprint(f"warning: frame {r.frame}: {r.note}")
    layout_warning = tracker.layout_warning()
    if layout_warning:
        _eprint(f"warning: {layout_warning}")
    elif (spacing := tracker.spacing_summary()) is not None:
        print(f"{args.out}: {spacing}")
    never = [i for i in layout.ids if i not in tracker.seen_ids]
    if never:
        seen = ", ".join(str(i) for i in sorted(tracker.seen_ids)) or "none"
        hint = (f": no {tracker.detector.dictionary_name} marker was found in any frame; is that the markers' "
                "dictionary (the layout's \"dictionary\", or --dictionary)?" if not tracker.seen_ids else "")
        _eprint(f"warning: layout marker(s) {', '.join(map(str, never))} never seen (detected ids: {seen}){hint}")
    if interrupted:
        _eprint(f"trocarpose markers track: {stop_word()} after {len(rows)} frames; {args.out} holds those")
        return 130
    return 0


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate_em, evaluate_truth, plot_report
    from .horn import load_transform
    from .metrics import format_table
    from .signals import read_timeseries

    if bool(args.truth) == bool(args.em):
        raise TrocarposeError("give exactly one of --truth (camera-frame ground truth) or --em (EM stream, with --transform)")
    if args.plot and not args.no_plot:
        from ..evaluate.plots import check_plot_path

        check_plot_path(args.plot)
    if args.savgol is not None and args.savgol != 0 and (args.savgol < 3 or args.savgol % 2 == 0):
        # A quadratic Savitzky-Golay fit needs an odd window of at least 3 samples; anything else
        # would silently mean "no filtering".
        raise TrocarposeError(f"--savgol: the window must be 0 (off) or an odd number of samples >= 3, got {args.savgol}")
    est = read_timeseries(args.estimate)
    if len(est) == 0:
        raise TrocarposeError(f"{args.estimate}: no rows")
    if args.truth:
        from .evaluate import in_time_order

        truth = _read_reference(args.truth)
        est_s = est
        if args.savgol and args.savgol > 2:
            from .signals import savgol

            est = in_time_order(est)  # the filter runs along the rows
            if args.savgol > len(est):
                raise TrocarposeError(f"--savgol {args.savgol}: longer than the {len(est)} rows of {args.estimate}; "
                                      "use a shorter window (or 0)")
            est_s = type(est)(est.t, savgol(est.xyz, args.savgol, 2), est.extra, est.columns, est.name)
        report, series = evaluate_truth(est_s, truth)
        title = f"{Path(args.estimate).name} vs {Path(args.truth).name}"
    else:
        if not args.transform:
            raise TrocarposeError("--em needs --transform T.json (camera -> tracker, from `markers register`)")
        if args.max_offset is not None and not (math.isfinite(args.max_offset) and args.max_offset > 0):
            raise TrocarposeError(f"--max-offset must be a positive number of seconds, got {args.max_offset}")
        em = _read_reference(args.em)
        T = load_transform(args.transform)
        report, series = evaluate_em(est, em, T, offset_s=args.offset, dt=args.dt,
                                     savgol_window=11 if args.savgol is None else args.savgol,
                                     max_offset_s=args.max_offset, sync_signal=args.sync_signal,
                                     drift=not args.no_drift)
        drift = report["clock_drift_ppm"]
        title = (f"{Path(args.estimate).name} vs {Path(args.em).name} (clock offset {report['clock_offset_s']:.4f} s"
                 + ("" if drift is None else f", drift {drift:+.0f} ppm") + ")")
    print(format_table(report, title))
    if args.em:  # scored on the common grid: its samples, not the files' rows, are what n counts
        print(f"scored: {report['n']} samples of the {report['grid_dt_s']:g}-s grid (predicted and short lost "
              f"stretches of the estimate interpolated), {report.get('n_nan', 0)} more in gaps of either stream; "
              f"rows left out: estimate lost {report['n_lost']}, estimate NaN {report['n_estimate_nan']}, "
              f"EM NaN {report['n_em_nan']} of {report['n_em']}")
        print(_clock_line(report))
    else:
        extra = [f"lost {report['n_lost']}"]
        for k in ("n_predicted", "n_nan", "n_unmatched", "n_truth_missing", "n_truth_nan"):
            if report.get(k):
                extra.append(f"{k[2:].replace('_', ' ')} {report[k]}")
        print("rows: " + ", ".join(extra))
    if "by_markers_used" in report:
        for key, v in report["by_markers_used"].items():
            print(f"  markers {key or '-'}: n = {v['n']}, Euclidean RMSE {v['rmse']:.3f} mm")
    for w in report.get("warnings", []):
        _eprint(f"warning: {w}")
    if report["n"] == 0:
        _eprint(f"error: {_why_nothing_paired(report, args.truth or args.em)}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    plot = args.plot
    if plot is None and args.out:  # beside the report; never over it (`--out r.png` is the report)
        plot = str(Path(args.out).with_suffix(".png"))
        if Path(plot).resolve() == Path(args.out).resolve():
            plot = str(Path(args.out).with_name(Path(args.out).stem + "_plot.png"))
    if plot and not args.no_plot and report["n"] > 0:
        plot_report(series, report, plot, title)
        print(f"plot: {plot}")
    return 0 if report["n"] > 0 else 1


def _clock_line(report: dict) -> str:
    """The summary's line on the EM clock: the offset, and the drift with its standard error or
    why there is none."""
    if report["clock_drift_ppm"] is None:
        return f"clock: EM = camera + {report['clock_offset_s']:.4f} s (constant; drift not estimated: " \
               f"{report['clock_drift_note']})"
    used, total = report["clock_drift_windows"]
    return (f"clock: EM = camera + {report['clock_offset_s']:.4f} s at camera time {report['clock_reference_s']:.3f} s, "
            f"drift {report['clock_drift_ppm']:+.1f} ± {report['clock_drift_sigma_ppm']:.1f} ppm (from {used} of "
            f"{total} windows; {report['clock_offset_constant_s']:.4f} s as a constant)")


def _read_reference(spec: str):
    """A reference stream: a CSV (timestamp_s, x_mm, y_mm, z_mm[, frame]) or a ROS bag's pose
    topic (``BAG:TOPIC``, or a bag with one pose topic)."""
    from ..io.frames import is_ros_bag, split_bag_spec
    from .signals import TimeSeries, read_timeseries

    path, topic = split_bag_spec(spec)
    if topic is None and not is_ros_bag(path):
        return read_timeseries(spec)
    from ..io import read_pose_topic

    t, xyz, _ = read_pose_topic(path, topic)
    return TimeSeries(t, xyz, name=spec)


def _why_nothing_paired(report: dict, reference: str) -> str:
    """The one line saying why no row of the estimate could be scored."""
    if report.get("n_truth_nan"):
        return f"{reference}: no finite x_mm/y_mm/z_mm in any row paired with the estimate"
    if (report.get("n_lost") or report.get("n_nan")) and not report.get("n_unmatched"):
        return "every estimate row paired with the reference is lost or has no position"
    return "no estimate row could be paired with the reference (no common time or frame)"


def cmd_register(args) -> int:
    import numpy as np

    from .horn import load_transform, read_fiducials_counted, register_fiducials, robust_centroids

    src, nan_s = read_fiducials_counted(args.source)
    tgt, nan_t = read_fiducials_counted(args.target)
    reg = register_fiducials(src, tgt, with_scale=args.scale, source_threshold=args.source_mad,
                             target_threshold=args.target_mad, flip_source_z=args.flip_source_z)
    d = reg.to_dict()
    d["nan_rows"] = nan_s + nan_t
    only_s, only_t = sorted(set(src) - set(tgt)), sorted(set(tgt) - set(src))
    d["unpaired_ids"] = {"source_only": only_s, "target_only": only_t}
    print(f"registered {len(reg.ids)} fiducials: FRE {reg.fre_mm:.3f} mm, scale {reg.scale:.6f}, "
          f"{reg.inliers} rows kept, {reg.outliers} rejected (MAD {args.source_mad}/{args.target_mad})"
          + (f", {nan_s + nan_t} NaN rows skipped" if nan_s + nan_t else ""))
    if only_s or only_t:
        _eprint("warning: fiducial ids in one file only, not used: "
                + "; ".join(x for x in (f"source {only_s}" if only_s else "", f"target {only_t}" if only_t else "") if x))
    if not 0.5 < reg.spread_ratio < 2.0:  # whether or not the scale is fitted
        _eprint(f"warning: the target fiducials spread {reg.spread_ratio:.4g}x as wide as the source's: are the two "
                "files in different units (mm vs m)?")
    if len(reg.ids) >= 4:
        # a rotation cannot map a left-handed frame onto a right-handed one: its best fit is mm off,
        # while the same points mirrored fit to the measurement noise
        other = register_fiducials(src, tgt, with_scale=args.scale, source_threshold=args.source_mad,
                                   target_threshold=args.target_mad, flip_source_z=not args.flip_source_z)
        if other.fre_mm < 0.5 * reg.fre_mm and reg.fre_mm - other.fre_mm > 0.2:
            flag = "without --flip-source-z" if args.flip_source_z else "with --flip-source-z"
            _eprint(f"warning: the source fiducials mirrored fit {other.fre_mm:.3f} mm against {reg.fre_mm:.3f} mm: "
                    f"is one frame left-handed (a z axis flipped)? Register {flag}")
    for name, ids in reg.few_rows.items():
        _eprint(f"warning: {name} fiducial(s) {', '.join(map(str, ids))}: fewer than 3 rows each, so not checked "
                "for outliers (repeat each measurement 3 or more times)")
    for line in suspect_lines(reg):
        _eprint(line)
    if args.truth:
        T_true = load_transform(args.truth)
        cs, _, _ = robust_centroids(src, args.source_mad)
        P = np.stack([cs[i] for i in reg.ids])
        e = np.linalg.norm(reg.apply(P) - (P @ T_true[:3, :3].T + T_true[:3, 3]), axis=1)
        d["vs_truth_mm"] = {"max": float(e.max()), "mean": float(e.mean())}
        print(f"fiducials mapped with the estimate vs the true transform: max {e.max():.3f} mm, mean {e.mean():.3f} mm")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(d, indent=2) + "\n")
    return 0


def suspect_lines(reg) -> list[str]:
    """What `register` says of single bad fiducials: the ones found (how far off, and the FRE
    with and without each), or, with 3 or 4, how little such a check can find."""
    import numpy as np

    k = len(reg.ids)
    if k == 3:
        return ["note: with 3 fiducials a wrong one cannot be singled out (only the FRE shows that one is "
                "off); measure 5 or more"]
    scaled = getattr(reg, "n_params", 6) > 6  # (--scale leaves the 3 others' fit 2 degrees of freedom, not 3)
    out = ["note: with 4 fiducials only a grossly wrong one can be singled out (10 mm against 0.1 mm of "
           + ("noise about a quarter of the time with --scale, which leaves the others' fit less to compare; "
              if scaled else "noise; 3 mm only sometimes); ") + "measure 5 or more"] if k == 4 else []
    bad = reg.suspect_fiducials()
    if bad:
        at = {i: j for j, i in enumerate(reg.ids)}
        rest = [float(reg.loo_fre_mm[at[i]]) for i in reg.ids if i not in bad]
        rest = [r for r in rest if np.isfinite(r)]
        others = f"; leaving out any other: {min(rest):.2f}-{max(rest):.2f} mm" if rest else ""
        each = ", ".join(f"{i} ({reg.loo_mm[at[i]]:.2f} mm off; FRE without it {reg.loo_fre_mm[at[i]]:.3f} mm)"
                         for i in bad)
        out.append(f"warning: fiducial{'s' * (len(bad) > 1)} {each} lie{'s' * (len(bad) == 1)} far from where the "
                   f"others put {'them' if len(bad) > 1 else 'it'} (FRE with all "
                   f"{reg.fre_mm:.3f} mm{others}): a bad measurement? Re-measure or leave it out")
    return out


def cmd_board(args) -> int:
    from .board import write_board
    from .layout import load_layout

    info = write_board(load_layout(args.layout), args.out, dpi=args.dpi)
    print(f"{args.out}: {info['width_mm']:.1f} x {info['height_mm']:.1f} mm, print at 100 % (check the 5 mm scale bar)")
    return 0
