"""``trocarpose train pose``: train the SC6D-style pose network (PyTorch, CPU or CUDA), resumable.

RUNDIR holds config.json ("kind": "pose"; without --val its "holdout": the crops held out for
validation, which a resumed run keeps), last.pt / best.pt checkpoints (every epoch; loaded with
``torch.load(weights_only=True)``), metrics.csv (one row per epoch; "minutes": training time
summed over all sessions) and metrics.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..cli.options import BATCH, FRACTION, NONNEGATIVE, NONNEGATIVE_INT, POSITIVE, THREADS, bounded
from ..cli.resume import changed_lines, check_kept, no_record_note, read_run_config, settle_resumed, was_typed
from ..cli.resume import left_out as _lo
from ..detect.export import read_checkpoint
from ..errors import TrocarposeError, no_progress, require_torch
from .data import SCALE_JITTER, SHIFT_JITTER

DEFAULTS = dict(crop_size=64, context=2.0, min_side=24.0, emb_dim=64, widths=[16, 32, 64, 96],
                codebook="s2", codebook_spacing=2.25, codebook_cap="auto", temperature=0.07, pos_radius=1.5)


MAX_CODEBOOK = 200_000  # entries; the shipped S² codebook has 4359
VAL_FRACTION = bounded(float, 0.0, 1.0, lo_open=True, hi_open=True)
CONTEXT = bounded(float, 1.0, 8.0)  # crop side / box side: below 1 the crop cuts the trocar, above 8 it is mostly background
SO3_SPACING = 3.5  # deg: the default so3 book (~170k entries); 2.25° would need 640k, over MAX_CODEBOOK
SPACING = bounded(float, 0.5, 30.0)  # codebook spacing [deg]: at 0.5° an S² cap already holds ~90k entries


def _crop_size(text: str) -> int:
    """--crop-size: a multiple of 16 px (the pose head flattens a crop_size / 16 grid)."""
    v = bounded(int, 16)(text)
    if v % 16:
        raise argparse.ArgumentTypeError(f"must be a multiple of 16 px, got {text!r}")
    return v


def _cap(text: str):
    """--codebook-cap: 'auto' or a half-angle in (0, 180] degrees."""
    if text == "auto":
        return text
    try:
        return bounded(float, 0.0, 180.0, lo_open=True)(text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"'auto' or a half-angle in degrees: {exc}") from None


_crop_size.__name__ = "crop size"
_cap.__name__ = "cap"


def add_train_args(p: argparse.ArgumentParser) -> None:
    """The pose trainer's options (the shared --data/--out/--epochs/... come from the CLI)."""
    p.add_argument("--batch", type=BATCH, default=_lo(96), help="batch size (default 96: InfoNCE wants many samples)")
    p.add_argument("--val", action="append", default=None, metavar="DIR",
                   help="validation BOP dataset(s) (default: --val-fraction of the training crops)")
    p.add_argument("--no-val", dest="val", action="store_const", const=[],
                   help="validate on --val-fraction of the --data crops (a resumed run that validated on --val "
                   "keeps it unless told)")
    p.add_argument("--val-split", default=None, help="split of the --val datasets (default: the only/first one)")
    p.add_argument("--val-fraction", type=VAL_FRACTION, default=_lo(0.05),
                   help="held-out fraction without --val (default 0.05; a resumed run keeps the crops it held out)")
    p.add_argument("--split", default=_lo("train"), help="split of the --data datasets (default: train)")
    p.add_argument("--lr", type=POSITIVE, default=_lo(2e-3), help="peak AdamW learning rate (default 2e-3)")
    p.add_argument("--crop-size", type=_crop_size, default=DEFAULTS["crop_size"], help="network crop size [px] (default 64)")
    p.add_argument("--context", type=CONTEXT, default=DEFAULTS["context"],
                   help="crop side / detection box long side (default 2.0)")
    p.add_argument("--codebook", choices=["s2", "so3"], default="s2",
                   help="s2: axis directions (symmetric trocar, default); so3: full rotations (any CAD model)")
    p.add_argument("--codebook-spacing", type=SPACING, default=None,
                   help=f"target codebook spacing [deg] (default {DEFAULTS['codebook_spacing']:g} for s2, "
                        f"{SO3_SPACING:g} for so3: about 170k entries)")
    p.add_argument("--codebook-size", type=NONNEGATIVE_INT, default=0, help="codebook entries (default: from the spacing)")
    p.add_argument("--codebook-cap", default="auto", type=_cap,
                   help="s2 cap half-angle around the camera-facing pole [deg], or 'auto' from the data")
    p.add_argument("--emb-dim", type=bounded(int, 1, 4096), default=DEFAULTS["emb_dim"], help="rotation embedding size (default 64)")
    p.add_argument("--temperature", type=POSITIVE, default=DEFAULTS["temperature"], help="InfoNCE temperature")
    p.add_argument("--pos-radius", type=POSITIVE, default=DEFAULTS["pos_radius"],
                   help="InfoNCE positives: entries within this many codebook spacings (default 1.5)")
    p.add_argument("--min-visib", type=FRACTION, default=_lo(0.3), help="skip instances less visible than this")
    p.add_argument("--partial-weight", type=POSITIVE, default=_lo(1.0),
                   help="draw partly visible instances (visib_fract < --partial-below) this many times as often "
                        "(default 1: uniform; 3 was tried in pose stage 8 without gain, pose_card.md)")
    p.add_argument("--partial-below", type=FRACTION, default=_lo(0.7),
                   help="visible fraction under which --partial-weight applies (default 0.7)")
    p.add_argument("--shift-jitter", type=NONNEGATIVE, default=_lo(SHIFT_JITTER),
                   help=f"crop-centre jitter: uniform within +-this fraction of the box's long side (default {SHIFT_JITTER})")
    p.add_argument("--scale-jitter", type=NONNEGATIVE, default=_lo(SCALE_JITTER),
                   help=f"crop-side jitter: uniform in log within +-this (default {SCALE_JITTER}, i.e. x0.78-1.28)")
    p.add_argument("--wide-jitter", type=FRACTION, default=_lo(0.0),
                   help="fraction of crops jittered like the detector's worst boxes (+-0.3 of the box, x0.61-1.65) "
                        "instead of --shift/--scale-jitter (default 0)")
    p.add_argument("--cache-dir", default=None, help="crop-cache folder (default RUNDIR/cache)")
    p.add_argument("--threads", type=THREADS, default=_lo(2), help="CPU threads for torch (default 2)")
    p.add_argument("--steps-per-epoch", type=NONNEGATIVE_INT, default=_lo(0), help="batches per epoch (default: one pass)")
    p.add_argument("--max-minutes", type=NONNEGATIVE, default=_lo(0.0),
                   help="stop after the epoch that crosses this wall time of this session (0: no limit); resume "
                        "later. It also paces the learning rate and the positives' curriculum by the clock, so "
                        "such a run is not bitwise reproducible")


