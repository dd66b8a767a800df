"""``trocarpose eval``: detection + 5-DoF pose on a BOP dataset against its ground truth.

Matching: per image, predictions are assigned one-to-one to ground truth by the distance
between the predicted trocar centre (the detection's ``center_px``) and the ground-truth centre
(the centre of ``bbox_obj``, clipped into the image: what the detector is trained to find),
Hungarian algorithm with a gate of half the trocar's box size (:mod:`.matching`).

Which ground truth counts (BOP practice, Hodaň et al. 2018/2020): instances with
``visib_fract >= 0.1``.  Predictions that land on an uncounted (less than 10 % visible)
instance are ignored rather than called false positives.  ``details.json`` reports recall per
visibility bin, including the uncounted one.

Outputs in DIR: metrics.json (the issue's keys only), details.json (settings, counts by
visibility, provenance), per_sample.csv (one row per ground-truth instance), axis_error.png,
translation_error.png, timing.png (the paper's Figs. 7-9).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..datasets.bop import dataset_fingerprint
from ..errors import TrocarposeError, no_progress, stop_word
from ..geometry import angle_between_deg, roll_error_deg, rotation_error_deg
from ..geometry.symmetry import NONE as NO_SYMMETRY, nearest_truth
from ..types import Detection
from .bootstrap import evaluation_cis
from .matching import counts_at_thresholds, match_detections
from .metrics import (DEPTH_BINS_MM, compute_metrics, counts_by_visibility, pose_errors, pose_figures_by_bin,
                      rotation_metrics, uncertainty_calibration, visibility_bins)

MIN_VISIB = 0.1


def _gt_centers(boxes: np.ndarray, width: int, height: int) -> np.ndarray:
    from ..detect.heatmap import box_centers

    return box_centers(boxes, width, height)


def _gt_tilt_deg(inst, sym) -> float:
    """The ground truth's tilt from the view ray [deg] (0: seen end-on), the same for all poses it
    looks alike in (the smallest of theirs: a part turned over is seen from the other end), so
    that it slices every model's errors, and missed trocars, alike."""
    from ..geometry.symmetry import equivalent_poses

    if not sym.discrete:
        return float(angle_between_deg(inst.axis, -inst.t))
    Rs, ts = equivalent_poses(inst.R, inst.t, sym)
    return float(np.nanmin(angle_between_deg(Rs[:, :, 2], -ts)))


def _symmetries(ds, estimator) -> dict:
    """obj_id -> the symmetry its models_info.json entry states (those without one, or with one
    this project cannot use: none, said), with a note where the pose model reads out what the
    stated symmetry makes meaningless, or was trained with another symmetry than the data state."""
    from ..geometry.symmetry import describe, same_symmetry

    syms = {}
    for oid in ds.obj_ids:
        try:
            sym = ds.symmetry(oid)
        except TrocarposeError as exc:
            print(f"eval: note: {exc}; object {oid} is scored as listed, without its symmetry", file=sys.stderr)
            continue
        if sym is None:
            continue
        syms[oid] = sym
        if getattr(estimator, "mode", None) == "so3" and sym.continuous_z:
            print(f"eval: note: {ds.models_info_path}: object {oid} is symmetric about its z axis, so its roll "
                  "cannot be seen: the so3 model's rotation and roll errors measure nothing (the axis error does)",
                  file=sys.stderr)
        own = getattr(estimator, "symmetry", None)
        if getattr(estimator, "symmetry_stated", False) and own is not None and not same_symmetry(own, sym):
            print(f"eval: note: the pose model was trained on an object {describe(own)} (pose.json \"symmetry\"), "
                  f"but {ds.models_info_path} states object {oid} {describe(sym)}: another object's model, or "
                  "another listing of it", file=sys.stderr)
        if sym.discrete:
            print(f"eval: object {oid}: scored against the nearest of its {len(sym.rotations)} equivalent poses "
                  f"(models_info.json symmetries_discrete)", file=sys.stderr)
    return syms


