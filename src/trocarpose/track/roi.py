"""Detection around predicted tracks: square regions of interest, run through the same detector.

The shipped detector is fully convolutional (CenterNet at a fixed input scale), so a crop at
full resolution is seen at exactly the scale it was trained for; only the crop side must be a
multiple of the network's input multiple divided by its input scale (16 / 0.5 = 32 px).
"""

from __future__ import annotations

import numpy as np

from ..types import Detection


def detect_on(detector, image: np.ndarray, threshold: float | None = None) -> list[Detection]:
    """``detector.detect`` on ``image`` (a full frame, a region or a band), keeping only detections
    with a finite box whose visible centre (``center_px``) lies inside that image: boxes are read in
    its pixels, so one outside it (a detector that ignores its input, e.g. a replay of full-frame
    boxes) would be placed wrong.  The amodal box of a trocar mostly out of view may reach past
    the border; its visible centre may not."""
    dets = detector.detect(image) if threshold is None else detector.detect(image, threshold=threshold)
    h, w = image.shape[:2]
    out = []
    for d in dets:
        c = np.asarray(d.center_px, dtype=float)
        if np.all(np.isfinite(d.bbox)) and np.all(np.isfinite(c)) and 0.0 <= c[0] <= w and 0.0 <= c[1] <= h:
            out.append(d)
    return out


def roi_square(center: np.ndarray, box_size: float, scale: float, min_side: int, multiple: float,
               width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) [px] of a square of side ~ ``scale`` x ``box_size`` (>= ``min_side``,
    rounded up to ``multiple``) centred on ``center`` (u, v) and shifted to lie inside the image."""
    side = max(float(min_side), float(scale) * float(box_size))
    side = int(np.ceil(side / multiple) * multiple)
    w, h = min(side, width), min(side, height)
    x0 = int(np.clip(round(center[0] - w / 2.0), 0, width - w))
    y0 = int(np.clip(round(center[1] - h / 2.0), 0, height - h))
    return x0, y0, w, h


def detect_in_rois(detector, image: np.ndarray, boxes: list[np.ndarray], scale: float = 3.0,
                   min_side: int = 64, multiple: float = 32, threshold: float | None = None,
                   edge_px: float = 2.0) -> list[Detection]:
    """Run ``detector.detect`` on one square crop per predicted box (x, y, w, h) [px].

    Returns full-image detections, duplicates from overlapping regions merged (centres closer
    than half a box: the higher score wins).  ``threshold`` is passed to the detector when set.
    A box cut by a crop edge inside the image is part of a trocar the region does not hold whole
    (one that moved by a box or more, a sudden pan): its centre and size are wrong, so the
    detector runs once more on a region centred on it, and the whole box found there is kept.
    """
    H, W = image.shape[:2]
    found: list[Detection] = []

    def run(c, size):  # -> (whole detections, cut ones), in full-image pixels
        x0, y0, w, h = roi_square(c, size, scale, min_side, multiple, W, H)
        crop = image[y0:y0 + h, x0:x0 + w]
        dets = detect_on(detector, crop, threshold)
        whole, cut = [], []
        for d in dets:
            lx, ly, bw, bh = (float(v) for v in d.bbox)  # crop pixels
            is_cut = ((x0 > 0 and lx < edge_px) or (y0 > 0 and ly < edge_px)
                      or (x0 + w < W and lx + bw > w - edge_px) or (y0 + h < H and ly + bh > h - edge_px))
            det = Detection(bbox=np.array([lx + x0, ly + y0, bw, bh]), score=float(d.score),
                            center_px=np.asarray(d.center_px) + (x0, y0))
            (cut if is_cut else whole).append(det)
        return whole, cut

    for b in boxes:
        b = np.asarray(b, dtype=float)
        c = b[:2] + b[2:] / 2.0
        if not np.all(np.isfinite(c)) or not (-b[2] <= c[0] <= W + b[2] and -b[3] <= c[1] <= H + b[3]):
            continue  # predicted out of view
        size = max(b[2], b[3])
        whole, cut = run(c, size)
        found += whole
        for d in cut:
            found += run(np.asarray(d.center_px, float), size)[0]
    return merge_duplicates(found)


def merge_duplicates(dets: list[Detection], radius: float = 0.5) -> list[Detection]:
    """Greedy merge by score: drop a detection whose centre is within ``radius`` x box size of a
    better one (a trocar seen by two overlapping regions)."""
    out: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        s = max(d.bbox[2], d.bbox[3], 1.0)
        if all(np.linalg.norm(d.center_px - o.center_px) > radius * max(s, o.bbox[2], o.bbox[3]) for o in out):
            out.append(d)
    return out


def scan_band(step: int, n: int, width: int, height: int, overlap: int = 64, multiple: float = 32) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the ``step``-th of ``n`` horizontal bands that together cover the image.

    Consecutive bands overlap by ``overlap`` px (>= twice the largest trocar box), so every trocar
    lies entirely inside at least one band; heights are rounded up to ``multiple``.
    """
    n = max(int(n), 1)
    pitch = int(np.ceil(height / n))
    h = min(int(np.ceil((pitch + overlap) / multiple) * multiple), height)
    y0 = int(np.clip((step % n) * pitch - overlap // 2, 0, height - h))
    return 0, y0, width, h


def detect_in_band(detector, image: np.ndarray, band: tuple[int, int, int, int], threshold: float | None = None,
                   edge_px: float = 2.0) -> list[Detection]:
    """Detections inside one band (full-image pixels).  Boxes cut by an inner band edge are dropped:
    the overlapping neighbour band sees that trocar whole."""
    x0, y0, w, h = band
    H = image.shape[0]
    crop = image[y0:y0 + h, x0:x0 + w]
    dets = detect_on(detector, crop, threshold)
    out = []
    for d in dets:
        bb = np.asarray(d.bbox, dtype=float).copy()
        top_cut = y0 > 0 and bb[1] < edge_px
        bottom_cut = y0 + h < H and bb[1] + bb[3] > h - edge_px
        if top_cut or bottom_cut:
            continue
        bb[:2] += (x0, y0)
        out.append(Detection(bbox=bb, score=float(d.score), center_px=np.asarray(d.center_px) + (x0, y0)))
    return out
