"""Training the trocar detector (``trocarpose train detector``): resumable, seeded, CPU or CUDA.

RUNDIR gets ``config.json`` (``"kind": "detector"`` plus everything needed to rebuild the run),
``last.pt`` (checkpoint after every epoch; ``--resume`` continues from it), ``best.pt`` (best
validation F1), ``metrics.csv`` (one row per epoch) and ``training.png`` (curves, redrawn each epoch).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ..cli.resume import changed_lines, check_kept, settle_resumed
from ..errors import TrocarposeError, no_progress, require_torch
from ..models import export_onnx
from .data import DetSample, load_detection_samples, read_image, training_example
from .detector import DEFAULT_CONFIG
from .export import read_checkpoint
from .heatmap import box_centers

VAL_COUNT_VISIB = 0.1  # ground truth counted by recall (BOP practice); see trocarpose.evaluate
THRESHOLDS = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)



class _TorchSet:
    """Map-style dataset: sample i of epoch e is always the same augmented crop (seed, e, i)."""

    def __init__(self, samples: list[DetSample], seed: int, crop: int, input_scale: float, stride: int, mean, std):
        self.samples, self.seed, self.crop, self.input_scale, self.stride = samples, seed, crop, input_scale, stride
        self.mean = np.asarray(mean, np.float32).reshape(3, 1, 1)
        self.std = np.asarray(std, np.float32).reshape(3, 1, 1)
        self.epoch = 0
        self.hard: dict[int, np.ndarray] = {}  # sample index -> mined false-positive centres (K,2) [full px]
        self.hard_pos: dict[int, np.ndarray] = {}  # sample index -> centres of trocars found late or not at all

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        torch = require_torch()
        rng = np.random.default_rng([self.seed, self.epoch, i])
        focus = None
        n = len(self.samples)
        if i >= n:  # index past the end: a crop centred on one of the sample's mined points
            mined = self.hard if i < 2 * n else self.hard_pos
            i = i % n
            pts = mined[i]
            focus = pts[rng.integers(len(pts))]
        img, t = training_example(self.samples[i], rng, self.crop, self.input_scale, stride=self.stride,
                                  focus=focus)
        x = (img.transpose(2, 0, 1).astype(np.float32) / 255.0 - self.mean) / self.std
        return (torch.from_numpy(x), torch.from_numpy(t["heat"]), torch.from_numpy(t["ignore"]),
                torch.from_numpy(t["reg"]), torch.from_numpy(t["reg_mask"]))


def _load_all(dirs: list[str], split: str, fallback: tuple[str, ...] = (), obj_id: int | None = None) -> list[DetSample]:
    out = []
    for d in dirs:
        first = None
        for sp in (split, *fallback):
            try:
                out += load_detection_samples(d, sp, obj_id)
                if sp != split:
                    print(f"note: {d} has no '{split}' split; validating on its '{sp}' split", file=sys.stderr)
                break
            except TrocarposeError as exc:
                # Only a split that is not there falls back; an error inside one that is (a bad
                # scene_gt.json, a corrupt image) is the one to report.
                if (Path(d) / sp).is_dir():
                    raise
                first = first or exc
        else:
            raise first
    return out


def _onnx_for_validation(net, path: Path) -> Path:
    """The current weights as ONNX: validation runs the inference engine itself (and is ~20x
    faster than a PyTorch CPU forward of a full 640x480 frame)."""
    import copy

    torch = require_torch()
    from .network import ExportWrapper

    model = ExportWrapper(copy.deepcopy(net).cpu().eval()).eval()
    export_onnx(torch, model, torch.zeros(1, 3, 64, 64), path, input_names=["image"], output_names=["out"],
                dynamic_axes={"image": {0: "b", 2: "h", 3: "w"}, "out": {0: "b", 2: "h", 3: "w"}})
    return path


def validate(net, samples: list[DetSample], cfg: dict, rundir: Path, desc: str = "val") -> dict:
    """Detection recall/precision on full validation images at several score thresholds."""
    from tqdm import tqdm

    from ..evaluate.matching import counts_at_thresholds
    from .detector import Detector

    onnx = _onnx_for_validation(net, rundir / "val_tmp.onnx")
    det = Detector(onnx, {**cfg, "max_detections": cfg["max_detections"]}, threads=2)
    counts = {t: [0, 0, 0] for t in THRESHOLDS}  # tp, n_gt, n_pred
    for s in tqdm(samples, desc=desc, leave=False, file=sys.stderr, dynamic_ncols=True, disable=no_progress()):
        img = read_image(s.image_path)
        h, w = img.shape[:2]
        dets = det.detect(img, threshold=min(THRESHOLDS))
        counted = s.visib >= VAL_COUNT_VISIB
        per_t = counts_at_thresholds([q.center_px for q in dets], [q.score for q in dets],
                                     box_centers(s.boxes, w, h), s.boxes, counted, THRESHOLDS)
        for t, (tp, npred) in per_t.items():
            counts[t][0] += tp
            counts[t][1] += int(counted.sum())
            counts[t][2] += npred
    onnx.unlink(missing_ok=True)
    res = {}
    for t, (tp, ng, npred) in counts.items():
        r = tp / ng if ng else float("nan")
        p = tp / npred if npred else float("nan")
        res[t] = (r, p, 2 * r * p / max(r + p, 1e-9) if ng and npred else 0.0)
    best = max(THRESHOLDS, key=lambda t: (round(res[t][2], 6), -abs(t - 0.3)))
    return {"threshold": best, "recall": res[best][0], "precision": res[best][1], "f1": res[best][2],
            "recall@0.3": res[0.3][0], "precision@0.3": res[0.3][1]}


def mine_hard_examples(net, samples: list[DetSample], cfg: dict, rundir: Path, n_images: int, threshold: float,
                       seed: int, threads: int = 2, positive_threshold: float = 0.5,
                       ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The current weights' mistakes on ``n_images`` training images drawn with ``seed``:
    (hard negatives, hard positives), each {sample index: (K,2) centres [full-image px]}.

    The detector runs (as in :func:`validate`, through ONNX Runtime). A peak at or above
    ``threshold`` that matches no trocar (counted or barely visible, as the evaluation matches them)
    is a hard negative. What a synthetic scene renders rarely (an ArUco marker the size of a trocar
    in a dark shot, a round highlight on a drape) is then seen as often as the training needs, the
    classic bootstrapping of Sung & Poggio (1998). A trocar that is a training positive (visible
    fraction >= ``POS_VISIB``) but has no peak at or above ``positive_threshold`` is a hard
    positive: the same bootstrapping for the misses, which are rare kinds too (pale or translucent
    hubs, close-ups, hubs on a printed board) that uniform crops show too seldom to learn.
    """
    from tqdm import tqdm

    from ..evaluate.matching import label_detections, match_detections
    from .data import POS_VISIB
    from .detector import Detector

    onnx = _onnx_for_validation(net, rundir / "mine_tmp.onnx")
    det = Detector(onnx, cfg, threads=threads)
    idx = np.random.default_rng(seed).choice(len(samples), min(n_images, len(samples)), replace=False)
    neg, pos = {}, {}
    for i in tqdm(sorted(int(v) for v in idx), desc="mining hard examples", leave=False, file=sys.stderr,
                  dynamic_ncols=True, disable=no_progress()):
        s = samples[i]
        img = read_image(s.image_path)
        gt = box_centers(s.boxes, img.shape[1], img.shape[0])
        dets = det.detect(img, threshold=min(threshold, positive_threshold))
        c = np.array([q.center_px for q in dets], float).reshape(-1, 2)
        sc = np.array([q.score for q in dets], float)
        counted = s.visib >= VAL_COUNT_VISIB
        peaks = c[sc >= threshold]
        lab = label_detections(peaks, gt, s.boxes, counted)
        if (lab == 0).any():
            neg[i] = peaks[lab == 0]
        found = {g for _, g in match_detections(c[sc >= positive_threshold], gt, s.boxes, counted)[0]}
        missed = [g for g in np.nonzero(s.visib >= POS_VISIB)[0] if int(g) not in found]
        if missed:
            pos[i] = gt[missed]
    onnx.unlink(missing_ok=True)
    return neg, pos


