"""Subcommands ``train detector``, ``train pose``, ``export`` and ``predict``."""

from __future__ import annotations

import argparse
import sys

from ..cli.options import BAG_CAMERA_HELP, BATCH, FRACTION, NONNEGATIVE_INT, POSITIVE, POSITIVE_INT, SCORE, SEED, THREADS, WORKERS, bounded
from ..cli.resume import left_out as _lo


NO_VAL_HELP = "validate on a hold-out of --data (a resumed run that validated on --val keeps it unless told)"


def _common_train_args(p: argparse.ArgumentParser, epochs: int = 30, batch: int = 16) -> None:
    p.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="BOP training dataset; repeat to mix several (e.g. synthetic + real)")
    p.add_argument("--out", required=True, metavar="RUNDIR", help="run folder (checkpoints, config, CSV, plots)")
    p.add_argument("--epochs", type=POSITIVE_INT, default=_lo(epochs), help=f"total epochs (default {epochs})")
    p.add_argument("--batch", type=BATCH, default=_lo(batch), help=f"batch size (default {batch})")
    p.add_argument("--device", choices=["cpu", "cuda"], default=_lo("cpu"), help="training device (default cpu)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUNDIR from its last checkpoint; options left out keep the run's own values")
    p.add_argument("--seed", type=SEED, default=_lo(0), help="random seed (default 0)")
    p.add_argument("--obj-id", type=bounded(int, 0), default=None, metavar="N",
                   help="the trocar's obj_id, when scene_gt.json lists other objects too (they are then "
                   "background; default: the datasets' only object)")
    p.add_argument("--workers", type=WORKERS, default=0, help="data-loading worker processes (default 0)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (a batch job's log); the per-epoch lines are still printed")


def _detector_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--val", action="append", default=None, metavar="DIR",
                   help="validation BOP dataset(s) (default: 5%% of the training images are held out)")
    p.add_argument("--no-val", dest="val", action="store_const", const=[], help=NO_VAL_HELP)
    p.add_argument("--val-split", default=_lo("val"), help="split of the --val datasets (default: val; falls back "
                   "to test, then train)")
    p.add_argument("--split", default=_lo("train"), help="split of the --data datasets (default: train)")
    p.add_argument("--lr", type=POSITIVE, default=_lo(2e-3), help="peak AdamW learning rate (default: 2e-3)")
    p.add_argument("--crop", type=bounded(int, 32, 2048), default=_lo(256), help="square training crop at input scale [px] (default 256)")
    p.add_argument("--input-scale", type=bounded(float, 0.0, 2.0, lo_open=True), default=_lo(0.5),
                   help="image downscale factor before the network (default 0.5: 1280x960 -> 640x480)")
    p.add_argument("--threads", type=THREADS, default=_lo(2), help="CPU threads for torch (default 2)")
    p.add_argument("--steps-per-epoch", type=NONNEGATIVE_INT, default=_lo(0),
                   help="batches per epoch (default: one pass over the training images)")
    p.add_argument("--keep-every", type=NONNEGATIVE_INT, default=_lo(0), metavar="K",
                   help="also keep the checkpoint of every K-th epoch as RUNDIR/epoch_NNN.pt (default 0: only "
                   "last.pt and best.pt), for choosing an epoch on a separate selection set")
    p.add_argument("--hard-negatives", type=NONNEGATIVE_INT, default=_lo(0), metavar="N",
                   help="mine the current model's false positives on N random training images every "
                   "--mine-every epochs and centre --hard-fraction of the crops on them (default 0: off)")
    p.add_argument("--mine-every", type=POSITIVE_INT, default=_lo(4), metavar="K", help="epochs between minings (default 4)")
    p.add_argument("--hard-fraction", type=FRACTION, default=_lo(0.2),
                   help="fraction of each epoch's crops centred on mined false positives (default 0.2)")
    p.add_argument("--mine-threshold", type=SCORE, default=_lo(0.15),
                   help="detector score from which an unmatched peak is a hard negative (default 0.15)")
    p.add_argument("--hard-positive-fraction", type=FRACTION, default=_lo(0.0), metavar="F",
                   help="with --hard-negatives: also centre this fraction of the crops on trocars the mined "
                   "images show with no peak >= --positive-threshold (default 0: off)")
    p.add_argument("--positive-threshold", type=SCORE, default=_lo(0.5),
                   help="score a trocar's peak must reach not to count as a hard positive (default 0.5)")


