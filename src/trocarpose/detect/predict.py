"""``trocarpose predict IMAGES... --camera CAM --out PRED.json``: detection + 5-DoF pose per image.

Output: a JSON list, one entry per image in the order given::

    {"image": NAME, "trocars": [{"bbox": [x, y, w, h], "center_px": [u, v], "score": s,
      "position_mm": [x, y, z], "axis": [ax, ay, az], "axis_uncertainty_deg": u,
      "position_uncertainty_mm": [sx, sy, sz], "visible_fraction": f}, ...]}

``position_uncertainty_mm`` (an addition to the issue's keys): the 1-sigma uncertainty of
``position_mm`` along each camera axis, from the spread of the translation over the pose network's
test-time views, widened for partly hidden hubs (null with ``--tta none``); it flags the rare
poses whose depth is tens of mm off.  ``visible_fraction`` (an addition too): the pose network's
estimate of how much of the hub is in view (0-1; its visible mask over its full mask): an
instrument or a neighbour over part of a hub is where the depth is least reliable.  A crop with
nothing in it (too dark to see the hub) gets score 0.

An image that cannot be read, or whose size differs from the camera's, gets
``{"image": NAME, "error": "...", "trocars": []}`` and a one-line message on stderr, so one bad
file does not lose the others; when *every* image fails the command fails without writing.
``--overlay DIR`` also writes ``DIR/NAME.png`` per image: the model rendered at each estimated pose,
its axis, box, index (the entry's position in ``trocars``) and score, and zoomed insets, because a
20 px trocar's pose is easier to judge by eye than from numbers.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from ..datasets.jsonio import json_number, write_text_atomic
from ..errors import TrocarposeError, no_progress, stop_word
from ..io.frames import blank_problem, expand_image_paths, to_bgr8
from ..io.images import opencv_path, read_image_file, shown_name
from .detector import check_image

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
        "position_uncertainty_mm": None,
        "visible_fraction": None,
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
        if pose.position_uncertainty_mm is not None:
            rec["position_uncertainty_mm"] = _finite(pose.position_uncertainty_mm)
        rec["visible_fraction"] = json_number(pose.extras.get("visible_fraction") if isinstance(pose.extras, dict) else None, 4)
        if getattr(pose, "rotation", None) is not None:  # an so3 model's whole rotation
            rec.update(pose.rotation_record())
    return rec


def load_pose_estimator(model_dir, refine: bool = True, tta: str | None = None, recrop: bool | None = None):
    """The pose estimator of ``model_dir`` with the geometric refinement on or off and the given
    test-time augmentation and re-cropping pass (None: the model's own choice)."""
    try:
        from ..pose import PoseEstimator
    except ImportError as exc:
        raise TrocarposeError(f"the pose estimator is not available ({exc}); use --detect-only") from None
    return PoseEstimator.from_dir(model_dir, refine=refine, tta=tta, recrop=recrop)


def _images(k: int) -> str:
    return f"{k} image" if k == 1 else f"{k} images"


def overlay_names(paths: list[Path]) -> list[str]:
    """One distinct ``.png`` file name per input image (stem, then stem_2, ... where stems repeat,
    skipping a name an input's own stem already takes: ``img``, ``img``, ``img_2`` -> ``img``,
    ``img_3``, ``img_2``).  Bytes of a name that are not UTF-8 become "_", which OpenCV can write."""
    stems = []
    for p in paths:
        stem = p.stem or "image"
        stems.append(stem.encode("utf-8", errors="surrogateescape").decode("utf-8", errors="replace").replace("\ufffd", "_"))
    taken = {s.lower() for s in stems}  # case-insensitive file systems (macOS, Windows)
    used: set[str] = set()
    names = []
    for stem in stems:
        name, k = stem, 1
        while name.lower() in used or (k > 1 and name.lower() in taken):
            k += 1
            name = f"{stem}_{k}"
        used.add(name.lower())
        names.append(f"{name}.png")
    return names


def _overlay_items(poses: list, detections: list) -> list[SimpleNamespace]:
    """What :class:`~trocarpose.track.overlay.Overlay` draws, for the poses of one image (ids are
    1-based positions in the image's ``trocars`` list; detections without a pose get no model)."""
    nan3 = np.full(3, np.nan)
    if poses:
        return [SimpleNamespace(track_id=k + 1, status="measured", score=float(q.score), bbox=np.asarray(q.detection.bbox, float),
                                position_mm=np.asarray(q.position_mm, float), axis=np.asarray(q.axis, float))
                for k, q in enumerate(poses)]
    return [SimpleNamespace(track_id=k + 1, status="measured", score=float(d.score), bbox=np.asarray(d.bbox, float),
                            position_mm=nan3, axis=nan3) for k, d in enumerate(detections)]


def _draw_boxes(img: np.ndarray, items: list) -> None:
    """Box and label for items the overlay cannot place in 3-D (detections only)."""
    from ..track.overlay import id_color, outlined_text

    for t in items:
        if np.all(np.isfinite(t.position_mm)):
            continue
        x, y, w, h = (int(round(v)) for v in t.bbox)
        col = id_color(t.track_id)
        cv2.rectangle(img, (x - 2, y - 2), (x + w + 2, y + h + 2), col, 1, cv2.LINE_AA)
        label = f"#{t.track_id} {t.score:.2f}"
        outlined_text(img, label, (x, max(y - 6, 12)), 0.5, col)


class PredictInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`predict_images`; carries what was done (``entries``, ``errors``, of
    ``n_images``), so that an interrupted run over many images still writes those."""

    def __init__(self, entries: list[dict], errors: list[str], n_images: int, cause: KeyboardInterrupt):
        super().__init__(f"{stop_word(cause)} after {len(entries)} of {n_images} images")
        self.entries, self.errors, self.n_images, self.cause = entries, errors, n_images, cause


def predict_images(paths: list[Path], camera, model_dir=None, detect_only: bool = False,
                   refine: bool | None = None, progress: bool = True, tta: str | None = None,
                   overlay_dir: str | Path | None = None, verify: bool = True,
                   detector_flip: bool | None = None, recrop: bool | None = None) -> tuple[list[dict], list[str]]:
    """Run the pipeline on each image; returns (JSON entries, error messages).

    refine: None runs the geometric refinement as the pose model's config says, True forces it on,
    False off; tta: the pose test-time augmentation (None: the model's); overlay_dir: also write
    an annotated PNG per image there (see the module docstring); verify / detector_flip: the
    detector's second stage and test-time flip (see :meth:`Detector.from_dir`); recrop: the pose's
    second, re-centred pass (None: the model's choice)."""
    from tqdm import tqdm

    from .detector import Detector

    detector = Detector.from_dir(model_dir, verify=verify, flip=detector_flip)
    detector.match_camera(camera)
    estimator = None if detect_only else load_pose_estimator(model_dir, tta=tta, recrop=recrop)
    overlay, names = None, overlay_names(paths)
    if overlay_dir is not None:
        # DIR/NAME.png beside the photos themselves: a PNG input would be drawn over
        inputs = {p.resolve() for p in paths if p.exists()}
        hit = next((n for n in names if (Path(overlay_dir) / n).resolve() in inputs), None)
        if hit is not None:
            raise TrocarposeError(f"--overlay {overlay_dir}: would write {hit} over the input {Path(overlay_dir) / hit}; "
                                  "give the overlays another folder")
        from ..io.writers import ImageWriter
        from ..track.overlay import Overlay

        overlay_dir = ImageWriter(overlay_dir).folder  # creates it; a file in the way is an error now
        overlay = Overlay(camera)
        if overlay.render_error and progress:
            print(f"trocarpose predict: overlay without rendered models ({overlay.render_error})", file=sys.stderr)
    entries, errors = [], []
    t_total = 0.0
    try:
        for p, ov_name in tqdm(list(zip(paths, names)), desc="predict", unit="img", file=sys.stderr,
                               disable=not progress or no_progress(), dynamic_ncols=True):
            t_total += _predict_one(p, ov_name, camera, detector, estimator, refine, overlay, overlay_dir,
                                    entries, errors)
    except KeyboardInterrupt as exc:
        raise PredictInterrupted(entries, errors, len(paths), exc) from None
    finally:
        if overlay is not None:
            overlay.close()
    n_ok = len(paths) - len(errors)
    if progress and n_ok:
        print(f"predict: {_images(n_ok)}, {1000 * t_total / n_ok:.1f} ms per image", file=sys.stderr)
    return entries, errors


def _predict_one(p: Path, ov_name: str, camera, detector, estimator, refine, overlay, overlay_dir,
                 entries: list, errors: list) -> float:
    """One image: appends its JSON entry (and error) and returns the seconds the models took."""
    name = shown_name(p)  # valid JSON text even for a name that is not UTF-8
    img, why = read_image_file(p, cv2.IMREAD_UNCHANGED)
    if img is not None:
        try:  # the same conversion as `track`'s frames, so both accept and refuse the same files
            img = to_bgr8(img)
        except ValueError as exc:
            img, why = None, str(exc)
    if img is None:
        msg = f"{name}: {why if why == 'image not found' else f'cannot read image: {why}'}"
        entries.append({"image": name, "error": msg, "trocars": []})
        errors.append(msg)
        return 0.0
    try:
        camera.check_image(img, name)
        blank = blank_problem(img)
        if blank:
            raise TrocarposeError(f"{name}: {blank}")
    except TrocarposeError as exc:
        entries.append({"image": name, "error": str(exc), "trocars": []})
        errors.append(str(exc))
        return 0.0
    t0 = time.perf_counter()
    dets = detector.detect(img)
    t_det = time.perf_counter() - t0
    poses = []
    if estimator is None:
        trocars = [trocar_record(detection=d) for d in dets]
    else:
        poses = estimator.estimate(img, camera, dets, refine=refine) if dets else []
        trocars = [trocar_record(pose=q) for q in poses]
    dt = time.perf_counter() - t0
    entries.append({"image": name, "trocars": trocars})
    if overlay is not None:
        items = _overlay_items(poses, dets)
        # A 16-bit or grey input is drawn on as 8-bit BGR, as the detector saw it.
        out = overlay.draw(check_image(img, name), items, {"frame": p.name, "ms": {"total": 1000 * dt, "detect": 1000 * t_det,
                                                                          "pose": 1000 * (dt - t_det)}})
        _draw_boxes(out, items)
        target = Path(overlay_dir) / ov_name
        if not cv2.imwrite(opencv_path(target), out):
            raise TrocarposeError(f"{target}: cannot write the overlay image")
    return dt


def run_predict(args) -> int:
    """The ``trocarpose predict`` handler."""
    from ..camera import load_camera
    from ..cli.options import detector_kwargs, pose_kwargs

    camera = load_camera(args.camera)
    paths = expand_image_paths(args.images)  # a missing file is kept: it gets its own error entry
    to_stdout = args.out == "-"  # for piping into a robot controller or jq
    out = Path(args.out)
    if not to_stdout and out.exists() and out.is_dir():
        raise TrocarposeError(f"{out}: is a folder, expected a .json file path")
    # (an --out below a file is refused before any work by cli.check_output_paths)
    pose_opts = pose_kwargs(args, args.detect_only)
    interrupted = None
    try:
        entries, errors = predict_images(paths, camera, args.models, args.detect_only, overlay_dir=args.overlay,
                                         **pose_opts, **detector_kwargs(args))
    except PredictInterrupted as exc:  # keep the images already done
        interrupted, entries, errors = exc, exc.entries, exc.errors
        if not entries:
            raise exc.cause from None
    if errors and len(errors) == len(paths):
        more = f" (and {len(errors) - 1} more failed)" if len(errors) > 1 else ""
        raise TrocarposeError(errors[0] + more)
    if to_stdout:
        sys.stdout.write(json.dumps(entries, indent=1) + "\n")
        sys.stdout.flush()
    else:
        write_text_atomic(out, json.dumps(entries, indent=1) + "\n")
    for e in errors:
        print(f"trocarpose predict: error: {e}", file=sys.stderr)
    n = sum(len(e["trocars"]) for e in entries)
    print(f"wrote {'stdout' if to_stdout else out}: {_images(len(entries))}, {n} trocar{'' if n == 1 else 's'}"
          + (f", {_images(len(errors))} failed" if errors else ""),
          file=sys.stderr)
    if interrupted is not None:
        print(f"trocarpose predict: {interrupted}; the output holds those", file=sys.stderr)
        return 130  # (143 after a SIGTERM: trocarpose.cli.main says so for every command)
    return 1 if errors else 0
