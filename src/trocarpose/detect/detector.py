"""Trocar detector inference with ONNX Runtime (no torch).

The model folder holds ``detector.onnx`` and ``detector.json`` (written by ``trocarpose
export``): input scale, stride, normalisation, score threshold and training provenance.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import TrocarposeError, is_finite_number, tell
from ..types import Detection
from .calibrate import apply_calibration, check_calibration
from .heatmap import decode

DEFAULT_CONFIG = {
    "kind": "detector",
    "input_scale": 0.5,
    "stride": 4,
    "input_multiple": 16,
    "mean": [0.5, 0.5, 0.5],
    "std": [0.25, 0.25, 0.25],
    "channel_order": "BGR",
    "score_threshold": 0.3,
    "max_detections": 20,
}


# The shipped detector's training cameras: synth's default, 1280x960 at f = 1075 px (detector_card.md).
SHIPPED_TRAIN_FOCAL_PX = 1075.0


def preprocess(image_bgr: np.ndarray, input_scale: float, multiple: int, mean, std) -> tuple[np.ndarray, float, float]:
    """Image (H,W,3) uint8 BGR -> network input (1,3,h,w) float32 and the (sx, sy) scale used.

    The image is resized by ``input_scale`` with area averaging (what the training crops see)
    to a multiple of ``multiple``: straight to it, x and y scaled apart, when that stretches the
    image by at most 5 % (1280x720, 1920x1080); otherwise (tiny images) it is zero-padded (in
    normalised units: mid-grey) at the right/bottom.  A grey band is nothing the network saw in
    training: beside it, trocars cut by the right or bottom border were found 12 times in 54
    against 28 with the stretch.
    """
    h, w = image_bgr.shape[:2]
    nw, nh = max(int(round(w * input_scale)), 1), max(int(round(h * input_scale)), 1)
    ph, pw = -(-nh // multiple) * multiple, -(-nw // multiple) * multiple
    if (ph, pw) != (nh, nw) and ph <= 1.05 * nh and pw <= 1.05 * nw:
        nw, nh = pw, ph
    img = image_bgr if (nw, nh) == (w, h) else cv2.resize(
        image_bgr, (nw, nh), interpolation=cv2.INTER_AREA if input_scale < 1 else cv2.INTER_LINEAR)
    std = np.asarray(std, np.float64).ravel()
    if np.all(std == std[0]):  # one C++ pass (subtract, scale, HWC->CHW): ~3x faster than numpy
        blob = cv2.dnn.blobFromImage(img, 1.0 / (255.0 * std[0]), mean=tuple(255.0 * np.asarray(mean, float)),
                                     swapRB=False, crop=False)
        if (ph, pw) == (nh, nw):
            return blob, nw / w, nh / h
        x = np.zeros((1, 3, ph, pw), np.float32)
        x[:, :, :nh, :nw] = blob
        return x, nw / w, nh / h
    x = np.zeros((1, 3, ph, pw), np.float32)
    m = np.asarray(mean, np.float32).reshape(3, 1, 1)
    s = std.astype(np.float32).reshape(3, 1, 1)
    x[0, :, :nh, :nw] = (img.transpose(2, 0, 1).astype(np.float32) / 255.0 - m) / s
    return x, nw / w, nh / h


def check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    """A BGR uint8 (H,W,3) view of an image (grey accepted); clear error for anything else."""
    if image is None:
        raise TrocarposeError(f"{name}: no image")
    from ..io.frames import to_bgr8

    image = np.asarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)) or min(image.shape[:2]) < 8:
        raise TrocarposeError(f"{name}: expected an HxWx3 colour image, got shape {image.shape}")
    try:  # the conversion every file and frame reader uses, so arrays and files are read alike
        return to_bgr8(image)
    except ValueError as exc:
        raise TrocarposeError(f"{name}: {exc}") from None


def _is_shipped(onnx_path: Path, config: dict) -> bool:
    """Whether this is the shipped detector, in its folder or copied (a fine-tuning folder holds a
    copy): known by the network's hash its config states, else by the folder."""
    from ..models import default_model_dir

    shipped = default_model_dir() / "detector.onnx"
    if onnx_path.parent.resolve() == shipped.parent.resolve():
        return True
    try:
        import json

        want = json.loads(shipped.with_suffix(".json").read_text()).get("onnx_sha256")
    except (OSError, ValueError):
        return False
    return isinstance(want, str) and config.get("onnx_sha256") == want


