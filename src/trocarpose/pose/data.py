"""Training data for the pose network: a crop cache per BOP dataset and on-the-fly augmentation.

Reading 1280x960 images on every step would dominate training on 2 CPU cores, so each annotated
instance is cut once into a context crop (``CACHE_CONTEXT`` x its visible box's long side, at
``CACHE_SIZE`` px: about the training crop's resolution) stored in an npz beside nothing else.
Training crops are then re-cut from the cache with random scale and shift jitter (the detector's
box is never exact) and augmented; their geometry (positional encoding, ray, targets) is computed
exactly in full-image coordinates, so the jitter does not blur the supervision.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..camera import Camera
from ..datasets.bop import dataset_fingerprint
from ..errors import TrocarposeError, no_progress
from .allocentric import ego_to_allo_R, ego_to_allo_axis
from .crop import CropBox, positional_encoding, ray_direction, warp_crop
from .translation import DZ0, encode_translation

if TYPE_CHECKING:
    from ..datasets.bop import BopSample

CACHE_CONTEXT = 3.2
CACHE_SIZE = 96
CACHE_VERSION = 3  # 2: the key counts mask files (session 20); 3: and each image's size and mtime (session 21)
# Default training-crop jitter [fractions of the box's long side; log crop side]: `train pose --shift-jitter/--scale-jitter`.
SHIFT_JITTER = 0.12
SCALE_JITTER = 0.25
# The detector's box errors are heavy-tailed: most boxes are within a few per cent, but a merged
# pair of touching hubs or the visible part of an occluded one gives a box 1.4-1.8x off and a centre
# a third of the box away, and a network that never saw such crops reports a depth that follows the
# box (tens of mm off).  ``--wide-jitter F`` draws that fraction of the crops from this wider range.
WIDE_SHIFT_JITTER = 0.3
WIDE_SCALE_JITTER = 0.5  # log: x0.61-1.65
MEAN, STD = 0.5, 0.25  # input normalisation of BGR in [0,1]


def normalize_image(crop_bgr_u8: np.ndarray) -> np.ndarray:
    """(N,N,3) uint8 BGR -> (3,N,N) float32 normalised, as the network expects."""
    return ((crop_bgr_u8.astype(np.float32) * (1.0 / 255.0) - MEAN) / STD).transpose(2, 0, 1)


def network_input(crop_bgr_u8: np.ndarray, camera: Camera, box: CropBox) -> np.ndarray:
    """(5,N,N) float32: normalised crop + positional encoding."""
    return np.concatenate([normalize_image(crop_bgr_u8), positional_encoding(camera, box)], axis=0)


def _cache_path(root: Path, split: str, cache_dir: Path, min_visib: float, obj_id: int | None = None) -> Path:
    key = (f"{root.resolve()}|{split}|{min_visib}|{CACHE_CONTEXT}|{CACHE_SIZE}|{CACHE_VERSION}|"
           f"{dataset_fingerprint(root, split)}" + ("" if obj_id is None else f"|obj {obj_id}"))
    h = hashlib.sha1(key.encode()).hexdigest()[:10]
    return cache_dir / f"posecache_{root.name}_{split}_{h}.npz"


def _box(inst) -> np.ndarray | None:
    """The box crops are centred on: the amodal box (what the shipped CenterNet detector predicts),
    else the visible one; None when the instance has neither."""
    for b in (inst.bbox_obj, inst.bbox_visib):
        if b is not None and b[2] >= 0 and b[3] >= 0:
            return np.asarray(b, dtype=float)
    return None


def _cached_instances(s: BopSample, min_visib: float) -> list[int]:
    """Indices of the instances of a BOP sample that the crop cache holds (in cache order)."""
    return [i for i, inst in enumerate(s.instances)
            if _box(inst) is not None and (inst.visib_fract or 0) >= min_visib
            and inst.mask_path is not None and inst.mask_visib_path is not None]


def crop_ids(root: str | os.PathLike, split: str | None, min_visib: float = 0.3,
             obj_id: int | None = None) -> list[str]:
    """A stable name for each crop of :func:`build_cache` (same order), from the labels alone:
    ``<resolved split folder>/<scene_id:06d>/<im_id:06d>_<gt_id:06d>`` (the BOP mask naming).

    A name survives another --data list, another order of the datasets and images added to a
    dataset later, so a run can keep the crops it held out for validation.
    """
    from ..datasets.bop import load_trocars

    ds = load_trocars(Path(root), split, obj_id, "a trocar")
    split_dir = ds.split_dir.resolve()
    return [f"{split_dir}/{s.scene_id:06d}/{s.im_id:06d}_{s.instances[i].gt_id:06d}"
            for s in ds for i in _cached_instances(s, min_visib)]


def build_cache(root: str | os.PathLike, split: str | None, cache_dir: str | os.PathLike,
                min_visib: float = 0.3, progress: bool = True, obj_id: int | None = None) -> Path:
    """Cut every instance with visib_fract >= ``min_visib`` of a BOP split into the crop cache:
    those of ``obj_id``, or of the only object (several without ``obj_id`` are an error).

    Returns the npz path (reused when it already exists).  Arrays: img (n,S,S,3) uint8 BGR,
    mask (n,S,S,2) uint8 (visible, full), box0 (n,3) cache crop (cu, cv, side), K (n,3,3),
    size (n,2) image (w,h), R (n,3,3), t (n,3), bbox (n,4) amodal box, visib (n,).
    """
    from tqdm import tqdm

    from ..datasets.bop import load_trocars

    root = Path(root)
    ds = load_trocars(root, split, obj_id, "a trocar")
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    # keyed by the folder given: a scene folder holds fewer crops than its whole split
    out = _cache_path(root, ds.split, cache_dir, min_visib, obj_id)
    if out.exists():
        return out
    keys = ("img", "mask", "box0", "K", "size", "R", "t", "bbox", "visib")
    acc: dict[str, list] = {k: [] for k in keys}
    for s in tqdm(ds, desc=f"pose cache {root.name}/{ds.split}", disable=not progress or no_progress(), file=None):
        todo = _cached_instances(s, min_visib)  # (crop_ids names the same instances)
        if not todo:
            continue
        if np.any(np.asarray(s.dist) != 0):  # the cache keeps K only: crops and labels are pinhole
            raise TrocarposeError(f"{s.rgb_path}: its camera has lens distortion; pose training needs undistorted "
                                  "images (the BOP convention; `trocarpose annotate` writes them so)")
        img = s.load_rgb(bgr=True)
        for i in todo:
            inst = s.instances[i]
            bx, by, bw, bh = (float(v) for v in _box(inst))
            L = max(bw, bh, 4.0)
            box0 = CropBox(bx + bw / 2.0, by + bh / 2.0, CACHE_CONTEXT * L, CACHE_SIZE)
            mv = s.load_mask(i, visible=True).astype(np.uint8) * 255
            mf = s.load_mask(i, visible=False).astype(np.uint8) * 255
            acc["img"].append(warp_crop(img, box0))
            acc["mask"].append(np.stack([warp_crop(mv, box0), warp_crop(mf, box0)], axis=-1))
            acc["box0"].append([box0.cu, box0.cv, box0.side])
            acc["K"].append(s.K)
            acc["size"].append([s.width, s.height])
            acc["R"].append(inst.R)
            acc["t"].append(inst.t)
            acc["bbox"].append(_box(inst))
            acc["visib"].append(inst.visib_fract)
    if not acc["img"]:
        raise TrocarposeError(f"{root}: no instance with visib_fract >= {min_visib} and masks in split '{ds.split}'")
    arrays = {k: np.asarray(v) for k, v in acc.items()}
    # A per-process name: two runs (e.g. two exports) building the same cache must not share it.
    tmp = out.with_name(f"{out.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, out)
    return out


class CropCache:
    """The arrays of one or more cache npz files, concatenated."""

    def __init__(self, paths: list[Path]):
        parts = [dict(np.load(p)) for p in paths]
        self.arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        self.sources = np.concatenate([np.full(len(p["img"]), i) for i, p in enumerate(parts)])

    def __len__(self) -> int:
        return len(self.arrays["img"])

    def subset(self, idx: np.ndarray) -> "CropCache":
        c = object.__new__(CropCache)
        c.arrays = {k: v[idx] for k, v in self.arrays.items()}
        c.sources = self.sources[idx]
        return c


def _occlude(img: np.ndarray, vis: np.ndarray, rng: np.random.Generator, other: np.ndarray) -> None:
    """Paint a random occluder (ellipse or polygon; flat colour or another crop's texture) in place
    and remove it from the visible mask."""
    n = img.shape[0]
    occ = np.zeros((n, n), np.uint8)
    c = rng.uniform(0.3, 0.7, 2) * n
    if rng.random() < 0.5:
        ax = tuple(int(v) for v in rng.uniform(0.08, 0.3, 2) * n)
        cv2.ellipse(occ, (int(c[0]), int(c[1])), ax, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    else:
        k = rng.integers(3, 7)
        pts = c + rng.normal(0, 0.15 * n, (k, 2))
        cv2.fillPoly(occ, [pts.astype(np.int32)], 255)
    # Only the outer part of the object: an occluder hiding the whole trocar would teach nothing.
    m = occ > 0
    if rng.random() < 0.5:
        img[m] = rng.integers(0, 256, 3)
    else:
        img[m] = other[m]
    vis[m] = 0.0


def augment(img: np.ndarray, vis: np.ndarray, rng: np.random.Generator, other: np.ndarray) -> np.ndarray:
    """Photometric augmentation of a (N,N,3) uint8 BGR crop aimed at real phantom photos (warm
    spotlight, defocus, sensor noise, JPEG, occluders).  ``vis`` (N,N) is updated for occluders."""
    img = img.copy()
    if rng.random() < 0.25:
        _occlude(img, vis, rng, other)
    x = img.astype(np.float32) * (1.0 / 255.0)
    if rng.random() < 0.9:
        gain = rng.uniform(0.75, 1.25, 3).astype(np.float32)
        if rng.random() < 0.35:  # warm halogen / LED spotlight: more red, less blue (BGR order)
            gain *= np.array([rng.uniform(0.65, 0.9), rng.uniform(0.85, 1.0), rng.uniform(1.0, 1.2)], np.float32)
        x = x * gain * rng.uniform(0.6, 1.4)
        mu = x.mean()
        x = (x - mu) * rng.uniform(0.7, 1.3) + mu
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * rng.uniform(0.5, 1.5)
        x = np.clip(x, 0.0, 1.0) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.4:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.3))
    elif rng.random() < 0.15:
        k = int(rng.integers(3, 6))
        ker = np.zeros((k, k), np.float32)
        ker[k // 2] = 1.0 / k
        rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        ker = cv2.warpAffine(ker, rot, (k, k))
        x = cv2.filter2D(x, -1, ker / max(ker.sum(), 1e-6))
    if rng.random() < 0.6:
        x = x + rng.normal(0.0, rng.uniform(0.003, 0.04), x.shape).astype(np.float32)
    out = np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.25:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


class PoseCropDataset:
    """Map-style dataset of training crops (a torch Dataset by duck typing; no torch import here).

    Item i -> dict(x (5,N,N) f32, mask (2,N,N) f32 [visible, full], axis (3,) allocentric axis,
    R (9,) allocentric rotation, delta (3,) of the anchor point, box (3,) crop (cu, cv, side), K (9,),
    t (3,) the origin, t_anchor (3,) the anchor point [mm], ray (3,)).
    Randomness is a function of (seed, epoch, i), so results do not depend on the worker count.
    """

    def __init__(self, cache: CropCache, crop_size: int = 64, context: float = 2.0, min_side: float = 24.0,
                 train: bool = True, seed: int = 0, shift_jitter: float = SHIFT_JITTER, scale_jitter: float = SCALE_JITTER,
                 dz0: float = DZ0, wide_jitter: float = 0.0, anchor_mm=None):
        self.c = cache
        # the model point whose position the network learns (geometry.symmetry.anchor_point): the
        # origin, or for a part that turns over the middle of its height, the same in every reading
        self.anchor = np.zeros(3) if anchor_mm is None else np.asarray(anchor_mm, float).reshape(3)
        self.n = crop_size
        self.context = context
        self.min_side = min_side
        self.train = train
        self.seed = seed
        self.epoch = 0
        self.shift_jitter = shift_jitter
        self.scale_jitter = scale_jitter
        self.wide_jitter = float(wide_jitter)
        self.dz0 = dz0

    def __len__(self) -> int:
        return len(self.c)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def crop_box(self, i: int, rng: np.random.Generator | None) -> CropBox:
        bx, by, bw, bh = (float(v) for v in self.c.arrays["bbox"][i])
        L = max(bw, bh, 4.0)
        cu, cv = bx + bw / 2.0, by + bh / 2.0
        side = self.context * L
        if rng is not None:
            sj, cj = self.shift_jitter, self.scale_jitter
            # (no extra draw when off: runs without --wide-jitter see the crops they always saw)
            if self.wide_jitter > 0.0 and rng.random() < self.wide_jitter:
                sj, cj = max(sj, WIDE_SHIFT_JITTER), max(cj, WIDE_SCALE_JITTER)
            cu, cv = np.array([cu, cv]) + rng.uniform(-sj, sj, 2) * L
            side *= float(np.exp(rng.uniform(-cj, cj)))
        return CropBox(float(cu), float(cv), max(side, self.min_side), self.n)

    def __getitem__(self, i: int) -> dict:
        a = self.c.arrays
        rng = np.random.default_rng([self.seed, self.epoch, int(i)]) if self.train else None
        w, h = (int(v) for v in a["size"][i])
        cam = Camera(K=a["K"][i], width=w, height=h)
        box = self.crop_box(i, rng)
        cu0, cv0, side0 = (float(v) for v in a["box0"][i])
        box0 = CropBox(cu0, cv0, side0, a["img"].shape[1])
        A0 = np.vstack([box0.affine(), [0.0, 0.0, 1.0]])
        M = box.affine() @ np.linalg.inv(A0)  # cache px -> training crop px
        img = cv2.warpAffine(a["img"][i], M, (self.n, self.n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        msk = cv2.warpAffine(a["mask"][i], M, (self.n, self.n), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT).astype(np.float32) * (1.0 / 255.0)
        vis = np.ascontiguousarray(msk[..., 0])
        if rng is not None:
            j = int(rng.integers(len(self.c)))
            other = cv2.resize(a["img"][j], (self.n, self.n), interpolation=cv2.INTER_LINEAR)
            img = augment(img, vis, rng, other)
        x = network_input(img, cam, box)
        ray = ray_direction(cam, np.array([box.cu, box.cv]))
        R = a["R"][i].astype(float)
        t_anchor = a["t"][i] + R @ self.anchor if self.anchor.any() else a["t"][i]
        return {
            "x": x,
            "mask": np.stack([vis, msk[..., 1]]).astype(np.float32),
            "axis": ego_to_allo_axis(R[:, 2], ray).astype(np.float32),
            "R": ego_to_allo_R(R, ray).reshape(9).astype(np.float32),
            "delta": encode_translation(t_anchor, cam, box, self.dz0).astype(np.float32),
            "box": np.array([box.cu, box.cv, box.side], np.float64),
            "K": a["K"][i].reshape(9).astype(np.float64),
            "size": a["size"][i].astype(np.int64),
            "t": a["t"][i].astype(np.float64),
            "t_anchor": np.asarray(t_anchor, np.float64),
            "ray": ray.astype(np.float64),
            "axis_ego": R[:, 2].astype(np.float64),
        }
