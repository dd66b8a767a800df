"""COCO detection labels (``<split>/coco.json``) for the trocar detector, next to the BOP files.

Format: Lin et al., "Microsoft COCO: Common Objects in Context", ECCV 2014, and
https://cocodataset.org/#format-data.  ``images[].file_name`` is relative to the split folder
(``000000/rgb/000000.jpg``); one category, id 1 "trocar".

Boxes follow COCO's own convention, the one ``pycocotools.mask.toBbox`` computes from a mask:
[x, y, w, h] with w, h the number of pixel columns/rows the visible mask spans (so a BOP
``bbox_visib`` [x, y, w, h] is COCO [x, y, w + 1, h + 1]).  ``area`` is the visible pixel count.
Segmentations are uncompressed RLE by default (exact for objects only 15-30 px wide), or
polygons through the boundary pixels' centres (cv2.findContours).  Extra keys kept for BOP
round trips: images have ``scene_id``/``im_id``; annotations ``gt_id``, ``obj_id``, ``visib_fract``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import TrocarposeError
from .jsonio import load_json, save_json

TROCAR_CATEGORY = {"id": 1, "name": "trocar", "supercategory": "instrument"}


# --------------------------------------------------------------------------------------------
# Masks <-> RLE / polygons
# --------------------------------------------------------------------------------------------
def mask_to_rle(mask: np.ndarray, offset: tuple[int, int] = (0, 0),
                image_size: tuple[int, int] | None = None) -> dict:
    """Uncompressed COCO RLE of a (H,W) bool mask: column-major run lengths, starting with zeros.

    ``mask`` may be a crop at ``offset`` (x0, y0) of an image of ``image_size`` (W, H): the RLE is
    that of the whole image, computed in O(set pixels) without building the full mask.
    """
    m = np.asarray(mask, dtype=bool)
    W, H = image_size if image_size is not None else (m.shape[1], m.shape[0])
    x0, y0 = offset
    xs, ys = np.nonzero(m.T)  # column-major order: sorted by x, then y
    idx = (xs.astype(np.int64) + x0) * H + (ys.astype(np.int64) + y0)
    total = int(W) * int(H)
    if idx.size == 0:
        return {"size": [int(H), int(W)], "counts": [total]}
    brk = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate([[idx[0]], idx[brk + 1]])
    ends = np.concatenate([idx[brk], [idx[-1]]]) + 1  # exclusive
    zeros = starts - np.concatenate([[0], ends[:-1]])
    ones = ends - starts
    counts = np.empty(2 * len(starts), np.int64)
    counts[0::2], counts[1::2] = zeros, ones
    counts = counts.tolist()
    if ends[-1] < total:
        counts.append(total - int(ends[-1]))
    return {"size": [int(H), int(W)], "counts": [int(c) for c in counts]}


def _decode_compressed_counts(s: str) -> list[int]:
    """pycocotools' compressed RLE string (6-bit chunks, offset 48, delta coding from the 3rd run)."""
    counts, p = [], 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_to_mask(rle: dict) -> np.ndarray:
    """(H,W) bool mask of a COCO RLE (uncompressed list or compressed string counts)."""
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (bytes, str)):
        counts = _decode_compressed_counts(counts.decode() if isinstance(counts, bytes) else counts)
    counts = np.asarray(counts, dtype=np.int64)
    if counts.sum() != h * w or np.any(counts < 0):
        raise ValueError(f"RLE counts sum to {int(counts.sum())}, expected {h}*{w}")
    values = np.arange(len(counts)) % 2 == 1
    flat = np.repeat(values, counts)
    return flat.reshape(w, h).T.copy()