def check_config(config, where: str) -> dict:
    """A detector config (detector.json) with every key `trocarpose export` writes, of the right
    type: a missing or garbled file must not silently fall back to other thresholds or scales."""
    if not isinstance(config, dict):
        raise TrocarposeError(f"{where}: expected a JSON object, got {type(config).__name__}")
    missing = [k for k in DEFAULT_CONFIG if k not in config]
    if missing:
        raise TrocarposeError(f"{where}: missing {', '.join(missing)} (re-export the model with `trocarpose export`)")

    def number(k, lo=0.0, integer=False):
        v = config[k]
        ok = is_finite_number(v) and v > lo
        if not ok or (integer and int(v) != v):
            raise TrocarposeError(f"{where}: {k} must be a {'whole ' if integer else ''}number > {lo:g}, got {v!r}")

    number("input_scale"); number("stride", integer=True); number("input_multiple", integer=True)
    number("max_detections", integer=True); number("score_threshold", lo=-1e-12)
    if config.get("train_focal_px") is not None:  # absent: a model that does not say (left as it is)
        number("train_focal_px")
    if config["score_threshold"] >= 1.0:
        raise TrocarposeError(f"{where}: score_threshold must be below 1 (scores are probabilities), "
                              f"got {config['score_threshold']!r}")
    for k in ("mean", "std"):
        v = config[k]
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(q, (int, float)) and np.isfinite(q) for q in v)):
            raise TrocarposeError(f"{where}: {k} must be a list of 3 numbers, got {v!r}")
    if min(config["std"]) <= 0:
        raise TrocarposeError(f"{where}: std must be positive, got {config['std']}")
    from ..models import check_channel_order

    check_channel_order(config, where)
    if not isinstance(config.get("flip_tta", False), bool):
        raise TrocarposeError(f"{where}: flip_tta must be true or false, got {config['flip_tta']!r}")
    if config.get("calibration") is not None:
        check_calibration(config["calibration"], where)
    for level in config.get("pyramid") or []:
        if not (isinstance(level, dict) and isinstance(level.get("scale"), (int, float)) and level["scale"] > 0):
            raise TrocarposeError(f"{where}: pyramid levels must be objects with a positive scale, got {level!r}")
    return config


