"""Subcommand ``eval``."""

from __future__ import annotations


def _eval(args) -> int:
    from .run import run_eval

    return run_eval(args)


def _compare(args) -> int:
    from .compare import run_compare

    return run_compare(args)


def register(subparsers) -> None:
    from ..cli.options import add_detector_options, add_pose_options, bounded

    p = subparsers.add_parser(
        "eval", help="evaluate detection + 5-DoF pose on a BOP dataset",
        description="Run the detector and the pose estimator on a BOP dataset, match predictions to the ground "
        "truth (per image, by centre distance) and write DIR/metrics.json, details.json, per_sample.csv and plots.")
    p.add_argument("dataset", metavar="DATASET", help="BOP dataset folder")
    p.add_argument("--split", default="test", help="split to evaluate (default: test)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--models", default=None, metavar="MODELDIR", help="model folder (default: the shipped models)")
    add_pose_options(p)
    add_detector_options(p)
    p.add_argument("--gt-boxes", action="store_true", help="evaluate the pose alone, on ground-truth boxes")
    p.add_argument("--detect-only", action="store_true", help="evaluate the detector only (pose figures null)")
    p.add_argument("--min-visib", type=float, default=0.1,
                   help="ground truth with at least this visible fraction is counted (default 0.1, BOP practice)")
    p.add_argument("--max-images", type=int, default=None, help="evaluate only the first N images")
    p.add_argument("--obj-id", type=int, default=None, metavar="N",
                   help="the trocar's obj_id, when scene_gt.json lists other objects too (default: its only object)")
    p.add_argument("--threshold-scan", default=None, metavar="T1,T2,...",
                   help="also report detection recall/precision/F1 at these score thresholds (details.json "
                   "'detection_by_threshold'), e.g. to choose a detector's threshold on a selection set")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_eval, out_is_folder=True)

    c = subparsers.add_parser(
        "compare", help="compare two eval folders of the same dataset (paired bootstrap intervals)",
        description="Compare two 'trocarpose eval' output folders of the same dataset and split, trocar by trocar: "
        "each figure of A and B and a 95 % interval of B - A from a paired bootstrap over images, so a model "
        "change can be told from noise. Pose figures are over the trocars both found.")
    c.add_argument("a", metavar="EVAL_A", help="eval output folder (the baseline)")
    c.add_argument("b", metavar="EVAL_B", help="eval output folder (the candidate)")
    c.add_argument("--out", default=None, metavar="DIR", help="also write DIR/compare.json and compare.png")
    c.add_argument("--resamples", type=bounded(int, hi=1_000_000), default=2000, help="bootstrap resamples (default 2000)")
    c.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    c.set_defaults(func=_compare, out_is_folder=True)