def _train_detector(args) -> int:
    from .train import train_detector

    return train_detector(args)


def _train_pose(args) -> int:
    from ..errors import TrocarposeError

    try:
        from ..pose.train import train_pose
    except ImportError as exc:
        raise TrocarposeError(f"pose training is not available ({exc})") from None
    return train_pose(args)


def _train_verifier(args) -> int:
    from .verify_train import train_verifier

    return train_verifier(args)


def _export(args) -> int:
    from ..errors import TrocarposeError
    from .export import export

    opts = {}
    if args.threshold is not None:
        opts["threshold"] = args.threshold
    if args.pyramid:
        try:
            opts["pyramid"] = [tuple(float(v) for v in p.split(":")) for p in args.pyramid]
        except ValueError:
            raise TrocarposeError(f"--pyramid {args.pyramid}: expected SCALE:MIN_SIZE_PX, e.g. 0.25:36") from None
        if any(len(p) != 2 or not 0 < p[0] <= 2 or not 0 <= p[1] < 1e5 for p in opts["pyramid"]):
            raise TrocarposeError(f"--pyramid {' '.join(args.pyramid)}: expected SCALE:MIN_SIZE_PX with 0 < SCALE <= 2 "
                                  "and 0 <= MIN_SIZE_PX < 100000")
    if args.flip_tta:
        opts["flip"] = True
    if args.tta is not None:
        opts["tta"] = args.tta
    if args.recrop:
        opts["recrop"] = True
    if args.calibrate is not None:
        opts["calibrate"] = args.calibrate
        split = "val" if args.calibrate_split is None else args.calibrate_split
        opts["calibrate_split"] = split or None
    elif args.calibrate_split is not None:
        raise TrocarposeError("--calibrate-split names a split of the --calibrate dataset: give --calibrate DATASET too")
    export(args.rundir, args.out, args.checkpoint, **opts)
    return 0


def _predict(args) -> int:
    from .predict import run_predict

    return run_predict(args)


