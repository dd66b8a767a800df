"""``trocarpose bench``: time the full tracking pipeline (decode -> detect -> pose -> track).

A pool of frames of :class:`~trocarpose.track.scene.EyeScene` is rendered first and JPEG-encoded
in memory (excluded from the timing); the timed loop decodes each JPEG (so decoding is timed, as
for a camera or video stream) and runs :meth:`Tracker.update`.  The camera motion is periodic over
the pool, so long runs (``--frames 10000``) cycle the pool without a jump and rendering does not
dominate.  The first ``--warmup`` frames (ONNX Runtime's first runs) are left out of the stats.

Extra measurements:
* ``--jitter``: a static camera (only the sensor noise changes), tracked twice — with the
  temporal codebook search (kNN) and with a full search every frame — and the frame-to-frame
  axis jitter (std of the angle between consecutive measured axes of a track on a true
  trocar) of both.
* ``--memory``: resident memory (current and peak RSS) every 1000 frames.
"""

from __future__ import annotations

import json
import resource
import sys
import time

import numpy as np

from ..cli.options import NONNEGATIVE_INT, RENDER_PX, SEED, bounded
from ..errors import TrocarposeError


BENCH_HELP = """\
Time the full tracking pipeline (JPEG decode -> detect -> pose -> track) on a rendered sequence.
Rendering and JPEG encoding of a pool of frames come first and are not timed; long runs cycle
the pool (the camera motion is periodic over it). Prints median and p99 ms per frame, fps and
the median ms of each stage; --json prints only
  {"fps": ..., "ms_median": ..., "ms_p99": ..., "stages": {...}}  (+ "jitter" / "memory" when asked)
--jitter: axis jitter (std of the angle between consecutive axes) on a static camera, with the
temporal codebook search and with a full search every frame.
--memory: RSS every 1000 frames (e.g. --frames 10000 --memory)."""


def register_bench(subparsers) -> None:
    import argparse

    p = subparsers.add_parser("bench", help="time the tracking pipeline on a rendered sequence (fps, p99, per stage)",
                              description=BENCH_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=bounded(int, hi=10_000_000), default=300, help="frames to run, the first --warmup of them untimed (default 300)")
    p.add_argument("--trocars", type=int, default=2, choices=(0, 1, 2, 3), help="trocars in the eye (default 2)")
    p.add_argument("--width", type=RENDER_PX, default=1280, help="frame width [px] (default 1280)")
    p.add_argument("--height", type=RENDER_PX, default=960, help="frame height [px] (default 960)")
    p.add_argument("--pool", type=bounded(int, hi=1000), default=150, help="distinct rendered frames, cycled (default 150)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality of the pool (default 90)")
    p.add_argument("--warmup", type=NONNEGATIVE_INT, default=None,
                   help="untimed first frames (default 10, fewer when --frames is small)")
    p.add_argument("--static", action="store_true", help="static camera (default: orbiting)")
    p.add_argument("--jitter", action="store_true", help="also measure axis jitter with and without kNN on a static camera")
    p.add_argument("--memory", action="store_true", help="report RSS every 1000 frames")
    p.add_argument("--seed", type=SEED, default=0, help="scene seed (default 0)")
    p.add_argument("--json", action="store_true", help="print only a JSON object on stdout (progress on stderr)")
    from .cli import add_tracker_options

    add_tracker_options(p)
    p.set_defaults(func=cmd_bench)


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process [MiB] (Linux /proc; getrusage for the peak)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    try:
        with open("/proc/self/statm") as f:
            cur = int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        cur = float("nan")
    return cur, peak


def render_pool(cfg, n: int, quality: int, quiet: bool) -> tuple[list, object, list]:
    """n frames of the scene (motion period = n frames) as JPEG bytes, the camera, and each
    frame's ground-truth boxes (k,4)."""
    import cv2
    from tqdm import tqdm

    from .scene import EyeScene, SceneConfig

    cfg = SceneConfig(**{**cfg.__dict__, "frames": n})
    pool, boxes = [], []
    with EyeScene(cfg) as scene:
        for i in tqdm(range(n), desc="render pool", unit="frame", file=sys.stderr, disable=quiet, leave=False):
            img, gt = scene.render(i)
            boxes.append(np.array([g["bbox_obj"] for g in gt]).reshape(-1, 4))
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
            if not ok:
                raise TrocarposeError("bench: JPEG encoding failed")
            pool.append(buf)
        camera = scene.camera
    return pool, camera, boxes


