"""5-DoF trocar pose from detections: ONNX Runtime network + numpy codebook + silhouette refinement.

No torch: the model folder holds ``pose.onnx``, ``pose.json`` and ``pose_codebook.npz`` written by
:func:`trocarpose.pose.export.export_pose`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..camera import Camera
from ..errors import TrocarposeError, is_finite_number, tell
from ..geometry import R_from_axis
from ..geometry.symmetry import symmetry_from_info
from ..types import Detection, TrocarPose
from .allocentric import allo_to_ego_axis, allo_to_ego_R, ego_to_allo_axis, ego_to_allo_R
from .codebook import CodebookMatcher
from .crop import CropBox, crop_box_from_bbox, ideal_bbox, positional_encoding, ray_direction, rectified_crop
from .refine import refine_silhouette, ring_points, ring_points_3d, silhouette, silhouette_box, soft_iou
from .tta import (augment_batch, check_mode, combine_similarities, matcher_maps, unmap_axes, unmap_deltas_each,
                  unmap_masks, variants)
from .translation import decode_translation, translation_sigma, visibility_factor, visible_fraction


# Grey-level contrast (95th - 5th percentile, 8-bit levels, after a Gaussian blur of CONTRAST_BLUR
# px so that sensor noise does not count as structure) of the hub's part of a crop at or below
# which the image holds no trocar to measure (a dark or covered camera: the network still returns
# a pose from nothing, at a normal score), and at which the score is no longer reduced.  4 of the
# acceptance set's 544 crops fall under 10 (the lowest: 5.9); a black frame with sensor noise
# of 5 levels per channel gives 1.3-1.6, of 8 levels 2.1-3.1.  Noise with a grain of a few
# pixels (demosaicing, denoising, JPEG) survives the blur: 6-14 levels at sigma 5-8, as much as the
# darkest 1 % of real hubs (14.2), and the crop's own surround does not tell them apart either
# (hub/surround contrast: real hubs 0.46-0.98 at the 5th-50th percentile, grainy noise 0.9-1.45).
CONTRAST_NONE = 2.5
CONTRAST_FULL = 10.0
CONTRAST_BLUR = 1.5


def crop_contrast(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    """(B,) grey-level contrast [8-bit levels] of the central half of each network input crop
    (blurred by CONTRAST_BLUR px first: noise is not structure).

    x: (B, 5, N, N) network input (BGR normalised as (v/255 - mean)/std, then the positional
    encoding); the central half is where the detector's box puts the hub (crops are 2x its box)."""
    n = x.shape[-1]
    a, b = n // 4, n - n // 4
    if b <= a:
        return np.zeros(len(x))
    grey = ((x[:, :3].astype(np.float32) * std + mean) * 255.0).mean(axis=1)
    grey = np.stack([cv2.GaussianBlur(g, (0, 0), CONTRAST_BLUR)[a:b, a:b].ravel() for g in grey])
    lo, hi = np.percentile(grey, [5, 95], axis=1)
    return (hi - lo).astype(float)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -30, 30)))


class MirroredViewsError(TrocarposeError):
    """A test-time augmentation with mirrored views asked of a model with an so3 codebook."""


