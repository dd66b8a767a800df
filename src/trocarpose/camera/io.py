"""Read and write camera calibrations.

Formats (detected from the content, not only the extension):

* OpenCV FileStorage YAML/XML: ``camera_matrix``, ``distortion_coefficients``, ``image_width``,
  ``image_height`` (what ``trocarpose calibrate`` writes).
* ROS ``camera_info`` YAML: ``image_width``, ``image_height``, ``camera_matrix: {rows, cols, data}``,
  ``distortion_coefficients: {data}``.
* Plain JSON: ``{"K": [[...],[...],[...]], "dist": [...], "width": W, "height": H}``.
* The BOP toolkit's ``camera.json``: ``fx``, ``fy``, ``cx``, ``cy``, ``width``, ``height`` (no
  distortion); ROS 2 ``CameraInfo`` as ``ros2 topic echo`` writes it: ``k``, ``d``, ``width``,
  ``height``, ``distortion_model``.
* A ROS bag's ``sensor_msgs/CameraInfo`` topic, named ``BAG:TOPIC`` (``BAG`` alone when it has one
  such topic): ROS 1 ``.bag`` files and ROS 2 bag folders, read by :func:`load_bag_camera`.
* The public Colibri5 dataset's ``camera_calibration.json``: ``"Camera Matrix"``, ``"Disortion"``
  (sic); it names no image size, so 1280x960 (the released resolution) is assumed unless the file
  or the caller gives one.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError, is_finite_number, tell

MAX_IMAGE_SIDE = 100_000  # px: far beyond any sensor; larger is a typo, and overflows float maths
from .model import Camera

PUBLIC_DATASET_SIZE = (1280, 960)
# ROS camera_info names of the models cv2 (not cv2.fisheye) implements.
SUPPORTED_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "radtan", "opencv", "none")
# Words that name a lens model cv2 does not implement, in a file's free-form "model" key (the
# layout many cv2.fisheye scripts dump: K, D with 4 coefficients, "model": "fisheye").
OTHER_LENS_MODELS = ("fisheye", "equidistant", "equi", "kannala", "kannala_brandt", "omnidir", "double_sphere")


def _matrix(value, name: str, path: Path, shape=None) -> np.ndarray:
    rows = cols = None
    if isinstance(value, dict) and "data" in value:  # ROS / OpenCV-YAML-as-plain-YAML layout
        rows, cols, value = value.get("rows"), value.get("cols"), value["data"]
    try:
        arr = np.asarray(value if value is not None else [], dtype=float)
    except (TypeError, ValueError):
        raise TrocarposeError(f"{path}: '{name}' is not a numeric array") from None
    if rows and cols:
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (rows, cols)) or arr.size != rows * cols:
            raise TrocarposeError(f"{path}: '{name}' says rows={rows!r} and cols={cols!r} but holds {arr.size} numbers")
        arr = arr.reshape(rows, cols)
    if shape is not None:
        if arr.size != int(np.prod(shape)):
            raise TrocarposeError(f"{path}: '{name}' must have shape {shape}, got {arr.shape}")
        arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise TrocarposeError(f"{path}: '{name}' contains NaN or inf")
    return arr


def _from_mapping(d: dict, path: Path | str, width: int | None, height: int | None) -> Camera:
    if "K" in d:
        K, dist = d["K"], d.get("dist", d.get("D", []))
        kw, kh = "width", "height"
    elif "camera_matrix" in d:
        K, dist = d["camera_matrix"], d.get("distortion_coefficients", [])
        kw, kh = "image_width", "image_height"
    elif "Camera Matrix" in d:
        K, dist = d["Camera Matrix"], d.get("Disortion", d.get("Distortion", []))
        kw, kh = "width", "height"
        if kw not in d and width is None:
            width, height = PUBLIC_DATASET_SIZE
    elif "k" in d:  # ROS 2 sensor_msgs/CameraInfo as `ros2 topic echo` writes it (lower-case fields)
        K, dist = d["k"], d.get("d", [])
        kw, kh = "width", "height"
    elif all(key in d for key in ("fx", "fy", "cx", "cy")):  # the BOP toolkit's camera.json
        if not all(is_finite_number(d[key]) for key in ("fx", "fy", "cx", "cy")):
            raise TrocarposeError(f"{path}: 'fx', 'fy', 'cx' and 'cy' must be numbers")
        K = [[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]]
        dist, kw, kh = [], "width", "height"
    else:
        raise TrocarposeError(
            f"{path}: no camera matrix found (expected 'K', 'camera_matrix', 'Camera Matrix', ROS 2's 'k', "
            "or BOP's 'fx', 'fy', 'cx', 'cy')"
        )
    model, model_key = d.get("distortion_model"), "distortion_model"
    for key in ("model", "camera_model"):  # free-form keys (also a camera's make): only a lens model's name
        words = re.split(r"[^a-z0-9_]+", str(d.get(key, "")).strip().lower())
        if model is None and any(w in OTHER_LENS_MODELS for w in words):
            model, model_key = d[key], key
    if model is not None and str(model).strip().lower() not in SUPPORTED_DISTORTION_MODELS:
        # Fisheye (equidistant) coefficients read as plumb_bob ones would give silently wrong rays.
        raise TrocarposeError(f"{path}: {model_key} {str(model)!r} is not supported (only the OpenCV "
                              f"pinhole model: {', '.join(SUPPORTED_DISTORTION_MODELS)}); undistort the images "
                              "first, or recalibrate with `trocarpose calibrate`")
    K = _matrix(K, "camera matrix", path, (3, 3))
    dist = _matrix(dist if dist is not None else [], "distortion", path).ravel()
    w = width if width is not None else d.get(kw, d.get("image_width", d.get("width")))
    h = height if height is not None else d.get(kh, d.get("image_height", d.get("height")))
    if w is None or h is None:
        other = ("image_width", "image_height") if kw == "width" else ("width", "height")
        raise TrocarposeError(f"{path}: the image size the intrinsics belong to is missing ('{kw}' and '{kh}', "
                              f"or '{other[0]}' and '{other[1]}')")
    for key, v in ((kw, w), (kh, h)):
        if not is_finite_number(v) or v != int(v) or not 0 < v <= MAX_IMAGE_SIDE:
            raise TrocarposeError(f"{path}: '{key}' must be a positive whole number of pixels (at most "
                                  f"{MAX_IMAGE_SIDE}), got {v!r}")
    try:
        cam = Camera(K=K, dist=dist, width=int(w), height=int(h))
    except TrocarposeError as exc:
        raise TrocarposeError(f"{path}: {exc}") from None
    problem = cam.intrinsics_problem()
    if problem:
        raise TrocarposeError(f"{path}: {problem}")
    # A file that states the intrinsics twice (BOP's fx, fy, cx, cy beside K) must agree with itself.
    for key, v in (("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)):
        other = d.get(key)
        if "K" in d and isinstance(other, (int, float)) and not isinstance(other, bool) and abs(other - v) > 1e-6 * max(1.0, abs(v)):
            raise TrocarposeError(f"{path}: '{key}' ({other:g}) disagrees with K ({v:g})")
    problem = cam.distortion_problem()
    if problem:
        raise TrocarposeError(f"{path}: the distortion coefficients {np.round(cam.dist, 6).tolist()} are not a "
                              f"lens of this camera ({problem}); check their order (k1, k2, p1, p2, k3) and units")
    notes = cam.intrinsics_notes()
    if "K" in d and "D" in d and "dist" not in d and cam.dist.size == 4 and d.get("distortion_model") is None:
        notes.append("its 'D' holds 4 coefficients and names no model: read as OpenCV's k1, k2, p1, p2, not "
                     "cv2.fisheye's k1-k4 (a fisheye lens is not supported: say distortion_model: fisheye to be told)")
    _note_once(path, notes)
    return cam


_NOTED: set = set()  # (file, note) already said in this process: a camera file is read many times


def _note_once(path: Path | str, notes: list[str], word: str = "note") -> None:
    for n in notes:
        key = (str(Path(path).resolve()), n)
        if key not in _NOTED:
            _NOTED.add(key)
            tell(f"{word}: {path}: {n}")


def _read_filestorage(path: Path) -> dict:
    import cv2

    from ..io.images import opencv_path

    fs = cv2.FileStorage(opencv_path(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise TrocarposeError(f"{path}: not a readable OpenCV FileStorage file")
        out = {}
        # OpenCV's calibration sample's names, and K / D / dist as many scripts write them
        for key in ("camera_matrix", "distortion_coefficients", "K", "D", "dist"):
            node = fs.getNode(key)
            if node.empty():
                continue
            if node.isSeq():  # a plain list ([k1, k2, ...] or nested rows) instead of an !!opencv-matrix
                vals = []
                for i in range(node.size()):
                    item = node.at(i)
                    vals += ([item.at(j).real() for j in range(item.size())] if item.isSeq() else [item.real()])
                out[key] = np.array(vals, dtype=float)
            elif node.isMap():
                out[key] = node.mat()
            else:
                raise TrocarposeError(f"{path}: {key} must be an !!opencv-matrix or a list of numbers")
        for key in ("image_width", "image_height", "width", "height"):
            node = fs.getNode(key)
            if not node.empty():
                # a string node reads as real() = DBL_MAX: keep it as text, for the size check's message
                out[key] = node.real() if (node.isInt() or node.isReal()) else (node.string() or "not a number")
        for key in ("distortion_model", "model", "camera_model"):
            node = fs.getNode(key)
            if not node.empty() and node.isString():
                out[key] = node.string()
        return out
    finally:
        fs.release()


def _bag_spec(spec: str) -> tuple[str, str | None] | None:
    """(bag, topic or None) when ``spec`` names a ROS bag (``BAG:TOPIC`` or ``BAG``); None for a file.

    A camera file that exists is a file even when its name holds ``":/"``; a missing ``X.bag:TOPIC``
    is still a bag (so that its error says the bag is missing, not a camera file)."""
    from ..io.frames import is_ros_bag, split_bag_spec

    p = Path(spec)
    if p.is_file() and not is_ros_bag(p):
        return None
    if spec.endswith(":") and not p.exists() and Path(spec[:-1]).exists():
        raise TrocarposeError(f"{spec}: an empty topic after ':'; give BAG:TOPIC, or the bag alone if it has one "
                              "camera_info topic")
    bag, topic = split_bag_spec(spec)
    if topic is not None or is_ros_bag(bag):
        return bag, topic
    if not p.exists():
        bags = (".bag", ".db3", ".mcap")
        left = spec.split(":/", 1)[0] if ":/" in spec else spec.rsplit(":", 1)[0]
        if left != spec and (":/" in spec or Path(left).suffix.lower() in bags):
            raise TrocarposeError(f"{left}: bag not found (for the camera_info topic {spec[len(left) + 1:]})")
        if p.suffix.lower() in bags:
            raise TrocarposeError(f"{p}: bag not found")
    return None


def _image_camera(K: np.ndarray, info) -> tuple[np.ndarray, int, int]:
    """(K [px], width, height) of the images a CameraInfo describes: its K is the full sensor's,
    and a camera that bins pixels or sends a region of interest publishes smaller images.  The
    reduction is image_geometry's (ROS's own rectification): fx / binning_x, (cx - x_offset) / binning_x."""
    bx, by = (max(1, b) for b in info.binning)  # 0 and 1 both mean no binning
    x0, y0, rw, rh = info.roi
    if rw == 0 or rh == 0:  # an all-zero ROI means the full resolution
        x0, y0, rw, rh = 0, 0, info.width, info.height
    K = K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    K[0] /= bx
    K[1] /= by
    return K, rw // bx, rh // by


_BAG_CAMERAS: dict = {}  # (bag, topic, mtime, size) -> BagCameraInfo: a bag is read whole, read it once


def load_bag_camera(bag: str | os.PathLike, topic: str | None = None, width: int | None = None,
                    height: int | None = None) -> Camera:
    """The camera of a ROS bag's ``sensor_msgs/CameraInfo`` topic (its only one when ``topic`` is None).

    The first message is the camera; a later one that differs is warned about once (the frames
    are all read with the first).  An uncalibrated camera (K all zeros), a fisheye model and every
    check of a camera file raise a one-line TrocarposeError naming ``BAG:TOPIC``.
    """
    from ..io.bags import read_camera_info

    st = Path(bag).stat() if Path(bag).exists() else None
    key = (str(Path(bag).resolve()), topic, st and st.st_mtime_ns, st and st.st_size)
    info = _BAG_CAMERAS.get(key)
    if info is None:
        info = _BAG_CAMERAS[key] = read_camera_info(bag, topic)
    spec = info.spec
    K = np.asarray(info.K, dtype=float)
    if K.size == 9 and np.all(np.isfinite(K)) and not np.any(K):
        raise TrocarposeError(f"{spec}: the camera_info is uncalibrated (K is all zeros, as a driver without a "
                              "calibration publishes it); calibrate the camera (`trocarpose calibrate`, or ROS's "
                              "camera_calibration) and use that file")
    if info.changed is not None:
        t, fields = info.changed
        _note_once(spec, [f"the calibration changes at t = {t:.3f} s ({', '.join(fields)} differ from the first "
                          f"message's, t = {info.stamp_s:.3f} s); every frame is read with the first"], "warning")
    img_K, w, h = _image_camera(K.reshape(3, 3), info) if K.size == 9 else (K, info.width, info.height)
    if (w, h) != (info.width, info.height):
        _note_once(spec, [f"binning {info.binning} / region of interest {info.roi}: the {info.width}x{info.height} "
                          f"sensor's intrinsics are reduced to its {w}x{h} images"])
    model = info.distortion_model.strip()
    # a driver that leaves the model empty names none; with no coefficients there is nothing to name
    d = {"K": img_K.tolist(), "D": info.D, "width": w, "height": h,
         "distortion_model": model or ("none" if not info.D else None)}
    return _from_mapping(d, spec, width, height)


def load_camera(path: str | os.PathLike, width: int | None = None, height: int | None = None) -> Camera:
    """Load a camera from any supported file, or from ``BAG:TOPIC`` (a ROS bag's CameraInfo topic,
    see :func:`load_bag_camera`); a malformed one raises a one-line TrocarposeError."""
    bag = _bag_spec(str(path))
    if bag is not None:
        return load_bag_camera(*bag, width=width, height=height)
    path = Path(path)
    if not path.exists():
        raise TrocarposeError(f"{path}: camera file not found")
    if path.is_dir():
        raise TrocarposeError(f"{path}: is a folder, expected a camera file")
    text = path.read_text(errors="replace")
    if not text.strip():
        raise TrocarposeError(f"{path}: camera file is empty")
    if text.lstrip().startswith(("{", "[")):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TrocarposeError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(d, dict):
            raise TrocarposeError(f"{path}: a camera file holds one JSON object, not a {type(d).__name__}")
        return _from_mapping(d, path, width, height)
    # OpenCV's own YAML may have lost its "%YAML:1.0" line (hand-edited, concatenated): its
    # !!opencv-matrix tags still say whose it is, and PyYAML cannot read them
    if text.lstrip().startswith(("%YAML", "<?xml")) or "!!opencv-matrix" in text:
        try:
            d = _read_filestorage(path)
        except TrocarposeError:
            raise
        except Exception as exc:  # cv2.error on malformed content; its last line may be Python's wrapper text
            lines = [ln for ln in str(exc).strip().splitlines() if ln.strip() and "returned a result with an exception set" not in ln]
            why = lines[-1].strip() if lines else "OpenCV's parser rejected it: check brackets, quotes and indentation"
            raise TrocarposeError(f"{path}: not a valid OpenCV FileStorage file ({why})") from None
        return _from_mapping(d, path, width, height)
    import yaml

    try:
        # `ros2 topic echo` (and `rostopic echo`) end each message with a "---" line: a second,
        # empty document; the first non-empty one is the camera (more than one is ambiguous)
        docs = [doc for doc in yaml.safe_load_all(text) if doc is not None]
        if len(docs) > 1:
            raise TrocarposeError(f"{path}: {len(docs)} YAML documents (messages); keep the one of this camera")
        d = docs[0] if docs else None
    except yaml.YAMLError as exc:
        raise TrocarposeError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise TrocarposeError(f"{path}: not a camera file (expected JSON, YAML or OpenCV FileStorage fields such as "
                              f"K or camera_matrix, width and height; the file parses as a {type(d).__name__})")
    return _from_mapping(d, path, width, height)


def camera_to_dict(camera: Camera) -> dict:
    """The plain JSON form: {"K": 3x3, "dist": [...], "width": W, "height": H}."""
    return {"K": camera.K.tolist(), "dist": camera.dist.tolist(), "width": camera.width, "height": camera.height}


def check_camera_out(path: str | os.PathLike) -> None:
    """Refuse, before any work, a camera file path that cannot be written as one, or one whose
    file :func:`load_camera` could not read back: a folder, or a ``.gz`` name (FileStorage would
    compress the file)."""
    path = Path(path)
    if path.is_dir():
        raise TrocarposeError(f"{path}: is a folder; give the camera file's name (e.g. {path / 'camera.yaml'})")
    if path.suffix.lower() == ".gz":
        raise TrocarposeError(f"{path}: a compressed camera file could not be read back; drop the .gz")


def save_camera(camera: Camera, path: str | os.PathLike, fmt: str | None = None) -> None:
    """Write a camera as ``json`` (plain form), ``opencv`` (FileStorage YAML) or ``ros`` (camera_info YAML).

    The format defaults to json for ``.json`` paths and OpenCV YAML otherwise.
    """
    path = Path(path)
    check_camera_out(path)
    fmt = fmt or ("json" if path.suffix.lower() == ".json" else "opencv")
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "json":
        path.write_text(json.dumps(camera_to_dict(camera), indent=2) + "\n")
    elif fmt == "opencv":
        import cv2

        from ..io.images import opencv_path

        fs = cv2.FileStorage(opencv_path(path), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise TrocarposeError(f"{path}: cannot write the camera file there")
        fs.write("image_width", camera.width)
        fs.write("image_height", camera.height)
        fs.write("camera_matrix", camera.K)
        fs.write("distortion_coefficients", camera.dist.reshape(1, -1))
        fs.release()
    elif fmt == "ros":
        import yaml

        d = {
            "image_width": camera.width,
            "image_height": camera.height,
            "camera_name": "camera",
            "camera_matrix": {"rows": 3, "cols": 3, "data": camera.K.ravel().tolist()},
            "distortion_model": "plumb_bob",
            "distortion_coefficients": {"rows": 1, "cols": len(camera.dist), "data": camera.dist.tolist()},
            "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
            "projection_matrix": {
                "rows": 3, "cols": 4, "data": np.hstack([camera.K, np.zeros((3, 1))]).ravel().tolist()
            },
        }
        path.write_text(yaml.safe_dump(d, sort_keys=False))
    else:
        raise TrocarposeError(f"unknown camera format '{fmt}' (expected json, opencv or ros)")