def mask_to_polygons(mask: np.ndarray) -> list[list[float]]:
    """COCO polygons [[x1, y1, x2, y2, ...], ...] of a mask's outer contours (holes are not kept).

    COCO's coordinates put pixel i on [i, i + 1), and its decoders fill the pixels whose centres
    lie inside a polygon.  A contour through the boundary pixels' centres would lose half of every
    boundary pixel (a 29-px mask decoded to 20 px by pycocotools), so the contour is traced on the
    mask at twice the resolution, whose boundary centres lie a quarter pixel inside the mask's
    edge: every pixel centre then falls on its own side, and pycocotools decodes the mask exactly.
    """
    m2 = np.kron(np.ascontiguousarray(mask, dtype=np.uint8), np.ones((2, 2), np.uint8))
    contours, _ = cv2.findContours(m2, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [[float(v) for v in ((c.reshape(-1, 2).astype(float) + 0.5) / 2.0).ravel()] for c in contours]


def has_holes(mask: np.ndarray) -> bool:
    """Whether a mask (h,w) has a hole (background enclosed by it, 8-connected): a trocar's lumen
    seen from above is one, which COCO polygons cannot hold."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if not m.any():
        return False
    _, hierarchy = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    return hierarchy is not None and bool(np.any(hierarchy[0][:, 3] >= 0))


def polygons_to_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """(H,W) bool mask filled from COCO polygons: the pixels whose centres lie inside (the
    inverse of :func:`mask_to_polygons`).  cv2.fillPoly puts pixel centres on integers, hence the
    -0.5; 2 fractional bits (``shift=2``) keep the quarter-pixel vertices exact."""
    m = np.zeros((height, width), np.uint8)
    pts = [np.round((np.asarray(p, float).reshape(-1, 2) - 0.5) * 4.0).astype(np.int32) for p in polygons if len(p) >= 6]
    if pts:
        cv2.fillPoly(m, pts, 1, lineType=cv2.LINE_8, shift=2)
    return m > 0


def coco_bbox(mask: np.ndarray) -> list[int]:
    """COCO box [x, y, w, h] of a mask: w, h = columns/rows spanned; [0, 0, 0, 0] when empty."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    return [int(v) for v in cv2.boundingRect(m)] if m.any() else [0, 0, 0, 0]


def coco_annotation_from_mask(mask_visib: np.ndarray, segmentation: str | None = "rle",
                              offset: tuple[int, int] = (0, 0), image_size: tuple[int, int] | None = None) -> dict:
    """bbox, area and segmentation of a visible mask.

    mask_visib: (h,w) bool, the whole image or a crop of it at ``offset`` (x0, y0) in an image
    of ``image_size`` (W, H) (crops make the RLE/polygon cheap for tiny objects).
    segmentation: "rle", "polygon" or None.  A mask with a hole (the lumen) gets RLE even when
    polygons are asked for: COCO decoders fill every polygon, so the lumen's pixels would be
    counted as the object's, against ``area`` (pycocotools reads both; a polygon-only loader,
    such as detectron2 with ``mask_format="polygon"``, does not).
    """
    m = np.asarray(mask_visib, dtype=bool)
    x0, y0 = offset
    box = coco_bbox(m)
    if m.any():
        box[0] += x0
        box[1] += y0
    ann = {"bbox": box, "area": int(np.count_nonzero(m))}
    if segmentation == "rle":
        ann["segmentation"] = mask_to_rle(m, offset, image_size)
    elif segmentation == "polygon" and has_holes(m):
        ann["segmentation"] = mask_to_rle(m, offset, image_size)
    elif segmentation == "polygon":
        ann["segmentation"] = [[v + (x0 if i % 2 == 0 else y0) for i, v in enumerate(p)] for p in mask_to_polygons(m)]
    elif segmentation is not None:
        raise TrocarposeError(f"unknown segmentation format '{segmentation}' (expected rle, polygon or none)")
    return ann


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def coco_from_records(records: Sequence, categories: Sequence[dict] = (TROCAR_CATEGORY,)) -> dict:
    """coco.json content from :class:`trocarpose.datasets.bop.ImageRecord` s (ids from 1, in order)."""
    images, annotations = [], []
    for image_id, rec in enumerate(records, start=1):
        images.append({"id": image_id, "file_name": rec.rgb_file, "width": rec.width, "height": rec.height,
                       "scene_id": rec.scene_id, "im_id": rec.im_id})
        for ann in rec.coco_anns:
            a = {"id": len(annotations) + 1, "image_id": image_id, "category_id": 1, "iscrowd": 0}
            a.update(ann)
            annotations.append(a)
    return {"info": {"description": "trocarpose detection labels", "version": "1.0"},
            "images": images, "annotations": annotations, "categories": [dict(c) for c in categories]}


def bop_to_coco(root: str | os.PathLike, split: str | None = None, segmentation: str | None = "rle",
                out: str | os.PathLike | None = None) -> Path:
    """Write ``<split>/coco.json`` for an existing BOP dataset (e.g. real annotated images).

    Uses the visible masks when the dataset has them, else ``bbox_visib`` (or, lacking
    scene_gt_info.json, nothing can be said about visibility and the instance is skipped).
    """
    from .bop import ImageRecord, load_bop

    ds = load_bop(root, split=split)
    records = []
    for s in ds:
        rel = s.rgb_path.relative_to(ds.split_dir).as_posix()
        rec = ImageRecord(s.scene_id, s.im_id, rel, s.width, s.height, s.K.ravel().tolist())
        for i, inst in enumerate(s.instances):
            extra = {"gt_id": inst.gt_id, "obj_id": inst.obj_id}
            if inst.visib_fract is not None:
                extra["visib_fract"] = inst.visib_fract
            if inst.mask_visib_path is not None:
                m = s.load_mask(i, visible=True)
                if not m.any():
                    continue
                ann = coco_annotation_from_mask(m, segmentation)
            elif inst.bbox_visib is not None and inst.bbox_visib[2] >= 0:
                x, y, w, h = (int(v) for v in inst.bbox_visib)
                ann = {"bbox": [x, y, w + 1, h + 1], "area": (w + 1) * (h + 1)}
            else:
                continue
            ann.update(extra)
            rec.coco_anns.append(ann)
        records.append(rec)
    path = Path(out) if out is not None else ds.split_dir / "coco.json"
    save_json(path, coco_from_records(records))
    return path


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
@dataclass
class CocoAnnotation:
    """bbox: (4,) [x, y, w, h] px (COCO convention); segmentation: RLE dict, polygon list or None."""

    id: int
    bbox: np.ndarray
    category_id: int
    area: float
    iscrowd: int = 0
    segmentation: dict | list | None = None
    extra: dict = field(default_factory=dict)

    def mask(self, height: int, width: int) -> np.ndarray:
        """(H,W) bool mask of the segmentation (the filled box when there is none)."""
        seg = self.segmentation
        if isinstance(seg, dict):
            return rle_to_mask(seg)
        if isinstance(seg, list) and seg:
            return polygons_to_mask(seg, height, width)
        m = np.zeros((height, width), bool)
        x, y, w, h = (int(round(v)) for v in self.bbox)
        m[max(y, 0):y + h, max(x, 0):x + w] = True
        return m


@dataclass
class CocoImage:
    id: int
    file_name: str
    path: Path
    width: int
    height: int
    annotations: list[CocoAnnotation]
    extra: dict = field(default_factory=dict)

    def load_rgb(self, bgr: bool = False) -> np.ndarray:
        from ..io.frames import read_bgr8

        img = read_bgr8(self.path)
        if (img.shape[1], img.shape[0]) != (self.width, self.height):
            raise TrocarposeError(f"{self.path}: image is {img.shape[1]}x{img.shape[0]}, coco.json says {self.width}x{self.height}")
        return img if bgr else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@dataclass
class CocoDataset:
    path: Path
    images: list[CocoImage]
    categories: list[dict]

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i):
        return self.images[i]

    def __iter__(self):
        return iter(self.images)