def _save_hard(path: Path, mined: tuple[dict[int, np.ndarray], dict[int, np.ndarray]], samples: list[DetSample],
               epoch: int, meta: dict) -> None:
    def items(hard):
        return [[str(samples[i].image_path), np.asarray(v).tolist()] for i, v in sorted(hard.items())]

    neg, pos = mined
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"epoch": epoch, **meta, "n_images_with_fp": len(neg),
                               "n_fp": int(sum(len(v) for v in neg.values())), "items": items(neg),
                               "n_missed": int(sum(len(v) for v in pos.values())), "positives": items(pos)}) + "\n")
    os.replace(tmp, path)


def _load_hard(path: Path, samples: list[DetSample], epoch: int, meta: dict,
               ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]] | None:
    """The mined sets saved at ``epoch`` with the same settings (a resumed run re-uses them), else None."""
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except ValueError:
        return None
    if d.get("epoch") != epoch or any(d.get(k) != v for k, v in meta.items()):
        return None
    where = {str(s.image_path): i for i, s in enumerate(samples)}

    def back(items):
        return {where[p]: np.array(v, float).reshape(-1, 2) for p, v in items if p in where}

    return back(d["items"]), back(d.get("positives", []))


def _plot(rundir: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for k in ("loss", "loss_heat", "loss_box", "loss_off"):
        ax[0].plot(ep, [h[k] for h in history], label=k, marker=".")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("epoch")
    ax[0].set_title("training loss")
    ax[0].legend()
    for k in ("val_recall", "val_precision", "val_f1"):
        ax[1].plot(ep, [h[k] for h in history], label=k, marker=".")
    ax[1].set_xlabel("epoch")
    ax[1].set_title("validation (best threshold)")
    ax[1].set_ylim(max(0.0, min(min(h["val_recall"], h["val_precision"]) for h in history) - 0.05), 1.005)
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(rundir / "training.png", dpi=90)
    plt.close(fig)


def _old_config(old_json: str | None) -> dict | None:
    """A checkpoint's stored config (JSON text), or None where it cannot be read."""
    try:
        old = json.loads(old_json) if old_json else None
    except (TypeError, ValueError):
        return None
    return old if isinstance(old, dict) else None


def _changed_settings(old_json: str | None, new: dict) -> list[str]:
    """What a resumed run changes against its checkpoint's config, one line each: a resumed run
    follows the options typed (stages add data, mining, epochs; the left-out ones are the run's
    own, :func:`trocarpose.cli.options.settle_resumed`), but nothing may change unsaid."""
    old = _old_config(old_json)
    if old is None:
        return []
    out = []
    a, b = old.get("detector", {}), new["detector"]
    if a.get("input_scale") != b.get("input_scale"):
        out.append(f"--input-scale {b.get('input_scale')} (the run so far: {a.get('input_scale')}; the network "
                   "will see trocars at another size from now on)")
    a, b = old.get("train", {}), dict(new["train"])
    # (the hold-out list itself is not a setting: a resumed run keeps it; a key the old run did not
    # record is not a change, in the mining options too)
    if isinstance(a.get("hard_negatives"), dict) and isinstance(b.get("hard_negatives"), dict):
        b["hard_negatives"] = {k: v for k, v in b["hard_negatives"].items() if k in a["hard_negatives"]}
    out += changed_lines(a, b, (("lr", "--lr"), ("crop", "--crop"), ("seed", "--seed"), ("split", "--split"),
                                ("data", "--data"), ("val", "--val"), ("hard_negatives", "the mining options"),
                                ("batch", "--batch"), ("steps_per_epoch", "--steps-per-epoch"),
                                ("threads", "--threads"), ("device", "--device"), ("epochs", "--epochs"),
                                ("keep_every", "--keep-every"), ("obj_id", "--obj-id"), ("val_split", "--val-split")))
    if (not isinstance(b.get("val"), list) and not a.get("holdout")
            and (a.get("seed") != b.get("seed") or a.get("data") != b.get("data"))):
        out.append("a new 5 % hold-out (--data or --seed changed): some validation images were trained on; "
                   "pass --val for a fixed validation set")
    return out


# (option name, flag) of the settings a resumed run keeps from its checkpoint where the command leaves them out
SETTLED_ON_RESUME = (("lr", "--lr"), ("crop", "--crop"), ("seed", "--seed"), ("split", "--split"), ("val", "--val"),
                     ("val_split", "--val-split"), ("batch", "--batch"), ("steps_per_epoch", "--steps-per-epoch"),
                     ("threads", "--threads"), ("device", "--device"), ("epochs", "--epochs"),
                     ("keep_every", "--keep-every"), ("input_scale", "--input-scale"),
                     ("hard_negatives", "--hard-negatives"), ("mine_every", "--mine-every"),
                     ("hard_fraction", "--hard-fraction"), ("mine_threshold", "--mine-threshold"),
                     ("hard_positive_fraction", "--hard-positive-fraction"),
                     ("positive_threshold", "--positive-threshold"), ("obj_id", "--obj-id"))
_MINING = {"images": "hard_negatives", "every": "mine_every", "fraction": "hard_fraction",
           "threshold": "mine_threshold", "positive_fraction": "hard_positive_fraction",
           "positive_threshold": "positive_threshold"}  # config["train"]["hard_negatives"] key -> option


def _recorded(old_json: str | None) -> dict | None:
    """A detector checkpoint's settings by option name (``old_json``: its stored config), or None."""
    old = _old_config(old_json)
    if old is None:
        return None
    train = dict(old.get("train") or {})
    mining = train.pop("hard_negatives", None)
    if not isinstance(train.get("val"), list):  # "5% hold-out of --data"
        train.pop("val", None)
    train["input_scale"] = (old.get("detector") or {}).get("input_scale")
    if isinstance(mining, dict):
        train.update({opt: mining.get(key) for key, opt in _MINING.items()})
    return train


def _validation_changed(old_json: str | None, new: dict) -> bool:
    """Whether a resumed run validates on other images than its checkpoint's (another --val, or
    another hold-out); False where the old config cannot be read."""
    old = _old_config(old_json)
    if old is None:
        return False
    a, b = old.get("train", {}), new["train"]
    if a.get("val") != b.get("val") or ("val_split" in a and a.get("val_split") != b.get("val_split")):
        return True
    if a.get("holdout") is not None:
        return a.get("holdout") != b.get("holdout")
    # a run that stored no hold-out draws it again from --seed over --data
    return not isinstance(b.get("val"), list) and (a.get("seed") != b.get("seed") or a.get("data") != b.get("data"))


def train_detector(args) -> int:
    """The ``trocarpose train detector`` handler."""
    torch = require_torch()
    from tqdm import tqdm

    from .network import CenterNetTiny, count_parameters, focal_loss, regression_loss

    rundir = Path(args.out)
    last = rundir / "last.pt"
    if last.exists() and not args.resume:
        raise TrocarposeError(f"{rundir}: already holds a training run (pass --resume to continue it, or "
                              "choose another --out)")
    if args.resume and not last.exists():
        raise TrocarposeError(f"{last}: no checkpoint to resume from")
    ck = None
    if args.resume:
        ck = read_checkpoint(last, map_location="cpu")
        if ck.get("kind") != "detector":
            raise TrocarposeError(f"{last}: not a detector checkpoint (kind={ck.get('kind')})")
    args = argparse.Namespace(**vars(args))  # (the caller's namespace stays as it was parsed)
    check_kept(args, settle_resumed(args, _recorded(ck.get("config") if ck else None), SETTLED_ON_RESUME,
                                    "train detector", tied={"val_split": "val"}))
    torch.set_num_threads(max(1, int(getattr(args, "threads", 2))))
    if ck is not None:
        if int(ck["epoch"]) >= args.epochs:  # nothing to do: said before any data is read
            print(f"{rundir}: already trained for {int(ck['epoch'])} epochs (raise --epochs to continue)", file=sys.stderr)
            return 0
    if args.epochs < 1 or args.batch < 1:
        raise TrocarposeError(f"--epochs and --batch must be >= 1, got {args.epochs} and {args.batch}")
    hn = {"images": int(getattr(args, "hard_negatives", 0) or 0), "every": int(getattr(args, "mine_every", 4)),
          "fraction": float(getattr(args, "hard_fraction", 0.2)),
          "threshold": float(getattr(args, "mine_threshold", 0.15)),
          "positive_fraction": float(getattr(args, "hard_positive_fraction", 0.0) or 0.0),
          "positive_threshold": float(getattr(args, "positive_threshold", 0.5))}
    if (hn["images"] < 0 or hn["every"] < 1 or not 0.0 <= hn["fraction"] < 1.0 or not 0.0 < hn["threshold"] < 1.0
            or not 0.0 <= hn["positive_fraction"] < 1.0 - hn["fraction"] or not 0.0 < hn["positive_threshold"] < 1.0):
        raise TrocarposeError(f"--hard-negatives {hn['images']}, --mine-every {hn['every']}, --hard-fraction "
                              f"{hn['fraction']}, --mine-threshold {hn['threshold']}, --hard-positive-fraction "
                              f"{hn['positive_fraction']}, --positive-threshold {hn['positive_threshold']}: need "
                              "N >= 0, K >= 1, 0 <= both fractions, their sum < 1, and 0 < thresholds < 1")
    if hn["positive_fraction"] > 0 and not hn["images"]:
        raise TrocarposeError("--hard-positive-fraction needs --hard-negatives N: the positives are found by the "
                              "same mining pass over N training images")
    device = args.device
    if device == "cuda" and not torch.cuda.is_available():
        raise TrocarposeError("--device cuda: no CUDA device available to PyTorch")

    obj_id = getattr(args, "obj_id", None)
    train = _load_all(args.data, args.split, obj_id=obj_id)
    if args.val:
        val = _load_all(args.val, args.val_split, ("test", "train"), obj_id)
    else:  # deterministic 5 % hold-out, kept by a resumed run (images added later all train)
        kept = None
        if args.resume and (rundir / "config.json").is_file():
            try:
                kept = json.loads((rundir / "config.json").read_text()).get("train", {}).get("holdout")
            except (OSError, ValueError):
                kept = None
        if isinstance(kept, list) and kept:
            kept = set(kept)
            val = [x for x in train if str(Path(x.image_path).resolve()) in kept]
            train = [x for x in train if str(Path(x.image_path).resolve()) not in kept]
        else:
            rng = np.random.default_rng(args.seed)
            idx = rng.permutation(len(train))
            nv = max(1, len(train) // 20) if len(train) > 1 else 0
            val = [train[i] for i in idx[:nv]]
            train = [train[i] for i in sorted(idx[nv:])]
    if not train:
        raise TrocarposeError(f"{args.data}: no training images")
    same = {Path(x.image_path).resolve() for x in train} & {Path(x.image_path).resolve() for x in val}
    if same:  # the best epoch, best.pt and the exported threshold would be chosen on training images
        raise TrocarposeError(f"--val: {len(same)} of its {len(val)} images are training images too (e.g. "
                              f"{next(iter(same))}); give a split that is not trained on (--val-split)")
    if args.val:
        from ..datasets.bop import same_origin

        why = same_origin(args.data, args.split, args.val, args.val_split)
        if why:
            raise TrocarposeError(f"--val: {why}")

    cfg = {**DEFAULT_CONFIG, "input_scale": float(args.input_scale)}
    config = {
        "kind": "detector",
        "detector": cfg,
        "network": {"class": "CenterNetTiny", "widths": [16, 32, 48, 64], "head": 32},
        "train": {
            "data": [str(Path(d).resolve()) for d in args.data], "split": args.split,
            "val": [str(Path(d).resolve()) for d in args.val] if args.val else "5% hold-out of --data",
            "n_train_images": len(train), "n_val_images": len(val),
            "n_train_instances": int(sum(len(s.boxes) for s in train)),
            "val_split": args.val_split if args.val else None, "obj_id": obj_id,
            "epochs": args.epochs, "batch": args.batch, "lr": args.lr, "crop": args.crop, "seed": args.seed,
            "device": device, "threads": args.threads, "steps_per_epoch": int(args.steps_per_epoch or 0),
            "command": " ".join(["trocarpose"] + sys.argv[1:]),
            "hard_negatives": hn, "keep_every": int(getattr(args, "keep_every", 0) or 0),
        },
    }
    if not args.val:  # which images the hold-out is, so that a resumed run validates on the same ones
        config["train"]["holdout"] = sorted(str(Path(x.image_path).resolve()) for x in val)
    rundir.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(args.seed)
    net = CenterNetTiny(tuple(config["network"]["widths"]), config["network"]["head"]).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    data = _TorchSet(train, args.seed, args.crop, cfg["input_scale"], cfg["stride"], cfg["mean"], cfg["std"])
    steps = args.steps_per_epoch or max(1, len(train) // args.batch)
    total = steps * args.epochs
    warm = min(steps, 200)

    def lr_at(step):  # linear warm-up then cosine to 2 % of the peak
        if step < warm:
            return (step + 1) / warm
        return 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    history, start, best_f1 = [], 0, -1.0
    if ck is not None:
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        sched.lr_lambdas[0] = lr_at  # new --epochs reshapes the rest of the schedule
        # a new --lr is the new peak of the rest of the schedule (as the config records it)
        sched.base_lrs = [float(args.lr)] * len(opt.param_groups)
        for g in opt.param_groups:
            g["initial_lr"] = float(args.lr)
        history, start, best_f1 = list(ck["history"]), int(ck["epoch"]), float(ck["best_f1"])
        torch.set_rng_state(ck["torch_rng"])
        print(f"resuming {rundir} after epoch {start}", file=sys.stderr)
        for line in _changed_settings(ck.get("config"), config):
            print(f"warning: resuming with {line}", file=sys.stderr)
        if _validation_changed(ck.get("config"), config):
            best_f1 = -1.0  # an F1 on other validation images is no bar to beat
            print("train detector: the validation images changed: best.pt is chosen afresh from this epoch on",
                  file=sys.stderr)
    (rundir / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    print(f"detector: {count_parameters(net)} parameters; {len(train)} training / {len(val)} validation images; "
          f"{steps} steps of {args.batch} per epoch on {device}", file=sys.stderr)
    hard_file = rundir / "hard_negatives.json"
    hard_meta = {"images": hn["images"], "threshold": hn["threshold"], "seed": args.seed}
    if hn["positive_fraction"] > 0:  # (a run mined without them keeps re-using its file)
        hard_meta["positive_threshold"] = hn["positive_threshold"]
    for epoch in range(start, args.epochs):
        t0 = time.time()
        data.epoch = epoch
        if hn["images"] and (epoch == start or epoch % hn["every"] == 0):
            # mined on the run's own schedule (every K epochs from its first), so that an interrupted
            # run resumes with the set in force: the one mined at or before this epoch, else mine anew
            block = epoch - epoch % hn["every"]
            mined = _load_hard(hard_file, train, block, hard_meta)
            if mined is None:
                mined = mine_hard_examples(net, train, cfg, rundir, hn["images"], hn["threshold"],
                                           args.seed * 1000 + epoch, threads=max(1, int(args.threads)),
                                           positive_threshold=hn["positive_threshold"])
                # to 0.01 px, as saved: a run resumed from the file trains on the same points
                mined = tuple({i: np.round(v, 2) for i, v in m.items()} for m in mined)
                _save_hard(hard_file, mined, train, block, hard_meta)
            data.hard, data.hard_pos = mined
            print(f"epoch {epoch + 1}: {sum(len(v) for v in data.hard.values())} hard negatives in "
                  f"{len(data.hard)} of {min(hn['images'], len(train))} mined images; "
                  f"{sum(len(v) for v in data.hard_pos.values())} trocars under {hn['positive_threshold']:g}",
                  file=sys.stderr)
        g = torch.Generator()
        g.manual_seed(args.seed * 1000 + epoch)
        idx = torch.randperm(len(data), generator=g).tolist()
        while len(idx) < steps * args.batch:
            idx += idx
        sampler = idx[: steps * args.batch]
        hr = np.random.default_rng([args.seed, epoch, 1])
        free = np.arange(len(sampler))
        for block, mined, frac in ((1, data.hard, hn["fraction"]), (2, data.hard_pos, hn["positive_fraction"])):
            if not mined or frac <= 0:
                continue
            keys = np.array(sorted(mined))
            at = hr.choice(free, int(round(frac * len(sampler))), replace=False)
            free = np.setdiff1d(free, at)
            for p, k in zip(at, hr.choice(keys, len(at))):
                sampler[int(p)] = block * len(data) + int(k)
        loader = torch.utils.data.DataLoader(data, batch_size=args.batch, sampler=sampler,
                                             num_workers=args.workers, drop_last=True,
                                             pin_memory=device == "cuda")
        net.train()
        sums = np.zeros(4)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{args.epochs}", file=sys.stderr, dynamic_ncols=True,
                   disable=no_progress())
        for i, (x, heat, ign, reg, mask) in enumerate(bar):
            x, heat, ign, reg, mask = (v.to(device, non_blocking=True) for v in (x, heat, ign, reg, mask))
            raw = net(x)
            l_heat = focal_loss(raw[:, :1], heat, ign)
            l_box, l_off = regression_loss(raw, reg, mask)
            loss = l_heat + 1.0 * l_box + 1.0 * l_off
            if not torch.isfinite(loss):
                raise TrocarposeError(f"epoch {epoch + 1} step {i}: loss became {loss.item()} (lower --lr)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            sched.step()
            sums += [loss.item(), l_heat.item(), l_box.item(), l_off.item()]
            bar.set_postfix(loss=f"{sums[0] / (i + 1):.3f}", lr=f"{sched.get_last_lr()[0]:.2e}")
        bar.close()
        n = max(1, steps)
        v = validate(net, val, cfg, rundir) if val else {"threshold": 0.3, "recall": float("nan"),
                                                          "precision": float("nan"), "f1": float("nan"),
                                                          "recall@0.3": float("nan"), "precision@0.3": float("nan")}
        row = {"epoch": epoch + 1, "lr": sched.get_last_lr()[0], "loss": sums[0] / n, "loss_heat": sums[1] / n,
               "loss_box": sums[2] / n, "loss_off": sums[3] / n, "val_recall": v["recall"],
               "val_precision": v["precision"], "val_f1": v["f1"], "val_threshold": v["threshold"],
               "val_recall@0.3": v["recall@0.3"], "val_precision@0.3": v["precision@0.3"],
               "hard_negatives": float(sum(len(q) for q in data.hard.values())),
               "hard_positives": float(sum(len(q) for q in data.hard_pos.values())), "time_s": time.time() - t0}
        history.append({k: float(x) for k, x in row.items()})
        ck = {"kind": "detector", "model": net.state_dict(), "optimizer": opt.state_dict(),
              "scheduler": sched.state_dict(), "epoch": epoch + 1, "history": history,
              "best_f1": max(best_f1, v["f1"] if v["f1"] == v["f1"] else -1.0),
              "score_threshold": float(v["threshold"]), "torch_rng": torch.get_rng_state(),
              "config": json.dumps(config)}
        # best.pt before last.pt: a Ctrl-C between the two then leaves last.pt one epoch behind
        # (resumed, that epoch runs again), never a best.pt older than the best epoch
        if not (v["f1"] == v["f1"]) or v["f1"] >= best_f1:
            best_f1 = max(best_f1, v["f1"]) if v["f1"] == v["f1"] else best_f1
            torch.save(ck, rundir / "best.pt.tmp")
            os.replace(rundir / "best.pt.tmp", rundir / "best.pt")
        tmp = rundir / "last.pt.tmp"
        torch.save(ck, tmp)
        os.replace(tmp, last)
        keep = int(getattr(args, "keep_every", 0) or 0)
        if keep > 0 and (epoch + 1) % keep == 0:
            shutil.copyfile(last, rundir / f"epoch_{epoch + 1:03d}.pt")
        with open(rundir / "metrics.csv", "w", newline="") as f:
            keys = list(dict.fromkeys(k for h in history for k in h))  # a resumed run may have added columns
            wr = csv.DictWriter(f, fieldnames=keys, restval="")
            wr.writeheader()
            wr.writerows({k: (int(v) if k == "epoch" else v) for k, v in h.items()} for h in history)
        _plot(rundir, history)
        print(f"epoch {epoch + 1}: loss {row['loss']:.4f}  val recall {v['recall']:.4f} precision "
              f"{v['precision']:.4f} @ {v['threshold']}  ({row['time_s']:.0f} s)", file=sys.stderr)
    return 0