def evaluate_dataset(root, split: str | None = "test", out: str | Path | None = None, model_dir=None,
                     refine: bool | None = None, gt_boxes: bool = False, detect_only: bool = False,
                     min_visib: float = MIN_VISIB, max_images: int | None = None,
                     progress: bool = True, verify: bool = True, tta: str | None = None,
                     threshold_scan: list[float] | None = None, detector_flip: bool | None = None,
                     recrop: bool | None = None, obj_id: int | None = None) -> dict:
    """Run the pipeline over a BOP split; returns metrics.json's content (and writes DIR if ``out``).

    ``refine``: None runs the geometric refinement as the pose model's config says, True forces it
    on, False off.  ``threshold_scan``: detector score thresholds at which detection recall and
    precision are also counted (details.json ``detection_by_threshold``); the pipeline itself runs
    at the detector's own threshold, so the main metrics do not change.  ``detector_flip``: force
    the detector's test-time flip on or off (None: its config's ``flip_tta``).  ``recrop``: the
    pose's second, re-centred pass on or off (None: the pose model's ``recrop``).  ``obj_id``: the
    trocar's object id in scene_gt.json, when it lists other objects too (None: the only one)."""
    from tqdm import tqdm

    from ..datasets.bop import load_trocars

    if max_images is not None and max_images < 1:
        raise TrocarposeError(f"--max-images: must be >= 1 (or left out for all images), got {max_images}")
    if not (np.isfinite(min_visib) and 0.0 <= min_visib <= 1.0):
        raise TrocarposeError(f"--min-visib: must be a visible fraction in [0, 1], got {min_visib}")
    # Every instance is scored as a trocar to find: another object a user's data labels (an
    # instrument, a port) would count as a miss, silently
    ds = load_trocars(root, split, obj_id, "a missed trocar")
    if ds.unlisted_images:
        u = ds.unlisted_images
        print(f"eval: note: {len(u)} image(s) have no scene_gt.json entry and are not evaluated ({u[0]}"
              + (" ..." if len(u) > 1 else "") + ")", file=sys.stderr)
    samples = list(ds)[: max_images] if max_images is not None else list(ds)
    if not samples:
        if ds.unlisted_images:
            raise TrocarposeError(f"{root}: split '{split}' has no annotated image (its {len(ds.unlisted_images)} "
                                  "image(s) have no scene_gt.json entry)")
        raise TrocarposeError(f"{root}: split '{split}' holds no images")
    for s in samples:  # before any work: the matching gate is defined on the amodal box
        info_path = s.rgb_path.parent.parent / "scene_gt_info.json"
        if any(i.bbox_obj is None for i in s.instances):
            raise TrocarposeError(f"{info_path}: image {s.im_id}: needs "
                                  "bbox_obj for every instance (BOP scene_gt_info.json; missing or incomplete)")
        for i in s.instances:
            vf = "(none)" if i.visib_fract is None else f"{i.visib_fract:g}"
            # BOP writes [-1, -1, -1, -1] for an instance no pixel of which is seen: it can be
            # matched to nothing, so counted it would turn its own detection into a false positive
            if (i.visib_fract is None or i.visib_fract >= min_visib) and min(i.bbox_obj[2], i.bbox_obj[3]) <= 0:
                where = f"{info_path}: image {s.im_id}: instance {i.gt_id}: bbox_obj {[int(v) for v in i.bbox_obj]} has no size"
                if i.visib_fract is not None and i.visib_fract <= 0:  # BOP's own unseen instance: the option counts it
                    raise TrocarposeError(f"{where} (nothing of it is seen): --min-visib {min_visib:g} counts such "
                                          "instances; give --min-visib above 0")
                raise TrocarposeError(f"{where}, but visib_fract {vf} counts it as seen")
            x, y, w, h = (float(v) for v in i.bbox_obj)
            if ((i.visib_fract is None or (i.visib_fract >= min_visib and i.visib_fract > 0))
                    and (x >= s.width or y >= s.height or x + w <= 0 or y + h <= 0)):
                # nothing of it in the image: no detection can be matched to it (--gt-boxes named
                # it only as "detection k", not the file)
                raise TrocarposeError(f"{info_path}: image {s.im_id}: instance {i.gt_id}: bbox_obj "
                                      f"{[int(v) for v in i.bbox_obj]} lies off the {s.width}x{s.height} image, but "
                                      f"visib_fract {vf} counts it as seen")
    detector = None
    if not gt_boxes:
        from ..detect import Detector

        detector = Detector.from_dir(model_dir, verify=verify, flip=detector_flip)
    scan = sorted(float(t) for t in threshold_scan) if threshold_scan else []
    if scan and gt_boxes:
        raise TrocarposeError("--threshold-scan: counts the detector's boxes at each threshold; --gt-boxes runs "
                              "without the detector")
    if scan and any(not 0.0 < t < 1.0 for t in scan):
        raise TrocarposeError(f"--threshold-scan: thresholds must lie in (0, 1), got {scan}")
    scan_counts = {t: [0, 0] for t in scan}  # threshold -> [true positives, predictions]
    estimator = None
    if not detect_only:
        from ..detect.predict import load_pose_estimator

        estimator = load_pose_estimator(model_dir, tta=tta, recrop=recrop)

    syms = _symmetries(ds, estimator) if estimator is not None else {}
    n_gt = n_pred = n_tp = 0
    ms_det, ms_pose, rows = [], [], []
    axis_t, axis_e, t_t, t_e, pos_sigma = [], [], [], [], []
    rot_full, roll = [], []  # whole-rotation and roll errors [deg] of an so3 model's poses (NaN for an axis)
    vis_m, depth_m = [], []  # the ground truth's visible fraction and depth per matched trocar
    vis_all, det_all = [], []
    img_counts, img_of_match = [], []  # per image (counted gt, predictions, true positives); image of each pose error
    img_ids = []  # (scene_id, im_id) of each image, beside img_counts
    per_image = (ms_det, ms_pose, rows, axis_t, axis_e, t_t, t_e, pos_sigma, vis_m, depth_m, vis_all, det_all,
                 img_counts, img_of_match, img_ids, rot_full, roll)
    dup = []  # the same trocar listed twice in an image: its copy would count as one more miss
    for s in samples:
        seen = set()
        for i in s.instances:
            key = (i.obj_id, tuple(np.round(np.asarray(i.R, float).ravel(), 6)), tuple(np.round(np.asarray(i.t, float), 4)))
            if key in seen:
                dup.append(f"scene {s.scene_id} image {s.im_id} gt {i.gt_id}")
            seen.add(key)
    if dup:
        print(f"eval: {len(dup)} ground-truth instance(s) repeat another of their image (same object and pose, "
              f"scene_gt.json): each copy counts as a trocar to find ({_first_few(dup)})", file=sys.stderr)
    # what compare tells the data by; taken before the images (seconds on a big split), so that
    # nothing slow stands between the last image and the outputs a Ctrl-C would then lose
    fingerprint = dataset_fingerprint(root, ds.split, mtimes=False) if out is not None else None
    no_vf = [f"scene {s.scene_id} image {s.im_id} gt {i.gt_id}" for s in samples for i in s.instances
             if i.visib_fract is None]
    if no_vf:  # counted as fully visible: say so, as it moves the recall
        print(f"eval: {len(no_vf)} ground-truth instance(s) have no visib_fract (scene_gt_info.json): counted as "
              f"fully visible ({_first_few(no_vf)})", file=sys.stderr)
    stopped = None  # "interrupted" (Ctrl-C) or "terminated" (SIGTERM): the figures are of the images done
    bar = tqdm(samples, desc="eval", unit="img", file=sys.stderr, disable=not progress or no_progress(), dynamic_ncols=True)
    for s in bar:
        # Ctrl-C keeps the images already evaluated: the one in progress is undone to this mark
        mark = ([len(v) for v in per_image], (n_gt, n_pred, n_tp), {t: list(c) for t, c in scan_counts.items()})
        try:
            img = s.load_rgb(bgr=True)
            cam = s.camera
            insts = s.instances
            boxes = np.array([i.bbox_obj for i in insts], float).reshape(-1, 4) if insts else np.zeros((0, 4))
            vis = np.array([1.0 if i.visib_fract is None else i.visib_fract for i in insts], float)
            counted = vis >= min_visib
            gt_c = _gt_centers(boxes, s.width, s.height)
            if detector is not None:
                detector.match_camera(cam)
            t0 = time.perf_counter()
            if gt_boxes:
                dets = [Detection(bbox=boxes[k], score=1.0, center_px=gt_c[k]) for k in np.nonzero(counted)[0]]
            elif scan:
                own = detector.score_threshold
                cand = detector.detect(img, threshold=min(scan[0], own))
                dets = [d for d in cand if d.score >= own]
            else:
                dets = detector.detect(img)
            t1 = time.perf_counter()
            if scan:
                per_t = counts_at_thresholds([d.center_px for d in cand], [d.score for d in cand], gt_c, boxes,
                                             counted, scan)
                for t, (tp, npred) in per_t.items():
                    scan_counts[t][0] += tp
                    scan_counts[t][1] += npred
            poses = estimator.estimate(img, cam, dets, refine=refine) if (estimator is not None and dets) else []
            t2 = time.perf_counter()
            ms_det.append(0.0 if gt_boxes else 1000 * (t1 - t0))
            ms_pose.append(1000 * (t2 - t1) if estimator is not None else 0.0)
            if estimator is not None:
                pred_c = np.array([p.detection.center_px if p.detection is not None else cam.project(p.position_mm[None])[0]
                                   for p in poses]).reshape(-1, 2)
                scores = [p.score for p in poses]
            else:
                pred_c = np.array([d.center_px for d in dets]).reshape(-1, 2)
                scores = [d.score for d in dets]
            pairs, ignored = match_detections(pred_c, gt_c, boxes, counted)
            n_gt += int(counted.sum())
            n_pred += len(pred_c) - len(ignored)
            n_tp += len(pairs)
            img_counts.append((int(counted.sum()), len(pred_c) - len(ignored), len(pairs)))
            img_ids.append((s.scene_id, s.im_id))
            matched = {g: p for p, g in pairs + ignored}
            for g, inst in enumerate(insts):
                row = {"scene_id": s.scene_id, "im_id": s.im_id, "gt_id": inst.gt_id, "obj_id": inst.obj_id,
                       "visib_fract": vis[g],
                       "counted": bool(counted[g]), "detected": g in matched, "score": "", "center_err_px": "",
                       "axis_err_deg": "", "dx_mm": "", "dy_mm": "", "dz_mm": "", "euclid_mm": "",
                       # the ground truth's conditions, to slice the errors by (e.g. the 110-190 mm of real use)
                       "gt_z_mm": float(inst.t[2]), "gt_tilt_deg": _gt_tilt_deg(inst, syms.get(inst.obj_id, NO_SYMMETRY)),  # 0: seen end-on
                       "gt_box_px": float(max(boxes[g][2], boxes[g][3])),
                       # the estimator's 1-sigma position uncertainty (empty without one)
                       "sigma_x_mm": "", "sigma_y_mm": "", "sigma_z_mm": "",
                       # the network's estimate of visib_fract (visible / amodal mask)
                       "pred_visible_fraction": "",
                       # an so3 model's whole-rotation error and its part about the model z (empty for an axis)
                       "rotation_err_deg": "", "roll_err_deg": ""}
                if g in matched:  # pose errors are also reported for uncounted ones in the CSV, not in metrics
                    p = matched[g]
                    row["score"] = float(scores[p])
                    row["center_err_px"] = float(np.linalg.norm(pred_c[p] - gt_c[g]))
                    if estimator is not None:
                        q = poses[p]
                        rot = getattr(q, "rotation", None)
                        # a symmetric object is scored against its nearest look-alike pose (BOP)
                        R_g, t_g = nearest_truth(inst.R, inst.t, syms.get(inst.obj_id, NO_SYMMETRY), rot, q.axis)
                        e = pose_errors(R_g[:, 2][None], q.axis[None], t_g[None], q.position_mm[None])
                        e_rot = e_roll = float("nan")
                        if rot is not None:
                            e_rot = float(rotation_error_deg(R_g, rot))
                            e_roll = float(roll_error_deg(R_g, rot))
                            row.update(rotation_err_deg=e_rot, roll_err_deg=e_roll)
                        if counted[g]:
                            img_of_match.append(len(img_counts) - 1)
                            axis_t.append(R_g[:, 2])
                            axis_e.append(q.axis)
                            t_t.append(t_g)
                            t_e.append(q.position_mm)
                            vis_m.append(vis[g])
                            depth_m.append(float(inst.t[2]))
                            rot_full.append(e_rot)
                            roll.append(e_roll)
                            pos_sigma.append(q.position_uncertainty_mm if q.position_uncertainty_mm is not None
                                             else np.full(3, np.nan))
                        if q.extras.get("visible_fraction") is not None:
                            row["pred_visible_fraction"] = float(q.extras["visible_fraction"])
                        if q.position_uncertainty_mm is not None:
                            row.update(zip(("sigma_x_mm", "sigma_y_mm", "sigma_z_mm"), map(float, q.position_uncertainty_mm)))
                        row.update(axis_err_deg=float(e["axis_deg"][0]), dx_mm=float(e["t_signed"][0, 0]),
                                   dy_mm=float(e["t_signed"][0, 1]), dz_mm=float(e["t_signed"][0, 2]),
                                   euclid_mm=float(e["t_euclid"][0]))
                rows.append(row)
                vis_all.append(vis[g])
                det_all.append(g in matched)
        except KeyboardInterrupt as exc:
            bar.close()
            for v, n in zip(per_image, mark[0]):
                del v[n:]
            (n_gt, n_pred, n_tp), scan_counts = mark[1], mark[2]
            if not img_counts or out is None:  # nothing kept, or nowhere to keep it: the caller stops
                raise
            stopped = stop_word(exc)
            print(f"eval: {stopped} after {len(img_counts)} of {len(samples)} images; the figures are of those",
                  file=sys.stderr)
            break
    err = pose_errors(np.array(axis_t).reshape(-1, 3), np.array(axis_e).reshape(-1, 3),
                      np.array(t_t).reshape(-1, 3), np.array(t_e).reshape(-1, 3))
    metrics = compute_metrics(n_gt, n_pred, n_tp, err["axis_deg"], err["t_signed"], np.array(ms_det),
                              np.array(ms_pose))
    metrics.update(rotation_metrics(np.array(rot_full, float), np.array(roll, float)))
    by_threshold = []
    for t, (tp, npred) in scan_counts.items():
        r = tp / n_gt if n_gt else None
        p = tp / npred if npred else None
        by_threshold.append({"threshold": t, "recall": r, "precision": p, "n_tp": tp, "n_pred": npred,
                             "f1": (2 * r * p / (r + p) if r is not None and p is not None and r + p > 0 else None)})
    metrics_details = {"detection_by_threshold": by_threshold} if scan else {}
    counts = np.array(img_counts, float).reshape(-1, 3)
    ci = evaluation_cis(len(counts), counts[:, 0], counts[:, 1], counts[:, 2], np.array(img_of_match, int),
                        None if estimator is None else err["axis_deg"], None if estimator is None else err["t_signed"])
    pos_sigma = np.array(pos_sigma, float).reshape(-1, 3) if estimator is not None else None
    pos_cal = uncertainty_calibration(err["t_signed"], pos_sigma) if estimator is not None else None
    # the ground-truth conditions the pose figures are broken down by: (values, bins)
    conditions = {} if estimator is None else {"visible fraction": (vis_m, visibility_bins(min_visib)),
                                               "depth [mm]": (depth_m, DEPTH_BINS_MM)}
    by = {key: pose_figures_by_bin(v, bins, err["axis_deg"], err["t_signed"])
          for key, (v, bins) in zip(("pose_by_visibility", "pose_by_depth_mm"), conditions.values())}
    if out is not None:
        write_outputs(Path(out), metrics, err, rows, ms_det, ms_pose, {
            "dataset": str(Path(root).resolve()), "split": ds.split, "n_images": len(img_counts),
            # stopped by Ctrl-C: the figures are of the first n_images of the split's n_images_in_split
            "interrupted": stopped is not None, "stopped_by": stopped, "n_images_in_split": len(samples),
            "models": str(model_dir) if model_dir else "shipped (trocarpose.models)",
            # what the estimator actually does: a model config may switch its refinement off
            "refine": estimator.will_refine(refine) if estimator is not None else False,
            "refine_requested": "model default" if refine is None else bool(refine),
            "gt_boxes": bool(gt_boxes), "detect_only": bool(detect_only),
            "min_visib_fract_counted": min_visib,
            "matching": "Hungarian on centre distance; gate max(0.5 * long side of bbox_obj, 4 px)",
            "counts_by_visibility": counts_by_visibility(np.array(vis_all), np.array(det_all), min_visib),
            "n_instances": len(vis_all),  # every ground-truth trocar, counted (visib_fract >= min_visib) or not
            "detector_score_threshold": getattr(detector, "score_threshold", None),
            "detector_flip_tta": getattr(detector, "flip", None),
            "verifier": (None if getattr(detector, "verifier", None) is None else
                         {"onnx": str(detector.verifier.onnx_path), "threshold": detector.verifier.threshold,
                          "candidate_threshold": detector.verifier.candidate_threshold}),
            "pose_tta": getattr(estimator, "tta", None),
            "pose_recrop": estimator.will_recrop() if estimator is not None else False,
            # what "nearest equivalent pose" meant: models_info.json's symmetries per object
            "symmetries": {str(k): {"continuous_z": v.continuous_z, "equivalent_poses": len(v.rotations)}
                           for k, v in syms.items()},
            "model_symmetry": (None if not getattr(estimator, "symmetry_stated", False) else
                               {"continuous_z": estimator.symmetry.continuous_z,
                                "equivalent_poses": len(estimator.symmetry.rotations)}),
            "ci95": ci,
            # a percentile bootstrap over fewer images is too narrow (20 images: a 95 % recall
            # interval held the truth 72 % of the time); compare gives no verdict below this
            "ci95_reliable": len(img_counts) >= MIN_IMAGES_FOR_INTERVALS,
            "dataset_fingerprint": fingerprint,
            "position_uncertainty": pos_cal,
            **by,
            **metrics_details,
        }, pos_sigma=pos_sigma, conditions=conditions,
            image_rows=[{"scene_id": sc, "im_id": im, "n_counted": c[0], "n_pred": c[1], "n_tp": c[2]}
                        for (sc, im), c in zip(img_ids, img_counts)])
    return metrics