def load_coco(path: str | os.PathLike, image_root: str | os.PathLike | None = None) -> CocoDataset:
    """Read a COCO detection file; image paths resolve against ``image_root`` (default: its folder).

    A missing file, bad JSON, missing fields or annotations of unknown images raise a
    TrocarposeError naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "coco.json"
    d = load_json(path, "COCO file")
    base = Path(image_root) if image_root is not None else path.parent
    if not isinstance(d, dict) or "images" not in d or "annotations" not in d:
        raise TrocarposeError(f"{path}: not a COCO file (needs 'images' and 'annotations')")
    images: dict[int, CocoImage] = {}
    try:
        for im in d["images"]:
            extra = {k: v for k, v in im.items() if k not in ("id", "file_name", "width", "height")}
            images[int(im["id"])] = CocoImage(int(im["id"]), im["file_name"], base / im["file_name"],
                                              int(im["width"]), int(im["height"]), [], extra)
    except (KeyError, TypeError, ValueError) as exc:
        raise TrocarposeError(f"{path}: malformed image entry (missing or bad {exc})") from None
    known = {"id", "image_id", "bbox", "category_id", "area", "iscrowd", "segmentation"}
    for a in d["annotations"]:
        try:
            img = images[int(a["image_id"])]
            bbox = np.asarray(a["bbox"], dtype=float).reshape(4)
            ann = CocoAnnotation(int(a.get("id", 0)), bbox, int(a.get("category_id", 1)),
                                 float(a.get("area", bbox[2] * bbox[3])), int(a.get("iscrowd", 0)),
                                 a.get("segmentation"), {k: v for k, v in a.items() if k not in known})
        except KeyError as exc:
            raise TrocarposeError(f"{path}: annotation {a.get('id', '?')}: unknown image or missing {exc}") from None
        except (TypeError, ValueError):
            raise TrocarposeError(f"{path}: annotation {a.get('id', '?')}: bbox must be 4 numbers") from None
        img.annotations.append(ann)
    return CocoDataset(path, [images[k] for k in sorted(images)], list(d.get("categories", [])))
