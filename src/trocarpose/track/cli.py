"""``trocarpose track`` / ``demo`` / ``bench``."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from ..errors import TrocarposeError

TRACK_HELP = """\
Track every trocar in a video stream and write one JSON line per frame:
  {"frame": i, "timestamp_s": t, "trocars": [{"track_id", "status": new|tracked|predicted, "score",
   "bbox": [x,y,w,h], "position_mm": [x,y,z], "axis": [ax,ay,az], "axis_uncertainty_deg",
   "position_uncertainty_mm": [sx,sy,sz] (1-sigma; null without pose TTA),
   "visible_fraction" (how much of the hub the pose network sees, 0-1)}],
   "ms": {"detect", "pose", "track", "total"}}
A "predicted" trocar coasts (missed, cut by the border, or too dark to measure) on its last pose,
its uncertainties growing each frame.  "jump": true flags a measurement that moved more than
--jump-mm / --jump-depth-mm / --jump-deg; "depth_held": true one whose depth is its last clear
view's (a partly hidden hub, see --hold-depth-below); "axis_held": true one whose axis is its last
clear view's (a partly hidden hub the codebook matched poorly, see --hold-axis-below).  A pose model with an so3 codebook (an object
without the trocar's symmetry) adds "R_m2c" (3x3 rows) and "roll_uncertainty_deg" per trocar.
An image folder's lines also name their file ("image").  A frame that cannot be read (or has the
wrong size) gets an "error" line and the stream goes on; a video of the wrong size is refused at once.
A frame whose pose stage failed keeps its line with "pose_error": "<why>" (its trocars coast).
--publish sends the same lines over ZeroMQ PUB, bound to 127.0.0.1 unless you name another
address (every-interface binds such as tcp://0.0.0.0:5555 also need --publish-any), and then,
however the run ends once the socket is bound, one end message (not written to --out; no
"frame" or "trocars" key; a command refused before it, e.g. for a source of another size, a
camera file or a port in use, exits with 2 and sends nothing):
  {"end": true, "reason": "end of input" | "max frames" | "preview closed" | "source failed: <why>"
   | "interrupted" | "terminated" | "error: <why>", "frames": n, "errors": m, "last_frame": i,
   "timestamp_s": t, "wall_time_s": host clock when sent, "run_id": id}
Every frame line carries "wall_time_s" too (the host's Unix time when it left: a stale pose shows),
"read_wall_time_s" (when the frame was got: a live camera's grab; the difference is the pipeline's
delay) and "run_id" (--run-id, else 12 random hex digits: a restarted tracker's lines differ).
Stop acting on the last pose when it comes.  A subscriber gets only what is sent after it has
connected (ZeroMQ's slow joiner): start it before the tracker, or compare "frames" to what it got."""


def add_tracker_options(p: argparse.ArgumentParser) -> None:
    from ..cli.options import add_detector_options

    g = p.add_argument_group("tracker")
    g.add_argument("--models", metavar="DIR", help="model folder (default: the shipped models)")
    g.add_argument("--knn", type=int, default=25, metavar="K",
                   help="temporal codebook search: match only the K codebook entries nearest the previous axis (default 25)")
    g.add_argument("--no-knn", action="store_true", help="always search the full codebook")
    g.add_argument("--full-search-interval", type=int, default=30, metavar="N",
                   help="full codebook search at least every N frames per track (default 30)")
    g.add_argument("--detect-interval", type=int, default=10, metavar="N",
                   help="search the whole frame once every N frames (default 10; 1 = the full frame on every frame); "
                        "in between, search around the tracks")
    g.add_argument("--full-frame", choices=("scan", "interval"), default="scan",
                   help="how the rest of the frame is searched between tracks: one band per frame covering it every "
                        "--detect-interval frames (scan, default), or the full frame every --detect-interval frames (interval)")
    g.add_argument("--expected", type=int, default=None, metavar="N",
                   help="number of trocars expected: run the full-frame detector while fewer are tracked")
    g.add_argument("--max-age", type=int, default=10, metavar="F", help="frames a lost track is predicted before it dies (default 10)")
    g.add_argument("--min-hits", type=int, default=3, metavar="F", help="consecutive detections before a new track is reported (default 3; as in SORT, "
                   "trocars seen in the stream's first F frames are reported at once)")
    g.add_argument("--smoothing", type=float, default=0.0, metavar="A",
                   help="smooth position and axis, and an so3 model's whole rotation (EMA weight of the previous state, "
                        "0..1; default 0 = off); jumps are flagged, never smoothed")
    g.add_argument("--jump-mm", type=float, default=3.0, metavar="MM",
                   help='a raw position that moves more than this across the viewing ray between measurements is '
                        'flagged "jump" (and resets the smoothing; default 3)')
    g.add_argument("--jump-depth-mm", type=float, default=5.0, metavar="MM",
                   help="the same along the viewing ray, where a monocular depth is ~10x noisier (default 5)")
    g.add_argument("--jump-deg", type=float, default=15.0, metavar="DEG",
                   help="the same for the axis, and for an so3 model's whole rotation, a turn about the axis "
                        "included (default 15)")
    g.add_argument("--hold-depth-below", type=float, default=0.9, metavar="F",
                   help="a hub the pose network sees less than this fraction of (an instrument over it) is "
                        'measured along its viewing ray at its last clear depth, flagged "depth_held" '
                        "(default 0.9; 0: off)")
    g.add_argument("--hold-check-below", type=float, default=0.95, metavar="F",
                   help="a view seen between --hold-depth-below and this fraction counts as clear only if its "
                        "depth is within --hold-check-mm of the held one (an instrument beside the hub; default "
                        "0.95; 0, or a value at or below --hold-depth-below: no check)")
    g.add_argument("--hold-check-mm", type=float, default=2.0, metavar="MM",
                   help="that check's depth tolerance (default 2)")
    g.add_argument("--hold-axis-below", type=float, default=0.8, metavar="S",
                   help="a hub whose depth is held whose codebook similarity reads under this reports its last "
                        'clear axis, flagged "axis_held", its uncertainty growing 1 deg a frame (a mostly hidden '
                        "hub's silhouette matched wrong axes; default 0.8; 0: off)")
    r = g.add_mutually_exclusive_group()
    r.add_argument("--refine", dest="refine", action="store_true", default=None,
                   help="force the pose estimator's geometric refinement on (default: the pose model's setting)")
    r.add_argument("--no-refine", dest="refine", action="store_false", help="force it off")
    g.add_argument("--refine-interval", type=int, default=1, metavar="N",
                   help="geometric refinement on every N-th frame only (default 1 = every frame)")
    g.add_argument("--threads", type=int, default=None,
                   help="ONNX Runtime intra-op threads per model (default: min(2, cores) for the pose network, "
                        "min(4, cores) for the detector)")
    g.add_argument("--prior-sigma", type=float, default=3.5, metavar="DEG",
                   help="temporal prior of the kNN search: expected frame-to-frame axis change [deg] "
                   "(default 3.5; 0: restriction only)")
    g.add_argument("--tta", choices=["none", "flip4", "d4", "rot4", "model"], default="flip4",
                   help="pose test-time augmentation per frame (default flip4, rot4 for an so3 model; 'model': the pose model's setting)")
    add_detector_options(g)


# TrackerOptions field -> the flag that sets it, so that a bad value is reported in the user's terms
OPTION_FLAGS = {"knn": "--knn", "full_search_interval": "--full-search-interval", "detect_interval": "--detect-interval",
                "full_frame": "--full-frame", "expected_trocars": "--expected", "max_age": "--max-age",
                "min_hits": "--min-hits", "smoothing": "--smoothing", "refine_interval": "--refine-interval",
                "threads": "--threads", "prior_sigma_deg": "--prior-sigma", "jump_mm": "--jump-mm",
                "jump_deg": "--jump-deg", "jump_depth_mm": "--jump-depth-mm",
                "hold_depth_below": "--hold-depth-below", "hold_check_below": "--hold-check-below",
                "hold_check_mm": "--hold-check-mm", "hold_axis_below": "--hold-axis-below"}


def tracker_options(args) -> dict:
    """The TrackerOptions keywords of the shared CLI options, checked now so a bad value fails
    before any model, frame or scene is loaded."""
    from ..cli.options import detector_kwargs, pose_tta
    from .tracker import TrackerOptions

    opts = dict(
        knn=None if args.no_knn else args.knn,
        full_search_interval=args.full_search_interval,
        detect_interval=args.detect_interval,
        full_frame=args.full_frame,
        expected_trocars=args.expected,
        max_age=args.max_age,
        min_hits=args.min_hits,
        smoothing=args.smoothing,
        jump_mm=args.jump_mm,
        jump_depth_mm=args.jump_depth_mm,
        hold_depth_below=args.hold_depth_below,
        hold_check_below=args.hold_check_below,
        hold_check_mm=args.hold_check_mm,
        hold_axis_below=args.hold_axis_below,
        jump_deg=args.jump_deg,
        refine=args.refine,
        refine_interval=args.refine_interval,
        threads=args.threads,
        tta=pose_tta(args),
        prior_sigma_deg=args.prior_sigma,
        **detector_kwargs(args),
    )
    try:
        TrackerOptions(**opts)
    except TrocarposeError as exc:
        msg = re.sub(r"(?<![-\w])(" + "|".join(OPTION_FLAGS) + r")\b", lambda m: OPTION_FLAGS[m.group(1)], str(exc))
        msg = msg.replace("turn the kNN search off", "pass --no-knn")
        raise TrocarposeError(msg) from None
    return opts


def register(subparsers) -> None:
    p = subparsers.add_parser("track", help="track trocars in a video stream (JSON lines, overlay, ZeroMQ)",
                              description=TRACK_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="SOURCE",
                   help="video file, image folder, live camera (index, /dev/videoN or rtsp:// URL), or BAG:TOPIC")
    p.add_argument("--camera", required=True, metavar="CAM", help="camera file (OpenCV YAML, ROS camera_info, JSON) "
                   "or BAG:TOPIC, a ROS bag's sensor_msgs/CameraInfo topic (BAG alone: its only one)")
    p.add_argument("--out", required=True, metavar="POSES.jsonl", help="JSON-lines output ('-' = stdout)")
    p.add_argument("--overlay", metavar="OUT.mp4|DIR", help="write the overlay video (.mp4/.avi) or PNG folder")
    p.add_argument("--publish", nargs="?", const="tcp://127.0.0.1:5555", default=None, metavar="ADDR",
                   help="publish each line over ZeroMQ PUB (default address tcp://127.0.0.1:5555)")
    p.add_argument("--publish-any", action="store_true", help="allow binding --publish to every interface (0.0.0.0 / *)")
    p.add_argument("--preview", action="store_true", help="show the overlay in a window (needs an OpenCV with GUI)")
    p.add_argument("--fps", type=float, default=None, help="frame rate of a folder without timestamps.csv (default 30) or of a video (instead of its "
                        "container's timing, e.g. for a high-speed recording)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--every-frame", action="store_true",
                   help="live cameras: process every frame even when the pipeline falls behind (default: always "
                        "the newest frame, skipping those it had no time for, so poses stay current)")
    p.add_argument("--run-id", default=None, metavar="ID",
                   help="the \"run_id\" of every line (1-64 of A-Za-z0-9._:-; default: 12 random hex digits), e.g. "
                        "your experiment's name, so the lines of two runs cannot be mixed up")
    p.add_argument("--quiet", "--no-progress", dest="quiet", action="store_true", help="no progress bar or summary")
    add_tracker_options(p)
    p.set_defaults(func=cmd_track)

    from .demo import register_demo
    from .bench import register_bench
    from .listen import register_listen

    register_demo(subparsers)
    register_bench(subparsers)
    register_listen(subparsers)


def require_models(model_dir=None) -> None:
    """Clear error when the models are not there (before anything slow starts)."""
    from ..models import default_model_dir

    d = Path(model_dir) if model_dir else default_model_dir()
    missing = [n for n in ("detector.onnx", "pose.onnx") if not (d / n).exists()]
    if missing:
        where = "the shipped models are missing" if not model_dir else "model files are missing"
        raise TrocarposeError(f"{d}: {where} ({', '.join(missing)} not found; train them with "
                              "`trocarpose train` + `trocarpose export`, or pass --models DIR)")


def track_video(source_spec: str, camera, out_path: str, *, tracker=None, models=None, options: dict | None = None,
                overlay: str | None = None, publish: str | None = None, publish_any: bool = False,
                preview: bool = False, fps: float | None = None, max_frames: int | None = None,
                quiet: bool = False, on_record=None, every_frame: bool = False, run_id: str | None = None):
    """What ``trocarpose track`` does (the demo runs it too); returns :class:`StreamStats`
    (``run_id``: every line's, random when None; its ``run_id`` says which)."""
    from ..io import open_camera_source
    from .stream import Preview, checked_run_id, new_run_id, run_stream

    run_id = new_run_id() if run_id is None else checked_run_id(run_id)

    if publish is not None:
        from .publish import check_address

        check_address(publish, publish_any)  # fail before anything slow starts
        if str(publish).strip().startswith("inproc://"):
            raise TrocarposeError(f"--publish {publish}: inproc:// reaches only subscribers inside this process, and "
                                  "`track` has none; use tcp://HOST:PORT or ipc://PATH")
    if max_frames is not None and max_frames < 1:
        raise TrocarposeError(f"--max-frames: must be >= 1, got {max_frames}")
    source = open_camera_source(source_spec, camera, fps=fps, latest=not every_frame)
    resources = [source]
    pub = None
    streaming = False
    try:
        ov = pv = None
        if publish is not None:
            from .publish import ZmqPublisher

            # Bound before the models load: subscribers waiting for the stream connect meanwhile
            # (ZeroMQ's slow joiner), so they also get the first frames.
            pub = ZmqPublisher(publish, publish_any)
            resources.append(pub)
            if not quiet or publish.rstrip().endswith(":*"):  # a port chosen by the system is said even with --quiet
                print(f"trocarpose track: publishing on {pub.endpoint}", file=sys.stderr)
        if tracker is None:
            from .tracker import Tracker

            if models is None or isinstance(models, (str, Path)):
                require_models(models)
            tracker = Tracker(camera, models, **(options or {}))
        if overlay:
            from .overlay import OverlayWriter

            ov = OverlayWriter(camera, overlay, fps=getattr(source, "fps", 30.0) or 30.0)
            resources.append(ov)
            if ov.overlay.render_error and not quiet:
                print(f"trocarpose track: overlay without rendered models ({ov.overlay.render_error})", file=sys.stderr)
        if preview:
            pv = Preview()
            resources.append(pv)
        progress = None
        if not quiet:
            from tqdm import tqdm

            progress = tqdm(total=source.length if max_frames is None else min(max_frames, source.length or max_frames),
                            unit="frame", file=sys.stderr, desc="track", leave=False)
            resources.append(progress)
        if out_path == "-":
            out = sys.stdout
        else:
            Path(out_path).parent.mkdir(parents=True, exist_ok=True)
            out = open(out_path, "w")
            resources.append(out)
        streaming = True  # from here on run_stream sends the end message, however it ends
        stats = run_stream(source, tracker, out, overlay=ov, publisher=pub, preview=pv, max_frames=max_frames,
                           progress=progress, on_record=on_record, run_id=run_id)
    except BaseException as exc:
        if pub is not None and not streaming:  # stopped before the first frame (e.g. the models): say so too
            from .stream import StreamStats, end_reason, end_record, send_end

            pub.settle()  # a subscriber waiting since before the bind reconnects within ~0.1 s
            send_end(pub, end_record(end_reason(exc), StreamStats(run_id=run_id)))
        raise
    finally:
        for r in reversed(resources):
            try:
                r.close()
            except Exception:
                pass
    if stats.frames == 0:
        raise TrocarposeError(f"{source_spec}: the source gave no frames")
    return stats


def cmd_track(args) -> int:
    from ..camera import load_camera

    camera = load_camera(args.camera)
    stats = track_video(args.source, camera, args.out, models=args.models, options=tracker_options(args),
                        overlay=args.overlay, publish=args.publish, publish_any=args.publish_any,
                        preview=args.preview, fps=args.fps, max_frames=args.max_frames, quiet=args.quiet,
                        every_frame=args.every_frame, run_id=args.run_id)
    if not args.quiet:
        print(f"trocarpose track: run {stats.run_id}: {stats.summary()}", file=sys.stderr)
        where = "stdout" if args.out == "-" else args.out
        if stats.reader_closed:
            n = stats.frames - 1  # (the frame whose line found the pipe closed is not in it)
            where = f"stdout, until {stats.reader_closed} after {n} line{'' if n == 1 else 's'}"
        if stats.out_failed:
            where = f"--publish only after --out failed ({stats.out_failed})"
        print(f"trocarpose track: poses -> {where}" + (f", overlay -> {args.overlay}" if args.overlay else ""),
              file=sys.stderr)
    if stats.out_failed:  # the stream went on, the file is incomplete: not a clean success
        return 1
    if stats.reader_closed:  # `--out - | head -1`: the reader stopped it, as it meant to
        return 0
    if stats.errors == stats.frames:
        print(f"trocarpose track: error: no frame could be processed ({stats.first_error})", file=sys.stderr)
        return 2
    return 0