def _first_few(names: list[str], k: int = 3) -> str:
    """The first ``k`` of ``names`` for a message, and how many more there are."""
    more = f" and {len(names) - k} more" if len(names) > k else ""
    return ", ".join(names[:k]) + more


PER_SAMPLE_FIELDS = ["scene_id", "im_id", "gt_id", "obj_id", "visib_fract", "counted", "detected", "score", "center_err_px",
                     "axis_err_deg", "dx_mm", "dy_mm", "dz_mm", "euclid_mm", "gt_z_mm", "gt_tilt_deg", "gt_box_px",
                     "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "pred_visible_fraction", "rotation_err_deg",
                     "roll_err_deg"]
PER_IMAGE_FIELDS = ["scene_id", "im_id", "n_counted", "n_pred", "n_tp"]
MIN_IMAGES_FOR_INTERVALS = 30


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:  # the header even without rows: a reader knows the columns
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def write_outputs(out: Path, metrics: dict, err: dict, rows: list[dict], ms_det, ms_pose, details: dict,
                  pos_sigma: np.ndarray | None = None, conditions: dict | None = None,
                  image_rows: list[dict] | None = None) -> None:
    """Every output file, with Ctrl-C and SIGTERM held back until the last one is written: a stop
    between two files left this run's metrics.json beside an earlier run's per_sample.csv, which
    compare then took for one evaluation.  The stop is recorded by a handler and acted on after
    (Python runs handlers in the main thread, whichever thread the kernel gave the signal to: a
    thread signal mask did not hold, with OpenBLAS's threads about); an error while writing wins
    over a stop that came meanwhile."""
    import signal
    import threading

    held = [signal.SIGINT, signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])
    pending: list = []
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in held:
            if signal.getsignal(sig) not in (signal.SIG_IGN, None):
                old[sig] = signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        _write_outputs(out, metrics, err, rows, ms_det, ms_pose, details, pos_sigma, conditions, image_rows or [])
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    for sig in pending[:1]:  # the first stop, now that every file is written, as it would have acted
        handler = old.get(sig)
        if callable(handler):
            handler(sig, None)
        raise KeyboardInterrupt