def time_pipeline(tracker, pool: list, frames: int, fps: float = 30.0, warmup: int = 10, memory: bool = False,
                  quiet: bool = False, on_tracks=None, keep_on_interrupt: bool = False) -> dict:
    """Decode + track ``frames`` frames cycling ``pool``; returns per-frame stage times and RSS samples.
    keep_on_interrupt: Ctrl-C ends the timing with the frames done (``interrupted_after``; else None)
    instead of raising."""
    from tqdm import tqdm

    stages = {k: np.zeros(frames) for k in ("decode", "detect", "pose", "track", "total")}
    mem = []
    n_tracks = np.zeros(frames, int)
    done = 0
    try:
        for i in tqdm(range(frames), desc="bench", unit="frame", file=sys.stderr, disable=quiet, leave=False,
                      mininterval=0.5):
            _time_frame(tracker, pool, i, fps, stages, n_tracks, on_tracks)
            done = i + 1
            if memory and ((i + 1) % 1000 == 0 or i + 1 == frames):
                cur, peak = rss_mb()
                mem.append({"frame": i + 1, "rss_mb": round(cur, 1), "peak_rss_mb": round(peak, 1)})
    except KeyboardInterrupt:  # a long --memory run stopped by hand still reports what it timed
        if not keep_on_interrupt or done <= warmup:
            raise
        if memory:
            cur, peak = rss_mb()
            mem.append({"frame": done, "rss_mb": round(cur, 1), "peak_rss_mb": round(peak, 1)})
    keep = slice(min(warmup, done - 1), done)
    return {"stages": {k: v[keep] for k, v in stages.items()}, "memory": mem, "n_tracks": n_tracks[:done],
            "interrupted_after": done if done < frames else None}


def _time_frame(tracker, pool: list, i: int, fps: float, stages: dict, n_tracks: np.ndarray, on_tracks) -> None:
    """Decode and track frame i of the cycled pool, storing its stage times [ms] in ``stages``."""
    import cv2

    buf = pool[i % len(pool)]
    t0 = time.perf_counter()
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    t1 = time.perf_counter()
    tracks = tracker.update(img, i / fps)
    t2 = time.perf_counter()
    tm = tracker.last_timing
    stages["decode"][i] = (t1 - t0) * 1e3
    stages["detect"][i] = tm["detect"]
    stages["pose"][i] = tm["pose"]
    stages["track"][i] = tm["track"] + max(0.0, (t2 - t1) * 1e3 - tm["total"])
    stages["total"][i] = (t2 - t0) * 1e3
    n_tracks[i] = len(tracks)
    if on_tracks is not None:
        on_tracks(i, tracks)


def summarize(result: dict) -> dict:
    tot = result["stages"]["total"]
    med = float(np.median(tot))
    return {
        "fps": round(1000.0 / med, 2),
        "ms_median": round(med, 3),
        "ms_p99": round(float(np.percentile(tot, 99)), 3),
        "stages": {k: round(float(np.median(v)), 3) for k, v in result["stages"].items()},
    }


def axis_jitter(records: dict[int, list[tuple[int, np.ndarray]]]) -> dict:
    """Frame-to-frame axis jitter from {track_id: [(frame, axis), ...]} of measured axes:
    std (and mean) of the angles between consecutive frames' axes [deg]."""
    from ..geometry import angle_between_deg

    angles = []
    for seq in records.values():
        for (f0, a0), (f1, a1) in zip(seq, seq[1:]):
            if f1 == f0 + 1:
                angles.append(float(angle_between_deg(a0, a1)))
    a = np.asarray(angles)
    if len(a) == 0:
        return {"std_deg": None, "mean_deg": None, "n": 0}
    return {"std_deg": round(float(a.std()), 4), "mean_deg": round(float(a.mean()), 4), "n": int(len(a))}


def _on_trocar(track, gt_boxes: np.ndarray) -> bool:
    """The track's box centre lies within a true trocar's box (grown by half its size)."""
    c = track.bbox[:2] + track.bbox[2:] / 2
    lo, hi = gt_boxes[:, :2] - gt_boxes[:, 2:] / 2, gt_boxes[:, :2] + 1.5 * gt_boxes[:, 2:]
    return bool(np.any(np.all((c >= lo) & (c <= hi), axis=1)))


def measure_jitter(camera, pool, frames: int, models, options: dict, warmup: int, quiet: bool,
                   gt_boxes: list | None = None) -> dict:
    """Track the same static frames with kNN (k = options['knn'] or 25) and with full search;
    only tracks on a true trocar count (false positives would measure the detector, not the search)."""
    from .tracker import Tracker

    out = {}
    models = _load_once(models, options)
    for name, knn in (("knn", options.get("knn") or 25), ("full", None)):
        tr = Tracker(camera, models, **{**_pair_options(options), "knn": knn})
        rec: dict = {}

        def collect(i, tracks, rec=rec):
            if i < warmup:
                return
            for t in tracks:
                if t.status != "predicted" and (gt_boxes is None or _on_trocar(t, gt_boxes[i % len(gt_boxes)])):
                    rec.setdefault(t.track_id, []).append((i, t.axis.copy()))

        time_pipeline(tr, pool, frames, warmup=warmup, quiet=quiet, on_tracks=collect)
        out[name] = axis_jitter(rec)
        out[name]["k"] = knn
    a, b = out["knn"]["std_deg"], out["full"]["std_deg"]
    out["ratio_knn_over_full"] = round(a / b, 4) if a is not None and b else None
    return out