class PoseEstimator:
    """Estimate each detected trocar's position [mm] and axis in the camera frame.

    ``refine``: default for :meth:`estimate` (silhouette alignment on/off); ``threads``: ORT threads;
    ``tta``: test-time augmentation ("none", "flip4", "d4", "rot4"; see :mod:`trocarpose.pose.tta`;
    an so3 model takes "none" or "rot4"), default the model's own choice (``pose.json`` "tta", chosen on validation data at export);
    ``recrop``: default for :meth:`estimate`'s second, re-centred pass (None: ``pose.json`` "recrop").
    """

    def __init__(self, onnx_path: str | os.PathLike, config: dict, codebook: dict, refine: bool = True,
                 threads: int | None = None, tta: str | None = None, recrop: bool | None = None):
        self.config = config
        self.crop_size = int(config["crop_size"])
        self.context = float(config["context"])
        self.min_side = float(config.get("min_side", 24.0))
        from ..models import check_channel_order

        where = str(Path(onnx_path).with_suffix(".json"))
        check_channel_order(config, where)
        for key, default in (("mean", 0.5), ("std", 0.25)):
            v = np.asarray(config.get(key, default), dtype=float).reshape(-1)
            if v.size == 0 or not np.all(np.isfinite(v)) or np.ptp(v) > 1e-9 or (key == "std" and v[0] <= 0):
                # crops, their contrast measure and the positional channels share one normalisation
                raise TrocarposeError(f"{where}: {key} must be one finite number (or equal ones per channel)"
                                      f"{', positive' if key == 'std' else ''}, got {config.get(key)!r}")
            setattr(self, key, float(v[0]))
        self.dz0 = float(config["dz0"])
        self.temperature = float(config.get("temperature", 0.07))  # the InfoNCE temperature of training
        # Median (δx, δy, δz) offset measured on validation data at export (0 for older models).
        self.delta_bias = np.asarray(config.get("delta_bias", [0.0, 0.0, 0.0]), dtype=float).reshape(3)
        self.mode = config.get("codebook", "s2")
        # the object's symmetry as trained (pose.json "symmetry"; none in older models, the shipped one too)
        self.symmetry = symmetry_from_info(config.get("symmetry"), f"{Path(onnx_path).with_suffix('.json')}: symmetry")
        self.symmetry_stated = "symmetry" in config
        # the model point the network finds (a part that turns over: its middle); the origin else
        anchor = config.get("position_anchor_mm")
        self.anchor = None if not anchor else np.asarray(anchor, dtype=float).reshape(3)
        self.uncertainty_scale = float(config.get("uncertainty_scale", 1.0))
        # so3 models exported before roll_uncertainty_scale existed: the axis's factor stands in
        self.roll_uncertainty_scale = float(config.get("roll_uncertainty_scale", self.uncertainty_scale))
        self.spacing = float(config.get("codebook_spacing_deg", 2.0))
        self.knn_default = int(config.get("knn_default", 256))
        # How the axis is read out when no temporal prior is given (chosen on validation data at
        # export): "codebook", "restricted" (codebook near the regressed axis) or "regression".
        self.axis_mode = str(config.get("axis_mode", "codebook"))
        self.axis_knn = int(config.get("axis_knn", 0))
        rc = config.get("refine", {})
        self.refine_dof = int(rc.get("dof", 5))
        self.refine_iters = int(rc.get("max_iter", 8))
        self.refine_shift = float(rc.get("max_shift_px", 4.0))
        try:
            self.matcher = CodebookMatcher(self.mode, codebook["entries"], codebook["embeddings"], codebook["neighbors"],
                                           refine_temperature=float(config.get("refine_temperature", 0.02)),
                                           spread_temperature=float(config.get("spread_temperature", 0.05)),
                                           spacing_deg=config.get("codebook_spacing_deg"), symmetry=self.symmetry)
        except KeyError as exc:
            raise TrocarposeError(f"pose codebook lacks array {exc}") from None
        except ValueError as exc:  # a "codebook" flag that does not fit the codebook file
            raise TrocarposeError(f"pose model config ('codebook': {self.mode!r}) and its codebook file: {exc}") from None
        try:
            self.tta = str(tta or config.get("tta", "none"))
            self._variants = variants(self.tta)
        except ValueError as exc:
            raise TrocarposeError(f"pose model: {exc}") from None
        try:
            check_mode(self.tta, self.mode)
        except ValueError as exc:
            raise MirroredViewsError(f"pose model: {exc}") from None
        # Position uncertainty: the spread of (δx, δy, δz) over the TTA views, scaled by factors
        # calibrated on validation data at export for this TTA mode (none without a spread).
        pu_all = config.get("position_uncertainty") or {}
        pu = pu_all.get(self.tta) if isinstance(pu_all, dict) and len(self._variants) > 1 else None
        if pu is None and len(self._variants) > 1 and isinstance(pu_all, dict) and pu_all:
            # a mode the export did not calibrate (rot4 on models exported before it existed)
            tell(f"note: the pose model has no position uncertainty calibrated for tta {self.tta} (it has: "
                 f"{', '.join(sorted(pu_all))}): positions come without sigmas, and without the re-crop pass")
        self.position_k = None
        self.visibility_power = 0.0
        if pu is not None:
            k = (pu.get("k_dxy"), pu.get("k_dz")) if isinstance(pu, dict) else (None, None)
            if not all(is_finite_number(v) and v > 0 for v in k):
                raise TrocarposeError(f"pose model config: position_uncertainty[{self.tta!r}] must hold positive "
                                      f"k_dxy and k_dz, got {pu!r}")
            self.position_k = (float(k[0]), float(k[1]))
            # models exported before the visibility power have none (0: the spread alone)
            vp = pu.get("visibility_power", 0.0)
            if not (is_finite_number(vp) and 0.0 <= vp <= 10.0):
                raise TrocarposeError(f"pose model config: position_uncertainty[{self.tta!r}].visibility_power must "
                                      f"be a number in [0, 10], got {vp!r}")
            self.visibility_power = float(vp)
        self._maps = matcher_maps(self.matcher, self._variants) if len(self._variants) > 1 else None
        profile = np.asarray(codebook.get("profile", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        self.ring = ring_points(profile) if len(profile) and self.mode == "s2" else None
        self.refine = bool(refine) and self.ring is not None and bool(rc.get("enabled", True))
        rr = config.get("recrop") or {}
        enabled, scale = (rr.get("enabled", False), rr.get("box_log_scale", 0.0)) if isinstance(rr, dict) else (None, None)
        if not isinstance(enabled, bool) or not is_finite_number(scale) or abs(scale) > 1.0:
            raise TrocarposeError(f"pose model config: \"recrop\" must be {{\"enabled\": true|false, "
                                  f"\"box_log_scale\": a number in [-1, 1]}}, got {rr!r}")
        self.recrop = enabled if recrop is None else bool(recrop)
        self.recrop_log_scale = float(scale)
        from ..models import open_session

        self.session = open_session(onnx_path, threads)
        inputs = self.session.get_inputs()
        names = [o.name for o in self.session.get_outputs()]
        # Another model's file copied over pose.onnx would fail later with an ONNX Runtime message
        # about input feeds; say what is wrong while loading.
        if ([i.name for i in inputs] != ["input"] or len(inputs[0].shape) != 4 or inputs[0].shape[1] != 5
                or inputs[0].shape[2:] != [self.crop_size, self.crop_size]
                or not {"mask_logits", "embedding", "delta"} <= set(names)):
            raise TrocarposeError(f"{onnx_path}: not the pose network of {self.config.get('codebook_file', 'pose_codebook.npz')} "
                                  f"and pose.json (expected input (N,5,{self.crop_size},{self.crop_size}) and outputs "
                                  f"mask_logits, embedding, delta; is it another model's file?)")

    @classmethod
    def from_dir(cls, model_dir: str | os.PathLike | None = None, refine: bool = True,
                 threads: int | None = None, tta: str | None = None, recrop: bool | None = None) -> "PoseEstimator":
        """Load pose.onnx, pose.json and pose_codebook.npz from ``model_dir`` (default: shipped models)."""
        from ..models import check_onnx_hash, model_path

        onnx_path = model_path("pose.onnx", model_dir)
        cfg_path = model_path("pose.json", model_dir)
        from ..datasets.jsonio import load_json

        config = load_json(cfg_path, "pose model config")
        if not isinstance(config, dict):
            raise TrocarposeError(f"{cfg_path}: expected a JSON object, got {type(config).__name__}")
        if config.get("kind") != "pose":
            raise TrocarposeError(f"{cfg_path}: not a pose model config (kind={config.get('kind')!r})")
        cb_path = model_path(config.get("codebook_file", "pose_codebook.npz"), model_dir)
        try:
            with np.load(cb_path, allow_pickle=False) as z:
                codebook = {k: z[k] for k in z.files}
        except Exception as exc:  # a junk file: numpy's own advice (allow_pickle) would mislead
            raise TrocarposeError(f"{cb_path}: not a readable codebook (.npz) file "
                                  f"({type(exc).__name__}; re-export the pose model)") from None
        est = cls(onnx_path, config, codebook, refine=refine, threads=threads, tta=tta, recrop=recrop)
        check_onnx_hash(onnx_path, config, cfg_path)  # after the network check, whose message is more specific
        return est

    # ------------------------------------------------------------------------------------------
    def _check(self, image: np.ndarray, camera: Camera, detections: Sequence[Detection]) -> np.ndarray:
        from ..detect.detector import check_image

        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
            raise TrocarposeError("image: expected an (H,W,3) BGR or (H,W) grey array")
        if not isinstance(camera, Camera):
            raise TrocarposeError(f"camera: expected a trocarpose Camera, got {type(camera).__name__}")
        camera.check_image(image)
        # The detector's own conversion (16-bit by bit depth, 0-1 floats x 255, others refused):
        # a 0-1 float image clipped to 0-255 here would be black and give a confident wrong pose.
        image = check_image(image)
        h, w = image.shape[:2]
        for i, d in enumerate(detections):
            if not hasattr(d, "bbox"):
                raise TrocarposeError(f"detection {i}: expected a trocarpose Detection (with .bbox, .score), "
                                      f"got {type(d).__name__}; wrap boxes as Detection(bbox=[x, y, w, h], score=s)")
            if not np.isfinite(float(getattr(d, "score", 1.0))):
                raise TrocarposeError(f"detection {i}: score {d.score} is not a number")
            b = np.asarray(d.bbox, dtype=float).reshape(-1)
            if b.size != 4 or not np.all(np.isfinite(b)) or b[2] <= 0 or b[3] <= 0:
                raise TrocarposeError(f"detection {i}: invalid box {b.tolist()} (expected x, y, w, h with w, h > 0)")
            # A box the trocar could not have (off the image, or far larger than it) gives a
            # pose from background pixels, or a crop of terabytes.
            if b[0] >= w or b[1] >= h or b[0] + b[2] <= 0 or b[1] + b[3] <= 0 or max(b[2], b[3]) > 2.0 * max(w, h):
                raise TrocarposeError(f"detection {i}: box {np.round(b, 1).tolist()} lies off the {w}x{h} image "
                                      "or is larger than it")
        return image

    def crops(self, image_bgr: np.ndarray, camera: Camera, detections: Sequence[Detection]) -> tuple[np.ndarray, list[CropBox]]:
        """The network input (B,5,N,N) float32 and crop boxes for the detections (whose boxes are in the
        captured image's pixels).

        With lens distortion the crops are rectified (:func:`~trocarpose.pose.crop.rectified_crop`)
        and the returned boxes are in the pixels of ``camera.undistorted()``, the camera that
        decodes them."""
        pin = camera.undistorted() if camera.has_distortion else camera
        boxes = [crop_box_from_bbox(ideal_bbox(camera, d.bbox), self.crop_size, self.context, self.min_side)
                 for d in detections]
        x = np.empty((len(boxes), 5, self.crop_size, self.crop_size), np.float32)
        for i, b in enumerate(boxes):
            c = rectified_crop(image_bgr, camera, b)
            x[i, :3] = ((c.astype(np.float32) * (1.0 / 255.0) - self.mean) / self.std).transpose(2, 0, 1)
            x[i, 3:] = positional_encoding(pin, b)
        return x, boxes

    def will_refine(self, refine: bool | None = None) -> bool:
        """Whether :meth:`estimate` runs the silhouette refinement for this ``refine`` argument
        (None: the estimator's default; True needs a solid-of-revolution profile)."""
        return self.refine if refine is None else (bool(refine) and self.ring is not None)

    def will_recrop(self, recrop: bool | None = None) -> bool:
        """Whether :meth:`estimate` runs the second, re-centred pass for this ``recrop`` argument
        (None: the model's default; it needs a position uncertainty and a solid-of-revolution profile)."""
        able = self.ring is not None and self.position_k is not None
        return able and (self.recrop if recrop is None else bool(recrop))

    def estimate(self, image_bgr: np.ndarray, camera: Camera, detections: Sequence[Detection],
                 prior_axes: Sequence[np.ndarray | None] | None = None, knn: int | None = None,
                 refine: bool | None = None, prior_sigma_deg: float | None = None,
                 recrop: bool | None = None) -> list[TrocarPose]:
        """One TrocarPose per detection (same order); see :meth:`_estimate_once` for the arguments.

        recrop (None: the estimator's default, from ``pose.json: recrop.enabled`` unless the
        constructor was given one): a second pass on crops cut around
        the box of the first pose's projected silhouette instead of the detector's box, and each
        trocar's position taken from whichever pass the network is more self-consistent on (the
        smaller spread of its depth over the test-time views, i.e. the smaller relative depth
        sigma, ``extras["depth_rel_sigma"]``).  A trocar whose silhouette box is implausible (not
        finite, off the image, over 4x or under 1/4 of the detector's box, or a first pose whose
        model would reach behind the camera) keeps its first pass.  The axis, score and visible
        centre stay the first pass's: on fresh data the re-cropped axis was no better and, for
        partly visible trocars, worse.  Costs a second
        network run; streams (``trocarpose track``) leave it off.
        """
        if knn is not None and (isinstance(knn, bool) or not isinstance(knn, (int, np.integer)) or knn < 1):
            raise TrocarposeError(f"knn: must be a whole number >= 1 of codebook neighbours (None: the whole "
                                  f"codebook), got {knn!r}")
        if prior_sigma_deg is not None and not (isinstance(prior_sigma_deg, (int, float, np.integer, np.floating))
                                                and np.isfinite(prior_sigma_deg) and prior_sigma_deg >= 0):
            raise TrocarposeError(f"prior_sigma_deg: must be a finite angle >= 0 (or None), got {prior_sigma_deg!r}")
        first = self._estimate_once(image_bgr, camera, detections, prior_axes, knn, refine, prior_sigma_deg)
        if not first or not self.will_recrop(recrop):
            return first
        idx, again = [], []
        for i, p in enumerate(first):
            b = self._recrop_box(p, camera)
            if b is None:
                p.extras["recrop"] = {"box": None, "position_from": "detector box"}
                continue
            idx.append(i)
            again.append(Detection(bbox=b, score=p.detection.score, center_px=p.detection.center_px))
        if not again:
            return first
        priors = None if prior_axes is None else [prior_axes[i] for i in idx]
        try:
            second = self._estimate_once(image_bgr, camera, again, priors, knn, refine, prior_sigma_deg)
        except (TrocarposeError, cv2.error):  # keep the first pass rather than lose the frame
            return first
        for i, q, d in zip(idx, second, again):
            p = first[i]
            r1, r2 = p.extras.get("depth_rel_sigma"), q.extras.get("depth_rel_sigma")
            use = r1 is not None and r2 is not None and r2 < r1
            info = {"box": [float(v) for v in d.bbox], "position_from": "recrop" if use else "detector box"}
            if use:
                p.position_mm, p.position_uncertainty_mm = q.position_mm, q.position_uncertainty_mm
                info.update({k: q.extras[k] for k in ("delta", "crop", "mask_iou", "depth_rel_sigma", "refined",
                                                      "visible_fraction")})
            p.extras["recrop"] = info
        return first

    def _recrop_box(self, pose: TrocarPose, camera: Camera) -> np.ndarray | None:
        """The second pass's box for a first-pass pose, or None where it would not be a sane crop."""
        det = pose.detection
        pts = ring_points_3d(self.ring, pose.position_mm, pose.axis)
        if det is None or not np.all(pts[:, 2] > 0.5 * pose.position_mm[2]):
            return None  # a model reaching (nearly) behind the camera: its projection is no box
        b = silhouette_box(self.ring, pose.position_mm, pose.axis, camera, self.recrop_log_scale)
        side, side0 = max(b[2], b[3]), max(det.bbox[2], det.bbox[3], 1.0)
        cu, cv = b[0] + b[2] / 2.0, b[1] + b[3] / 2.0
        w, h = camera.size
        if (not np.all(np.isfinite(b)) or not 0.25 <= side / side0 <= 4.0
                or not (-side <= cu <= w + side and -side <= cv <= h + side)):
            return None
        return b

    def _estimate_once(self, image_bgr: np.ndarray, camera: Camera, detections: Sequence[Detection],
                       prior_axes: Sequence[np.ndarray | None] | None = None, knn: int | None = None,
                       refine: bool | None = None, prior_sigma_deg: float | None = None) -> list[TrocarPose]:
        """One TrocarPose per detection (same order), all crops in one ONNX Runtime run.

        prior_axes: per detection a previous axis (3,) in the camera frame or None; with it the
        codebook search is restricted to the ``knn`` entries nearest that axis (temporal kNN
        search of the Colibri5 tracker); with ``prior_sigma_deg`` as well, the previous axis is also a
        Gaussian prior on the frame-to-frame rotation: entry similarities s (the network's
        log-likelihood times its InfoNCE temperature τ) are read as s - τ θ²/(2σ²), θ the angle to
        the previous axis, i.e. the MAP axis under that motion model instead of the likelihood
        maximum.  refine: silhouette refinement (default: the estimator's).
        ``position_uncertainty_mm``: 1-sigma (3,) [mm] from the spread of the translation over the
        TTA views, widened by max(visible fraction, 0.25)^-p for partly hidden hubs (k factors and p
        calibrated on validation data at export; None without TTA or a calibration in pose.json);
        it describes the network's own translation, before any silhouette refinement.
        ``extras``: codebook_index, similarity, margin, spread_deg, mask_iou (silhouette vs predicted
        mask), mask_confidence, visible_fraction (the network's visible / amodal mask: its estimate of
        visib_fract, which also widens ``position_uncertainty_mm``; after a re-crop that took the
        second pass's position, the sigma is that pass's, whose fraction is in extras["recrop"]), contrast (grey levels of the
        hub's part of the crop; the score falls to 0 from CONTRAST_FULL down to CONTRAST_NONE) and
        low_contrast (at or under CONTRAST_NONE: the crop shows nothing, the pose is a guess; a
        tracker does not take it as a measurement), center_px (projected visible centre, captured-image pixels), refined,
        delta, crop ((cu, cv, side) of the network's crop, in the pixels of ``camera.undistorted()``:
        the same as captured pixels without lens distortion).
        """
        detections = list(detections)
        if not detections:
            return []
        image_bgr = self._check(image_bgr, camera, detections)
        if prior_axes is not None and len(prior_axes) != len(detections):
            raise TrocarposeError(f"prior_axes: {len(prior_axes)} entries for {len(detections)} detections")
        do_refine = self.will_refine(refine)
        x, boxes = self.crops(image_bgr, camera, detections)
        contrast = crop_contrast(x, self.mean, self.std)
        # the crops are pinhole views of this camera (rectified where the lens distorts)
        pin = camera.undistorted() if camera.has_distortion else camera
        vs, nb = self._variants, len(detections)
        outs = self.session.run(None, {"input": augment_batch(x, vs) if len(vs) > 1 else x})
        mask_logits, emb, delta = outs[:3]
        delta_sd = None
        axis_reg = outs[3] if len(outs) > 3 else None
        probs = _sigmoid(mask_logits.astype(np.float64)).astype(np.float32)
        if len(vs) > 1:  # variant-major batch (V*B, ...) -> one averaged output per detection
            probs = np.stack([unmap_masks(probs[i::nb], vs) for i in range(nb)]).astype(np.float32)
            delta_each = np.stack([unmap_deltas_each(delta[i::nb], vs) for i in range(nb)])  # (B,V,3)
            delta, delta_sd = delta_each.mean(axis=1), delta_each.std(axis=1)
            if axis_reg is not None:
                axis_reg = np.stack([unmap_axes(axis_reg[i::nb].astype(float), vs) for i in range(nb)])
        all_sims = self.matcher.similarities(emb)  # (V*B, n) in one product
        if len(vs) > 1:
            sims = [combine_similarities(all_sims[i::nb], self._maps) for i in range(nb)]
        else:
            sims = list(all_sims)
        raw_sims = list(sims)
        out = []
        for i, (det, box) in enumerate(zip(detections, boxes)):
            ray = ray_direction(pin, np.array([box.cu, box.cv]))
            cand = None
            prior = None if prior_axes is None else prior_axes[i]
            if prior is not None:
                prior = np.asarray(prior, dtype=float).reshape(-1)
                prior_R = None
                if prior.size == 9:  # a full rotation: its z column is the axis
                    prior_R = prior.reshape(3, 3)
                    if not np.all(np.isfinite(prior_R)) or abs(np.linalg.det(prior_R) - 1.0) > 1e-3:
                        raise TrocarposeError(f"prior_axes[{i}]: a (3,3) prior must be a rotation matrix")
                    prior = prior_R[:, 2]
                if prior.size != 3 or not np.all(np.isfinite(prior)) or np.linalg.norm(prior) < 1e-9:
                    raise TrocarposeError(f"prior_axes[{i}]: expected a finite (3,) axis")
                prior_allo = ego_to_allo_axis(prior / np.linalg.norm(prior), ray)
                # (a symmetric object's track may hold any of its look-alike readings: the matcher's
                # search and prior angles take them all)
                whole = prior_R is not None and self.mode == "so3"  # the whole rotation, roll included
                R_allo = ego_to_allo_R(prior_R, ray) if whole else None
                if whole:
                    cand = self.matcher.candidates_near_rotation(R_allo, knn or self.knn_default)
                else:
                    cand = self.matcher.candidates_near(prior_allo, knn or self.knn_default)
                if prior_sigma_deg:
                    theta = self.matcher.prior_angles(prior_allo, R_allo)
                    sims[i] = sims[i] - self.temperature * theta**2 / (2.0 * np.radians(prior_sigma_deg) ** 2)
            reg_allo = None
            if axis_reg is not None:
                reg_allo = axis_reg[i].astype(float)
                reg_allo = reg_allo / max(float(np.linalg.norm(reg_allo)), 1e-12)
            if cand is None and reg_allo is not None and self.axis_mode == "restricted" and self.axis_knn > 0:
                cand = self.matcher.candidates_near(reg_allo, self.axis_knn)
            m = self.matcher.match_similarities(sims[i], cand)
            if prior is not None and prior_sigma_deg:  # report the likelihood's similarity, not the posterior's
                m.similarity = float(raw_sims[i][m.index])
                # and its margin: the prior would hide a mode that the image supports better
                m.margin = self.matcher.mode_margin(raw_sims[i], m.index)
            rotation = None
            if self.mode == "s2" and prior is None and reg_allo is not None and self.axis_mode == "regression":
                axis = allo_to_ego_axis(reg_allo, ray)
            elif self.mode == "s2":
                axis = allo_to_ego_axis(m.orientation, ray)
            else:
                rotation = allo_to_ego_R(m.orientation, ray)
                axis = rotation[:, 2]
            t = decode_translation(delta[i].astype(float) - self.delta_bias, pin, box, self.dz0)
            if self.anchor is not None:  # the network found the anchor: the origin of the reading read out
                t = t - (rotation if rotation is not None else R_from_axis(axis)) @ self.anchor
            vis, full = probs[i, 0], probs[i, 1]
            # The network's own estimate of how much of the hub is in view: partly hidden hubs
            # (an instrument shaft, a neighbour) are where its depth fails.
            vis_fract = visible_fraction(vis, full)
            pos_unc, depth_rel_sigma = None, None
            if self.position_k is not None and delta_sd is not None:
                k_xy, k_z = self.position_k
                # the view spread floored as in the export's calibration, times its factors
                sigma_delta = np.maximum(delta_sd[i], 1e-6) * np.array([k_xy, k_xy, k_z])
                # σ(log z) of the views alone, a relative depth sigma: the re-crop's choice of pass
                # was validated on it (the visibility factor below would favour a pass by its mask)
                depth_rel_sigma = float(sigma_delta[2])
                sigma_delta = sigma_delta * visibility_factor(vis_fract, self.visibility_power)
                pos_unc = translation_sigma(sigma_delta, t, pin, box)
            Kc = box.camera(pin).K
            refined = False
            if self.ring is not None:
                if do_refine:
                    r = refine_silhouette(full, Kc, self.ring, t, axis, self.refine_dof, self.refine_iters,
                                          self.refine_shift)
                    refined = bool(r.iou > r.iou_before)
                    t, axis, iou = r.t, r.axis, r.iou
                else:
                    iou = soft_iou(silhouette(self.ring, t, axis, Kc, self.crop_size), full)
            else:
                iou = float("nan")
            conf_px = vis[vis > 0.5]
            mask_conf = float(np.mean(2.0 * conf_px - 1.0)) if conf_px.size else 0.0
            s = float(vis.sum())
            if s > 1e-6:
                g = np.arange(self.crop_size, dtype=float)
                center = camera.raw_pixels(box.to_full(np.array([(vis.sum(axis=0) * g).sum() / s, (vis.sum(axis=1) * g).sum() / s])))
            else:
                center = camera.project(t[None])[0] if t[2] > 0 else np.asarray(det.center_px, float)
            # Pose quality: a clear codebook winner (margin) and a mask the silhouette explains.
            q_margin = 1.0 / (1.0 + np.exp(-m.margin / 0.05))
            q_mask = float(np.clip(iou, 0.0, 1.0)) if np.isfinite(iou) else max(mask_conf, 0.0)
            quality = float(np.sqrt(q_margin * q_mask))
            # ... and an image that shows something: a near-black crop scored 0.6 from nothing
            q_light = float(np.clip((contrast[i] - CONTRAST_NONE) / (CONTRAST_FULL - CONTRAST_NONE), 0.0, 1.0))
            quality *= q_light
            unc = max(m.spread_deg * self.uncertainty_scale, 0.25 * self.spacing)
            roll_unc = (max(m.roll_spread_deg * self.roll_uncertainty_scale, 0.25 * self.spacing)
                        if rotation is not None else float("nan"))
            extras = {"codebook_index": m.index, "similarity": m.similarity, "margin": m.margin,
                      "spread_deg": m.spread_deg, "mask_iou": float(iou), "mask_confidence": mask_conf,
                      "center_px": [float(center[0]), float(center[1])], "refined": refined,
                      "delta": [float(v) for v in delta[i]], "crop": [box.cu, box.cv, box.side],
                      "depth_rel_sigma": depth_rel_sigma, "visible_fraction": vis_fract,
                      "contrast": float(contrast[i]), "low_contrast": bool(q_light == 0.0)}
            if reg_allo is not None:  # the auxiliary direct regression, for diagnostics
                extras["axis_regressed"] = allo_to_ego_axis(reg_allo, ray).tolist()
            if prior is not None:  # the whole codebook's best similarity: does the image agree with the prior?
                extras["full_similarity"] = float(np.max(raw_sims[i]))
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(axis)) and t[2] > 0):
                raise TrocarposeError(f"detection {i}: pose network returned a non-finite pose")
            out.append(TrocarPose(position_mm=t, axis=axis, score=float(np.clip(det.score, 0, 1)) * quality,
                                  axis_uncertainty_deg=float(unc), detection=det, extras=extras,
                                  position_uncertainty_mm=pos_unc, rotation=rotation, roll_uncertainty_deg=roll_unc))
        return out