def _write_outputs(out: Path, metrics: dict, err: dict, rows: list[dict], ms_det, ms_pose, details: dict,
                   pos_sigma, conditions, image_rows: list[dict]) -> None:
    from .plots import (plot_axis_error, plot_errors_by_condition, plot_position_uncertainty, plot_timing,
                        plot_translation_error)

    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "details.json").write_text(json.dumps(details, indent=2) + "\n")
    _write_csv(out / "per_sample.csv", list(rows[0]) if rows else PER_SAMPLE_FIELDS, rows)
    _write_csv(out / "per_image.csv", PER_IMAGE_FIELDS, image_rows)
    tag = " (refined)" if details.get("refine") else (" (no refinement)" if not details.get("detect_only") else "")
    empty = "no pose errors: a detection-only run (--detect-only)" if details.get("detect_only") else "no matched trocars"
    plot_axis_error(err["axis_deg"], out / "axis_error.png", "axis error" + tag, empty)
    plot_translation_error(err["t_signed"], out / "translation_error.png", "translation error" + tag, empty)
    plot_timing({"detect": np.asarray(ms_det), "pose": np.asarray(ms_pose),
                 "total": np.asarray(ms_det) + np.asarray(ms_pose)}, out / "timing.png")
    if conditions:
        plot_errors_by_condition(conditions, err["axis_deg"], err["t_signed"], out / "errors_by_condition.png",
                                 "pose errors by visible fraction and depth" + tag, empty)
    else:
        (out / "errors_by_condition.png").unlink(missing_ok=True)
    # only where the pose model reports a position uncertainty (and no stale plot of an earlier run)
    if pos_sigma is None or not plot_position_uncertainty(err["t_signed"], pos_sigma, out / "position_uncertainty.png"):
        (out / "position_uncertainty.png").unlink(missing_ok=True)


