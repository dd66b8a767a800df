"""CenterNet target encoding and peak decoding (numpy + OpenCV only: shared by training and inference).

Encoding (Zhou et al., "Objects as Points", arXiv:1904.07850, §3): each object puts a 2-D
Gaussian on a class heatmap at its centre, at output stride ``stride``; the size regression
and the sub-pixel offset are supervised at the centre cell only.

Differences from the paper, both for small trocars that may be cut by the image border:

* The regressed box is the *amodal* box (``bbox_obj``, the whole projected trocar) given as
  log-distances from the centre to its left/top/right/bottom edges (as in FCOS), so a trocar
  cut by the border still gets its full box (what a pose-network crop needs).
* The centre is the amodal box centre clipped into the image, so truncated trocars keep a
  peak inside the heatmap.

Coordinates: pixel centres at integers; an input pixel x maps to output coordinate x / stride
(CenterNet's convention), decoded back by (cell + offset) * stride.

Channel layout of the network output (7, H/stride, W/stride):
0: centre heatmap (after sigmoid), 1-4: log(l, t, r, b) distances [input px],
5-6: sub-pixel offset (dx, dy) in [0, 1) output cells (after sigmoid).
"""

from __future__ import annotations

import cv2
import numpy as np

N_OUT = 7


def gaussian_radius(w: float, h: float, min_overlap: float = 0.7) -> float:
    """CenterNet's Gaussian radius (output cells) for a box w x h (output cells).

    CornerNet's three-case corner-displacement bound (Law & Deng, ECCV 2018) exactly as
    CenterNet's ``gaussian_radius`` computes it.  That code takes the larger quadratic roots, so
    the radius is about twice what the stated IoU bound gives; it is kept as is because
    CenterNet's loss weights and sigma = (2r + 1) / 6 were tuned with it.  Scales linearly with
    the box size.
    """
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return float(min(r1, r2, r3))


# The heat map's peak is trained half a pixel up and left of the box centre (the box read as the
# pixel span [x, x+w), whose middle pixel centre is x + w/2 - 0.5).  The boxes are BOP's (their
# centre is x + w/2, a projected trocar's to 0.01 px), so decoding adds the half pixel back
# (detector.to_detections): a detection's center_px estimates box_centers, not target_centers.
HEAT_TARGET_SHIFT_PX = 0.5


