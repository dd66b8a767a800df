"""Inference options shared by ``predict``, ``eval`` and ``track``: one definition of each flag and
of how it maps onto :meth:`Detector.from_dir` / :class:`PoseEstimator` arguments."""

from __future__ import annotations

import argparse

from ..errors import TrocarposeError

DETECTOR_FLIP = {"model": None, "none": False, "flip": True}  # --detector-tta -> Detector.from_dir(flip=)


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
    p.add_argument("--tta", choices=["model", "none", "flip4", "d4"], default=None,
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
    if detect_only and (args.refine or args.no_refine or args.recrop or args.no_recrop or pose_tta(args) is not None):
        raise TrocarposeError("--detect-only runs no pose: --refine / --no-refine / --recrop / --no-recrop / --tta do not apply")
    return {"refine": True if args.refine else (False if args.no_refine else None), "tta": pose_tta(args),
            "recrop": True if args.recrop else (False if args.no_recrop else None)}