def _parse_thresholds(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values:  # "" or " " would otherwise run no scan without a word
        raise TrocarposeError(f"--threshold-scan {text!r}: expected comma-separated numbers, e.g. 0.3,0.4,0.5")
    return values


def run_eval(args) -> int:
    """The ``trocarpose eval`` handler."""
    from ..cli.options import detector_kwargs, pose_kwargs

    if args.detect_only and args.gt_boxes:  # ground-truth boxes would score as a perfect detector
        raise TrocarposeError("--gt-boxes and --detect-only exclude each other (--gt-boxes evaluates the pose alone)")
    m = evaluate_dataset(args.dataset, args.split, args.out, args.models, gt_boxes=args.gt_boxes, obj_id=args.obj_id,
                         detect_only=args.detect_only, min_visib=args.min_visib, max_images=args.max_images,
                         threshold_scan=_parse_thresholds(args.threshold_scan),
                         **pose_kwargs(args, args.detect_only), **detector_kwargs(args))

    def fmt(v, spec=".4f"):
        return "n/a" if v is None else format(v, spec)

    print(f"detection: recall {fmt(m['detection_recall'])}  precision {fmt(m['detection_precision'])}  "
          f"({m['n_gt']} ground truth, {m['n_pred']} predictions)", file=sys.stderr)
    if not args.detect_only:
        r, ta = m["rot_err_deg"], m["trans_abs_err_mm"]
        print(f"axis error {fmt(r['mean'], '.2f')} ± {fmt(r['std'], '.2f')}° (median {fmt(r['median'], '.2f')}°), "
              f"<5° {fmt(m['acc_lt_5deg'], '.3f')}, <10° {fmt(m['acc_lt_10deg'], '.3f')}; translation |x| "
              f"{fmt(ta['x']['mean'], '.2f')} |y| {fmt(ta['y']['mean'], '.2f')} |z| {fmt(ta['z']['mean'], '.2f')} mm",
              file=sys.stderr)
        if "full_rotation_err_deg" in m:  # an so3 model: the whole rotation, roll included
            fr, rl = m["full_rotation_err_deg"], m["roll_err_deg"]
            print(f"whole rotation error {fmt(fr['mean'], '.2f')} ± {fmt(fr['std'], '.2f')}° (median "
                  f"{fmt(fr['median'], '.2f')}°), <5° {fmt(m['acc_lt_5deg_full'], '.3f')}, <10° "
                  f"{fmt(m['acc_lt_10deg_full'], '.3f')}; about the model z {fmt(rl['mean'], '.2f')}° (median "
                  f"{fmt(rl['median'], '.2f')}°)", file=sys.stderr)
    details = json.loads((Path(args.out) / "details.json").read_text())
    if details.get("interrupted"):
        print(f"warning: {details.get('stopped_by') or 'interrupted'}: {args.out} holds the figures of the first "
              f"{details['n_images']} of {details['n_images_in_split']} images", file=sys.stderr)
    if m["n_gt"] == 0 and details.get("n_instances"):
        print(f"warning: all {details['n_instances']} ground-truth trocars are less visible than --min-visib "
              f"{args.min_visib:g}, so none is counted and every figure is n/a", file=sys.stderr)
    scan = details.get("detection_by_threshold", [])
    ci = details.get("ci95") or {}

    def iv(key, spec=".2f", unit=""):
        v = ci.get(key)
        return "n/a" if v is None else f"[{v[0]:{spec}}, {v[1]:{spec}}]{unit}"

    line = f"95 % intervals (bootstrap over images): recall {iv('detection_recall', '.3f')}"
    if not args.detect_only:
        line += (f", axis mean {iv('axis_mean_deg', unit='°')}, <5° {iv('acc_lt_5deg', '.3f')}, "
                 f"<10° {iv('acc_lt_10deg', '.3f')}, |z| {iv('z_abs_mean_mm', unit=' mm')}")
    if details.get("ci95_reliable") is False:
        line += f" (only {details.get('n_images')} images: such intervals are too narrow below {MIN_IMAGES_FOR_INTERVALS})"
    print(line, file=sys.stderr)
    pu = details.get("position_uncertainty")
    if pu:
        w1, w2 = pu["within_1sigma"], pu["within_2sigma"]
        print("position uncertainty (the reported 1-sigma): errors within 1 sigma x {:.0%} y {:.0%} z {:.0%}, "
              "within 2 sigma x {:.0%} y {:.0%} z {:.0%} (a calibrated Gaussian: 68 %, 95 %)".format(
                  w1["x"], w1["y"], w1["z"], w2["x"], w2["y"], w2["z"]), file=sys.stderr)
    for key, name, unit in (("pose_by_visibility", "visible fraction", ""), ("pose_by_depth_mm", "depth", " mm")):
        parts = []
        for b in details.get(key) or []:
            if b["n"]:
                lo, hi = b["range"]
                rng = f"{lo:g}-{hi:g}{unit}" if hi is not None else f">= {lo:g}{unit}"
                parts.append(f"{rng}: {b['n']}, {b['axis_mean_deg']:.2f}° (<5° {b['acc_lt_5deg']:.0%}), |z| {b['abs_z_mm']:.2f} mm")
        if parts:
            print(f"by {name}: " + "; ".join(parts), file=sys.stderr)
    for row in scan:
        print(f"  score >= {row['threshold']:.2f}: recall {fmt(row['recall'])}  precision {fmt(row['precision'])}  "
              f"F1 {fmt(row['f1'])}  ({row['n_tp']} / {row['n_pred']} predictions)", file=sys.stderr)
    t = m["ms_per_image"]
    print(f"time per image: detect {fmt(t['detect'], '.1f')} ms, pose {fmt(t['pose'], '.1f')} ms, "
          f"total {fmt(t['total'], '.1f')} ms; wrote {Path(args.out) / 'metrics.json'}", file=sys.stderr)
    return 130 if details.get("interrupted") else 0