def register(subparsers) -> None:
    from ..cli.options import add_detector_options, add_pose_options

    tr = subparsers.add_parser("train", help="train the detector, its verifier or the pose network",
                               description="Train a model from BOP datasets (needs the 'train' extra: torch).")
    tsub = tr.add_subparsers(dest="model", metavar="MODEL", required=True)

    pd = tsub.add_parser("detector", help="train the trocar detector (CenterNet-style)",
                         description="Train the trocar detector; resumable with --resume.")
    _common_train_args(pd)
    _detector_train_args(pd)
    pd.set_defaults(func=_train_detector, out_is_folder=True)

    pv = tsub.add_parser("verifier", help="train the detector's second-stage verifier",
                         description="Mine a detector's candidates on BOP images it was not trained on and "
                         "train the full-resolution verifier that rejects its look-alikes; resumable with --resume.")
    _common_train_args(pv, epochs=12, batch=256)
    pv.add_argument("--detector", default=None, metavar="MODELDIR",
                    help="folder with the detector.onnx whose candidates are verified (default: shipped models)")
    pv.add_argument("--val", action="append", default=None, metavar="DIR",
                    help="validation BOP dataset(s) (default: 10%% of the training images are held out)")
    pv.add_argument("--no-val", dest="val", action="store_const", const=[], help=NO_VAL_HELP)
    pv.add_argument("--val-split", default=_lo("val"), help="split of the --val datasets (default: val)")
    pv.add_argument("--split", default=_lo("train"), help="split of the --data datasets (default: train)")
    pv.add_argument("--lr", type=POSITIVE, default=_lo(3e-3), help="peak AdamW learning rate (default: 3e-3)")
    pv.add_argument("--candidate-threshold", type=SCORE, default=_lo(0.08),
                    help="detector score from which candidates are verified (default 0.08)")
    pv.add_argument("--threads", type=THREADS, default=_lo(2), help="CPU threads for torch (default 2)")
    pv.add_argument("--neg-per-pos", type=POSITIVE, default=_lo(4.0),
                    help="negatives drawn per positive each epoch (default 4; all positives are used)")
    pv.set_defaults(func=_train_verifier, out_is_folder=True)

    pp = tsub.add_parser("pose", help="train the pose network (SC6D-style)", conflict_handler="resolve",
                         description="Train the pose network; resumable with --resume.")
    _common_train_args(pp)
    # The pose trainer's own options come from trocarpose.pose.train.add_train_args; that module
    # imports torch, so it is loaded only when `train pose` is actually being parsed.
    argv = [a for a in sys.argv[1:] if not a.startswith("-")]
    if argv[:2] == ["train", "pose"]:
        try:
            from ..pose import train as pose_train

            if hasattr(pose_train, "add_train_args"):
                pose_train.add_train_args(pp)
        except ImportError:  # pose package not built or torch missing: the handler reports it
            pass
    pp.set_defaults(func=_train_pose, out_is_folder=True)

    pe = subparsers.add_parser("export", help="export a training run to ONNX (+ JSON config)",
                               description="Export RUNDIR's best checkpoint to ONNX; the parity with PyTorch "
                               "is checked to 1e-4 and a .json config is written beside the .onnx.")
    pe.add_argument("rundir", metavar="RUNDIR")
    pe.add_argument("--out", required=True, metavar="MODEL.onnx")
    pe.add_argument("--checkpoint", default=None, help="checkpoint file (default: RUNDIR/best.pt, else last.pt)")
    pe.add_argument("--threshold", type=SCORE, default=None,
                    help="detector score threshold (default: the best-F1 threshold of the run's validation)")
    pe.add_argument("--pyramid", action="append", default=None, metavar="SCALE:MIN_PX",
                    help="detector: also search the image at SCALE for trocars at least MIN_PX wide "
                    "(repeatable; e.g. 0.25:36 for close-ups)")
    pe.add_argument("--flip-tta", action="store_true",
                    help="detector: average the centre heat map with the mirrored image's at inference "
                    "(higher precision at the same recall, twice the detector's time)")
    pe.add_argument("--tta", choices=["none", "flip4", "d4", "rot4"], default=None,
                    help="pose: the test-time augmentation to ship (default: chosen on the run's validation data, "
                    "the cheapest within 2%% of the best mean axis error)")
    pe.add_argument("--recrop", action="store_true",
                    help="pose: ship the second, re-centred pass on (position from the more self-consistent "
                    "crop; `predict`/`eval --no-recrop` still turn it off)")
    pe.add_argument("--calibrate", default=None, metavar="DATASET",
                    help="detector: measure the exported detector's constant box offset and size bias on this "
                    "BOP dataset (one it was not trained on) and remove them at inference")
    pe.add_argument("--calibrate-split", default=None, metavar="SPLIT",
                    help="split of the --calibrate dataset (default: val; '' for every split)")
    pe.add_argument("--no-progress", action="store_true", help="no progress bars")
    pe.set_defaults(func=_export)

    pr = subparsers.add_parser("predict", help="5-DoF trocar poses for images",
                               description="Detect every trocar and estimate its 5-DoF pose in each image; "
                               "writes a JSON list with one entry per image.")
    pr.add_argument("images", nargs="+", metavar="IMAGES", help="image files or folders of images")
    pr.add_argument("--camera", required=True, metavar="CAM", help="camera calibration file (its image size must "
                    "match the images) " + BAG_CAMERA_HELP)
    pr.add_argument("--out", required=True, metavar="PRED.json", help="output JSON file ('-' = stdout)")
    pr.add_argument("--models", default=None, metavar="MODELDIR", help="folder with detector.onnx/pose.onnx "
                    "(default: the shipped models)")
    add_pose_options(pr)
    add_detector_options(pr)
    pr.add_argument("--detect-only", action="store_true", help="detections only (pose fields null)")
    pr.add_argument("--overlay", default=None, metavar="DIR",
                    help="also write DIR/NAME.png per image: the model drawn at each pose, axis, box, index, score")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")
    pr.set_defaults(func=_predict)
