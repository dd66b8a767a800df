"""``trocarpose train verifier`` and its export: mine a detector's candidates, train the verifier.

Mining: the detector (without a verifier) runs at the verifier's candidate threshold on every
image of the training datasets; each candidate matched to a trocar (the evaluation's matching:
centre within half a box, one-to-one, ground truth >= 10 % visible) is a positive, every other
one a negative, and candidates on barely visible trocars are left out.  Use images the detector
was *not* trained on: on its own training images its scores are over-confident.  Crops are stored
with 25 % more context than the network uses, so scale and shift jitter can be applied on the fly.

RUNDIR holds config.json ("kind": "verifier"), cache/ (the mined crops), last.pt / best.pt
(every epoch; loaded with ``weights_only=True``), metrics.csv and training.png.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..cli.resume import changed_lines, check_kept, no_record_note, read_run_config, settle_resumed, was_typed
from ..errors import TrocarposeError, no_progress, require_torch
from ..models import export_onnx
from .export import read_checkpoint
from .verify import DEFAULTS, aux_features

STORE_FACTOR = 1.25  # stored crops: 1.25 x the network's crop (side and context)
THRESHOLDS = np.round(np.arange(0.05, 0.96, 0.05), 2)


# -------------------------------------------------------------------------------- mining
def mine(roots: list[str], split: str | None, detector, cfg: dict, progress: bool = True,
         obj_id: int | None = None) -> dict:
    """Candidates of ``detector`` on BOP datasets: crops (M,S,S,3) uint8, aux (M,2), label (M,)
    in {0,1}, image (M,) index, and n_gt (I,) counted ground truth per image.  The trocars are the
    instances of ``obj_id``, or of the only object; a candidate on another object is a negative."""
    from tqdm import tqdm

    from ..datasets.bop import load_trocars, note_unlisted
    from ..evaluate.matching import label_detections
    from ..pose.crop import crop_box_from_bbox, warp_crop
    from .heatmap import box_centers
    from .train import VAL_COUNT_VISIB

    n_store = int(round(cfg["crop_size"] * STORE_FACTOR))
    crops, aux, labels, image, n_gt = [], [], [], [], []
    samples = []
    for r in roots:
        ds = load_trocars(r, split, obj_id, "a trocar")
        note_unlisted(ds, r)
        samples += list(ds)
    for k, s in enumerate(tqdm(samples, desc="mining candidates", unit="img", file=sys.stderr,
                               disable=not progress or no_progress(), dynamic_ncols=True)):
        img = s.load_rgb(bgr=True)
        h, w = img.shape[:2]
        boxes = np.array([i.bbox_obj for i in s.instances], float).reshape(-1, 4)
        vis = np.array([1.0 if i.visib_fract is None else i.visib_fract for i in s.instances], float)
        counted = vis >= VAL_COUNT_VISIB
        n_gt.append(int(counted.sum()))
        dets = detector.detect(img, threshold=cfg["candidate_threshold"])
        if not dets:
            continue
        lab = label_detections(np.array([d.center_px for d in dets]), box_centers(boxes, w, h), boxes, counted)
        keep = [i for i in range(len(dets)) if lab[i] >= 0]
        for i in keep:
            box = crop_box_from_bbox(dets[i].bbox, n_store, cfg["context"] * STORE_FACTOR,
                                     cfg["min_side"] * STORE_FACTOR)
            crops.append(warp_crop(img, box))
        aux.append(aux_features([dets[i] for i in keep], cfg["size_ref_px"]))
        labels += [int(lab[i]) for i in keep]
        image += [k] * len(keep)
    return {"crops": np.asarray(crops, np.uint8).reshape(-1, n_store, n_store, 3),
            "aux": np.concatenate(aux) if aux else np.zeros((0, 2), np.float32),
            "label": np.asarray(labels, np.int64), "image": np.asarray(image, np.int64),
            "n_gt": np.asarray(n_gt, np.int64)}


def mined(roots: list[str], split: str | None, detector, cfg: dict, cache_dir: Path, obj_id: int | None = None,
          detector_sha256: str | None = None) -> dict:
    """:func:`mine`, cached in ``cache_dir`` under a key of the datasets, detector (its ONNX file's
    sha256, hashed here unless given) and crop settings."""
    from ..datasets.bop import dataset_fingerprint

    # the datasets' contents too: one regenerated in place must be mined again
    key = json.dumps({"roots": [str(Path(r).resolve()) for r in roots], "split": split,
                      "data": [dataset_fingerprint(r, split) for r in roots],
                      "detector": detector_sha256 or hashlib.sha256(Path(detector.onnx_path).read_bytes()).hexdigest(),
                      **{k: cfg[k] for k in ("crop_size", "context", "min_side", "candidate_threshold",
                                             "size_ref_px")}}, sort_keys=True) + ("" if obj_id is None else f"|obj {obj_id}")
    path = Path(cache_dir) / f"mined_{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"
    if path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    data = mine(roots, split, detector, cfg, obj_id=obj_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path.with_suffix(".tmp.npz"), **data)
    path.with_suffix(".tmp.npz").replace(path)
    return data


# -------------------------------------------------------------------------------- network
def _net(width: int = 16):
    import torch
    from torch import nn

    def block(i, o, s):
        return nn.Sequential(nn.Conv2d(i, o, 3, s, 1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True))

    class VerifierNet(nn.Module):
        """32x32 crop -> 4x4 features -> pooled, joined with (score logit, log size) -> logit."""

        def __init__(self):
            super().__init__()
            w = width
            self.features = nn.Sequential(block(3, w, 1), block(w, 2 * w, 2), block(2 * w, 2 * w, 1),
                                          block(2 * w, 4 * w, 2), block(4 * w, 4 * w, 1), block(4 * w, 6 * w, 2))
            self.head = nn.Sequential(nn.Linear(6 * w + 2, 32), nn.ReLU(inplace=True), nn.Linear(32, 1))

        def forward(self, crops, aux):
            f = self.features(crops).mean(dim=(2, 3))
            return self.head(torch.cat([f, aux], dim=1))

    return VerifierNet()


def _augment(crop: np.ndarray, n: int, rng: np.random.Generator, train: bool) -> np.ndarray:
    """Stored crop (S,S,3) -> network crop (n,n,3): centre region, with scale/shift/D4/photometric
    jitter when training."""
    from .data import photometric

    s = crop.shape[0]
    scale = n / (s / STORE_FACTOR)  # network px per stored px
    shift = np.zeros(2)
    if train:
        scale *= float(np.exp(rng.uniform(-0.12, 0.12)))
        shift = rng.uniform(-0.08, 0.08, 2) * n
    c = (s - 1) / 2.0
    A = np.array([[scale, 0.0, (n - 1) / 2.0 + shift[0] - scale * c],
                  [0.0, scale, (n - 1) / 2.0 + shift[1] - scale * c]])
    out = cv2.warpAffine(crop, A, (n, n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if train:
        if rng.random() < 0.5:
            out = out[:, ::-1]
        if rng.random() < 0.5:
            out = out[::-1]
        if rng.random() < 0.5:
            out = out.transpose(1, 0, 2)
        out = photometric(np.ascontiguousarray(out), rng)
    return np.ascontiguousarray(out)


class _Crops:
    def __init__(self, data: dict, cfg: dict, train: bool, seed: int):
        self.data, self.cfg, self.train, self.seed, self.epoch = data, cfg, train, seed, 0

    def __len__(self):
        return len(self.data["label"])

    def __getitem__(self, i):
        import torch

        rng = np.random.default_rng([self.seed, self.epoch, i])
        c = _augment(self.data["crops"][i], self.cfg["crop_size"], rng, self.train)
        x = ((c.astype(np.float32) / 255.0 - self.cfg["mean"]) / self.cfg["std"]).transpose(2, 0, 1)
        aux = self.data["aux"][i].astype(np.float32).copy()
        if self.train:
            aux[0] += np.float32(rng.normal(0.0, 0.2))  # do not lean on the exact detector score
        return torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(aux), torch.tensor(
            float(self.data["label"][i]))


def operating_points(p: np.ndarray, label: np.ndarray, n_gt: int) -> dict:
    """End-to-end recall (over all counted ground truth, also what the detector never proposed),
    precision and F1 per threshold; the best-F1 threshold; average precision of the ranking."""
    res = {}
    for t in THRESHOLDS:
        sel = p >= t
        tp = int((label[sel] == 1).sum())
        r, q = tp / max(n_gt, 1), tp / max(int(sel.sum()), 1)
        res[float(t)] = (r, q, 2 * r * q / max(r + q, 1e-9))
    best = max(res, key=lambda t: (round(res[t][2], 6), -t))
    order = np.argsort(-p)
    hits = label[order] == 1
    prec = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    ap = float((prec * hits).sum() / max(n_gt, 1))
    return {"threshold": best, "recall": res[best][0], "precision": res[best][1], "f1": res[best][2], "ap": ap,
            "max_recall": float((label == 1).sum() / max(n_gt, 1))}


def _predict(net, ds: _Crops, device, batch: int = 512) -> np.ndarray:
    import torch

    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=False)
    net.eval()
    out = []
    with torch.no_grad():
        for x, a, _ in loader:
            out.append(torch.sigmoid(net(x.to(device), a.to(device))).cpu().numpy().reshape(-1))
    net.train()
    return np.concatenate(out) if out else np.zeros(0)


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(ep, [h["loss"] for h in history], marker=".", label="training BCE")
    ax[0].plot(ep, [h["val_loss"] for h in history], marker=".", label="validation BCE")
    ax[0].set_xlabel("epoch"), ax[0].set_yscale("log"), ax[0].legend(), ax[0].set_title("loss")
    for k in ("val_recall", "val_precision", "val_ap"):
        ax[1].plot(ep, [h[k] for h in history], marker=".", label=k)
    ax[1].axhline(0.98, color="grey", ls=":", lw=1)
    ax[1].set_xlabel("epoch"), ax[1].legend(), ax[1].set_title("detector + verifier on validation (best F1)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# (option name, flag) of the settings a resumed run keeps from its last session where the command leaves them out
SETTLED_ON_RESUME = (("epochs", "--epochs"), ("batch", "--batch"), ("lr", "--lr"), ("seed", "--seed"),
                     ("device", "--device"), ("threads", "--threads"), ("split", "--split"), ("val", "--val"),
                     ("val_split", "--val-split"), ("neg_per_pos", "--neg-per-pos"), ("obj_id", "--obj-id"),
                     ("detector", "--detector"))


def _session(args, detector_sha256: str | None = None) -> dict:
    """A session's settings as its checkpoint and config.json record them (``val``: the resolved
    folders, or the hold-out's description; ``detector``: the folder given, None for the shipped one)."""
    out = {name: getattr(args, name, None) for name, _ in SETTLED_ON_RESUME}
    out["val"] = [str(Path(d).resolve()) for d in args.val] if args.val else "10% of the images held out"
    out["val_split"] = args.val_split if args.val else None
    out["detector"] = str(Path(args.detector).resolve()) if args.detector else None
    if detector_sha256 is not None:
        out["detector_sha256"] = detector_sha256
    return out


