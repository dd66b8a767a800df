"""Detector training samples from BOP datasets, and their on-the-fly augmentation (numpy + OpenCV).

Only what a detector needs is read: the image path and, per instance, the amodal box
(``bbox_obj``), the visible box and the visible fraction from ``scene_gt_info.json``.

Which instances are targets: a trocar is a positive when at least ``POS_VISIB`` (15 %) of it is
visible in the (cropped) training image; less visible ones are *ignored* (no heatmap loss around
them either way), so the network is neither forced to find a sliver nor punished for finding one.
The evaluation counts ground truth with visib_fract >= 0.1 (BOP practice); the gap between the
two thresholds keeps borderline cases from being counted as misses after training on them as
background.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import TrocarposeError
from ..io.frames import read_bgr8
from .heatmap import encode_targets

POS_VISIB = 0.15


@dataclass
class DetSample:
    """One training image: path, amodal boxes (N,4) xywh [px], visible boxes (N,4), visible fractions (N,)."""

    image_path: Path
    boxes: np.ndarray
    boxes_visib: np.ndarray
    visib: np.ndarray


def load_detection_samples(root: str | Path, split: str | None = "train", obj_id: int | None = None) -> list[DetSample]:
    """All images of a BOP split with their trocar boxes: those of ``obj_id``, or of the only
    object (several without ``obj_id`` are an error; another object is background to the detector).

    ``root``: a dataset root, a split folder or a scene folder (see
    :func:`trocarpose.datasets.bop.load_bop`); the dataset needs scene_gt_info.json.
    """
    from ..datasets.bop import image_size, load_trocars, note_unlisted

    samples = []
    ds = load_trocars(root, split, obj_id, "a trocar to find")
    note_unlisted(ds, root)
    for s in ds:
        # from the file's header (as decoded: EXIF orientation is ignored by both), before any
        # epoch: eval and pose training refuse such an image, the detector trained on boxes beside
        # its trocars; found while training, it came at epoch 7, or as a worker's traceback
        got = image_size(Path(s.rgb_path))
        if tuple(got) != (s.width, s.height):
            raise TrocarposeError(f"{s.rgb_path}: image is {got[0]}x{got[1]} but the camera is {s.width}x{s.height}")
        boxes, bv, vis = [], [], []
        for inst in s.instances:
            if inst.bbox_obj is None or inst.visib_fract is None:
                raise TrocarposeError(
                    f"{s.rgb_path.parent.parent / 'scene_gt_info.json'}: image {s.im_id}: needs bbox_obj, "
                    "bbox_visib and visib_fract (BOP scene_gt_info.json)"
                )
            boxes.append(inst.bbox_obj)
            bv.append(inst.bbox_visib if inst.bbox_visib is not None else inst.bbox_obj)
            vis.append(inst.visib_fract)
        samples.append(DetSample(Path(s.rgb_path), np.array(boxes, float).reshape(-1, 4),
                                 np.array(bv, float).reshape(-1, 4), np.array(vis, float).reshape(-1)))
    return samples


def read_image(path: Path, reduce2: bool = False) -> np.ndarray:
    """BGR uint8 image; ``reduce2`` decodes at half size (JPEG's DCT scaling: ~3x faster)."""
    return read_bgr8(path, "image", reduce2)


# --------------------------------------------------------------------------------------------
# augmentation


def _clip_visib(sample: DetSample, A: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map boxes through the axis-aligned affine A (2x3, full px -> crop px); visible fraction in the crop."""
    s = A[0, 0]

    def tf(b):
        b = b.copy()
        b[:, 0] = (b[:, 0] - 0.5) * s + A[0, 2] + 0.5
        b[:, 1] = (b[:, 1] - 0.5) * s + A[1, 2] + 0.5
        b[:, 2:] *= s
        return b

    boxes, bv = tf(sample.boxes), tf(sample.boxes_visib)
    x0 = np.clip(bv[:, 0], 0, size)
    y0 = np.clip(bv[:, 1], 0, size)
    x1 = np.clip(bv[:, 0] + bv[:, 2], 0, size)
    y1 = np.clip(bv[:, 1] + bv[:, 3], 0, size)
    inside = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None) / np.maximum(bv[:, 2] * bv[:, 3], 1e-6)
    return boxes, bv, sample.visib * inside


def _flip_rot(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random flips and 90° rotation of a square crop and its boxes (xywh, pixel-edge convention)."""
    n = img.shape[0]
    boxes = boxes.copy()
    if rng.random() < 0.5:
        img = img[:, ::-1]
        boxes[:, 0] = n - boxes[:, 0] - boxes[:, 2]
    if rng.random() < 0.5:
        img = img[::-1]
        boxes[:, 1] = n - boxes[:, 1] - boxes[:, 3]
    if rng.random() < 0.5:  # transpose = rotate 90° + flip
        img = img.transpose(1, 0, 2)
        boxes = boxes[:, [1, 0, 3, 2]]
    return np.ascontiguousarray(img), boxes


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Colour, exposure, blur, noise and compression jitter aimed at real phantom-eye photos.

    A warm spotlight and auto-exposure shift the colour balance and brightness; defocus and
    motion blur the small trocar; sensors add noise; video codecs add JPEG blocks.
    """
    f = img.astype(np.float32)
    gains = np.exp(rng.normal(0.0, 0.12, 3)).astype(np.float32)  # white balance (BGR)
    if rng.random() < 0.3:
        gains *= np.array([0.8, 0.95, 1.15], np.float32)  # warm light
    f *= gains * np.float32(np.exp(rng.normal(0.0, 0.25)))
    mean = f.mean()
    f = (f - mean) * np.float32(np.exp(rng.normal(0.0, 0.2))) + mean  # contrast
    f = np.clip(f, 0, 255)
    if rng.random() < 0.3:
        gamma = float(np.exp(rng.normal(0.0, 0.25)))
        f = 255.0 * (f / 255.0) ** gamma
    if rng.random() < 0.3:  # saturation
        g = f.mean(axis=2, keepdims=True)
        f = g + (f - g) * np.float32(rng.uniform(0.3, 1.6))
    r = rng.random()
    if r < 0.25:
        s = rng.uniform(0.3, 1.3)
        f = cv2.GaussianBlur(f, (0, 0), s)
    elif r < 0.35:
        k = int(rng.integers(3, 8))
        kern = np.zeros((k, k), np.float32)
        kern[k // 2] = 1.0 / k
        M = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), rng.uniform(0, 180), 1.0)
        kern = cv2.warpAffine(kern, M, (k, k))
        f = cv2.filter2D(f, -1, kern / max(kern.sum(), 1e-6))
    if rng.random() < 0.5:
        f = f + rng.normal(0.0, rng.uniform(1.0, 8.0), f.shape).astype(np.float32)
    out = np.clip(f, 0, 255).astype(np.uint8)
    if rng.random() < 0.25:
        ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 95))])
        out = cv2.imdecode(enc, cv2.IMREAD_COLOR)
    return out


def occlude(img: np.ndarray, centers: np.ndarray, rng: np.random.Generator, max_n: int = 3) -> np.ndarray:
    """Paint 0..max_n random occluders (flat or textured polygons); returns a bool mask (N,) of
    target centres they covered (those objects become ignored)."""
    n = img.shape[0]
    covered = np.zeros(len(centers), bool)
    for _ in range(int(rng.integers(1, max_n + 1))):
        c = rng.uniform(0, n, 2)
        r = rng.uniform(4, n / 5)
        k = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = r * rng.uniform(0.4, 1.0, k)
        pts = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1).astype(np.int32)
        mask = np.zeros((n, n), np.uint8)
        cv2.fillPoly(mask, [pts], 1)
        if rng.random() < 0.5:
            colour = rng.uniform(0, 255, 3)
            img[mask > 0] = colour.astype(np.uint8)
        else:  # a displaced patch of the image itself: texture-like, hardest case
            sh = rng.integers(-n // 2, n // 2, 2)
            img[mask > 0] = np.roll(img, tuple(int(v) for v in sh), axis=(0, 1))[mask > 0]
        if len(centers):
            ij = np.clip(np.round(centers).astype(int), 0, n - 1)
            covered |= mask[ij[:, 1], ij[:, 0]] > 0
    return covered


def training_example(
    sample: DetSample,
    rng: np.random.Generator,
    crop: int = 256,
    input_scale: float = 0.5,
    scale_jitter: tuple[float, float] = (0.7, 1.35),
    stride: int = 4,
    augment: bool = True,
    focus: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A square training crop (crop x crop BGR uint8) at the detector's input scale (x jitter) and its targets.

    ``focus`` (2,) [full-image px]: put the crop around this point instead (a mined hard negative).
    """
    reduce2 = input_scale <= 0.5 and sample.image_path.suffix.lower() in (".jpg", ".jpeg")
    img = read_image(sample.image_path, reduce2)
    full_w = img.shape[1] * (2 if reduce2 else 1)
    full_h = img.shape[0] * (2 if reduce2 else 1)
    s = input_scale * (float(np.exp(rng.uniform(*np.log(scale_jitter)))) if augment else 1.0)
    sw, sh = full_w * s, full_h * s
    # where the crop sits in the scaled image: often around a random visible trocar
    vis_idx = np.nonzero(sample.visib >= POS_VISIB)[0]
    if focus is not None:
        c = (np.asarray(focus, float) + 0.5) * s - 0.5
        ox = c[0] - rng.uniform(0.15, 0.85) * crop
        oy = c[1] - rng.uniform(0.15, 0.85) * crop
    elif augment and len(vis_idx) and rng.random() < 0.7:
        b = sample.boxes[rng.choice(vis_idx)]
        c = (b[:2] + b[2:] / 2.0 - 0.5) * s
        ox = c[0] - rng.uniform(0.1, 0.9) * crop
        oy = c[1] - rng.uniform(0.1, 0.9) * crop
    else:
        ox, oy = rng.uniform(0, max(sw - crop, 0)), rng.uniform(0, max(sh - crop, 0))
    ox = float(np.clip(ox, min(0.0, sw - crop), max(sw - crop, 0.0)))
    oy = float(np.clip(oy, min(0.0, sh - crop), max(sh - crop, 0.0)))
    # full-image px u -> crop px: (u + 0.5) * s - 0.5 - o
    A = np.array([[s, 0.0, 0.5 * s - 0.5 - ox], [0.0, s, 0.5 * s - 0.5 - oy]])
    src_s = s / (0.5 if reduce2 else 1.0)
    A_src = np.array([[src_s, 0.0, 0.5 * src_s - 0.5 - ox], [0.0, src_s, 0.5 * src_s - 0.5 - oy]])
    if src_s < 0.9:  # warpAffine does not area-average: pre-blur against aliasing
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * np.sqrt(1.0 / src_s**2 - 1.0))
    out = cv2.warpAffine(img, A_src, (crop, crop), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=tuple(int(v) for v in rng.integers(0, 256, 3)) if augment else (0, 0, 0))
    boxes, _, vis = _clip_visib(sample, A, crop)
    if augment:
        out, boxes = _flip_rot(out, boxes, rng)
        if rng.random() < 0.3:
            from .heatmap import target_centers

            covered = occlude(out, target_centers(boxes, crop, crop), rng)
            vis = np.where(covered & (vis > 0), np.minimum(vis, 0.01), vis)  # hidden centre: ignore, not background
        out = photometric(out, rng)
    pos = vis >= POS_VISIB
    targets = encode_targets(boxes[pos], crop, crop, stride, ignore_boxes=boxes[~pos & (vis > 0)])
    return out, targets