def partial_sampling_weights(visib: np.ndarray, weight: float, below: float) -> np.ndarray:
    """(n,) float64 sampling weights: ``weight`` for instances with visib_fract < ``below``, else 1.

    Partly visible trocars (< 0.7) are 7 % of the training crops but a quarter of the acceptance
    set's axis-error sum, so drawing them more often spends more of a CPU-bound epoch where the
    errors are.
    """
    if not (np.isfinite(weight) and weight > 0.0):
        raise TrocarposeError(f"--partial-weight must be a positive number (got {weight:g})")
    if not 0.0 < below <= 1.0:
        raise TrocarposeError(f"--partial-below must be in (0, 1] (got {below:g})")
    visib = np.asarray(visib, float)
    return np.where(visib < below, float(weight), 1.0)


def _arg(args, name, default=None):
    v = getattr(args, name, None)
    return default if v is None else v


def split_holdout(ids: list[str], fraction: float, seed: int,
                  kept: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(validation, training) crop indices of a run without --val; ``ids``: the crops' names
    (:func:`trocarpose.pose.data.crop_ids`).

    ``kept``: the names a resumed run held out: those crops validate again and every other one
    trains (a dataset or images added later entirely).  Without it, ``fraction`` of the crops is
    drawn from ``seed`` (as runs always drew it).  Every copy of a held-out name validates, so a
    dataset given twice in --data does not train on its own validation crops.
    """
    if kept is None:
        perm = np.random.default_rng(seed).permutation(len(ids))
        kept = [ids[i] for i in perm[: max(1, int(round(len(perm) * fraction)))]]
    names = set(kept)
    is_val = np.fromiter((k in names for k in ids), bool, len(ids))
    return np.flatnonzero(is_val), np.flatnonzero(~is_val)


def _stored_holdout(config_path: Path) -> list[str] | None:
    """The crop names a run held out (config.json "holdout"); None when it stored none (a run from
    before the hold-out was kept, or one validated on --val) or config.json cannot be read."""
    try:
        kept = json.loads(config_path.read_text()).get("holdout")
    except (OSError, ValueError, AttributeError):
        return None
    return kept if isinstance(kept, list) and kept and all(isinstance(k, str) for k in kept) else None


# Settings a resumed run keeps from its checkpoint whatever the command says (the network and its
# codebook), with their command-line defaults: a value typed that differs from both is ignored.
KEPT_ON_RESUME = (("crop_size", "--crop-size", DEFAULTS["crop_size"]), ("context", "--context", DEFAULTS["context"]),
                  ("emb_dim", "--emb-dim", DEFAULTS["emb_dim"]), ("temperature", "--temperature", DEFAULTS["temperature"]),
                  ("pos_radius", "--pos-radius", DEFAULTS["pos_radius"]), ("codebook", "--codebook", "s2"),
                  ("codebook_spacing", "--codebook-spacing", None), ("codebook_size", "--codebook-size", 0))
# Settings a stage may change: typed, a resumed session follows them and says so; left out, it
# keeps the run's own (SETTLED_ON_RESUME)
FOLLOWED_ON_RESUME = (("seed", "--seed"), ("lr", "--lr"), ("batch", "--batch"), ("steps_per_epoch", "--steps-per-epoch"),
                      ("threads", "--threads"), ("device", "--device"), ("epochs", "--epochs"),
                      ("shift_jitter", "--shift-jitter"), ("scale_jitter", "--scale-jitter"),
                      ("wide_jitter", "--wide-jitter"), ("min_visib", "--min-visib"),
                      ("partial_weight", "--partial-weight"), ("partial_below", "--partial-below"),
                      ("data", "--data"), ("val", "--val"), ("obj_id", "--obj-id"), ("max_minutes", "--max-minutes"))


SETTLED_ON_RESUME = tuple(o for o in FOLLOWED_ON_RESUME if o[0] != "data") + (
    ("val_split", "--val-split"), ("split", "--split"))


def _changed_pose_settings(before: dict, now: dict, args) -> list[str]:
    """What a resumed pose run changes against its last session (``before``: its config.json, or
    the checkpoint's config), one line each: nothing may change unsaid."""
    out = []
    for key, flag, default in KEPT_ON_RESUME:
        typed = getattr(args, key, None)
        if typed is not None and typed != default and typed != now.get(key):
            out.append(f"{flag} {typed} ignored: the network keeps {now.get(key)} (a new one needs a new run)")
    return out + changed_lines(before, now, FOLLOWED_ON_RESUME)


def _earlier_minutes(ckpt: dict) -> float:
    """Training minutes of a run's earlier sessions.  A checkpoint from before they were stored
    continues from its last metrics row's "minutes" (its history is the CSV; that row counted
    only its own session, all that is known), else from 0."""
    v = ckpt.get("minutes")
    if v is None:
        rows = ckpt.get("history") or []
        v = rows[-1].get("minutes") if rows and isinstance(rows[-1], dict) else None
    try:
        v = float(v)
    except (TypeError, ValueError):
        return 0.0
    return v if math.isfinite(v) and v > 0.0 else 0.0


# --------------------------------------------------------------------------------------------
def _codebook(cfg: dict):
    from .codebook import build_codebook, codebook_inputs, neighbor_table

    entries = build_codebook(cfg["codebook"], cfg["codebook_size"], float(cfg["codebook_cap_deg"]), cfg["pole"])
    return entries, codebook_inputs(cfg["codebook"], entries), neighbor_table(cfg["codebook"], entries, 16)


def _spacing_arg(args, kind: str) -> float:
    """--codebook-spacing [deg], or the default of the codebook kind."""
    v = _arg(args, "codebook_spacing", None)
    return float(v) if v is not None else (SO3_SPACING if kind == "so3" else float(DEFAULTS["codebook_spacing"]))


def _codebook_entries(kind: str, spacing_deg_: float, cap_deg: float, size: int = 0) -> int:
    """Codebook entries for --codebook KIND at this spacing [deg] and S² cap [deg] (or --codebook-size
    when > 0); a TrocarposeError naming the option when over MAX_CODEBOOK."""
    from .codebook import n_for_spacing

    if size > 0:
        n = size
    elif kind == "s2":
        n = n_for_spacing(spacing_deg_, cap_deg)
    else:  # Super-Fibonacci's mean nearest-neighbour geodesic ≈ 0.79 (8π²/n)^(1/3) rad (measured, 0.71-0.89 for n 2k-170k)
        n = int(0.79**3 * 8 * math.pi**2 / np.radians(spacing_deg_) ** 3)
    if n > MAX_CODEBOOK:  # the neighbour table and the similarity matrix grow with n: fail now, not at 100 GiB
        why = f"--codebook-size {n}" if size > 0 else f"--codebook {kind} with spacing {spacing_deg_:g}° means {n} entries"
        raise TrocarposeError(f"{why} (at most {MAX_CODEBOOK}); use a coarser --codebook-spacing or a smaller "
                              "--codebook-size")
    return n


def _auto_cap(cache, ray_fn) -> tuple[list[float], float]:
    """Pole (±z) and cap half-angle covering every training axis in the allocentric frame (+8°)."""
    from ..camera import Camera
    from .allocentric import ego_to_allo_axis

    a = cache.arrays
    allo = []
    for i in range(len(cache)):
        bx, by, bw, bh = a["bbox"][i]
        cam = Camera(K=a["K"][i], width=int(a["size"][i][0]), height=int(a["size"][i][1]))
        allo.append(ego_to_allo_axis(a["R"][i][:, 2], ray_fn(cam, np.array([bx + bw / 2, by + bh / 2]))))
    allo = np.asarray(allo)
    pole = np.array([0.0, 0.0, -1.0 if allo[:, 2].mean() < 0 else 1.0])
    ang = np.degrees(np.arccos(np.clip(allo @ pole, -1, 1)))
    return pole.tolist(), float(min(180.0, np.ceil(ang.max() + 8.0)))


def _lr_at(step: int, total: int, peak: float, warmup: int = 200, time_frac: float = 0.0) -> float:
    """Linear warm-up, then cosine decay to 3 % of ``peak``.  Progress is the larger of the step
    fraction and ``time_frac`` (this session's elapsed time / --max-minutes, the session's budget:
    not the run's cumulative minutes), so a time-limited session still anneals."""
    if step < warmup:
        return peak * (step + 1) / warmup
    p = min(1.0, max((step - warmup) / max(1, total - warmup), time_frac))
    return peak * (0.03 + 0.97 * 0.5 * (1.0 + math.cos(math.pi * p)))


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for k in ("loss", "loss_rot", "loss_mask", "loss_trans", "loss_axis"):
        ax[0].plot(ep, [h[k] for h in history], label=k)
    ax[0].set_yscale("log"), ax[0].set_xlabel("epoch"), ax[0].legend(), ax[0].set_title("training loss")
    ax[1].plot(ep, [h["val_axis_mean"] for h in history], label="mean axis error [deg]")
    ax[1].plot(ep, [h["val_axis_median"] for h in history], label="median [deg]")
    ax[1].plot(ep, [h["val_axis_reg_mean"] for h in history], ":", label="aux. regression mean [deg]")
    ax2 = ax[1].twinx()
    ax2.plot(ep, [h["val_lt5"] for h in history], "g--", label="<5°")
    ax2.plot(ep, [h["val_lt10"] for h in history], "r--", label="<10°")
    ax2.set_ylim(0, 1)
    ax[1].set_xlabel("epoch"), ax[1].legend(loc="upper left"), ax2.legend(loc="upper right"), ax[1].set_title("val axis")
    for k in ("x", "y", "z"):
        ax[2].plot(ep, [h[f"val_t{k}"] for h in history], label=f"|{k}| [mm]")
    ax[2].set_xlabel("epoch"), ax[2].legend(), ax[2].set_title("val translation (mean abs)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _write_csv(history: list[dict], path: Path) -> None:
    keys = list(dict.fromkeys(k for h in history for k in h))  # every column any epoch had, in order
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for h in history:
            w.writerow(h)


def evaluate_batches(net, mlp, loader, cfg: dict, code_inputs, neighbors, entries, device, sym=None) -> dict:
    """Validation: axis error [deg] through the codebook, translation error [mm] (no refinement)."""
    import torch

    from ..camera import Camera
    from ..geometry import rotation_error_deg
    from ..geometry.symmetry import nearest_truth, symmetry_from_info
    from .allocentric import allo_to_ego_axis
    from .codebook import CodebookMatcher
    from .crop import CropBox
    from .translation import decode_translation

    if sym is None:  # (the run's, parsed once by train_pose)
        sym = symmetry_from_info(cfg.get("symmetry"), "the run's config: symmetry")
    readings = _readings(sym, cfg["codebook"])
    net.eval()
    with torch.no_grad():
        code = mlp(torch.as_tensor(code_inputs, dtype=torch.float32, device=device)).cpu().numpy()
        matcher = CodebookMatcher(cfg["codebook"], entries, code, neighbors,
                                  refine_temperature=cfg["refine_temperature"],
                                  spacing_deg=cfg.get("codebook_spacing_measured"), symmetry=sym)
        errs, spreads, terr, ious, errs_reg, rot = [], [], [], [], [], []
        for b in loader:
            mask, emb, delta, axis_reg = net(b["x"].to(device))
            emb, delta = emb.cpu().numpy(), delta.cpu().numpy().astype(float)
            axis_reg = axis_reg.cpu().numpy().astype(float)
            pm = torch.sigmoid(mask).cpu().numpy()
            gt = b["mask"].numpy()
            inter = (pm * gt).sum(axis=(2, 3))
            ious.append(inter / np.maximum(pm.sum(axis=(2, 3)) + gt.sum(axis=(2, 3)) - inter, 1e-6))
            for j in range(len(emb)):
                m = matcher.match(emb[j])
                axis_allo = m.orientation if cfg["codebook"] == "s2" else m.orientation[:, 2]
                ray = b["ray"][j].numpy()
                axis = allo_to_ego_axis(axis_allo, ray)
                ar = allo_to_ego_axis(axis_reg[j], ray)
                ae, Ra = b["axis_ego"][j].numpy(), b["R"][j].numpy().reshape(3, 3).astype(float)
                errs.append(nearest_axis_error_deg(axis, ae, Ra, ray, readings))
                errs_reg.append(nearest_axis_error_deg(ar, ae, Ra, ray, readings))
                if cfg["codebook"] == "so3":  # what an so3 model reads out: the whole rotation
                    Rg = nearest_truth(Ra, np.zeros(3), sym, rotation=m.orientation)[0]
                    rot.append(float(rotation_error_deg(Rg, m.orientation)))
                spreads.append(m.spread_deg)
                cu, cv, side = b["box"][j].numpy()
                w, h = b["size"][j].numpy()
                cam = Camera(K=b["K"][j].numpy().reshape(3, 3), width=int(w), height=int(h))
                t = decode_translation(delta[j], cam, CropBox(cu, cv, side, cfg["crop_size"]), cfg["dz0"])
                terr.append(np.abs(t - b["t_anchor"][j].numpy()))  # the point learnt (the origin, for the trocar)
    net.train()
    errs, spreads, terr = np.asarray(errs), np.asarray(spreads), np.asarray(terr)
    ious = np.concatenate(ious)
    ratio = errs / np.maximum(spreads, 1e-3)
    return {
        "val_axis_mean": float(errs.mean()), "val_axis_median": float(np.median(errs)),
        "val_axis_reg_mean": float(np.mean(errs_reg)),
        "val_lt5": float((errs < 5).mean()), "val_lt10": float((errs < 10).mean()),
        "val_tx": float(terr[:, 0].mean()), "val_ty": float(terr[:, 1].mean()), "val_tz": float(terr[:, 2].mean()),
        "val_mask_iou_visib": float(ious[:, 0].mean()), "val_mask_iou_full": float(ious[:, 1].mean()),
        # Calibration: the factor that makes spread·c cover 68 % of the true errors (≈ 1 sigma).
        "uncertainty_scale": float(np.quantile(ratio, 0.68)),
        **({"val_rotation_mean": float(np.mean(rot))} if rot else {}),
    }


def _no_crops(data: list[str], split: str, min_visib: float) -> None:
    """Raise the reason the datasets give no crop: no scene_gt_info.json (no visible fractions,
    no boxes), or no instance visible enough with masks."""
    for d in data:
        base = Path(d) / split if (Path(d) / split).is_dir() else Path(d)
        scenes = [q for q in sorted(base.iterdir()) if (q / "scene_gt.json").is_file()] if base.is_dir() else []
        missing = [q for q in scenes if not (q / "scene_gt_info.json").is_file()]
        if missing:
            raise TrocarposeError(f"{missing[0] / 'scene_gt_info.json'}: not found (pose training needs each "
                                  "instance's boxes and visible fraction; the BOP toolkit's calc_gt_info.py writes it)")
    raise TrocarposeError(f"{', '.join(data)}: no instance with visib_fract >= {min_visib:g} and masks in "
                          f"split '{split}'")


def _stated_symmetry(sets: list[tuple[str, str | None]], obj_id: int | None = None):
    """(first dataset, the symmetry its models_info.json states for the trocar: ``obj_id``, or the
    only object) for the (folder, split) pairs a run trains and validates on, the same for every
    one; (None, None) where none states one."""
    from ..datasets.bop import stated_symmetry
    from ..geometry.symmetry import describe, same_symmetry

    known = [(d, s) for d, split in sets if (s := stated_symmetry(d, split, obj_id)) is not None]
    for d, s in known[1:]:
        a = known[0][1]
        if not same_symmetry(s, a):
            raise TrocarposeError(f"{d}: its models_info.json states another symmetry ({describe(s)}) than "
                                  f"{known[0][0]}'s ({describe(a)}): a pose network learns one object")
    return known[0] if known else (None, None)


def _training_symmetry(stated: tuple, cfg: dict, out: Path, resumed: bool = False):
    """The object's symmetry for this run, kept as ``cfg["symmetry"]`` (models_info.json's keys):
    the data's (:func:`_stated_symmetry`), which must be the resumed run's own.  Says where the
    codebook cannot read out what the symmetry leaves, or reads what it hides."""
    from ..geometry.symmetry import (NONE, anchor_point, axis_only_ignored, describe, readings, same_symmetry,
                                     symmetry_from_info)

    where, sym = stated
    if "symmetry" in cfg:  # a resumed run keeps its own (older runs have none: taken from the data)
        own = symmetry_from_info(cfg["symmetry"], f"{out / 'config.json'}: symmetry")
        if sym is not None and not same_symmetry(sym, own):
            raise TrocarposeError(f"{where}: its models_info.json states another symmetry ({describe(sym)}) than "
                                  f"the run in {out} was trained with ({describe(own)}): a pose network learns one "
                                  "object")
        sym = own
    sym = sym if sym is not None else NONE
    if "symmetry" not in cfg and sym.discrete:  # (a resumed run keeps the point it learns positions at)
        try:
            anchor = anchor_point(sym)
        except TrocarposeError as exc:
            raise TrocarposeError(f"{where}: models_info.json: {exc}") from None
        if cfg["codebook"] == "s2":  # an axis without its roll can carry a point on the axis only
            anchor = np.array([0.0, 0.0, anchor[2]]) if len(readings(sym, "s2")) > 1 else np.zeros(3)
        if np.any(anchor != 0) and not resumed:
            cfg["position_anchor_mm"] = [float(v) for v in anchor]
        elif np.any(anchor != 0):
            print(f"train pose: {where}: the object's poses all keep {[float(v) for v in anchor]} mm in place, but "
                  "this run began before positions were learnt there: it goes on learning them at the origin",
                  file=sys.stderr)
    cfg["symmetry"] = sym.to_json()
    if where is not None and cfg["codebook"] == "s2" and not sym.continuous_z:
        print(f"train pose: {where}: models_info.json states no symmetry about z: an s2 codebook estimates the axis "
              "only (--codebook so3 estimates the whole rotation)", file=sys.stderr)
    if cfg["codebook"] == "so3" and sym.continuous_z:
        print(f"train pose: {where}: models_info.json states a symmetry about z: the roll cannot be seen, so an so3 "
              "codebook learns it from nothing (--codebook s2 fits this object)", file=sys.stderr)
    if sym.discrete:
        anchor = cfg.get("position_anchor_mm")
        print(f"train pose: the object looks the same in {len(sym.rotations)} poses (models_info.json "
              "symmetries_discrete): each of them counts as right"
              + (f"; positions are learnt at the model point they all keep in place, {anchor} mm, and given for "
                 "the origin of the reading read out" if anchor else ""), file=sys.stderr)
        ignored = axis_only_ignored(sym)
        if cfg["codebook"] == "s2" and ignored:
            print(f"train pose: {ignored} of them take the model z axis to another direction: an s2 codebook (an "
                  "axis without its roll) cannot use them and counts only the axis and its upside-down twin",
                  file=sys.stderr)
    return sym


def nearest_axis_error_deg(axis: np.ndarray, true_axis: np.ndarray, R_allo: np.ndarray, ray: np.ndarray,
                           readings: np.ndarray | None) -> float:
    """Axis error [deg] of an estimate (3,) (camera frame) against the true axis (3,) or, for a
    symmetric object (``readings`` (S,3,3), :func:`_readings`), against the nearest of the axes it
    looks the same with: R_allo (3,3, the allocentric truth) S e_z, taken to the camera frame by
    the crop's ``ray`` (3,)."""
    from ..geometry import angle_between_deg
    from .allocentric import allo_to_ego_axis

    if readings is None:
        return float(angle_between_deg(axis, true_axis))  # NaN for a zero vector, not 0°
    return float(np.min(angle_between_deg(allo_to_ego_axis((R_allo @ readings)[:, :, 2], ray), axis[None])))


def _readings(sym, codebook: str):
    """(S,3,3) the symmetries that change what the codebook reads (geometry.symmetry.readings),
    or None where only the identity does: the plain loss."""
    from ..geometry.symmetry import readings

    R = readings(sym, codebook)
    return R if len(R) > 1 else None


def train_pose(args) -> int:
    """Train (or resume) a pose run; returns 0.  See :func:`add_train_args` for the options."""
    torch = require_torch()
    from tqdm import tqdm

    from .codebook import spacing_deg
    from .crop import ray_direction
    from .data import CropCache, PoseCropDataset, build_cache, crop_ids
    from .losses import mask_loss, multi_positive_infonce, positives_mask, symmetric_positives, translation_loss
    from .network import CodebookMLP, PoseNet, count_parameters
    from .translation import DZ0

    out = Path(args.out)
    ckpt_path = out / "last.pt"
    resume = bool(_arg(args, "resume", False))
    if resume and not ckpt_path.exists():
        raise TrocarposeError(f"{ckpt_path}: no checkpoint to resume from")
    if not resume and ckpt_path.exists():
        raise TrocarposeError(f"{out}: already holds a run (use --resume to continue it, or another --out)")
    ckpt = None
    if resume:  # a run of another kind is refused before any crop is cut
        ckpt = read_checkpoint(ckpt_path)
        if ckpt.get("kind") != "pose":
            raise TrocarposeError(f"{ckpt_path}: not a pose checkpoint (kind={ckpt.get('kind')!r})")
    args = argparse.Namespace(**vars(args))  # (the caller's namespace stays as it was parsed)
    fraction_typed = was_typed(getattr(args, "val_fraction", None))
    # the last session's settings: kept in its checkpoints (config.json is rewritten when a session
    # starts, so a session stopped before its first epoch would hide its changes); older ones in config.json
    last_session = None if ckpt is None else (ckpt.get("session") or read_run_config(out / "config.json"))
    recorded = None if ckpt is None else {**dict(ckpt.get("config") or {}), **(last_session or {})}
    kept = settle_resumed(args, recorded, SETTLED_ON_RESUME, "train pose", tied={"val_split": "val"})
    if ckpt is not None and not last_session:  # (what the network's own config records is still kept)
        no_record_note("train pose", out / "config.json", [f for n, f in SETTLED_ON_RESUME if n in kept])
    check_kept(args, kept)
    if "val" in kept and fraction_typed:
        print(f"warning: --val-fraction ignored: the run validates on its own --val (give --no-val for a hold-out "
              "of the --data crops)", file=sys.stderr)
    torch.set_num_threads(int(_arg(args, "threads", 2)))
    device = torch.device(_arg(args, "device", "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrocarposeError("--device cuda: no CUDA device available")
    seed = int(_arg(args, "seed", 0))
    # absolute: export reads them from config.json to calibrate, from whatever folder it runs in
    data = [str(Path(d).resolve()) for d in (_arg(args, "data", []) or [])]
    if not data:
        raise TrocarposeError("train pose: give at least one --data DIR")
    for d in data:
        if not Path(d).is_dir():
            raise TrocarposeError(f"{d}: dataset folder not found")
    cache_dir = Path(_arg(args, "cache_dir", out / "cache"))
    split = _arg(args, "split", "train")
    min_visib = float(_arg(args, "min_visib", 0.3))
    obj_id = _arg(args, "obj_id")  # the trocar's, where scene_gt.json lists other objects too
    partial_weight = float(_arg(args, "partial_weight", 1.0))
    partial_below = float(_arg(args, "partial_below", 0.7))
    partial_sampling_weights(np.zeros(0), partial_weight, partial_below)  # bad options fail before the cache build
    # Crop jitter stands in for the detector's box errors; a stage may narrow it towards the shipped
    # detector's measured errors (like the --partial options, it is this stage's, not the run's).
    shift_jitter = float(_arg(args, "shift_jitter", SHIFT_JITTER))
    scale_jitter = float(_arg(args, "scale_jitter", SCALE_JITTER))
    if not 0.0 <= shift_jitter <= 0.5:
        raise TrocarposeError(f"--shift-jitter must be in [0, 0.5] (got {shift_jitter:g})")
    if not 0.0 <= scale_jitter <= 1.0:
        raise TrocarposeError(f"--scale-jitter must be in [0, 1] (got {scale_jitter:g})")
    wide_jitter = float(_arg(args, "wide_jitter", 0.0))
    if not 0.0 <= wide_jitter <= 1.0:
        raise TrocarposeError(f"--wide-jitter must be a fraction in [0, 1] (got {wide_jitter:g})")

    if not resume:  # a codebook too large fails before the crop cache is built, where the data do not set its size
        kind, cap = _arg(args, "codebook", "s2"), str(_arg(args, "codebook_cap", "auto"))
        if int(_arg(args, "codebook_size", 0)) > 0 or kind == "so3" or cap != "auto":
            _codebook_entries(kind, _spacing_arg(args, kind), 180.0 if cap == "auto" else float(cap),
                              int(_arg(args, "codebook_size", 0)))

    if resume:
        done = int(ckpt["epoch"]) + 1
        if done >= int(_arg(args, "epochs", 30)):  # nothing to do: said, and the run's files left as they are
            print(f"{out}: already trained for {done} epochs (raise --epochs to continue)", file=sys.stderr)
            return 0
    holdout = validated = None  # without --val: the names of the held-out crops (config.json "holdout")
    from ..datasets.bop import folders_overlap, same_origin

    # best.pt and the export's calibration would be chosen on training crops (the crops are
    # compared only where the folders can share images: listing a large set takes seconds)
    if _arg(args, "val") and folders_overlap(data, split, args.val, _arg(args, "val_split")):
        train_ids = {k for d in data for k in crop_ids(d, split, min_visib, obj_id)}
        val_ids = [k for v in args.val for k in crop_ids(v, _arg(args, "val_split"), min_visib, obj_id)]
        same = [k for k in val_ids if k in train_ids]
        if same:
            raise TrocarposeError(f"--val: {len(same)} of its {len(val_ids)} crops are training crops too (e.g. "
                                  f"{same[0]}); validate on other images, or leave --val out to hold some out")
    if _arg(args, "val"):
        why = same_origin(data, split, args.val, _arg(args, "val_split"))
        if why:
            raise TrocarposeError(f"--val: {why}")
    if not _arg(args, "val"):  # from the labels alone: a hold-out that is refused refuses before the crops are cut
        ids = [k for d in data for k in crop_ids(d, split, min_visib, obj_id)]
        if not ids:  # the cache's own reason, not "all held out"
            _no_crops(data, split, min_visib)
        frac = float(_arg(args, "val_fraction", 0.05))
        kept = _stored_holdout(out / "config.json") if resume else None
        if resume and kept is None:
            print(f"{out / 'config.json'}: no stored hold-out (a run from before it was kept, or one validated on "
                  f"--val): drew {frac:g} of the --data crops again from --seed {seed} and stored them "
                  "(crops trained on before may validate now)", file=sys.stderr)
        val_idx, train_idx = split_holdout(ids, frac, seed, kept)
        if kept is not None:
            gone = len(set(kept) - set(ids))
            if gone == len(set(kept)):
                raise TrocarposeError(f"{out}: none of the run's {gone} held-out crops is in --data any more; give "
                                      "their datasets again (config.json \"holdout\" names them) or --val DIR")
            if gone:
                print(f"{out}: {gone} of the run's {len(set(kept))} held-out crops are not in --data any more; "
                      f"validating on the other {len(val_idx)}", file=sys.stderr)
        if not len(train_idx):
            raise TrocarposeError(f"{', '.join(data)}: {len(ids)} crops, all held out for validation; add data "
                                  "or give --val DIR")
        # names of a dataset left out this session stay stored: back later, they validate again
        holdout = sorted({ids[i] for i in val_idx} | set(kept or ()))
        validated = sorted({ids[i] for i in val_idx})  # (those still in --data: what this session validates on)
    stated = _stated_symmetry([(d, split) for d in data]
                              + [(v, _arg(args, "val_split")) for v in (_arg(args, "val") or [])], obj_id)
    out.mkdir(parents=True, exist_ok=True)  # only now: a refused command leaves no empty run folder
    torch.manual_seed(seed)
    np.random.seed(seed)
    train_cache = CropCache([build_cache(d, split, cache_dir, min_visib, obj_id=obj_id) for d in data])
    if _arg(args, "val"):
        val_cache = CropCache([build_cache(d, _arg(args, "val_split"), cache_dir, min_visib, obj_id=obj_id)
                               for d in args.val])
    else:
        if len(ids) != len(train_cache):  # the cache is keyed by the labels: only a dataset changed just now
            raise TrocarposeError(f"{', '.join(data)}: the labels changed while the crops were cut; run again")
        val_cache, train_cache = train_cache.subset(val_idx), train_cache.subset(train_idx)

    if resume:
        cfg = dict(ckpt["config"])
        before = last_session or dict(cfg)
        # the data this session trains and validates on (a stage adds sets; export calibrates on the val)
        cfg.update(data=data, split=split, seed=seed, obj_id=obj_id)
        # what this session validates on (and export calibrates on): its --val, or none (a hold-out)
        cfg.update(val=[str(Path(v).resolve()) for v in (_arg(args, "val") or [])], val_split=_arg(args, "val_split"))
    else:
        cfg = dict(DEFAULTS)
        cfg.update(kind="pose", crop_size=int(_arg(args, "crop_size", 64)), context=float(_arg(args, "context", 2.0)),
                   emb_dim=int(_arg(args, "emb_dim", 64)), codebook=_arg(args, "codebook", "s2"),
                   codebook_spacing=_spacing_arg(args, _arg(args, "codebook", "s2")),
                   temperature=float(_arg(args, "temperature", 0.07)), pos_radius=float(_arg(args, "pos_radius", 1.5)),
                   dz0=DZ0 * 64.0 / int(_arg(args, "crop_size", 64)), refine_temperature=0.02, seed=seed, data=data, split=split, min_visib=min_visib, obj_id=obj_id,
                   val=[str(Path(v).resolve()) for v in (_arg(args, "val") or [])], val_split=_arg(args, "val_split"),
                   mean=0.5, std=0.25, channel_order="BGR")
        cap = str(_arg(args, "codebook_cap", "auto"))
        if cfg["codebook"] == "s2":
            if cap == "auto":
                pole, cap_deg = _auto_cap(train_cache, ray_direction)
            else:
                pole, cap_deg = [0.0, 0.0, -1.0], float(cap)
        else:
            pole, cap_deg = [0.0, 0.0, -1.0], 180.0
        cfg.update(pole=pole, codebook_cap_deg=cap_deg)
        n = _codebook_entries(cfg["codebook"], cfg["codebook_spacing"], cap_deg, int(_arg(args, "codebook_size", 0)))
        cfg["codebook_size"] = n
    sym = _training_symmetry(stated, cfg, out, resume)
    entries, code_inputs, neighbors = _codebook(cfg)
    cfg["codebook_spacing_measured"] = spacing_deg(cfg["codebook"], entries)
    radius = cfg["pos_radius"] * cfg["codebook_spacing_measured"]

    net = PoseNet(tuple(cfg["widths"]), cfg["emb_dim"], crop_size=cfg["crop_size"]).to(device)
    mlp = CodebookMLP(3 if cfg["codebook"] == "s2" else 6, cfg["emb_dim"]).to(device)
    params = list(net.parameters()) + list(mlp.parameters())
    lr = float(_arg(args, "lr", 2e-3))
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    history: list[dict] = []
    start_epoch, best, global_step = 0, float("inf"), 0
    minutes0 = 0.0  # training minutes of the earlier sessions: metrics.csv "minutes" is the run's, not a session's
    curriculum_done = False
    if resume:
        net.load_state_dict(ckpt["model"])
        mlp.load_state_dict(ckpt["codebook_mlp"])
        opt.load_state_dict(ckpt["optimizer"])
        history = list(ckpt.get("history", []))
        start_epoch, best = int(ckpt["epoch"]) + 1, float(ckpt.get("best", float("inf")))
        global_step = int(ckpt.get("global_step", 0))
        minutes0 = _earlier_minutes(ckpt)
        # A resumed run (possibly with a new --epochs) must not restart the coarse-positive curriculum
        # once it has finished: older checkpoints without the flag had finished it after a few epochs.
        curriculum_done = bool(ckpt.get("curriculum_done", len(history) >= 10))
        if "torch_rng" in ckpt:  # where the interrupted session left it (older checkpoints: reseeded)
            torch.set_rng_state(ckpt["torch_rng"])
    run_cfg = dict(cfg, epochs=int(_arg(args, "epochs", 30)), batch=int(_arg(args, "batch", 96)), lr=lr,
                   parameters=count_parameters(net), n_train=len(train_cache), n_val=len(val_cache),
                   shift_jitter=shift_jitter, scale_jitter=scale_jitter, wide_jitter=wide_jitter,
                   threads=int(_arg(args, "threads", 2)), device=str(device),
                   steps_per_epoch=int(_arg(args, "steps_per_epoch", 0)), min_visib=min_visib,
                   partial_weight=partial_weight, partial_below=partial_below,
                   max_minutes=float(_arg(args, "max_minutes", 0.0)), command=" ".join(sys.argv))
    best_metric = "rotation" if cfg["codebook"] == "so3" and not sym.continuous_z else "axis"
    if resume and ckpt.get("best_metric", "axis") != best_metric:  # (older so3 runs: the axis)
        best = float("inf")
        print(f"train pose: best.pt is now chosen on the {best_metric} error (the run so far chose it on the "
              f"{ckpt.get('best_metric', 'axis')}'s): chosen afresh from this session on", file=sys.stderr)
    session = {k: run_cfg.get(k) for k, _ in FOLLOWED_ON_RESUME}
    session.update(val_split=run_cfg.get("val_split"), validated=validated)
    if resume:
        for line in _changed_pose_settings(before, run_cfg, args):
            print(f"warning: resuming with {line}", file=sys.stderr)
        # (an older checkpoint has no "session": its config.json says no more than
        # which --val it had, so a hold-out run is not judged changed by it; nor by a --val-split,
        # which a hold-out run does not read)
        compared = ("val", "validated") + (("val_split",) if session.get("val") else ())
        if any(before.get(k) != session.get(k) for k in compared if k in before):
            best = float("inf")  # a score on other validation data is no bar to beat
            print("train pose: the validation data changed: best.pt is chosen afresh from this session on",
                  file=sys.stderr)
    if float(_arg(args, "max_minutes", 0.0)) > 0:
        print("train pose: --max-minutes also paces the learning rate and the positives' curriculum by this "
              "session's clock: the run is not bitwise reproducible (leave it out for that)", file=sys.stderr)
    if holdout is not None:  # so that a resumed run validates on the same crops (data added later all trains)
        run_cfg["holdout"] = holdout
    (out / "config.json").write_text(json.dumps(run_cfg, indent=2) + "\n")

    anchor = cfg.get("position_anchor_mm")
    ds_train = PoseCropDataset(train_cache, cfg["crop_size"], cfg["context"], cfg["min_side"], True, seed,
                               shift_jitter=shift_jitter, scale_jitter=scale_jitter, dz0=cfg["dz0"],
                               wide_jitter=wide_jitter, anchor_mm=anchor)
    ds_val = PoseCropDataset(val_cache, cfg["crop_size"], cfg["context"], cfg["min_side"], False, seed, dz0=cfg["dz0"],
                             anchor_mm=anchor)
    batch = run_cfg["batch"]
    workers = int(_arg(args, "workers", 0))
    epochs = run_cfg["epochs"]
    steps = int(_arg(args, "steps_per_epoch", 0)) or max(1, len(ds_train) // batch)
    total_steps = epochs * steps
    val_loader = torch.utils.data.DataLoader(ds_val, batch_size=128, shuffle=False, num_workers=workers)
    code_t = torch.as_tensor(code_inputs, dtype=torch.float32, device=device)
    readings = _readings(sym, cfg["codebook"])
    sym_t = None if readings is None else torch.as_tensor(readings, dtype=torch.float32, device=device)
    entries_t = torch.as_tensor(entries, dtype=torch.float32, device=device)
    t0 = time.time()  # this session's start: --max-minutes and the time-based progress count from it
    max_min = float(_arg(args, "max_minutes", 0.0))
    sample_weights = (torch.as_tensor(partial_sampling_weights(train_cache.arrays["visib"], partial_weight,
                                                               partial_below)) if partial_weight != 1.0 else None)
    print(f"pose training: {len(ds_train)} train / {len(ds_val)} val crops, codebook {cfg['codebook']} "
          f"{len(entries)} entries ({cfg['codebook_spacing_measured']:.2f}° spacing, cap {cfg['codebook_cap_deg']}°), "
          f"{run_cfg['parameters'] / 1e6:.2f} M parameters, epochs {start_epoch}..{epochs - 1}", file=sys.stderr)
    for epoch in range(start_epoch, epochs):
        ds_train.set_epoch(epoch)
        g = torch.Generator().manual_seed(seed * 1000 + epoch)
        if sample_weights is not None:
            sampler = torch.utils.data.WeightedRandomSampler(sample_weights, num_samples=steps * batch,
                                                             replacement=True, generator=g)
        else:
            sampler = torch.utils.data.RandomSampler(ds_train, replacement=steps * batch > len(ds_train),
                                                     num_samples=steps * batch, generator=g)
        loader = torch.utils.data.DataLoader(ds_train, batch_size=batch, sampler=sampler, num_workers=workers,
                                             drop_last=True)
        sums = {"loss": 0.0, "loss_rot": 0.0, "loss_mask": 0.0, "loss_trans": 0.0, "loss_axis": 0.0}
        n_b = 0
        bar = tqdm(loader, desc=f"pose epoch {epoch + 1}/{epochs}", total=steps, file=sys.stderr, disable=no_progress())
        for b in bar:
            tf = (time.time() - t0) / 60.0 / max_min if max_min > 0 else 0.0
            for gparam in opt.param_groups:
                # a short run reaches its peak too (200 warm-up steps, at most a tenth of the run)
                gparam["lr"] = _lr_at(global_step, total_steps, lr, warmup=min(200, max(1, total_steps // 10)),
                                      time_frac=tf)
            x = b["x"].to(device)
            mask, emb, delta, axis_reg = net(x)
            code = mlp(code_t)
            # Curriculum on the positives: coarse (25°) first, the final radius from 25 % of the run.
            prog = max(global_step / max(total_steps, 1), tf)
            rad = radius if curriculum_done else max(radius, 25.0 * (1.0 - 4.0 * prog))
            curriculum_done = curriculum_done or rad <= radius
            R_b = b["R"].to(device).view(-1, 3, 3)
            if sym_t is not None:  # any of the poses it looks the same in is right
                pos = symmetric_positives(R_b, sym_t, entries_t, rad, cfg["codebook"])
                cand = torch.stack([(R_b @ S)[:, :, 2] for S in sym_t], dim=1)  # (B,S,3) equivalent axes
                l_ax = (axis_reg[:, None] - cand).norm(dim=2).min(dim=1).values.mean() * 10.0
            else:
                target_axis = b["axis"].to(device) if cfg["codebook"] == "s2" else R_b[:, :, 2]
                pos = positives_mask(target_axis if cfg["codebook"] == "s2" else R_b, entries_t, rad, cfg["codebook"])
                l_ax = (axis_reg - target_axis).norm(dim=1).mean() * 10.0  # chord ≈ angle [rad]
            l_rot = multi_positive_infonce(emb, code, pos, cfg["temperature"])
            l_mask = mask_loss(mask, b["mask"].to(device))
            l_t = translation_loss(delta, b["delta"].to(device), 0.02, 0.02)
            loss = l_rot + l_mask + 0.5 * l_t + l_ax
            if not torch.isfinite(loss):
                raise TrocarposeError(f"epoch {epoch + 1} step {n_b}: loss became {loss.item()}: training diverged "
                                      "(lower --lr); last.pt keeps the epoch before, if any")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            global_step += 1
            n_b += 1
            for k, v in (("loss", loss), ("loss_rot", l_rot), ("loss_mask", l_mask), ("loss_trans", l_t),
                         ("loss_axis", l_ax)):
                sums[k] += float(v.detach())
            bar.set_postfix(loss=f"{sums['loss'] / n_b:.3f}", rot=f"{sums['loss_rot'] / n_b:.3f}",
                            ax=f"{sums['loss_axis'] / n_b:.3f}")
        bar.close()
        val = evaluate_batches(net, mlp, val_loader, cfg, code_inputs, neighbors, entries, device, sym)
        row = {"epoch": epoch + 1, **{k: v / max(n_b, 1) for k, v in sums.items()}, **val,
               "lr": opt.param_groups[0]["lr"], "minutes": minutes0 + (time.time() - t0) / 60.0}
        history.append(row)
        _write_csv(history, out / "metrics.csv")
        _plot(history, out / "metrics.png")
        if (not all(bool(torch.isfinite(p).all()) for p in net.parameters())
                or not all(np.isfinite(val[k]) for k in ("val_axis_mean", "val_tx", "val_ty", "val_tz"))):
            # a finite but exploding loss (1e26) leaves weights that give NaN poses: not saved
            raise TrocarposeError(f"epoch {epoch + 1}: the network's weights or validation poses are no longer finite "
                                  f"(loss {row['loss']:.3g}): training diverged (lower --lr); last.pt keeps the epoch "
                                  "before, if any")
        state = {"kind": "pose", "epoch": epoch, "model": net.state_dict(), "codebook_mlp": mlp.state_dict(),
                 "optimizer": opt.state_dict(), "config": cfg, "history": history, "global_step": global_step,
                 "uncertainty_scale": val["uncertainty_scale"], "best": best, "curriculum_done": curriculum_done,
                 "minutes": row["minutes"], "torch_rng": torch.get_rng_state(), "session": session,
                 "best_metric": best_metric}
        # best.pt by what the model reads out: the axis (s2, or a round object), the whole rotation
        # (so3), and the position
        score = ((val["val_rotation_mean"] if best_metric == "rotation" else val["val_axis_mean"])
                 + 2.0 * (val["val_tx"] + val["val_ty"] + val["val_tz"]))
        if score < best:
            best = score
            state["best"] = best
            torch.save(state, out / "best.tmp")
            (out / "best.tmp").replace(out / "best.pt")  # never a half-written best.pt
        torch.save(state, out / "last.tmp")
        Path(out / "last.tmp").replace(ckpt_path)
        whole = f", rotation {val['val_rotation_mean']:.2f}°" if "val_rotation_mean" in val else ""
        print(f"epoch {epoch + 1}: loss {row['loss']:.3f} | val axis {val['val_axis_mean']:.2f}° "
              f"(<5° {val['val_lt5']:.1%}, <10° {val['val_lt10']:.1%}){whole} | t |x| {val['val_tx']:.2f} "
              f"|y| {val['val_ty']:.2f} |z| {val['val_tz']:.2f} mm | mask IoU {val['val_mask_iou_full']:.3f}",
              file=sys.stderr, flush=True)
        if max_min > 0 and (time.time() - t0) / 60.0 > max_min:
            print(f"stopping after {max_min:g} minutes; continue with --resume", file=sys.stderr)
            break
    return 0