class Detector:
    """Finds every trocar (0..N) in a full image.

    ``detect`` returns :class:`~trocarpose.types.Detection` objects in full-image pixels,
    best first: ``bbox`` is the amodal box (x, y, w, h) of the whole trocar, which may extend
    past the image border for a trocar cut by it; ``center_px`` is the estimated centre of the
    trocar (the box centre, kept inside the image).
    """

    def __init__(self, onnx_path: str | Path, config: dict | None = None, threads: int | None = None,
                 verifier=None, flip: bool | None = None):
        self.onnx_path = Path(onnx_path)
        self.config = {**DEFAULT_CONFIG, **(config or {})}
        # Test-time flip (CenterNet, Zhou et al. 2019, sec. 5): the centre heat map is averaged with
        # that of the mirrored image.  A look-alike rarely scores high in both views, a trocar does,
        # so the same recall comes at a higher precision.  None: the config's "flip_tta".
        self.flip = bool(self.config.get("flip_tta", False)) if flip is None else bool(flip)
        if self.config.get("kind", "detector") != "detector":
            raise TrocarposeError(f"{self.onnx_path}: not a detector model (kind={self.config.get('kind')})")
        from ..models import open_session

        self.session = open_session(self.onnx_path, threads or min(os.cpu_count() or 1, 4))
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        # A pose or verifier network copied over detector.onnx would fail later with an ONNX Runtime
        # message about input feeds; say what is wrong while loading.
        if (len(inputs) != 1 or len(inputs[0].shape) != 4 or inputs[0].shape[1] != 3 or len(outputs) != 1
                or len(outputs[0].shape) != 4 or outputs[0].shape[1] != 7):
            raise TrocarposeError(f"{self.onnx_path}: not a detector network (expected one image input "
                                  f"and a heat-map output; is it another model's file?)")
        self.input_name = inputs[0].name
        # With a verifier the detector proposes candidates at the verifier's low threshold and the
        # verifier's probability becomes the score; ``score_threshold`` is then the verifier's.
        self.verifier = verifier
        self.score_threshold = float(verifier.threshold if verifier is not None else self.config["score_threshold"])
        # Constant box offset and size bias measured on held-out images at export (detect/calibrate.py).
        self.calibration = self.config.get("calibration") or None
        self._noted: set = set()
        self._note: str | None = None
        self._trained = {"input_scale": self.config["input_scale"], "pyramid": self.config.get("pyramid")}

    def match_camera(self, camera) -> float:
        """Feed this camera's images at the scale that shows trocars the size the network was
        trained on, and return the input scale.  The input scale is tied to the training cameras'
        focal length (``train_focal_px``, 1075 px for the shipped model): a trocar spans about
        s f d / z input pixels, so a 640x480 camera (f 537 px) at the default 0.5 shows it at half
        the trained size (recall 0.76 instead of 0.95, boxes 20 % wide).  Only a focal length
        outside the training jitter (0.75-1.33x) changes the scale; a note says so, once.  A model
        whose config does not say its training cameras' focal length is left as it is."""
        f_train = self.config.get("train_focal_px")
        if not is_finite_number(f_train) or f_train <= 0:
            return float(self.config["input_scale"])
        trained = self._trained  # the exported scale and pyramid, whatever cameras came before
        s0 = float(trained["input_scale"])
        f = float(min(camera.fx, camera.fy))
        ratio = f / float(f_train)
        s = s0 if 0.75 <= ratio <= 1.33 else float(np.clip(s0 / ratio, 0.125, 1.0))
        if s != float(self.config["input_scale"]):
            if trained.get("pyramid"):
                self.config["pyramid"] = [{**lv, "scale": float(np.clip(lv["scale"] * s / s0, 0.05, 1.0))}
                                          for lv in trained["pyramid"]]
            self.config["input_scale"] = s
            key = (round(f, 3), s)
            if s != s0 and key not in self._noted:  # said with the first detection, after any error in the options
                self._noted.add(key)
                self._note = (f"note: the camera's focal length ({f:g} px) is {ratio:.2f}x the detector's training "
                              f"cameras' ({f_train:g} px): images are fed to it at scale {s:g} (not {s0:g}), so that "
                              "trocars have the size it was trained on")
        return float(self.config["input_scale"])

    def for_camera(self, camera) -> "Detector":
        """A detector for ``camera`` (:meth:`match_camera`) that shares this one's network and
        verifier but has its own input scale: two trackers on cameras of different focal lengths
        can share one loaded model without retuning each other's detector."""
        import copy

        other = copy.copy(self)
        other.config = copy.deepcopy(self.config)
        other._noted, other._note = set(), None
        other.match_camera(camera)
        return other

    @classmethod
    def from_dir(cls, model_dir: str | Path | None = None, threads: int | None = None,
                 verify: bool = True, flip: bool | None = None) -> "Detector":
        """Load ``detector.onnx`` + ``detector.json`` from ``model_dir`` (default: the shipped models),
        and the second-stage ``verifier.onnx`` beside them when present (``verify=False``: skip it).
        ``flip``: force the test-time flip on or off (default: the config's ``flip_tta``)."""
        from ..models import check_onnx_hash, model_path

        onnx_path = model_path("detector.onnx", model_dir)
        from ..datasets.jsonio import load_json

        cfg_path = onnx_path.with_suffix(".json")
        config = check_config(load_json(cfg_path, "detector config (written by `trocarpose export`)"), str(cfg_path))
        verifier = None
        if verify and (onnx_path.parent / "verifier.onnx").exists():
            from .verify import Verifier

            verifier = Verifier.from_file(onnx_path.parent / "verifier.onnx", threads)
        if "train_focal_px" not in config and _is_shipped(onnx_path, config):
            config["train_focal_px"] = SHIPPED_TRAIN_FOCAL_PX  # exported before the key existed
        det = cls(onnx_path, config, threads, verifier, flip)
        check_onnx_hash(onnx_path, config, cfg_path)  # after the network check, whose message is more specific
        return det

    def raw(self, image_bgr: np.ndarray, scale: float | None = None) -> tuple[np.ndarray, float, float]:
        """Network output (7,h,w) for an image at ``scale`` (default input_scale) and the (sx, sy) used."""
        c = self.config
        x, sx, sy = preprocess(image_bgr, c["input_scale"] if scale is None else scale, c["input_multiple"],
                               c["mean"], c["std"])
        if not self.flip:
            return self.session.run(None, {self.input_name: x})[0][0], sx, sy
        # Mirror the padded input, so that cell i of one view is cell W-1-i of the other; boxes and
        # offsets come from the unmirrored view (only the heat map is symmetric).  At stride 4 the
        # mirrored cell is the same cell only up to the sub-cell offset: a centre in the last
        # quarter of a cell peaks one cell right in the mirrored view (a slightly lower averaged
        # score there, no loss of detections on validation data).
        both = self.session.run(None, {self.input_name: np.concatenate([x, x[..., ::-1]])})[0]
        out = both[0].copy()
        out[0] = 0.5 * (both[0, 0] + both[1, 0, :, ::-1])
        return out, sx, sy

    @property
    def pyramid(self) -> list[dict]:
        """Scales the image is searched at: [{"scale": s, "min_size_px": m}] (m: smallest long box side
        [full px] accepted from that scale).  Default: input_scale alone."""
        return self.config.get("pyramid") or [{"scale": self.config["input_scale"], "min_size_px": 0.0}]

    def detect(self, image_bgr: np.ndarray, threshold: float | None = None) -> list[Detection]:
        """All trocars in a BGR image, best first (full-image pixels)."""
        if self._note:  # at the first image: inside a command's progress bar
            tell(self._note)
            self._note = None
        image_bgr = check_image(image_bgr)
        h, w = image_bgr.shape[:2]
        if threshold is not None and not (isinstance(threshold, (int, float, np.integer, np.floating))
                                          and 0.0 <= threshold < 1.0):  # NaN fails too
            raise TrocarposeError(f"threshold: must be a score in [0, 1) (or None: the model's), got {threshold!r}")
        thr = self.score_threshold if threshold is None else float(threshold)
        if self.verifier is not None:
            final_thr, thr = thr, min(thr, self.verifier.candidate_threshold)
        dets: list[Detection] = []
        for level in self.pyramid:
            out, sx, sy = self.raw(image_bgr, float(level["scale"]))
            # Low-threshold candidates for the verifier: keep more, so look-alikes cannot crowd out trocars.
            cap = int(self.config["max_detections"]) * (3 if self.verifier is not None else 1)
            boxes, centers, scores = decode(out, int(self.config["stride"]), thr, cap)
            boxes, centers = apply_calibration(boxes, centers, self.calibration)
            d = to_detections(boxes, centers, scores, sx, sy, w, h)
            dets += [q for q in d if max(q.bbox[2], q.bbox[3]) >= float(level.get("min_size_px", 0.0))]
        if len(self.pyramid) > 1:
            dets = merge_detections(dets)
        if self.verifier is not None and dets:
            p = self.verifier.probabilities(image_bgr, dets)
            dets = sorted((Detection(bbox=d.bbox, score=float(q), center_px=d.center_px)
                           for d, q in zip(dets, p) if q >= final_thr), key=lambda d: -d.score)
        return dets[: int(self.config["max_detections"])]