def _load_once(models, options):
    from .tracker import TrackerOptions, load_models

    return load_models(models, options.get("threads"), options.get("tta", TrackerOptions.tta),
                       options.get("verify", TrackerOptions.verify), options.get("detector_flip", TrackerOptions.detector_flip))


def _pair_options(options: dict) -> dict:
    """The tracker options without those the models were loaded with (the pair carries them)."""
    return {k: v for k, v in options.items() if k not in ("threads", "tta", "verify", "detector_flip")}


def cmd_bench(args) -> int:
    from .cli import require_models, tracker_options
    from .scene import SceneConfig, check_frame_size
    from .tracker import Tracker

    if args.frames < 1 or args.pool < 2:
        raise TrocarposeError("--frames must be >= 1 and --pool >= 2")
    check_frame_size(args.width, args.height)
    if args.warmup is None:
        args.warmup = min(10, args.frames - 1)
    elif args.warmup >= args.frames:
        raise TrocarposeError(f"--warmup {args.warmup} leaves none of the {args.frames} --frames to time")
    if not 1 <= args.quality <= 100:
        raise TrocarposeError(f"--quality: JPEG quality must be 1..100, got {args.quality}")
    if args.jitter and getattr(args, "no_knn", False):
        raise TrocarposeError("--jitter compares the kNN codebook search with the full one: --no-knn leaves "
                              "nothing to compare (give --knn K to choose the kNN arm's K)")
    require_models(args.models)
    quiet = False
    log = sys.stderr
    options = tracker_options(args)
    cfg = SceneConfig(width=args.width, height=args.height, trocars=args.trocars, seed=args.seed,
                      motion="static" if args.static else "orbit")
    n_pool = min(args.pool, max(args.frames, 2))
    print(f"bench: rendering a pool of {n_pool} frames at {args.width}x{args.height} with {args.trocars} trocars "
          f"({'static' if args.static else 'orbiting'} camera) ...", file=log)
    pool, camera, gt_boxes = render_pool(cfg, n_pool, args.quality, quiet)
    models = _load_once(args.models, options)
    tracker = Tracker(camera, models, **_pair_options(options))
    import onnxruntime as ort

    print(f"bench: timing {args.frames} frames (decode -> detect -> pose -> track; first {args.warmup} untimed) ...", file=log)
    res = time_pipeline(tracker, pool, args.frames, warmup=args.warmup, memory=args.memory, quiet=quiet,
                        keep_on_interrupt=True)
    summary = summarize(res)
    extra = {}
    stopped = res["interrupted_after"]
    if stopped is not None:
        extra["interrupted_after_frames"] = stopped
        print(f"bench: interrupted after {stopped} of {args.frames} frames; the figures below are of those"
              + ("; jitter not measured" if args.jitter else ""), file=log)
    if args.memory:
        extra["memory"] = res["memory"]
    if args.jitter and stopped is None:
        print("bench: jitter on a static camera, with and without the temporal codebook search ...", file=log)
        jcfg = SceneConfig(**{**cfg.__dict__, "motion": "static"})
        jpool, jcam, jgt = (pool, camera, gt_boxes) if args.static else render_pool(jcfg, n_pool, args.quality, quiet)
        extra["jitter"] = measure_jitter(jcam, jpool, min(args.frames, 300) if not args.static else args.frames,
                                         models, options, args.warmup, quiet, jgt)
    if args.json:
        print(json.dumps({**summary, **extra}))
        return 0 if stopped is None else 130
    st = summary["stages"]
    n_med = int(np.median(res["n_tracks"]))
    print(f"pipeline at {args.width}x{args.height}, {args.trocars} trocars ({n_med} tracked, median), "
          f"{len(res['stages']['total'])} timed frames, ORT {ort.__version__}, threads={options.get('threads') or 'default'}:")
    print(f"  median {summary['ms_median']:.1f} ms/frame = {summary['fps']:.1f} fps   p99 {summary['ms_p99']:.1f} ms")
    print("  per stage (median ms): " + "  ".join(f"{k} {v:.2f}" for k, v in st.items()))
    if args.memory:
        for m in res["memory"]:
            print(f"  frame {m['frame']:>6}: RSS {m['rss_mb']:.1f} MiB (peak {m['peak_rss_mb']:.1f} MiB)")
    if "jitter" not in extra:
        pass
    elif None in (extra["jitter"]["knn"]["std_deg"], extra["jitter"]["full"]["std_deg"]):  # e.g. --trocars 0
        print("  axis jitter: no trocar was tracked in both passes, nothing to measure")
    else:
        j = extra["jitter"]
        print(f"  axis jitter, static camera (std of consecutive-axis angles): with kNN (k={j['knn']['k']}) "
              f"{j['knn']['std_deg']}°, full search {j['full']['std_deg']}°  (ratio {j['ratio_knn_over_full']})")
    return 0 if stopped is None else 130