def _recorded(ck: dict | None, out: Path) -> dict | None:
    """The settings of the run a checkpoint continues: its last session's (config.json for a
    checkpoint from before they were kept in it), or None for a new run."""
    if ck is None:
        return None
    rec = ck.get("session")
    return dict(rec) if isinstance(rec, dict) else read_run_config(out / "config.json")


def train_verifier(args) -> int:
    """Mine (cached) and train (or resume) a verifier run; returns 0."""
    torch = require_torch()
    from tqdm import tqdm

    from .detector import Detector

    out = Path(args.out)
    last = out / "last.pt"
    if last.exists() and not args.resume:
        raise TrocarposeError(f"{out}: already holds a run (use --resume to continue it, or another --out)")
    if args.resume and not last.exists():
        raise TrocarposeError(f"{last}: no checkpoint to resume from")
    ck = read_checkpoint(last) if args.resume else None
    if ck is not None and ck.get("kind") != "verifier":
        raise TrocarposeError(f"{last}: not a verifier checkpoint (kind={ck.get('kind')!r})")
    typed = argparse.Namespace(**vars(args))
    args = argparse.Namespace(**vars(args))  # (the caller's namespace stays as it was parsed)
    recorded = _recorded(ck, out)
    if ck is not None and recorded is None:
        no_record_note("train verifier", out / "config.json")
    settleable = None if recorded is None else {k: v for k, v in recorded.items()
                                                if k != "val" or isinstance(v, list)}  # (not the hold-out's text)
    kept = settle_resumed(args, settleable, SETTLED_ON_RESUME, "train verifier", tied={"val_split": "val"})
    check_kept(args, kept)
    now = _session(args)
    for line in changed_lines(recorded or {}, now, SETTLED_ON_RESUME):  # (typed: the left-out ones are the run's)
        print(f"warning: resuming with {line}", file=sys.stderr)
    if ck is not None and was_typed(typed.candidate_threshold) \
            and typed.candidate_threshold != ck["config"].get("candidate_threshold"):
        print(f"warning: --candidate-threshold {typed.candidate_threshold:g} ignored: the run's candidates were mined "
              f"at {ck['config'].get('candidate_threshold'):g} (another needs a new run)", file=sys.stderr)
    if args.epochs < 1 or args.batch < 1:
        raise TrocarposeError(f"--epochs and --batch must be >= 1, got {args.epochs} and {args.batch}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise TrocarposeError("--device cuda: no CUDA device available to PyTorch")
    for d in list(args.data) + list(args.val or []):
        if not Path(d).is_dir():
            raise TrocarposeError(f"{d}: dataset folder not found")
    torch.set_num_threads(max(1, int(args.threads)))
    device = torch.device(args.device)
    detector = Detector.from_dir(args.detector, threads=int(args.threads), verify=False)
    det_sha = hashlib.sha256(Path(detector.onnx_path).read_bytes()).hexdigest()
    if recorded and recorded.get("detector_sha256") not in (None, det_sha):
        print(f"warning: resuming with another detector ({detector.onnx_path}, sha256 {det_sha[:12]}) than the run's "
              f"(sha256 {str(recorded['detector_sha256'])[:12]}): its candidates are mined anew, and the verifier "
              "learns that detector's look-alikes from here on", file=sys.stderr)
    cfg = dict(ck["config"]) if ck is not None else {**DEFAULTS, "candidate_threshold": float(args.candidate_threshold),
                                                     "width": 16}
    if args.val:  # the threshold and best.pt would be chosen on training images
        from ..datasets.bop import same_origin, shared_images

        same = shared_images(args.data, args.split, args.val, args.val_split)
        if same:
            raise TrocarposeError(f"--val: {len(same)} of its images are training images too (e.g. {same[0]}); "
                                  "validate on other images")
        why = same_origin(args.data, args.split, args.val, args.val_split)
        if why:
            raise TrocarposeError(f"--val: {why}")
    out.mkdir(parents=True, exist_ok=True)
    obj_id = getattr(args, "obj_id", None)
    train = mined(args.data, args.split, detector, cfg, out / "cache", obj_id, det_sha)
    if len(train["label"]) == 0:  # nothing to split or learn from; said before any indexing
        raise TrocarposeError(f"{', '.join(map(str, args.data))}: the detector found no candidate at or above "
                              f"--candidate-threshold {cfg['candidate_threshold']:g}; give a lower one, or a "
                              "better trained --detector")
    if args.val:
        val = mined(args.val, args.val_split, detector, cfg, out / "cache", obj_id, det_sha)
    else:  # hold out 10 % of the images (all their candidates)
        img_ids = np.unique(train["image"])
        held = set(np.random.default_rng(args.seed).permutation(img_ids)[: max(1, len(img_ids) // 10)].tolist())
        sel = np.array([i in held for i in train["image"]], dtype=bool)
        n_gt_val = int(sum(train["n_gt"][i] for i in held))
        val = {k: v[sel] for k, v in train.items() if k != "n_gt"} | {"n_gt": np.array([n_gt_val])}
        train = {k: v[~sel] for k, v in train.items() if k != "n_gt"} | {"n_gt": train["n_gt"]}
    n_pos, n_neg = int((train["label"] == 1).sum()), int((train["label"] == 0).sum())
    if n_pos == 0 or n_neg == 0:
        raise TrocarposeError(f"{', '.join(map(str, args.data))}: mining gave {n_pos} positive and {n_neg} negative candidates; "
                              "both are needed (more images, or a lower --candidate-threshold)")
    run_cfg = {"kind": "verifier", **cfg, "detector_onnx": str(detector.onnx_path), "detector_sha256": det_sha,
               "data": [str(Path(d).resolve()) for d in args.data], "split": args.split,
               "val": [str(Path(d).resolve()) for d in args.val] if args.val else "10% of the images held out",
               "n_train": {"positive": n_pos, "negative": n_neg},
               "n_val": {"positive": int((val["label"] == 1).sum()), "negative": int((val["label"] == 0).sum()),
                         "ground_truth": int(val["n_gt"].sum())},
               **_session(args, det_sha), "command": " ".join(["trocarpose"] + sys.argv[1:])}

    torch.manual_seed(args.seed)
    net = _net(int(cfg.get("width", 16))).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    history, start, best_f1, step = [], 0, -1.0, 0
    if ck is not None:
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        history, start, best_f1, step = list(ck["history"]), int(ck["epoch"]), float(ck["best_f1"]), int(ck["step"])
        print(f"resuming {out} after epoch {start}", file=sys.stderr)
        if recorded and any(k in recorded and recorded[k] != now[k] for k in ("val", "val_split")):
            best_f1 = -1.0  # an F1 on other validation candidates is no bar to beat
            print("train verifier: the validation data changed: best.pt is chosen afresh from this epoch on",
                  file=sys.stderr)
    ds_train, ds_val = _Crops(train, cfg, True, args.seed), _Crops(val, cfg, False, args.seed)
    pos_idx, neg_idx = np.flatnonzero(train["label"] == 1), np.flatnonzero(train["label"] == 0)
    # Each epoch: every positive and a fresh random draw of at most --neg-per-pos negatives per
    # positive (candidates are ~10:1 negative); positives are weighted so both classes count alike.
    n_neg_epoch = int(min(n_neg, max(1.0, float(args.neg_per_pos)) * n_pos))
    if n_pos + n_neg_epoch < args.batch:  # full batches only (batch norm), so an epoch would have no step
        raise TrocarposeError(f"{', '.join(map(str, args.data))}: mining gave {n_pos} positive and {n_neg} negative candidates, "
                              f"{n_pos + n_neg_epoch} per epoch, fewer than --batch {args.batch}; use more images "
                              "or a smaller --batch")
    (out / "config.json").write_text(json.dumps(run_cfg, indent=2) + "\n")  # (a refused session leaves it as it was)
    steps = max(1, (n_pos + n_neg_epoch) // args.batch)
    total = steps * args.epochs
    pos_weight = torch.tensor([n_neg_epoch / n_pos], device=device)
    print(f"verifier: {sum(p.numel() for p in net.parameters())} parameters; {n_pos} positive / {n_neg} negative "
          f"training candidates ({n_neg_epoch} negatives drawn per epoch); {steps} steps of {args.batch} per epoch "
          f"on {device}", file=sys.stderr)
    for epoch in range(start, args.epochs):
        t0 = time.time()
        ds_train.epoch = epoch
        rng = np.random.default_rng([args.seed, epoch])
        order = np.concatenate([pos_idx, rng.choice(neg_idx, n_neg_epoch, replace=False)])
        order = rng.permutation(order)[: steps * args.batch].tolist()
        loader = torch.utils.data.DataLoader(ds_train, batch_size=args.batch, drop_last=True, num_workers=args.workers,
                                             sampler=order)
        tot, n, lr = 0.0, 0, args.lr
        bar = tqdm(loader, desc=f"verifier epoch {epoch + 1}/{args.epochs}", total=steps, file=sys.stderr,
                   dynamic_ncols=True, disable=no_progress())
        for x, a, y in bar:
            warm = min(200, steps)
            lr = args.lr * ((step + 1) / warm if step < warm else
                            0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm)))))
            for gp in opt.param_groups:
                gp["lr"] = lr
            logit = net(x.to(device), a.to(device)).reshape(-1)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, y.to(device), pos_weight=pos_weight)
            if not torch.isfinite(loss):
                raise TrocarposeError(f"step {step}: loss became {loss.item()}: training diverged (lower --lr)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            tot, n = tot + float(loss.detach()), n + 1
            bar.set_postfix(loss=f"{tot / n:.4f}", lr=f"{lr:.1e}")
        bar.close()
        p = _predict(net, ds_val, device)
        yv = val["label"].astype(float)
        pv = np.clip(p, 1e-6, 1 - 1e-6)
        val_loss = float(-np.mean(yv * np.log(pv) + (1 - yv) * np.log(1 - pv)))
        op = operating_points(p, val["label"], int(val["n_gt"].sum()))
        row = {"epoch": epoch + 1, "loss": tot / max(n, 1), "val_loss": val_loss, "val_ap": op["ap"],
               "val_recall": op["recall"], "val_precision": op["precision"], "val_f1": op["f1"],
               "val_threshold": op["threshold"], "val_max_recall": op["max_recall"], "lr": lr,
               "time_s": time.time() - t0}
        history.append(row)
        with open(out / "metrics.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            w.writeheader()
            w.writerows(history)
        _plot(history, out / "training.png")
        state = {"kind": "verifier", "epoch": epoch + 1, "model": net.state_dict(), "optimizer": opt.state_dict(),
                 "config": cfg, "history": history, "best_f1": max(best_f1, op["f1"]), "step": step,
                 "session": _session(args, det_sha),
                 "threshold": op["threshold"], "detector_sha256": det_sha}
        if op["f1"] > best_f1:
            best_f1 = op["f1"]
            torch.save(state, out / "best.tmp")
            (out / "best.tmp").replace(out / "best.pt")  # never a half-written best.pt
        torch.save(state, out / "last.tmp")
        (out / "last.tmp").replace(last)
        print(f"epoch {epoch + 1}: loss {row['loss']:.4f} | val recall {op['recall']:.4f} precision "
              f"{op['precision']:.4f} @ {op['threshold']:.2f} (AP {op['ap']:.4f}, candidates reach "
              f"{op['max_recall']:.4f}) ({row['time_s']:.0f} s)", file=sys.stderr, flush=True)
    return 0


# -------------------------------------------------------------------------------- export
def export_verifier(rundir: str | Path, out: str | Path, checkpoint: str | Path | None = None,
                    threshold: float | None = None) -> Path:
    """RUNDIR/best.pt (else last.pt) -> OUT.onnx (inputs "crops", "aux"; output "logit") + OUT.json."""
    import onnxruntime as ort
    import torch

    from .export import load_checkpoint

    rundir, out = Path(rundir), Path(out)
    ck_path, ck = load_checkpoint(rundir, checkpoint, "verifier")
    cfg = ck["config"]
    net = _net(int(cfg.get("width", 16)))
    net.load_state_dict(ck["model"])
    net.eval()
    n = int(cfg["crop_size"])
    g = torch.Generator().manual_seed(0)
    x, a = torch.randn(3, 3, n, n, generator=g), torch.randn(3, 2, generator=g)
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(torch, net, (x, a), out, input_names=["crops", "aux"], output_names=["logit"],
                dynamic_axes={"crops": {0: "batch"}, "aux": {0: "batch"}, "logit": {0: "batch"}})
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref = net(x, a).numpy()
    err = float(np.abs(sess.run(None, {"crops": x.numpy(), "aux": a.numpy()})[0] - ref).max())
    if err > 1e-4:
        raise TrocarposeError(f"{out}: ONNX Runtime differs from PyTorch by {err:.2e} (> 1e-4)")
    last = ck.get("history", [{}])[-1]
    run_cfg = json.loads((rundir / "config.json").read_text()) if (rundir / "config.json").exists() else {}
    config = {"kind": "verifier", "onnx": out.name, "onnx_sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
              **{k: cfg[k] for k in ("crop_size", "context", "min_side", "mean", "std", "candidate_threshold",
                                     "size_ref_px")},
              "threshold": float(threshold if threshold is not None else ck.get("threshold", 0.5)),
              "channel_order": "BGR",
              "input": {"crops": "BGR crop around the box centre, side context x long box side (>= min_side), "
                                 "resized to crop_size, (x/255 - mean)/std, NCHW float32",
                        "aux": "(logit of the detector score, log(long box side / size_ref_px))"},
              "detector_sha256": ck.get("detector_sha256"), "parity_max_abs_err": err,
              "checkpoint": {"path": str(ck_path), "epoch": int(ck.get("epoch", 0))},
              "validation": {k: last.get(k) for k in ("val_recall", "val_precision", "val_f1", "val_threshold",
                                                      "val_ap", "val_max_recall")},
              "training": {k: run_cfg.get(k) for k in ("data", "split", "val", "n_train", "n_val", "epochs", "batch",
                                                       "lr", "seed", "device", "threads", "command")}}
    out.with_suffix(".json").write_text(json.dumps(config, indent=2) + "\n")
    print(f"exported {out.name} ({out.stat().st_size / 1e6:.2f} MB, parity {err:.1e}) and {out.with_suffix('.json').name}",
          file=sys.stderr)
    return out
