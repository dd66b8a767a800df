"""``trocarpose demo``: render a synthetic surgical video, track it, and score the tracking.

1. renders ``--frames`` frames (default 240 at 1280x960) of :class:`~trocarpose.track.scene.EyeScene`
   — a camera orbiting an eye phantom with two trocars, an instrument entering one — to
   ``OUT/input.mp4`` with ``OUT/ground_truth.jsonl`` and ``OUT/camera.json``;
2. runs exactly what ``trocarpose track OUT/input.mp4 --camera OUT/camera.json --out
   OUT/poses.jsonl --overlay OUT/overlay.mp4`` runs, with the shipped models;
3. writes ``OUT/report.json`` (axis and per-axis translation errors, id switches; the table is
   printed) and ``OUT/report.png`` (errors and ids over time).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..cli.options import RENDER_PX, SEED, bounded
from ..errors import TrocarposeError
from ..io.images import opencv_path


DEMO_HELP = """\
Render a synthetic surgical video (a camera orbiting an eye phantom with two trocars, an
instrument entering one), track it with the shipped models exactly as `trocarpose track` does,
and score the tracking against the ground truth. Writes to OUT (default ./trocarpose_demo):
  input.mp4           rendered input video        ground_truth.jsonl  true poses per frame
  camera.json         camera                      poses.jsonl         tracked poses
  overlay.mp4         models drawn at the tracked poses, axes, ids
  report.json         axis / per-axis translation errors, id switches (also printed)
  report.png          errors and ids over time"""


def register_demo(subparsers) -> None:
    import argparse

    p = subparsers.add_parser("demo", help="render a synthetic surgery video, track it, report errors (the README's main command)",
                              description=DEMO_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="trocarpose_demo", metavar="DIR", help="output folder (default ./trocarpose_demo)")
    p.add_argument("--frames", type=bounded(int, hi=1_000_000), default=240, help="frames to render (default 240 = 8 s at 30 fps)")
    p.add_argument("--trocars", type=int, default=2, choices=(1, 2, 3), help="trocars in the eye (default 2)")
    p.add_argument("--width", type=RENDER_PX, default=1280, help="frame width [px] (default 1280)")
    p.add_argument("--height", type=RENDER_PX, default=960, help="frame height [px] (default 960)")
    p.add_argument("--seed", type=SEED, default=0, help="scene seed: eye, trocars, motion (default 0)")
    p.add_argument("--no-instrument", action="store_true", help="no instrument entering a trocar")
    p.add_argument("--input-format", choices=("mp4", "avi", "jpg"), default="mp4",
                   help="how the rendered input is stored: mp4 (default), MJPEG avi, or a folder of JPEGs")
    p.add_argument("--quiet", action="store_true", help="no progress bars or stage messages on stderr (the table is still printed)")
    from .cli import add_tracker_options

    add_tracker_options(p)
    p.set_defaults(func=cmd_demo, out_is_folder=True)


def render_sequence(cfg, out_dir: Path, input_format: str = "mp4", quiet: bool = False):
    """Render the scene to OUT/input.mp4 (or OUT/frames/*.jpg) + ground_truth.jsonl + camera.json;
    returns (source spec, camera)."""
    import cv2
    from tqdm import tqdm

    from ..camera import save_camera
    from ..io import VideoWriter
    from .scene import EyeScene

    out_dir.mkdir(parents=True, exist_ok=True)
    # an earlier run in another --input-format: its input is not this run's scene
    for other in ("mp4", "avi"):
        if other != input_format:
            (out_dir / f"input.{other}").unlink(missing_ok=True)
    if input_format in ("mp4", "avi") and (out_dir / "frames").is_dir():
        for old in [*(out_dir / "frames").glob("[0-9][0-9][0-9][0-9][0-9][0-9].jpg"), out_dir / "frames" / "timestamps.csv"]:
            old.unlink(missing_ok=True)
        if not any((out_dir / "frames").iterdir()):
            (out_dir / "frames").rmdir()
    with EyeScene(cfg) as scene:
        camera = scene.camera
        save_camera(camera, out_dir / "camera.json")
        if input_format in ("mp4", "avi"):
            spec = out_dir / f"input.{input_format}"
            writer = VideoWriter(spec, cfg.fps)
        else:
            spec = out_dir / "frames"
            spec.mkdir(exist_ok=True)
            # an earlier, longer run's frames would be left beside this one's (and unnamed in
            # its timestamps.csv): only the demo's own NNNNNN.jpg are removed
            for old in spec.glob("[0-9][0-9][0-9][0-9][0-9][0-9].jpg"):
                old.unlink()
            writer = None
            (spec / "timestamps.csv").write_text("name,timestamp_s\n" + "".join(
                f"{i:06d}.jpg,{i / cfg.fps:.6f}\n" for i in range(cfg.frames)))
        with open(out_dir / "ground_truth.jsonl", "w") as gt_file:
            for i in tqdm(range(cfg.frames), desc="render", unit="frame", file=sys.stderr, disable=quiet, leave=False):
                img, gt = scene.render(i)
                if writer is not None:
                    writer.write(img)
                else:
                    cv2.imwrite(opencv_path(spec / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
                gt_file.write(json.dumps({"frame": i, "timestamp_s": round(i / cfg.fps, 6),
                                          "trocars": [_gt_json(g) for g in gt]}) + "\n")
        if writer is not None:
            writer.close()
    return str(spec), camera


# What a demo writes: an earlier demo's are replaced; another folder holding one of them is refused
DEMO_FILES = frozenset({"camera.json", "input.mp4", "input.avi", "frames", "ground_truth.jsonl", "poses.jsonl",
                        "overlay.mp4", "report.json", "report.png"})


def _demo_folder(out: Path) -> bool:
    """Whether ``out`` holds an earlier demo's run: its ground_truth.jsonl starts with a line the
    demo writes (frame, timestamp and trocars with their rendered pixel counts)."""
    gt = out / "ground_truth.jsonl"
    if gt.is_file() and gt.stat().st_size == 0:  # a run stopped before its first frame: only its own files
        return all(p.name in DEMO_FILES or p.name.startswith(".") for p in out.iterdir())
    try:
        with open(gt) as f:
            first = json.loads(f.readline())
    except (OSError, ValueError):
        return False
    trocars = first.get("trocars") if isinstance(first, dict) else None
    return (isinstance(trocars, list) and {"frame", "timestamp_s"} <= set(first)
            and all(isinstance(t, dict) and {"trocar", "visib_px", "bbox_obj"} <= set(t) for t in trocars))


def _gt_json(g: dict) -> dict:
    def lst(v, nd):
        return [None if not np.isfinite(x) else round(float(x), nd) for x in np.asarray(v, float)]

    return {"trocar": g["trocar"], "position_mm": lst(g["position_mm"], 5), "axis": lst(g["axis"], 7),
            "bbox_obj": lst(g["bbox_obj"], 2), "bbox_visib": lst(g["bbox_visib"], 2),
            "visib_px": int(g["visib_px"]), "visible": bool(g["visible"])}


def cmd_demo(args) -> int:
    from .cli import require_models, track_video, tracker_options
    from .evaluation import evaluate_tracks, format_table, load_jsonl, plot_report
    from .scene import SceneConfig, check_frame_size

    require_models(args.models)  # before minutes of rendering
    if args.frames < 10:
        raise TrocarposeError(f"--frames: need at least 10, got {args.frames}")
    check_frame_size(args.width, args.height)
    options = tracker_options(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise TrocarposeError(f"{out}: exists and is not a folder")
    # The demo replaces its own files: in another folder holding one of those names - a dataset's
    # camera.json, say - the dataset would then be read with the demo's intrinsics.  A folder with
    # an earlier demo's ground truth is a demo folder (the user's own files beside it are kept).
    clash = sorted(n for n in DEMO_FILES if (out / n).exists()) if out.is_dir() else []
    if clash and not _demo_folder(out):
        name = clash[0] + ("/" if (out / clash[0]).is_dir() else "")
        raise TrocarposeError(f"--out {out}: holds {name}, but no earlier demo's ground truth (ground_truth.jsonl); "
                              "give a new folder or an earlier demo's")
    # An earlier run's outputs go first: a run stopped half-way must not leave its video beside the
    # previous run's poses or report, which would then describe another scene.
    for name in ("poses.jsonl", "overlay.mp4", "report.json", "report.png"):
        (out / name).unlink(missing_ok=True)
    cfg = SceneConfig(width=args.width, height=args.height, frames=args.frames, trocars=args.trocars,
                      seed=args.seed, instrument=not args.no_instrument)
    t0 = time.perf_counter()
    if not args.quiet:
        print(f"trocarpose demo: rendering {cfg.frames} frames at {cfg.width}x{cfg.height} ...", file=sys.stderr)
    spec, camera = render_sequence(cfg, out, args.input_format, args.quiet)
    t1 = time.perf_counter()
    if not args.quiet:
        print(f"trocarpose demo: rendered in {t1 - t0:.1f} s; tracking ...", file=sys.stderr)
    stats = track_video(spec, camera, str(out / "poses.jsonl"), models=args.models, options=options,
                        overlay=str(out / "overlay.mp4"), quiet=args.quiet)
    t2 = time.perf_counter()
    report = evaluate_tracks(load_jsonl(out / "poses.jsonl"), load_jsonl(out / "ground_truth.jsonl"))
    series = report.pop("series")
    report["timing"] = {"render_s": round(t1 - t0, 2), "track_s": round(t2 - t1, 2),
                        "track_ms_median": round(float(np.median(stats.total_ms)), 2) if stats.total_ms else None,
                        "track_ms_p99": round(float(np.percentile(stats.total_ms, 99)), 2) if stats.total_ms else None}
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False))  # strict JSON
    plot_report({**report, "series": series}, out / "report.png")
    print(format_table(report))
    print(f"tracking: {stats.summary()}")
    print(f"outputs in {out.resolve()}:")
    for name, what in ((Path(spec).name, "rendered input video"),
                       ("ground_truth.jsonl", "ground truth per frame"), ("camera.json", "camera"),
                       ("poses.jsonl", "tracked poses (trocarpose track output)"), ("overlay.mp4", "overlay video"),
                       ("report.json", "error report"), ("report.png", "errors and ids over time")):
        print(f"  {out / name}  ({what})")
    return 0
