"""One-to-one matching of predictions to ground truth by image distance (Hungarian algorithm)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def match_by_distance(pred_xy: np.ndarray, gt_xy: np.ndarray, max_dist: np.ndarray | float) -> list[tuple[int, int]]:
    """Minimum-total-distance one-to-one assignment with a gate.

    pred_xy (P,2), gt_xy (G,2) [px]; max_dist: scalar or (G,) per-ground-truth gate [px].
    Returns (pred index, gt index) pairs with distance <= the gate, sorted by gt index.
    Solved with scipy's linear_sum_assignment (Crouse, "On implementing 2D rectangular
    assignment algorithms", IEEE TAES 2016); pairs beyond the gate get a prohibitive cost so
    they never displace a valid pair.
    """
    pred_xy = np.asarray(pred_xy, float).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, float).reshape(-1, 2)
    if len(pred_xy) == 0 or len(gt_xy) == 0:
        return []
    gate = np.broadcast_to(np.asarray(max_dist, float), (len(gt_xy),))
    d = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
    valid = d <= gate[None, :]  # False for a NaN centre (a pose behind the camera has no pixel)
    big = 1e6 + (float(d[valid].max()) if valid.any() else 0.0)
    rows, cols = linear_sum_assignment(np.where(valid, d, big))
    pairs = [(int(r), int(c)) for r, c in zip(rows, cols) if valid[r, c]]
    return sorted(pairs, key=lambda rc: rc[1])


def detection_gate_px(gt_boxes: np.ndarray, frac: float = 0.5, min_px: float = 4.0) -> np.ndarray:
    """Matching gate per ground truth (G,) [px]: half the long side of its box, at least ``min_px``.

    A centre estimate farther than half the trocar's size from the truth no longer points at
    that trocar (for 15-30 px trocars, 7.5-15 px).
    """
    b = np.asarray(gt_boxes, float).reshape(-1, 4)
    return np.maximum(frac * np.maximum(b[:, 2], b[:, 3]), min_px)


def match_detections(
    pred_xy: np.ndarray, gt_xy: np.ndarray, gt_boxes: np.ndarray, counted: np.ndarray
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Match predictions to counted ground truth, then let leftovers claim uncounted (barely visible) ones.

    pred_xy (P,2), gt_xy (G,2) [px]; gt_boxes (G,4) xywh [px] (for the gate); counted (G,) bool:
    the ground truth that recall is computed over.  Returns (pairs with counted ground truth,
    pairs with uncounted ground truth); predictions in the second list are neither true nor
    false positives (BOP/COCO "ignore" semantics).  Indices are into pred_xy and gt_xy.
    """
    pred_xy = np.asarray(pred_xy, float).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, float).reshape(-1, 2)
    counted = np.asarray(counted, bool).reshape(-1)
    gate = detection_gate_px(gt_boxes)
    ci = np.nonzero(counted)[0]
    pairs = [(p, int(ci[g])) for p, g in match_by_distance(pred_xy, gt_xy[ci], gate[ci])]
    ui = np.nonzero(~counted)[0]
    left = np.setdiff1d(np.arange(len(pred_xy)), [p for p, _ in pairs])
    ignored = []
    if len(ui) and len(left):
        ignored = [(int(left[p]), int(ui[g])) for p, g in match_by_distance(pred_xy[left], gt_xy[ui], gate[ui])]
    return pairs, ignored


def label_detections(pred_xy: np.ndarray, gt_xy: np.ndarray, gt_boxes: np.ndarray, counted: np.ndarray) -> np.ndarray:
    """(P,) int label per prediction, from :func:`match_detections`: 1 true positive, 0 false
    positive, -1 ignored (it matched a barely visible, uncounted trocar)."""
    pairs, ignored = match_detections(pred_xy, gt_xy, gt_boxes, counted)
    lab = np.zeros(len(np.asarray(pred_xy).reshape(-1, 2)), int)
    lab[[p for p, _ in pairs]] = 1
    lab[[p for p, _ in ignored]] = -1
    return lab


def counts_at_thresholds(pred_xy: np.ndarray, scores: np.ndarray, gt_xy: np.ndarray, gt_boxes: np.ndarray,
                         counted: np.ndarray, thresholds) -> dict[float, tuple[int, int]]:
    """{threshold: (true positives, counted predictions)} for one image, the predictions with
    score >= threshold matched afresh at each threshold (a one-to-one assignment depends on which
    predictions take part); ignored predictions are not counted (see :func:`match_detections`)."""
    pred_xy = np.asarray(pred_xy, float).reshape(-1, 2)
    scores = np.asarray(scores, float).reshape(-1)
    out = {}
    for t in thresholds:
        pairs, ignored = match_detections(pred_xy[scores >= t], gt_xy, gt_boxes, counted)
        out[t] = (len(pairs), int((scores >= t).sum()) - len(ignored))
    return out
