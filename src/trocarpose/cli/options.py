"""Inference options shared by ``predict``, ``eval`` and ``track``: one definition of each flag and
of how it maps onto :meth:`Detector.from_dir` / :class:`PoseEstimator` arguments."""

from __future__ import annotations

import argparse
import math

from ..errors import TrocarposeError

DETECTOR_FLIP = {"model": None, "none": False, "flip": True}  # --detector-tta -> Detector.from_dir(flip=)


def bounded(kind=float, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            hi_open: bool = False):
    """An argparse ``type=`` for a finite int or float within [lo, hi] (``lo_open``/``hi_open``:
    excluding that end), so that a nonsense value is refused at parse time with one line naming
    the option, before any work, rather than as a traceback deep inside (or not at all)."""
    def fmt(v):
        return str(int(v)) if kind is int else f"{v:g}"

    if lo is not None and hi is not None:
        need = f"in {'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"
    elif lo is not None:
        need = f"{'>' if lo_open else '>='} {fmt(lo)}"
    elif hi is not None:
        need = f"{'<' if hi_open else '<='} {fmt(hi)}"
    else:
        need = "(finite)"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid {kind.__name__} value: {text!r}") from None
        if (not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo))
                or (hi is not None and (v >= hi if hi_open else v > hi))):
            raise argparse.ArgumentTypeError(f"must be {'a whole number' if kind is int else 'a number'} {need}, "
                                             f"got {text!r}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its own messages
    return parse


POSITIVE_INT = bounded(int, 1)
NONNEGATIVE_INT = bounded(int, 0)
POSITIVE = bounded(float, 0.0, lo_open=True)
NONNEGATIVE = bounded(float, 0.0)
FRACTION = bounded(float, 0.0, 1.0)
SCORE = bounded(float, 0.0, 1.0, hi_open=True)  # a probability threshold: 1 or more keeps nothing
SEED = bounded(int, 0, 2**32 - 1)  # numpy's seeds are unsigned 32-bit
# Upper ends for sizes and counts that are allocated up front: a typo of a few digits otherwise
# ends in a MemoryError traceback (or thousands of worker processes) instead of one line
MAX_RENDER_PX = 8192
RENDER_PX = bounded(int, hi=MAX_RENDER_PX)  # the lower end is each command's own check
WORKERS = bounded(int, 0, 64)
THREADS = bounded(int, 1, 256)
BATCH = bounded(int, 1, 4096)


def add_detector_options(p) -> None:
    """--detector-tta and --no-verify (on a parser or an argument group)."""
    p.add_argument("--detector-tta", choices=list(DETECTOR_FLIP), default="model",
                   help="detector test-time flip (default: the model's own choice, see detector.json)")
    p.add_argument("--no-verify", action="store_true",
                   help="detector candidates without the second-stage verifier (when the models have one)")


def add_pose_options(p: argparse.ArgumentParser) -> None:
    """--refine / --no-refine and --tta for one-shot commands (``track`` has its own defaults)."""
    p.add_argument("--no-refine", action="store_true", help="pose without the geometric refinement")
    p.add_argument("--refine", action="store_true",
                   help="run the geometric refinement even where the model's config switches it off")
    p.add_argument("--recrop", action="store_true",
                   help="second pose pass on a crop re-centred on the first pose, its position kept where its depth "
                   "sigma is smaller (default: the model's choice; needs a multi-view --tta and the model's calibration)")
    p.add_argument("--no-recrop", action="store_true", help="pose from the detector's crop only")
    p.add_argument("--tta", choices=["model", "none", "flip4", "d4", "rot4"], default=None,
                   help="pose test-time augmentation (default 'model': the model's own choice, see pose.json)")


def detector_kwargs(args) -> dict:
    """``verify`` and ``detector_flip`` from :func:`add_detector_options`' flags."""
    return {"verify": not args.no_verify, "detector_flip": DETECTOR_FLIP[args.detector_tta]}


def pose_tta(args) -> str | None:
    """The pose test-time augmentation asked for (None: the model's own)."""
    return None if args.tta in (None, "model") else args.tta


def pose_kwargs(args, detect_only: bool = False) -> dict:
    """``refine`` (None: the model's config) and ``tta`` from :func:`add_pose_options`' flags;
    contradictory flags are one-line errors."""
    if args.refine and args.no_refine:
        raise TrocarposeError("--refine and --no-refine exclude each other")
    if args.recrop and args.no_recrop:
        raise TrocarposeError("--recrop and --no-recrop exclude each other")
    if args.recrop and pose_tta(args) == "none":
        raise TrocarposeError("--recrop needs a multi-view --tta (flip4 or d4): its choice uses the views' depth spread")
    if detect_only and (args.refine or args.no_refine or args.recrop or args.no_recrop or pose_tta(args) is not None):
        raise TrocarposeError("--detect-only runs no pose: --refine / --no-refine / --recrop / --no-recrop / --tta do not apply")
    return {"refine": True if args.refine else (False if args.no_refine else None), "tta": pose_tta(args),
            "recrop": True if args.recrop else (False if args.no_recrop else None)}


# What every --camera's help adds (load_camera reads these as well as camera files).
BAG_CAMERA_HELP = "or BAG:TOPIC, a ROS bag's sensor_msgs/CameraInfo topic (BAG alone: its only one)"