def target_centers(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """The heat map's training targets (N,2) [px, in the image the boxes (N,4 xywh) are in]: the
    amodal box centres less HEAT_TARGET_SHIFT_PX, clipped into the image's pixel centres."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    c = boxes[:, :2] + boxes[:, 2:] / 2.0 - HEAT_TARGET_SHIFT_PX
    c[:, 0] = np.clip(c[:, 0], 0.0, width - 1.0)
    c[:, 1] = np.clip(c[:, 1], 0.0, height - 1.0)
    return c


def box_centers(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    """Amodal box centres (N,2) [px] (x + w/2, y + h/2 of (N,4) xywh boxes), clipped as a trocar
    cut by the border has its peak clipped (into [0.5, W - 0.5]): what a detection's center_px
    estimates, and what it is matched against."""
    return target_centers(boxes, width, height) + HEAT_TARGET_SHIFT_PX


def encode_targets(
    boxes: np.ndarray,
    width: int,
    height: int,
    stride: int = 4,
    ignore_boxes: np.ndarray | None = None,
    min_sigma: float = 0.6,
) -> dict[str, np.ndarray]:
    """Training targets for boxes (N,4) [x, y, w, h, input px] in a width x height input.

    Returns ``heat`` (1,h,w) Gaussian targets in [0,1]; ``ignore`` (1,h,w) 1 where the heatmap
    loss is switched off (boxes listed in ``ignore_boxes``: barely visible trocars, which are
    neither required nor punished); ``reg`` (6,h,w) log-ltrb + offset targets and ``reg_mask``
    (1,h,w) 1 at each object's centre cell. h = ceil(height / stride), w likewise.
    """
    ho, wo = -(-height // stride), -(-width // stride)
    heat = np.zeros((ho, wo), np.float32)
    ignore = np.zeros((ho, wo), np.float32)
    reg = np.zeros((6, ho, wo), np.float32)
    reg_mask = np.zeros((ho, wo), np.float32)
    yy, xx = np.mgrid[0:ho, 0:wo].astype(np.float32)

    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    centers = target_centers(boxes, width, height)
    order = np.argsort(-(boxes[:, 2] * boxes[:, 3]))  # small boxes last: they win their centre cell
    for i in order:
        x, y, w, h = boxes[i]
        if w <= 0 or h <= 0:
            continue
        cx, cy = centers[i]
        co = np.array([cx, cy]) / stride
        ci = np.clip(np.floor(co).astype(int), 0, [wo - 1, ho - 1])
        r = gaussian_radius(w / stride, h / stride)
        sigma = max((2 * max(r, 0.0) + 1) / 6.0, min_sigma)
        g = np.exp(-((xx - ci[0]) ** 2 + (yy - ci[1]) ** 2) / (2 * sigma**2))
        np.maximum(heat, g, out=heat)
        heat[ci[1], ci[0]] = 1.0
        ltrb = np.array([cx - (x - 0.5), cy - (y - 0.5), x + w - 0.5 - cx, y + h - 0.5 - cy])
        reg[:4, ci[1], ci[0]] = np.log(np.maximum(ltrb, 0.5))
        reg[4:, ci[1], ci[0]] = np.clip(co - ci, 0.0, 0.999)
        reg_mask[ci[1], ci[0]] = 1.0
    if ignore_boxes is not None:
        ib = np.asarray(ignore_boxes, dtype=float).reshape(-1, 4)
        for c, (x, y, w, h) in zip(target_centers(ib, width, height), ib):
            r = max(w, h) / 2.0 / stride + 1.0
            m = (xx - c[0] / stride) ** 2 + (yy - c[1] / stride) ** 2 <= r**2
            ignore[m & (heat < 1.0)] = 1.0
    return {"heat": heat[None], "ignore": ignore[None], "reg": reg, "reg_mask": reg_mask[None]}


def extract_peaks(
    heat: np.ndarray, threshold: float = 0.3, max_peaks: int = 50, kernel: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of a heatmap (h,w) above ``threshold``: CenterNet's max-pool NMS with cv2.dilate.

    Returns (cells (K,2) int [x, y], scores (K,)), best first, at most ``max_peaks``.
    Plateaus (equal neighbours) keep only their first cell in raster order.
    """
    heat = np.ascontiguousarray(heat, dtype=np.float32)
    dil = cv2.dilate(heat, np.ones((kernel, kernel), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    ys, xs = np.nonzero((heat >= dil) & (heat >= threshold))
    scores = heat[ys, xs]
    order = np.argsort(-scores, kind="stable")
    cells, scores = np.stack([xs, ys], 1)[order], scores[order]
    # A plateau (equal neighbours) passes the max test at every cell: keep its best-ranked one.
    r = kernel // 2
    keep: list[int] = []
    for i, (x, y) in enumerate(cells):
        if all(abs(x - cells[j, 0]) > r or abs(y - cells[j, 1]) > r for j in keep):
            keep.append(i)
            if len(keep) >= max_peaks:
                break
    cells, scores = cells[keep].reshape(-1, 2), scores[keep]
    return cells.astype(int), scores.astype(float)


def decode(
    out: np.ndarray, stride: int = 4, threshold: float = 0.3, max_peaks: int = 50
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Network output (7,h,w) -> (boxes (K,4) xywh, centres (K,2), scores (K,)) in input pixels."""
    cells, scores = extract_peaks(out[0], threshold, max_peaks)
    if len(cells) == 0:
        return np.zeros((0, 4)), np.zeros((0, 2)), np.zeros(0)
    x, y = cells[:, 0], cells[:, 1]
    ltrb = np.exp(out[1:5, y, x].T.astype(float))
    off = out[5:7, y, x].T.astype(float)
    c = (cells + off) * stride
    x0, y0 = c[:, 0] - ltrb[:, 0] + 0.5, c[:, 1] - ltrb[:, 1] + 0.5
    x1, y1 = c[:, 0] + ltrb[:, 2] + 0.5, c[:, 1] + ltrb[:, 3] + 0.5
    boxes = np.stack([x0, y0, x1 - x0, y1 - y0], 1)
    return boxes, c, scores