def merge_detections(dets: list[Detection], frac: float = 0.5) -> list[Detection]:
    """Greedy NMS across pyramid levels: a detection whose centre lies within ``frac`` x the long
    box side of a better one is the same trocar (trocars never sit that close: their hubs would
    overlap).  Returns the survivors, best first."""
    kept: list[Detection] = []
    for d in sorted(dets, key=lambda q: -q.score):
        if all(np.linalg.norm(d.center_px - k.center_px) >= frac * max(k.bbox[2], k.bbox[3], d.bbox[2], d.bbox[3])
               for k in kept):
            kept.append(d)
    return kept


def to_detections(boxes: np.ndarray, centers: np.ndarray, scores: np.ndarray, sx: float, sy: float,
                  width: int, height: int) -> list[Detection]:
    """Input-pixel boxes/centres -> full-image Detections (centres clipped into the image).

    A peak at input pixel c (pixel-centre coordinates) is full-image pixel (c + 0.5) / s - 0.5,
    plus the half pixel the heat map's targets are trained short of the box centre
    (heatmap.HEAT_TARGET_SHIFT_PX): center_px is the box centre's estimate."""
    from .heatmap import HEAT_TARGET_SHIFT_PX as d

    dets = []
    for b, c, s in zip(boxes, centers, scores):
        bb = np.array([b[0] / sx, b[1] / sy, b[2] / sx, b[3] / sy])
        cc = np.array([(c[0] + 0.5) / sx - 0.5 + d, (c[1] + 0.5) / sy - 0.5 + d])
        cc = np.clip(cc, [d, d], [width - 1.0 + d, height - 1.0 + d])
        dets.append(Detection(bbox=bb, score=float(s), center_px=cc))
    return dets
