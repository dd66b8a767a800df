"""Box calibration of the detector: remove the constant offset and size bias of its output.

The shipped CenterNet-style detector puts its centres about 0.3 input px (0.6 full-image px) right
of and below the true amodal-box centre, on held-out images and on its own training crops alike,
whatever the centre's sub-cell position, and its boxes are about 3 % narrower than the amodal box.
A plausible cause: stride-2 convolutions with zero padding are not exactly mirror-equivariant, and a
network trained on randomly mirrored images cannot tell whether it looks at a mirrored one, so it
learns the average of the two biases.  Whatever the cause, a constant bias is what a calibration
removes: measured once at export on held-out images (medians: a few mismatched trocars do not pull
it) and subtracted at inference, like a camera's principal-point offset.  It matters downstream:
the pose network's crops are centred on the box, and shifting validation crops by the measured
0.6 px away from the true centre raises its mean axis error by about 0.3°.

Offsets are kept in the network's input pixels (full-image px x ``input_scale``), so the same
numbers hold at every pyramid level of the same network.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError, no_progress

MIN_PAIRS = 20  # fewer matched trocars than this give no trustworthy median


def fit_calibration(pred_boxes: np.ndarray, pred_centers: np.ndarray, gt_boxes: np.ndarray,
                    input_scale: float, min_pairs: int = MIN_PAIRS) -> dict:
    """Median offset and size ratio of detections matched to ground truth.

    pred_boxes (N,4) xywh and pred_centers (N,2) [full-image px] of detections matched to the
    amodal boxes gt_boxes (N,4) xywh [full px] (fully visible trocars, so that the box is not cut
    by the image border).  Centres follow the pixel-centre convention of
    :func:`trocarpose.detect.heatmap.box_centers` (centre x + w/2).
    Returns ``center_offset`` (du, dv) and ``box_offset`` (du, dv) [input px]: what to subtract
    from the predicted centre and box centre; ``box_scale`` (sw, sh): what the predicted width and
    height are to be divided by.  Fewer than ``min_pairs`` pairs: an error, not a guess.
    """
    pb = np.asarray(pred_boxes, float).reshape(-1, 4)
    pc = np.asarray(pred_centers, float).reshape(-1, 2)
    gb = np.asarray(gt_boxes, float).reshape(-1, 4)
    if not (len(pb) == len(pc) == len(gb)):
        raise ValueError(f"fit_calibration: {len(pb)} boxes, {len(pc)} centres, {len(gb)} ground-truth boxes")
    if len(gb) < max(int(min_pairs), 1):
        raise TrocarposeError(f"detector calibration: only {len(gb)} matched fully visible trocars "
                              f"(need {min_pairs}); use a larger calibration dataset")
    if np.any(gb[:, 2:] <= 0) or np.any(pb[:, 2:] <= 0):
        raise ValueError("fit_calibration: boxes need positive width and height")
    s = float(input_scale)
    g_c = gb[:, :2] + gb[:, 2:] / 2.0
    center = np.median(pc - g_c, axis=0) * s
    box = np.median((pb[:, :2] + pb[:, 2:] / 2.0) - (gb[:, :2] + gb[:, 2:] / 2.0), axis=0) * s
    scale = np.exp(np.median(np.log(pb[:, 2:] / gb[:, 2:]), axis=0))
    return {"center_offset": [float(v) for v in center], "box_offset": [float(v) for v in box],
            "box_scale": [float(v) for v in scale]}


def apply_calibration(boxes: np.ndarray, centers: np.ndarray, calibration: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated (boxes (K,4) xywh, centres (K,2)) [input px] from the decoded ones.

    The box keeps its (corrected) centre and its width and height are divided by ``box_scale``.
    ``calibration`` None or empty: returned unchanged.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    centers = np.asarray(centers, float).reshape(-1, 2)
    if not calibration:
        return boxes, centers
    c = centers - np.asarray(calibration["center_offset"], float)
    wh = boxes[:, 2:] / np.asarray(calibration["box_scale"], float)
    mid = boxes[:, :2] + boxes[:, 2:] / 2.0 - np.asarray(calibration["box_offset"], float)
    return np.concatenate([mid - wh / 2.0, wh], axis=1), c


def check_calibration(calibration, where: str) -> None:
    """Clear error for a garbled ``calibration`` block of detector.json."""
    if not isinstance(calibration, dict):
        raise TrocarposeError(f"{where}: calibration must be an object, got {type(calibration).__name__}")
    for key, positive in (("center_offset", False), ("box_offset", False), ("box_scale", True)):
        v = calibration.get(key)
        ok = (isinstance(v, list) and len(v) == 2
              and all(isinstance(q, (int, float)) and not isinstance(q, bool) and np.isfinite(q) for q in v))
        if not ok or (positive and min(v) <= 0) or (not positive and max(abs(q) for q in v) > 8.0):
            need = "2 positive numbers" if positive else "2 numbers of at most 8 input px"
            raise TrocarposeError(f"{where}: calibration.{key} must be {need}, got {v!r}")


def calibrate_detector(detector, dataset: str | Path, split: str | None = None, min_visib: float = 0.9,
                       progress: bool = True, min_pairs: int = MIN_PAIRS) -> dict:
    """Measure a detector's box calibration on a BOP dataset it was not trained on.

    Runs ``detector`` (uncalibrated) at its own threshold and test-time options, matches its
    detections to the ground truth as ``trocarpose eval`` does, and fits :func:`fit_calibration` on the
    pairs whose trocar is at least ``min_visib`` visible.  Returns the fit plus ``dataset``,
    ``split``, ``n_pairs`` and the median centre error [full px] before and after.
    """
    from tqdm import tqdm

    from ..datasets.bop import load_bop
    from ..evaluate.matching import match_detections
    from .heatmap import box_centers

    saved = detector.calibration
    detector.calibration = None
    pb, pc, gb = [], [], []
    try:
        samples = list(load_bop(dataset, split))
        if not samples:
            raise TrocarposeError(f"{dataset}: no images to calibrate the detector on (split {split!r})")
        for s in tqdm(samples, desc="calibrate detector", unit="img", file=sys.stderr, disable=not progress or no_progress(),
                      dynamic_ncols=True):
            boxes = np.array([i.bbox_obj for i in s.instances if i.bbox_obj is not None], float).reshape(-1, 4)
            vis = np.array([1.0 if i.visib_fract is None else i.visib_fract for i in s.instances
                            if i.bbox_obj is not None])
            if not len(boxes):
                continue
            dets = detector.detect(s.load_rgb(bgr=True))
            if not dets:
                continue
            pairs, _ = match_detections(np.array([d.center_px for d in dets]), box_centers(boxes, s.width, s.height),
                                        boxes, vis >= 0.1)
            for p, g in pairs:
                if vis[g] >= min_visib:
                    pb.append(dets[p].bbox); pc.append(dets[p].center_px); gb.append(boxes[g])
    finally:
        detector.calibration = saved
    pb, pc, gb = np.array(pb).reshape(-1, 4), np.array(pc).reshape(-1, 2), np.array(gb).reshape(-1, 4)
    s = float(detector.config["input_scale"])
    fit = fit_calibration(pb, pc, gb, s, min_pairs)
    g_c = gb[:, :2] + gb[:, 2:] / 2.0
    after = pc - np.asarray(fit["center_offset"]) / s  # an input-px offset is offset / s full px
    return {**fit, "dataset": str(dataset), "split": split, "n_pairs": int(len(gb)), "min_visib": float(min_visib),
            "median_center_error_px": {"before": float(np.median(np.linalg.norm(pc - g_c, axis=1))),
                                       "after": float(np.median(np.linalg.norm(after - g_c, axis=1)))}}
