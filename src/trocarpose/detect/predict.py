"""``trocarpose predict IMAGES... --camera CAM --out PRED.json``: detection + 5-DoF pose per image.

Output: a JSON list, one entry per image in the order given::

    {"image": NAME, "trocars": [{"bbox": [x, y, w, h], "center_px": [u, v], "score": s,
      "position_mm": [x, y, z], "axis": [ax, ay, az], "axis_uncertainty_deg": u}, ...]}

An image that cannot be read, or whose size differs from the camera's, gets
``{"image": NAME, "error": "...", "trocars": []}`` and a one-line message on stderr, so one bad
file does not lose the others; when *every* image fails the command fails without writing.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import TrocarposeError
from ..io.images import read_image_file

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def expand_images(items: list[str]) -> list[Path]:
    """Image paths from files and folders (a folder contributes its images, sorted)."""
    out: list[Path] = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_EXTS)
            if not found:
                raise TrocarposeError(f"{p}: folder holds no images ({', '.join(IMAGE_EXTS)})")
            out += found
        else:
            out.append(p)
    if not out:
        raise TrocarposeError("no images given")
    return out


def _finite(v) -> list | None:
    a = np.asarray(v, dtype=float).ravel()
    return [float(x) for x in a] if np.all(np.isfinite(a)) else None


def trocar_record(pose=None, detection=None) -> dict:
    """The JSON record of one trocar (pose fields are null for a detection without a pose)."""
    det = detection if detection is not None else getattr(pose, "detection", None)
    rec = {
        "bbox": _finite(det.bbox) if det is not None else None,
        "center_px": None,
        "score": float(pose.score if pose is not None else det.score),
        "position_mm": None,
        "axis": None,
        "axis_uncertainty_deg": None,
    }
    if det is not None:
        rec["center_px"] = _finite(det.center_px)
    if pose is not None:
        c = pose.extras.get("center_px") if isinstance(pose.extras, dict) else None
        if c is not None:
            rec["center_px"] = _finite(c)
        rec["position_mm"] = _finite(pose.position_mm)
        rec["axis"] = _finite(pose.axis)
        u = float(pose.axis_uncertainty_deg)
        rec["axis_uncertainty_deg"] = u if np.isfinite(u) else None
    return rec


def load_pose_estimator(model_dir, refine: bool = True, tta: str | None = None):
    """The pose estimator of ``model_dir`` with the geometric refinement on or off and the given
    test-time augmentation (None: the model's own choice)."""
    try:
        from ..pose import PoseEstimator
    except ImportError as exc:
        raise TrocarposeError(f"the pose estimator is not available ({exc}); use --detect-only") from None
    return PoseEstimator.from_dir(model_dir, refine=refine, tta=tta)


def predict_images(paths: list[Path], camera, model_dir=None, detect_only: bool = False,
                   refine: bool = True, progress: bool = True) -> tuple[list[dict], list[str]]:
    """Run the pipeline on each image; returns (JSON entries, error messages)."""
    from tqdm import tqdm

    from .detector import Detector

    detector = Detector.from_dir(model_dir)
    estimator = None if detect_only else load_pose_estimator(model_dir, refine)
    entries, errors = [], []
    t_total = 0.0
    for p in tqdm(paths, desc="predict", unit="img", file=sys.stderr, disable=not progress, dynamic_ncols=True):
        name = str(p)
        img, why = read_image_file(p)
        if img is None:
            msg = f"{p}: {why if why == 'image not found' else f'cannot read image: {why}'}"
            entries.append({"image": name, "error": msg, "trocars": []})
            errors.append(msg)
            continue
        try:
            camera.check_image(img, name)
        except TrocarposeError as exc:
            entries.append({"image": name, "error": str(exc), "trocars": []})
            errors.append(str(exc))
            continue
        t0 = time.perf_counter()
        dets = detector.detect(img)
        if estimator is None:
            trocars = [trocar_record(detection=d) for d in dets]
        else:
            poses = estimator.estimate(img, camera, dets) if dets else []
            trocars = [trocar_record(pose=q) for q in poses]
        t_total += time.perf_counter() - t0
        entries.append({"image": name, "trocars": trocars})
    n_ok = len(paths) - len(errors)
    if progress and n_ok:
        print(f"predict: {n_ok} images, {1000 * t_total / n_ok:.1f} ms per image", file=sys.stderr)
    return entries, errors


def run_predict(args) -> int:
    """The ``trocarpose predict`` handler."""
    from ..camera import load_camera

    camera = load_camera(args.camera)
    paths = expand_images(args.images)
    to_stdout = args.out == "-"  # for piping into a robot controller or jq
    out = Path(args.out)
    if not to_stdout and out.exists() and out.is_dir():
        raise TrocarposeError(f"{out}: is a folder, expected a .json file path")
    blocker = None if to_stdout else next((q for q in out.parents if q.exists()), None)
    if blocker is not None and not blocker.is_dir():  # say so before minutes of work, not after
        raise TrocarposeError(f"{out}: cannot write there, {blocker} is a file")
    entries, errors = predict_images(paths, camera, args.models, args.detect_only, not args.no_refine)
    if errors and len(errors) == len(paths):
        more = f" (and {len(errors) - 1} more images failed)" if len(errors) > 1 else ""
        raise TrocarposeError(errors[0] + more)
    if to_stdout:
        sys.stdout.write(json.dumps(entries, indent=1) + "\n")
        sys.stdout.flush()
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(json.dumps(entries, indent=1) + "\n")
        tmp.replace(out)
    for e in errors:
        print(f"trocarpose predict: error: {e}", file=sys.stderr)
    n = sum(len(e["trocars"]) for e in entries)
    print(f"wrote {'stdout' if to_stdout else out}: {len(entries)} images, {n} trocars" + (f", {len(errors)} images failed" if errors else ""),
          file=sys.stderr)
    return 1 if errors else 0
