"""Real-time multi-trocar tracking: detector + pose estimator + SORT ids + temporal codebook search.

``Tracker(camera, models).update(image, timestamp) -> list[TrocarTrack]``, one call per frame.

Per frame
---------
1. **Predict** every track's box with its Kalman filter (:mod:`.kalman_box`, :mod:`.sort`).
2. **Detect** (the detection policy):

   * *Around the tracks* (the usual frame): one square region of ``roi_scale`` x the predicted
     box (at least ``roi_min_px``, default 3 x and 64 px) per live track is cut from the
     full-resolution frame and run through the same detector; the CenterNet detector is fully
     convolutional at a fixed input scale, so a crop is seen at the scale it was trained on, and
     the 2 crops of a 2-trocar scene cost far less than the whole 1280x960 frame.  Inside a
     region the score threshold is ``roi_threshold_factor`` (0.6) x the detector's, because a
     weak peak next to a known track (a trocar half hidden by the instrument) is still that
     trocar; new trocars are found by the bands / the full frame at the detector's own threshold.
   * *The rest of the frame*, ``full_frame="scan"`` (default): one horizontal band of the frame
     per frame, the bands overlapping by 64 px and covering the whole frame every
     ``detect_interval`` frames (default 10: a trocar entering the view is found within a third
     of a second at 30 fps).  The cost of a full-frame pass is spread evenly over the frames
     instead of every 10th frame paying for all of it, which is what keeps the p99 latency down.
     A track that missed frames is searched in a region that grows by half its size per missed
     frame (up to 4x), besides the bands.
   * *The full frame* when nothing is tracked (no track, not even a tentative one), and on every
     frame while fewer tracks are confirmed than ``expected_trocars`` (when given).
     ``full_frame="interval"`` is the simpler policy: the full frame every ``detect_interval``
     frames and whenever a confirmed track missed the previous frame or a track is tentative.
     With regions, the full frame runs once more when they find fewer trocars than were measured
     in each of the last 3 frames (a jerk past them; not for one that flickers), and a track
     carried faster than a box a frame is also searched at its last measured box (a pan that
     reverses, or brings it back into the view).
     ``detect_interval=1`` runs the full-frame detector on every frame.
3. **Associate** detections to tracks (Hungarian on size-normalised centre distance; births after
   ``min_hits``, deaths after ``max_age``, ids reclaimed from a short memory: see :mod:`.sort`).
4. **Pose** for each confirmed track measured this frame, with the **temporal codebook search**
   (the kNN step of the Colibri5 paper): the rotation embedding is matched only against the
   ``knn`` codebook entries nearest to the track's previous axis.  A full codebook search is done
   on birth (and re-identification), on the frame after a low-confidence estimate
   (score < ``min_confidence``), and every ``full_search_interval`` frames (default 30), so a
   track cannot stay locked onto a wrong axis.  Such a re-check is a test of two hypotheses: the
   crop is matched both around the previous axis and over the full codebook in one batched run,
   and the track moves to the full search's axis only when its codebook similarity is higher by
   ``switch_margin`` (0.05): a single noisy full search (a near-symmetric view's flipped tilt)
   cannot throw a good track onto a wrong mode, while a clearly better mode still wins.  On any
   frame, a restricted reading whose crop the whole codebook matches better by that margin
   (the estimator's ``extras["full_similarity"]``) is read again at once without the prior.
   ``knn=None`` (CLI ``--no-knn``) always searches the full codebook (the pose model's default
   read-out).  k = 25 by default.  Within the k entries the previous axis is also a Gaussian
   prior on the frame-to-frame rotation (``prior_sigma_deg``, 3.5° by default): the MAP axis
   instead of the best match.  With a well-trained model the restriction alone no longer changes
   a static scene's answer (no mode jumps to suppress: 0.46° jitter with and without it); the prior
   takes the jitter to 0.13° (`trocarpose bench --static --jitter`), and on the moving demo scene
   it costs at most 0.3° of mean axis error (σ = 2° cost 1.2°: lag; σ = 6° gave 0.18° jitter).
   σ went from 4° to 3.5° with the stage-5 detector (detector_card.md), whose boxes left the kNN
   search at 0.215° against 0.423° for the full search (ratio 0.51, over the 0.5 target): 3.5°
   gives 0.187° (0.44) for +0.05° of mean axis error on three moving demo scenes (3°: 0.38, +0.17°);
   with the stage-6 detector it gives 0.196° against 0.417° (0.47), and 0.181° against 0.509° (0.36)
   once its boxes are calibrated (detector_card.md, "Box calibration"); 0.166° against 0.653° (0.25) with the
   stage-9 pose model (pose_card.md).
5. **Report** confirmed tracks: ``new`` on the first frame an id is reported, ``tracked`` when
   measured, ``predicted`` while coasting (up to ``max_age`` frames: missed, or found in a crop too
   dark to measure, the pose's ``low_contrast``) or while its box is cut by
   the image border (a partial trocar's depth is not measurable, so its last pose is held; one
   that enters the view cut is reported once it is whole): its box is the Kalman
   prediction, its position the last one moved onto the predicted box's viewing ray at the last
   depth, its axis the last one, its score decays by ``predicted_score_decay`` per frame, its
   axis uncertainty grows by ``uncertainty_growth_deg`` per frame and its position sigma by its
   recent per-frame motion (:meth:`Tracker._coasting_sigma`).

The pose estimator's geometric (silhouette) refinement follows the pose model's own default
(``refine=None``; True/False force it); ``refine_interval`` n > 1 allows it on every n-th frame
only, to trade accuracy for speed.

Optional smoothing (``smoothing`` > 0, off by default) and jump flags: :mod:`.pose_filter`.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..datasets.jsonio import json_number
from ..detect.detector import check_image
from ..errors import TrocarposeError, is_finite_number, tell
from ..geometry import rotation_between
from ..geometry.symmetry import nearest_reading
from ..io.frames import blank_problem
from ..types import Detection, DetectorLike, PoseEstimatorLike, TrocarPose
from .pose_filter import PoseSmoother, is_jump
from .roi import detect_in_band, detect_in_rois, detect_on, merge_duplicates, scan_band
from .sort import Sort, SortParams, SortTrack

STATUSES = ("new", "tracked", "predicted")
# The gap rule (a step of more than max_age missed frames ends the tracks) needs a frame period it
# can believe.  A live camera's first frames often arrive as a burst of queued buffers within a
# few ms, and a period learnt from them makes the next regular frame look like a gap of dozens of
# frames.  So: at least MIN_FRAME_PERIOD_S (240 frames/s), and no gap judged by a period of fewer
# than GAP_RULE_MIN_PERIODS intervals, unless it lasts GAP_RULE_MIN_S of wall time anyway.
MIN_FRAME_PERIOD_S = 1.0 / 240.0
GAP_RULE_MIN_PERIODS = 5
GAP_RULE_MIN_S = 1.0
# Two hubs closer than this many box sizes overlap in the image; the pose network then reads one
# spool from both (the front one came out 10-35 mm off in depth below 0.85 box sizes apart), so
# their depths are held as a partly hidden hub's (Tracker._held_depth).
OVERLAP_BOXES = 1.0
# A held depth's sigma grows by the drift of the last DRIFT_VIEWS clear positions, once there are
# DRIFT_MIN_VIEWS of them (Tracker._drift_growth).
DRIFT_VIEWS = 20
DRIFT_MIN_VIEWS = 6
# ... and at least by DRIFT_FLOOR_MM a frame (3 mm/s at 30 fps), for motion nothing measured; a
# clear view's depth is read to about DEPTH_NOISE_MM (the demo scene's frame-to-frame noise).
DRIFT_FLOOR_MM = 0.1
DEPTH_NOISE_MM = 1.5
# Two or more other trocars whose depth changed alike (within this, or 20 %) saw the camera move
# in depth (Tracker._common_depth_change); unalike, the view turned.
COMMON_DEPTH_AGREE_MM = 1.0
# A trocar that died behind another (Tracker._hiding) is back when a track born since is this
# near the front one (in its box sizes).  It counts as behind one when, in its first
# HIDDEN_SINCE_FRAMES missed frames, its box overlaps that one's; and only once it was measured
# HIDDEN_MIN_HITS times.
BESIDE_BOXES = 1.5  # a weak detection this near a strong one (in its box sizes) is its rim (_trocars_found)
RESCUE_STREAK = 3  # consecutive measured frames that make a track's miss worth a full-frame search
HIDDEN_BACK_BOXES = 3.0
HIDDEN_SINCE_FRAMES = 3
HIDDEN_MIN_HITS = 30


@dataclass
class TrocarTrack(TrocarPose):
    """A tracked trocar in one frame: a :class:`~trocarpose.types.TrocarPose` with its id, status
    ("new" | "tracked" | "predicted") and image box ``bbox`` (x, y, w, h) [px]; ``jump`` flags a
    raw measurement that moved more than the tracker's jump thresholds since the last one."""

    bbox: np.ndarray | None = None
    jump: bool = False

    def __post_init__(self):
        super().__post_init__()
        self.bbox = np.asarray(self.bbox if self.bbox is not None else np.full(4, np.nan), dtype=float).reshape(4)

    def to_json(self) -> dict:
        """The JSON object of one trocar in a ``trocarpose track`` line."""
        d = {
            "track_id": int(self.track_id),
            "status": self.status,
            "score": json_number(self.score, 4),
            "bbox": [json_number(v, 2) for v in self.bbox],
            "position_mm": [json_number(v, 4) for v in self.position_mm],
            "axis": [json_number(v, 6) for v in self.axis],
            "axis_uncertainty_deg": json_number(self.axis_uncertainty_deg, 3),
            "position_uncertainty_mm": (None if self.position_uncertainty_mm is None
                                        else [json_number(v, 3) for v in self.position_uncertainty_mm]),
            # the pose network's estimate of how much of the hub is in view (null where none)
            "visible_fraction": json_number(self.extras.get("visible_fraction", float("nan")), 4),
        }
        d.update(self.rotation_record(6))  # an so3 model's whole rotation (none for the trocar)
        if self.jump:
            d["jump"] = True
        if self.extras.get("depth_held"):
            d["depth_held"] = True
        if self.extras.get("axis_held"):
            d["axis_held"] = True
        return d


def _box_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) distances between the centres of boxes ``a`` (N, 4) and ``b`` (M, 4), (x, y, w, h)
    [px], in long sides of the larger box of each pair."""
    a, b = np.asarray(a, dtype=float).reshape(-1, 4), np.asarray(b, dtype=float).reshape(-1, 4)
    ca, cb = a[:, :2] + a[:, 2:] / 2.0, b[:, :2] + b[:, 2:] / 2.0
    side = np.maximum(a[:, 2:].max(axis=1)[:, None], b[:, 2:].max(axis=1)[None])
    return np.linalg.norm(ca[:, None] - cb[None], axis=-1) / side


def _overlapping(tracks: list, within: float) -> set:
    """uids of the tracks whose box centre lies within ``within`` long sides (of the larger box)
    of another track's: two hubs that overlap in the image."""
    if len(tracks) < 2:
        return set()
    b = np.array([t.box for t in tracks], dtype=float)
    d = _box_distances(b, b)
    np.fill_diagonal(d, np.inf)
    return {t.uid for t, near in zip(tracks, (d < within).any(axis=1)) if near}


def _line_at(points: list[tuple[int, float]], frame: int) -> float:
    """The least-squares line through (frame, value) points, at ``frame``: unlike their mean or
    median, not a few frames behind while the value moves."""
    f = np.array([q[0] for q in points], dtype=float)
    v = np.array([q[1] for q in points], dtype=float)
    if np.ptp(f) == 0:
        return float(np.median(v))
    return float(np.polyfit(f - frame, v, 1)[1])


def _prior_contradicted(pose: TrocarPose, margin: float) -> bool:
    """Whether a prior-restricted reading's codebook similarity is more than ``margin`` below the
    whole codebook's best (``extras["full_similarity"]``; an estimator that reports none: no)."""
    ex = pose.extras or {}
    full, own = ex.get("full_similarity"), ex.get("similarity")
    return full is not None and own is not None and float(full) > float(own) + margin


def _trocars_found(dets: list[Detection], base: float | None) -> int:
    """How many trocars the detections show: a weak one (below the detector's threshold ``base``)
    within BESIDE_BOXES of a stronger one is taken for that trocar's rim, not another trocar."""
    def beside(d, e):
        return np.linalg.norm(np.asarray(d.center_px) - e.center_px) < BESIDE_BOXES * max(e.bbox[2], e.bbox[3])
    return sum(1 for d in dets if base is None or d.score >= base
               or not any(e.score >= base and beside(d, e) for e in dets))


def _cut_by_border(box: np.ndarray, width: int, height: int, edge_px: float = 1.0) -> bool:
    """True when a box (x, y, w, h) [px] reaches within ``edge_px`` of the image border."""
    x, y, w, h = (float(v) for v in box)
    return x < edge_px or y < edge_px or x + w > width - edge_px or y + h > height - edge_px


@dataclass
class TrackerOptions:
    """Tracker settings (frames, box sizes, mm, degrees); see the module docstring."""

    max_age: int = 10
    min_hits: int = 3
    metric: str = "center"
    gate: float = 2.5
    reid_gate: float = 5.0
    memory_frames: int = 150
    detect_interval: int = 10
    full_frame: str = "scan"  # "scan" | "interval"
    roi_scale: float = 3.0
    roi_min_px: int = 64
    roi_threshold_factor: float = 0.6  # around a known track a weaker peak is still that trocar
    expected_trocars: int | None = None
    knn: int | None = 25
    full_search_interval: int = 30
    min_confidence: float = 0.3
    switch_margin: float = 0.05  # a full search replaces the tracked axis only if its codebook similarity is this much higher
    refine: bool | None = None  # None: the pose model's own default (its pose.json)
    refine_interval: int = 1  # geometric refinement on every n-th frame only (it costs ms per trocar)
    smoothing: float = 0.0
    jump_mm: float = 3.0  # across the viewing ray
    # along it: a monocular depth is ~10x noisier (pose_filter); frame-to-frame depth steps in
    # seven synthetic scenes stayed under 4 mm (median 0.5-0.9 mm)
    jump_depth_mm: float = 5.0
    jump_deg: float = 15.0
    predicted_score_decay: float = 0.8
    # A partly hidden hub (the pose network's visible fraction under this) is measured along its
    # viewing ray at the depth of its last clear view, at most hold_depth_frames old (0: off).
    # 0.9: on a fresh synthetic set 3.7 % of fully visible hubs read under it (held at a recent
    # depth of their own: harmless) and 10 % of those under 0.8 visible read above it (0.85: 0.9 %
    # and 20 %); those read under it had 9.4 mm mean depth error, the others 2.2 mm.
    hold_depth_below: float = 0.9
    # A view read under hold_check_below (but not under hold_depth_below) counts as clear only if
    # its depth, and that of the view before it unless that one was read clear, lies within
    # hold_check_mm of the depth a hold would give it; else it is held too (0: no check).  A 1 mm
    # shaft hovering over one side of a hub read 0.90-0.93 visible at 67-85 % in view and 5-23 mm
    # too deep, and such views replaced the held depth one by one
    # (62 and 78 of 84 covered frames over 5 mm in two scenes; 0 with the check).  An instrument
    # inside the lumen (the demo) reads 0.90-0.95 too, but at the right depth (0.5-0.7 mm mean
    # error), so the band alone cannot tell them apart (holding the whole band, or hysteresis
    # 0.9/0.95, held the demo's hub 60-78 frames at a stale depth, up to 10 mm off).  3 mm let a
    # bias creeping 0.5-2 mm a frame walk the depth away (27 frames over 5 mm): a bias that starts
    # within the gate and creeps in smaller steps can still do so.  With the network's 1.5 mm depth
    # noise a 5 mm bias fell inside the gate now and then, and the view let in reset the held depth
    # onto the bias, so a view in the band is let in only after another within the gate just before
    # it, or a view read clear (Tracker._held_depth): that makes it rarer, not impossible (two
    # noisy views in a row; 2 of 10 seeds in a 90-frame test).  The price: a hub that moves in
    # depth by more than the gate while read in the band (an instrument in its lumen) is held
    # behind it, with a sigma that covers the disagreement, until a view reads >= hold_check_below
    # or the hold runs out.
    hold_check_below: float = 0.95
    hold_check_mm: float = 2.0
    hold_depth_frames: int = 90
    # A partly hidden hub (its depth held, above) whose codebook similarity (the pose's
    # extras["similarity"]) reads under hold_axis_below reports the axis of its last clear view
    # (not held, similarity at or above it; at most hold_depth_frames old), moved with its viewing
    # ray, flagged "axis_held", its uncertainty grown by uncertainty_growth_deg a frame since; with
    # no such view, the measured axis with its uncertainty raised (Tracker._held_axis); 0: off.
    # An instrument over 60 % of a hub gave axes 42-72 deg off at similarities of 0.27-0.71 (mask
    # IoU 0.6-0.77), read "tracked", while the visible fraction (0.8-0.9) did not tell them apart
    # from good views; 3464 correct measured views of 7 demo scenes never read under 0.885, 9490
    # of 79 camera-motion videos (blur) under 0.823 (0.1 %: 0.872); dim, partly hidden hubs read
    # 0.30-0.84 at the right axis (held too: their last clear axis is as good).
    hold_axis_below: float = 0.8
    uncertainty_growth_deg: float = 1.0
    # ONNX Runtime intra-op threads of both models.  None: the models' own default (min(2, cores)
    # for the pose network, min(4, cores) for the detector), whose pools sleep between runs
    # (models.open_session): spin-waiting pools cost more than they saved (23 ms/frame with 1
    # thread, 110 with 2 on 2 busy cores); sleeping ones save a quarter (`trocarpose bench --frames
    # 150 --pool 30` on 2 cores: 23 ms/frame against 31 with 1 thread; the poses are identical).
    threads: int | None = None
    # Pose test-time augmentation in a stream: "flip4" (4 views) by default, cheaper than the
    # model's offline choice (d4, 8 views) while the temporal kNN prior and the Kalman filter take
    # out much of the per-frame noise (an so3 model gets "rot4"); None: the pose model's own setting.
    tta: str | None = "flip4"
    # Temporal prior of the kNN search: the MAP axis under a Gaussian frame-to-frame rotation of
    # this std [deg] (see PoseEstimator.estimate); None/0: the plain restricted search.
    prior_sigma_deg: float | None = 3.5
    verify: bool = True  # the detector's second stage, when the model folder has one
    detector_flip: bool | None = None  # the detector's test-time flip (None: its detector.json)
    # The frames' colour order: "bgr" (OpenCV's: cv2.imread, VideoCapture) or "rgb" (PIL, imageio,
    # most camera SDKs).  The networks were trained on BGR, and nothing in a frame tells the two
    # apart; fed RGB, the acceptance set's recall fell from 0.96 to 0.76 and the axis error rose
    # from 3.8 to 6.6 degrees, with no error raised.
    channel_order: str = "bgr"

    def __post_init__(self):
        # Counts must be whole numbers: a config file's 25.0 is 25, but 2.5 frames or "5" is a
        # mistake (a float knn once made every frame's pose fail inside the stream, silently).
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int", "int | None") and not (v is None and f.type != "int"):
                whole = isinstance(v, (int, np.integer)) or (is_finite_number(v) and float(v).is_integer())
                if isinstance(v, (bool, np.bool_)) or not whole:
                    raise TrocarposeError(f"{f.name}: must be a whole number, got {v!r}")
                setattr(self, f.name, int(v))
            elif f.type in ("bool", "bool | None") and not (v is None and f.type != "bool"):
                if not isinstance(v, (bool, np.bool_)):
                    raise TrocarposeError(f"{f.name}: must be True or False{' (or None)' if 'None' in f.type else ''}, got {v!r}")
                setattr(self, f.name, bool(v))
            elif f.type in ("float", "float | None") and not (v is None and f.type != "float") and (
                    isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating))):
                raise TrocarposeError(f"{f.name}: must be a number{' (or None)' if 'None' in f.type else ''}, got {v!r}")
        if self.full_frame not in ("scan", "interval"):
            raise TrocarposeError(f"full_frame: must be 'scan' or 'interval', got {self.full_frame!r}")
        if self.channel_order not in ("bgr", "rgb"):
            raise TrocarposeError(f"channel_order: must be 'bgr' (OpenCV's) or 'rgb', got {self.channel_order!r}")
        if self.detect_interval < 1:
            raise TrocarposeError(f"detect_interval: must be >= 1, got {self.detect_interval}")
        SortParams(max_age=self.max_age, min_hits=self.min_hits, metric=self.metric)  # SORT checks its own
        if self.knn is not None and self.knn < 1:
            raise TrocarposeError(f"knn: must be >= 1 codebook neighbours, got {self.knn} (to search the whole codebook, turn the kNN search off)")
        if self.expected_trocars is not None and self.expected_trocars < 1:
            raise TrocarposeError(f"expected_trocars: must be >= 1, got {self.expected_trocars}")
        if self.threads is not None and not 1 <= self.threads <= 256:  # thousands of threads slowed it 100x
            raise TrocarposeError(f"threads: must be in [1, 256], got {self.threads}")
        if self.prior_sigma_deg is not None and not (np.isfinite(self.prior_sigma_deg) and self.prior_sigma_deg >= 0):
            raise TrocarposeError(f"prior_sigma_deg: must be a finite angle >= 0 (0: no prior), got {self.prior_sigma_deg}")
        if self.full_search_interval < 1:
            raise TrocarposeError(f"full_search_interval: must be >= 1, got {self.full_search_interval}")
        if self.refine_interval < 1:
            raise TrocarposeError(f"refine_interval: must be >= 1, got {self.refine_interval}")
        if not 0.0 <= self.smoothing < 1.0:
            raise TrocarposeError(f"smoothing: must be in [0, 1), got {self.smoothing}")
        # (name, allowed, what the allowed range is): NaN fails every comparison, so it is refused too
        for name, ok, what in (
            ("gate", lambda v: 0 < v < np.inf, "a finite distance > 0 (in box sizes)"),
            ("reid_gate", lambda v: 0 < v < np.inf, "a finite distance > 0 (in box sizes)"),
            ("memory_frames", lambda v: v >= 0, "a frame count >= 0"),
            ("roi_scale", lambda v: 1 <= v < np.inf, "a finite box multiple >= 1"),
            ("roi_min_px", lambda v: v >= 1, "a size >= 1 px"),
            ("roi_threshold_factor", lambda v: 0 < v <= 1, "a factor in (0, 1]"),
            ("min_confidence", lambda v: 0 <= v <= 1, "a score in [0, 1]"),
            ("switch_margin", lambda v: 0 <= v < np.inf, "a finite similarity margin >= 0"),
            ("jump_mm", lambda v: 0 < v < np.inf, "a finite distance > 0 mm"),
            ("jump_depth_mm", lambda v: 0 < v < np.inf, "a finite distance > 0 mm"),
            ("jump_deg", lambda v: 0 < v <= 180, "an angle in (0, 180] deg"),
            ("predicted_score_decay", lambda v: 0 < v <= 1, "a factor in (0, 1]"),
            ("hold_depth_below", lambda v: 0 <= v <= 1, "a visible fraction in [0, 1] (0: off)"),
            ("hold_check_below", lambda v: 0 <= v <= 1, "a visible fraction in [0, 1] (0: no check)"),
            ("hold_check_mm", lambda v: 0 < v < np.inf, "a finite distance > 0 mm"),
            ("hold_depth_frames", lambda v: v >= 0, "a frame count >= 0"),
            ("hold_axis_below", lambda v: 0 <= v <= 1, "a codebook similarity in [0, 1] (0: off)"),
            ("uncertainty_growth_deg", lambda v: 0 <= v < np.inf, "a finite angle >= 0 deg per frame"),
        ):
            v = getattr(self, name)
            if not is_finite_number(v) or not ok(v):
                raise TrocarposeError(f"{name}: must be {what}, got {v!r}")
        if self.tta not in (None, "none", "flip4", "d4", "rot4"):
            raise TrocarposeError(f"tta: must be 'none', 'flip4', 'd4', 'rot4' or None (the model's own), got {self.tta!r}")


def load_models(models: str | Path | tuple[DetectorLike, PoseEstimatorLike] | None = None, threads: int | None = None,
                tta: str | None = None, verify: bool = True,
                detector_flip: bool | None = None) -> tuple[DetectorLike, PoseEstimatorLike]:
    """(detector, pose_estimator) from None (shipped models), a model folder, or a ready pair."""
    if isinstance(models, (tuple, list)):
        if len(models) != 2:
            raise TrocarposeError("models: expected a model folder or a (detector, pose_estimator) pair")
        return models[0], models[1]
    if models is not None and not isinstance(models, (str, Path)):
        raise TrocarposeError(f"models: expected a folder or a (detector, pose_estimator) pair, got {type(models).__name__}")
    if models is not None and not Path(models).is_dir():
        raise TrocarposeError(f"{models}: model folder not found")
    from ..detect import Detector
    from ..pose import PoseEstimator

    from ..pose.estimator import MirroredViewsError

    kw = {} if threads is None else {"threads": threads}
    detector = Detector.from_dir(models, verify=verify, flip=detector_flip, **kw)
    try:
        pose = PoseEstimator.from_dir(models, tta=tta, **kw)
    except MirroredViewsError:
        if tta not in (None, "flip4"):  # asked for by name: the error says why not
            raise
        # the stream's default (flip4), or an old so3 export's own choice, on a model of an object
        # without the trocar's symmetry: its crop rotations are the 4-view augmentation valid for it
        tell(f"note: the pose model has an so3 codebook, which takes no mirrored views: "
             f"tta {tta or 'of the model'} -> rot4")
        pose = PoseEstimator.from_dir(models, tta="rot4", **kw)
    return detector, pose


class Tracker:
    """Tracks 0..N trocars in a video stream (see the module docstring for the per-frame steps).

    camera: the calibrated camera; frames of another size are refused.
    models: None (the shipped models), a model folder, or a (detector, pose_estimator) pair: any
      objects with the methods of :class:`~trocarpose.types.DetectorLike` and
      :class:`~trocarpose.types.PoseEstimatorLike` (the detector is also run on regions and bands
      of the frame, and gives boxes in the pixels of the image it is given; those centred outside
      it are dropped).
    options: :class:`TrackerOptions` fields as keywords.
    """

    def __init__(self, camera: Camera, models: str | Path | tuple[DetectorLike, PoseEstimatorLike] | None = None,
                 **options):
        known = {f.name for f in fields(TrackerOptions)}
        bad = sorted(set(options) - known)
        if bad:
            raise TrocarposeError(f"Tracker: unknown option(s) {', '.join(bad)}")
        self.options = TrackerOptions(**options)
        if not isinstance(camera, Camera):
            raise TrocarposeError(f"Tracker: camera must be a trocarpose Camera (trocarpose.camera.load_camera(path) "
                                  f"reads a camera file), got {type(camera).__name__}")
        self.camera = camera
        given = sorted(k for k in ("tta", "threads", "verify", "detector_flip")
                       if k in options and options[k] != getattr(TrackerOptions, k))
        if isinstance(models, (tuple, list)) and given:
            # the objects are the caller's, set up as they chose: changing them here would change
            # them for every other user of the same objects
            tell(f"note: Tracker: a (detector, pose_estimator) pair is used as it was made: "
                 f"{', '.join(given)} not applied (give them to Detector.from_dir / PoseEstimator.from_dir, "
                 "or pass a model folder or None to have the tracker load the models with them)")
        self.detector, self.pose_estimator = load_models(models, self.options.threads, self.options.tta,
                                                                self.options.verify, self.options.detector_flip)
        # the trocars' size in the network's input, in a copy: a shared detector keeps its own scale
        if hasattr(self.detector, "for_camera"):
            self.detector = self.detector.for_camera(camera)
        elif hasattr(self.detector, "match_camera"):
            self.detector.match_camera(camera)
        cfg = getattr(self.detector, "config", {}) or {}
        # Crop sides step by input_multiple / input_scale full px (32 at 0.5, 21.3 at 0.75), so a
        # resized crop needs no padding (rounded to 21 px, a 0.75-scale crop would be padded).
        self._roi_multiple = float(cfg.get("input_multiple", 16)) / float(cfg.get("input_scale", 0.5))
        self.reset()

    def reset(self, keep_ids: bool = False) -> None:
        """Forget all tracks (a new video); ``keep_ids``: the next track ids go on from the last
        one given (a restarted stream whose reader keys on ids), else they start again at 1."""
        o = self.options
        next_id = self.sort._next_id if keep_ids and hasattr(self, "sort") else 1
        self.sort = Sort(SortParams(max_age=o.max_age, min_hits=o.min_hits, metric=o.metric, gate=o.gate,
                                    reid_gate=o.reid_gate, memory_frames=o.memory_frames))
        self.sort._next_id = next_id
        self.frame_index = -1
        self._last_full = -10**9
        self._last_t: float | None = None
        self._periods: deque = deque(maxlen=30)
        self.last_timing = {"detect": 0.0, "pose": 0.0, "track": 0.0, "total": 0.0}
        self.last_full_frame = False
        self.last_band: tuple[int, int, int, int] | None = None
        self._scan_step = 0
        self.last_detections: list[Detection] = []
        self.last_pose_error: str | None = None
        self._behind: dict[int, int] = {}  # coasting track id -> uid of the measured one it overlapped (_hiding)

    # -- per frame -------------------------------------------------------------------------
    def update(self, image: np.ndarray, timestamp: float | None = None, name: str = "frame") -> list[TrocarTrack]:
        """Process one frame; returns the confirmed tracks (sorted by id) with their poses.

        image: (H,W,3) uint8 in OpenCV's BGR order (or RGB with ``channel_order="rgb"``), at the
        camera's size (grey, BGRA, 12/16-bit and 0-1 float frames are converted as the file
        readers do).  timestamp: the frame's
        time in seconds (any origin, strictly increasing; None: one frame period after the last);
        the frame gap rules count in seconds, so milliseconds or ROS nanoseconds must be converted.
        A new video needs :meth:`reset` (or a new Tracker).

        Raises TrocarposeError for a frame of the wrong size or type, or a timestamp that does not
        advance (the tracker's state is kept, so a stream can go on with the next frame).  When the
        pose estimator fails on a frame, its trocars coast and ``last_pose_error`` says why."""
        t0 = time.perf_counter()
        self.last_pose_error = None  # this frame's, if its pose stage fails
        # grey, BGRA, 12/16-bit and 0-1 float frames become 8-bit BGR as in every reader (and the detector)
        image = check_image(image, name)
        if self.options.channel_order == "rgb":  # the networks were trained on BGR
            image = np.ascontiguousarray(image[..., ::-1])
        self.camera.check_image(image, name)
        blank = blank_problem(image)
        if blank:
            raise TrocarposeError(f"{name}: {blank}")
        if timestamp is not None:
            # A stamp that does not advance would make the filters step backwards (and the next
            # good frame look like a jump of several frames): the frame is refused, the state kept.
            if not is_finite_number(timestamp):
                raise TrocarposeError(f"{name}: timestamp must be a finite number of seconds (or None), got {timestamp!r}")
            if self._last_t is not None and float(timestamp) <= self._last_t:
                raise TrocarposeError(f"{name}: timestamp {float(timestamp):.6f} s is not after the previous frame's "
                                      f"{self._last_t:.6f} s; frame skipped (a new video needs Tracker.reset())")
        self.frame_index += 1
        # plausible frame intervals the period is learnt from (a burst's are not)
        known = sum(1 for d in self._periods if d >= MIN_FRAME_PERIOD_S)
        gap_s = 0.0 if timestamp is None or self._last_t is None else float(timestamp) - self._last_t
        steps = self._steps(timestamp)
        max_step = max(self.options.max_age, 1)
        # e.g. the camera was off for longer than a lost track lives: they have ended.  A step of
        # n periods misses n - 1 frames, and a track lives max_age missed frames; half a frame of
        # slack, since float timestamps make a regular period 1.00003 frames.
        if steps - 1.0 > self.options.max_age + 0.5 and (known >= GAP_RULE_MIN_PERIODS or gap_s >= GAP_RULE_MIN_S):
            self.sort.retire_all()
            self._behind.clear()  # (their ids do not come back: the entries would stay for good)
        dt = float(np.clip(steps, 0.25, max_step))

        live = self.sort.predict(dt)
        confirmed = [t for t in live if t.confirmed]
        t1 = time.perf_counter()
        dets = self._detect(image, live, confirmed)
        t2 = time.perf_counter()

        boxes = np.array([d.bbox for d in dets], dtype=float).reshape(-1, 4)
        scores = np.array([d.score for d in dets], dtype=float)
        base = getattr(self.detector, "score_threshold", None)
        reported = self.sort.update(boxes, scores, min_new_score=None if base is None else float(base))
        # A box cut by the image border holds part of a trocar: the network reads depth from its
        # apparent size (37 % in view gave z 22 mm off), so such a frame is not a measurement.
        H, W = image.shape[:2]
        measured = [t for t in reported if t.det_index is not None and not _cut_by_border(boxes[t.det_index], W, H)]
        t3 = time.perf_counter()

        poses = self._estimate(image, dets, measured) if measured else []
        t4 = time.perf_counter()

        crowded = _overlapping(reported, OVERLAP_BOXES) | self._hiding(reported, measured)
        out = []
        for t in reported:
            tr = self._report(t, poses.get(t.uid) if poses else None, t.uid in crowded)
            if tr is not None:
                out.append(tr)
        t5 = time.perf_counter()
        self.last_timing = {
            "detect": (t2 - t1) * 1e3,
            "pose": (t4 - t3) * 1e3,
            "track": ((t1 - t0) + (t3 - t2) + (t5 - t4)) * 1e3,
            "total": (t5 - t0) * 1e3,
        }
        return out

    def _hiding(self, reported: list[SortTrack], measured: list[SortTrack]) -> set:
        """uids of the tracks that hide a trocar: one that coasts, or whose track died (up to
        ``hold_depth_frames`` ago, and has not come back), after it last overlapped theirs in
        the image.

        Why: a trocar passing behind another coasts, then dies, and from then on nothing overlaps
        the front one, whose depth was taken as measured again.  But the one behind keeps showing
        its rim around the front one's, and the network reads the two as one larger spool: in a
        crossing the front trocar came out 10-35 mm too near while the one behind came back
        into view, with no flag."""
        o, sort = self.options, self.sort
        live_ids = {t.track_id for t in sort.tracks}
        # Which measured trocar each coasting one was last seen overlapping: by the time it dies
        # (max_age frames on), its predicted box may have coasted past the front one.
        # Only as it disappears (a prediction coasting on after a pan slides anywhere), and only a
        # trocar tracked for a while (a false detection dying beside a real one held its depth
        # for 90 frames).
        coasting = [t for t in sort.tracks if t.confirmed and 0 < t.time_since_update <= HIDDEN_SINCE_FRAMES
                    and t.hits >= HIDDEN_MIN_HITS]
        for t in sort.tracks:
            if t.time_since_update == 0:
                self._behind.pop(t.track_id, None)
        if coasting and measured:
            d = _box_distances(np.array([t.box for t in coasting]), np.array([t.box for t in measured]))
            for t, row in zip(coasting, d):
                if row.min() < OVERLAP_BOXES:
                    self._behind[t.track_id] = measured[int(np.argmin(row))].uid
        died = [m.track_id for m in sort.memory if m.frame == sort.frame_count and m.track_id not in live_ids]
        by_uid = {t.uid: t for t in sort.tracks}
        for tid in died:
            front = by_uid.get(self._behind.pop(tid, None))
            if front is not None:
                front.payload["hides"] = (self.frame_index, tid, sort.next_uid)
        out = set()
        for t in reported:
            h = t.payload.get("hides")
            if h is None:
                continue
            # over; or it came back, with its id or as a new track beside this one
            back = h[1] in live_ids or any(
                u.uid >= h[2] and _box_distances(u.box, t.box)[0, 0] < HIDDEN_BACK_BOXES for u in sort.tracks)
            if self.frame_index - h[0] > o.hold_depth_frames or back:
                del t.payload["hides"]
            else:
                out.add(t.uid)
        # and while the one behind still coasts, once its prediction has moved past
        return out | set(self._behind.values())

    def _detect(self, image: np.ndarray, live: list[SortTrack], confirmed: list[SortTrack]) -> list[Detection]:
        """The detection policy (module docstring): full frame, or regions around the tracks plus,
        with ``full_frame="scan"``, one band of the frame."""
        o = self.options
        expected_missing = o.expected_trocars is not None and len(confirmed) < o.expected_trocars
        if o.full_frame == "scan":
            full = not live or expected_missing or o.detect_interval == 1
        else:
            full = (self.frame_index - self._last_full >= o.detect_interval or not confirmed or expected_missing
                    or any(t.time_since_update >= 2 for t in confirmed) or any(not t.confirmed for t in live))
        self.last_band = None
        if full:
            dets = detect_on(self.detector, image)
            self._last_full = self.frame_index
            self._scan_step = 0
        else:
            base = getattr(self.detector, "score_threshold", None)
            tracks = live if o.full_frame == "scan" else confirmed
            # The weaker threshold only next to a confirmed trocar seen in the last frame (half hidden
            # by the instrument, it is still that trocar); a tentative track's region, or a lost
            # track's growing one, is searched at the detector's own threshold, or a faint blob would
            # keep itself alive until confirmed (a phantom trocar), or stand in for an occluded one.
            near, far = [], []
            for t in tracks:
                b = t.box.copy()
                lag = max(t.time_since_update - 1, 0)  # a lost track is searched in a growing region
                if lag:
                    grow = min(1.0 + 0.5 * lag, 4.0)
                    b = np.concatenate([b[:2] + b[2:] / 2 - b[2:] * grow / 2, b[2:] * grow])
                (near if t.confirmed and not lag else far).append(b)
                # A track carried faster than a box a frame (a followed pan) is also searched where
                # it was last seen: a pan that reverses leaves the predictions two steps ahead, and
                # one that took it out of the view brings it back near where it left
                if t.last_box is not None and np.linalg.norm(t.kf.velocity) > max(float(t.box[2:].max()), 1.0):
                    far.append(np.asarray(t.last_box, float))
            args = (o.roi_scale, o.roi_min_px, self._roi_multiple)
            dets = detect_in_rois(self.detector, image, far, *args)
            if near:
                weak = float(base) * o.roi_threshold_factor if base is not None and o.roi_threshold_factor != 1.0 else None
                dets += detect_in_rois(self.detector, image, near, *args, threshold=weak)
            if o.full_frame == "scan":
                H, W = image.shape[:2]
                self.last_band = scan_band(self._scan_step, o.detect_interval, W, H, multiple=self._roi_multiple)
                self._scan_step += 1
                dets = dets + detect_in_band(self.detector, image, self.last_band)
            dets = merge_duplicates(dets)
            # Fewer trocars found than were measured in each of the last RESCUE_STREAK frames: one
            # moved out of its region (a jerk of more than a region's half side) or is now hidden.
            # The whole frame once, or the one found is given to whichever track is nearest,
            # perhaps its neighbour's.  (Steady tracks only: a trocar that flickers under an
            # instrument would call it every other frame, doubling their time.)
            # A weak peak beside a trocar found (a blob on its rim, which the regions' lower
            # threshold admits) is not a second trocar: counted as one, it hid a snap-back that
            # left the other trocar outside its region, and the one found went to its neighbour.
            if _trocars_found(dets, base) < sum(1 for t in confirmed if t.time_since_update == 1 and t.hit_streak >= RESCUE_STREAK):
                dets = merge_duplicates(dets + detect_on(self.detector, image))
                full = True
                self._last_full = self.frame_index
        self.last_full_frame, self.last_detections = full, dets
        return dets

    def _steps(self, timestamp: float | None) -> float:
        """Step in frames, uncapped: the time since the last frame over the typical frame period
        of the frames before it (dropped or unreadable frames make a longer step; 1 without
        timestamps).  Typical: the larger of the median and the 10 %-trimmed mean, so that neither
        an earlier gap nor frames that arrive in bursts or pairs (whose median interval is far
        below the real rate) make a regular frame look like a gap; and at least MIN_FRAME_PERIOD_S,
        for a stream that starts with such a burst.  ``update`` has already refused
        a timestamp that is not finite or does not advance."""
        if timestamp is None:
            return 1.0
        if self._last_t is None:
            self._last_t = float(timestamp)
            return 1.0
        dt = float(timestamp) - self._last_t
        before = np.sort(np.asarray(self._periods if self._periods else [dt], dtype=float))
        cut = len(before) // 10
        period = max(float(np.median(before)), float(np.mean(before[cut:len(before) - cut])), MIN_FRAME_PERIOD_S)
        self._periods.append(dt)
        self._last_t = float(timestamp)
        return dt / period

    # -- pose ------------------------------------------------------------------------------
    def _prior(self, t: SortTrack):
        o, p = self.options, t.payload
        if (o.knn is None or "axis" not in p or p.get("need_full", True)
                or p.get("since_full", 0) + 1 >= o.full_search_interval):
            return None
        return self._last_orientation(p)

    def _last_orientation(self, p: dict) -> np.ndarray:
        """The track's axis (3,), or for an so3 estimator its whole rotation (3,3) where it has one."""
        if p.get("rotation") is not None and getattr(self.pose_estimator, "mode", None) == "so3":
            return np.asarray(p["rotation"], dtype=float)
        return np.asarray(p["axis"], dtype=float)

    def _estimate(self, image: np.ndarray, dets: list[Detection], tracks: list[SortTrack]) -> dict:
        o = self.options
        priors = [self._prior(t) for t in tracks]
        det_list = [dets[t.det_index] for t in tracks]
        # A due full search of a track that has an axis is a test of two hypotheses: the same crop
        # is matched once around the previous axis and once over the full codebook (one batched
        # network run), and the track switches only if the full search matches clearly better.
        dual = [i for i, (t, pr) in enumerate(zip(tracks, priors))
                if pr is None and o.knn is not None and "axis" in t.payload]
        det_list += [det_list[i] for i in dual]
        priors += [self._last_orientation(tracks[i].payload) for i in dual]
        # refine=None leaves the choice to the pose model (its config may disable refinement)
        kw = {"refine": o.refine if self.frame_index % o.refine_interval == 0 else False}
        # No second, re-centred pose pass in a stream (ours has one): it doubles the pose time, and
        # the temporal prior already steadies the pose.
        if hasattr(self.pose_estimator, "will_recrop"):
            kw["recrop"] = False
        if any(p is not None for p in priors):
            kw.update(prior_axes=priors, knn=o.knn, prior_sigma_deg=o.prior_sigma_deg)
        try:
            poses = self.pose_estimator.estimate(image, self.camera, det_list, **kw)
        except TrocarposeError as exc:  # e.g. a non-finite network output: those tracks coast this frame
            self.last_pose_error = str(exc)
            return {}
        if len(poses) != len(det_list):
            raise TrocarposeError(f"pose estimator returned {len(poses)} poses for {len(det_list)} detections")
        # A reading the prior restricted, where the whole codebook matches the crop clearly better
        # (by the full search's switch margin): the image shows another axis than the track's (a
        # track that took another trocar, a turn faster than the k entries reach).  Read again
        # without the prior, at once: kept, it mixed one trocar's axis with another's position.
        # Not for a track whose axis is held (its hub covered) while even the whole codebook matches
        # under hold_axis_below: that reading would be held too (an occluded hub cost a second pose
        # pass on 23 of its 45 covered frames for nothing).
        redo = [i for i in range(len(tracks)) if priors[i] is not None and i not in dual and poses[i] is not None
                and _prior_contradicted(poses[i], o.switch_margin)
                and not (tracks[i].payload.get("axis_held")
                         and float(poses[i].extras["full_similarity"]) < o.hold_axis_below)]
        if redo:
            plain = {k: v for k, v in kw.items() if k not in ("prior_axes", "knn", "prior_sigma_deg")}
            try:
                again = self.pose_estimator.estimate(image, self.camera, [det_list[i] for i in redo], **plain)
            except TrocarposeError as exc:
                self.last_pose_error = str(exc)
                again = [None] * len(redo)
            for i, pose in zip(redo, again if len(again) == len(redo) else [None] * len(redo)):
                poses[i] = pose
                priors[i] = None
                if pose is not None:
                    pose.extras["full_search"] = "prior contradicted"
        kept = {}
        for j, i in enumerate(dual):
            full, local = poses[i], poses[len(tracks) + j]
            sf = (full.extras or {}).get("similarity") if full is not None else None
            sk = (local.extras or {}).get("similarity") if local is not None else None
            if sf is not None and sk is not None and local is not None and sf <= sk + o.switch_margin:
                poses[i] = local
                kept[i] = True
        result = {}
        for i, (t, prior, pose) in enumerate(zip(tracks, priors, poses)):
            if pose is None or not np.all(np.isfinite(pose.position_mm)) or not np.all(np.isfinite(pose.axis)):
                continue
            if (pose.extras or {}).get("low_contrast"):
                continue  # a crop with nothing in it (dark or covered camera): the track coasts
            p = t.payload
            p["since_full"] = 0 if prior is None else p.get("since_full", 0) + 1
            p["need_full"] = bool(pose.score < o.min_confidence)
            p["knn_used"] = prior is not None or i in kept
            if i in dual:
                pose.extras["full_search"] = "kept" if i in kept else "switched"
            result[t.uid] = pose
        return result

    def _report(self, t: SortTrack, pose: TrocarPose | None, crowded: bool = False) -> TrocarTrack | None:
        o, p = self.options, t.payload
        if pose is not None:
            measured, pos_unc = pose.position_mm, pose.position_uncertainty_mm
            held = self._held_depth(p, pose, crowded)
            if held is not None:
                measured, pos_unc = held
            # a re-identified trocar is compared with where its id was last measured
            prev = p if "raw_pos" in p else p.get("memory", {})
            rotation = getattr(pose, "rotation", None)  # an so3 model's; an estimator's own pose type may have none
            axis = pose.axis
            sym = getattr(self.pose_estimator, "symmetry", None)
            if sym is not None:  # of a symmetric object's look-alike readings, the id's last one
                axis, measured, rotation = nearest_reading(sym, axis, measured, rotation, prev.get("raw_axis"),
                                                           prev.get("raw_rotation"))
            unc = float(pose.axis_uncertainty_deg)
            axis_held = self._held_axis(p, pose, axis, rotation, measured, held is not None)
            if axis_held is not None:
                axis, rotation, unc, axis_held = axis_held
            p["axis_held"] = bool(axis_held)
            jump = is_jump(prev.get("raw_pos"), prev.get("raw_axis"), measured, axis, o.jump_mm, o.jump_deg,
                           o.jump_depth_mm, prev.get("raw_rotation"), rotation)
            # how fast it moves per frame [mm], per camera axis: between two measurements as they
            # were (a held depth is not one, and the step after it would count the hold's drift)
            if "raw_pos" in p and not jump and held is None and not p.get("was_held"):
                step = np.abs(measured - p["raw_pos"]) / (int(p.get("since_measured", 0)) + 1)
                p["rate"] = step if "rate" not in p else 0.7 * p["rate"] + 0.3 * step
            p["raw_pos"], p["raw_axis"], p["was_held"] = measured.copy(), axis.copy(), held is not None
            p["raw_rotation"] = None if rotation is None else np.array(rotation, dtype=float)
            pos = measured
            if o.smoothing > 0:
                sm = p.setdefault("smoother", PoseSmoother(o.smoothing))
                pos, axis = sm.update(pos, axis, reset=jump)
                if rotation is not None:  # averaged alike, its z on the smoothed axis
                    rotation = sm.update_rotation(rotation, axis, reset=jump)
            elif rotation is not None:
                rotation = rotation_between(rotation[:, 2], axis) @ rotation
            roll_unc = float(getattr(pose, "roll_uncertainty_deg", float("nan")))
            p.update(axis=axis.copy(), position=pos.copy(), score=float(pose.score),
                     unc=unc, box=t.box.copy(), since_measured=0,
                     pos_unc=pos_unc, vis=(pose.extras or {}).get("visible_fraction"),
                     rotation=None if rotation is None else rotation.copy(), roll_unc=roll_unc)
            extras = dict(pose.extras)
            extras["knn"] = bool(p.get("knn_used", False))
            if held is not None:
                extras["depth_held"] = True
            if axis_held:
                extras["axis_held"] = True
            # "new" on an id's first line, also when its first frames gave no pose (entering cut by
            # the border); a re-identified id is known to the consumer already
            status = "new" if not p.get("reported") and "memory" not in p else "tracked"
            p["reported"] = True
            return TrocarTrack(position_mm=pos, axis=axis, score=float(pose.score),
                               axis_uncertainty_deg=unc, detection=pose.detection,
                               track_id=t.track_id, status=status,
                               extras=extras, bbox=t.box, jump=jump, position_uncertainty_mm=pos_unc,
                               rotation=rotation, roll_uncertainty_deg=roll_unc)
        if "axis" not in p:
            return None  # confirmed but never got a pose (the estimator rejected it): nothing to report
        k = int(p.get("since_measured", 0)) + 1
        p["since_measured"] = k
        if k > o.max_age:  # held no longer than a lost track is predicted (one cut by the border stays tracked)
            return None
        pos = self._shift_to_box(p["position"], p["box"], t.box)
        return TrocarTrack(position_mm=pos, axis=p["axis"], score=p["score"] * o.predicted_score_decay**k,
                           axis_uncertainty_deg=p["unc"] + o.uncertainty_growth_deg * k, track_id=t.track_id,
                           status="predicted", bbox=t.box,
                           rotation=None if p.get("rotation") is None else p["rotation"].copy(),
                           roll_uncertainty_deg=p.get("roll_unc", float("nan")) + o.uncertainty_growth_deg * k,
                           extras={"frames_predicted": k, **({} if p.get("vis") is None else {"visible_fraction": p["vis"]})},
                           # the last measurement's, grown by how fast the trocar was moving (the depth
                           # is held, the image position follows the box)
                           position_uncertainty_mm=self._coasting_sigma(p, k, pos - p["position"]))

    def _held_depth(self, p: dict, pose: TrocarPose, crowded: bool = False) -> tuple[np.ndarray, np.ndarray | None] | None:
        """(position [mm], sigma [mm] or None) of a partly hidden trocar measured at the depth of its
        last clear view, or None to take the pose as it is.

        The pose network reads depth from the hub's apparent size, which an instrument over part
        of it shrinks: half-hidden hubs came out 15-60 mm off in depth (and, along the viewing
        ray, mm sideways), while their direction from the camera stays right.  So below
        ``hold_depth_below`` visible fraction (the network's own estimate), or while the hub
        overlaps another in the image (within OVERLAP_BOXES box sizes) or hides one
        (:meth:`_hiding`), the measured viewing
        ray is kept and the depth is that of the last clear view (at or above it), if it is at most
        ``hold_depth_frames`` old, moved by the depth change of the other trocars seen clearly
        since (:meth:`_common_depth_change`); its sigma grows by the trocar's drift
        (:meth:`_drift_growth`) and DRIFT_FLOOR_MM a frame.  A view read just above the
        threshold (under ``hold_check_below``) is held too unless its depth and that of the view
        before it (or that view was read clear) are within ``hold_check_mm`` of the held one.  A
        trocar never seen clearly keeps its measurement."""
        o = self.options
        old = p.get("memory", {})  # a re-identified id goes on from its last track's views
        for key in ("clear", "pending", "rate", "clear_hist", "clear_depths", "gate_run", "clear_axis"):
            if key not in p and key in old:
                p[key] = old[key]
        vf = (pose.extras or {}).get("visible_fraction")
        # a hub overlapping another in the image: the network sees two spools as one
        partly = crowded or (is_finite_number(vf) and vf < o.hold_depth_below)
        # a view just above the threshold must agree with the held depth: beside an instrument the
        # visible fraction hovers about it, and the views read just above it were as deep as those
        # under it (and agreed with each other, so a second biased view confirmed the first)
        disagree = 0.0  # how far a view the check held lies from the held depth [mm]
        checked = (not partly and o.hold_depth_below > 0 and is_finite_number(vf) and vf < o.hold_check_below
                   and pose.position_mm[2] > 0)
        if checked:
            held = self._hold_depth(p)
            if held is not None:
                off = abs(float(pose.position_mm[2]) - held[0])
                near, p["gate_run"] = off <= o.hold_check_mm, (p.get("gate_run", 1) + 1 if off <= o.hold_check_mm else 0)
                # one view inside the gate is not enough: noise brings a biased one there now and then
                # (two in a row are rarer, not impossible: README)
                if not near or p["gate_run"] < 2:
                    partly, disagree = True, off
            else:  # nothing held to check against: this view is the new clear one
                p["gate_run"] = 1
        elif partly:
            p["gate_run"] = 0
        else:  # read clearly visible: the next view in the band needs no second one
            p["gate_run"] = 1
        if not (o.hold_depth_below > 0 and partly):
            view = (self.frame_index, float(pose.position_mm[2]), pose.position_uncertainty_mm)
            # A clear view's depth replaces the held one unless it jumps from it: then only once a
            # second clear view agrees (beside a thin shaft a view read 0.92 visible came out 24 mm
            # deep, and held its error over the frames after it).
            near = [c for c in (p.get("clear"), p.get("pending")) if c is not None
                    and abs(view[1] - c[1]) <= o.jump_depth_mm]
            if p.get("clear") is None or near:
                p["clear"], p["pending"] = view, None
                hist = p.setdefault("clear_hist", [])
                hist.append((self.frame_index, pose.position_mm.copy()))
                del hist[:-DRIFT_VIEWS]
                # every clear depth of the hold span: what the others' motion is read from
                depths = p.setdefault("clear_depths", [])
                depths.append((self.frame_index, float(pose.position_mm[2])))
                while depths and depths[0][0] < self.frame_index - o.hold_depth_frames - 2:
                    depths.pop(0)
            else:
                p["pending"] = view
            return None
        held = self._hold_depth(p)
        if held is None or pose.position_mm[2] <= 0:
            return None
        z, common = held
        (frame, _, sigma), frames = p["clear"], self.frame_index - p["clear"][0]
        position = pose.position_mm * (z / float(pose.position_mm[2]))
        if sigma is None:
            return position, None
        # its own drift (the slope of its clear views), a floor for motion nothing measured, and
        # the noise of the others' depth change it was moved by
        grow = self._drift_growth(p, frames) + frames * DRIFT_FLOOR_MM
        if common is not None:
            grow[2] = np.hypot(grow[2], common[1])
        sigma = np.sqrt(np.asarray(sigma, dtype=float) ** 2 + grow**2)
        # a view the check held may be the right one (the hub moved while an instrument was in its
        # lumen): the depth sigma then covers the disagreement, so that the hold is not trusted more
        sigma[2] = max(sigma[2], disagree)
        return position, sigma

    def _held_axis(self, p: dict, pose: TrocarPose, axis: np.ndarray, rotation, position: np.ndarray,
                   depth_held: bool) -> tuple[np.ndarray, np.ndarray | None, float, bool] | None:
        """(axis (3,), rotation (3,3) or None, axis uncertainty [deg], whether the axis is held) of a
        partly hidden trocar whose pose reads a low codebook similarity, or None to take the
        measured axis (``axis``, after the symmetry choice) as it is; records a clear view's axis.

        Below ``hold_axis_below`` similarity, on a frame whose depth is held (the hub partly
        hidden, :meth:`_held_depth`), the axis is that of the last clear view (its depth not held,
        its similarity at or above the threshold) if it is at most ``hold_depth_frames`` old, moved
        with the trocar's viewing ray (the codebook reads the axis relative to the ray, so a pan
        turns the camera-frame axis with it), its uncertainty grown by ``uncertainty_growth_deg``
        a frame since, as a coasting track's; without one, the measured axis, with the uncertainty
        it would have after a whole hold.  Why: an instrument over most of a hub left a silhouette
        the codebook matched to axes 42-72 deg off (similarity 0.27-0.71, good views >= 0.82);
        reported as measured, that axis also became the next frame's kNN prior."""
        o = self.options
        sim = (pose.extras or {}).get("similarity")
        if o.hold_axis_below <= 0 or not is_finite_number(sim):
            return None
        if not depth_held:
            if float(sim) >= o.hold_axis_below:
                p["clear_axis"] = (self.frame_index, axis.copy(), float(pose.axis_uncertainty_deg), position.copy(),
                                   None if rotation is None else np.array(rotation, dtype=float))
            return None
        if float(sim) >= o.hold_axis_below:
            return None
        clear = p.get("clear_axis")
        if clear is None or self.frame_index - clear[0] > o.hold_depth_frames:
            return axis, rotation, float(pose.axis_uncertainty_deg) + o.uncertainty_growth_deg * o.hold_depth_frames, False
        frame, axis0, unc0, pos0, rot0 = clear
        turn = np.eye(3)
        if pos0[2] > 0 and position[2] > 0:
            turn = rotation_between(pos0, position)
        return (turn @ axis0, None if rot0 is None else turn @ rot0,
                unc0 + o.uncertainty_growth_deg * (self.frame_index - frame), True)

    def _hold_depth(self, p: dict) -> tuple[float, tuple[float, float] | None] | None:
        """(depth [mm], the others' common depth change or None) a hold would give this trocar now:
        its last clear view's depth, moved by the depth change of the other trocars seen clearly
        since (:meth:`_common_depth_change`); None without a clear view in ``hold_depth_frames``."""
        clear = p.get("clear")
        if clear is None or self.frame_index - clear[0] > self.options.hold_depth_frames:
            return None
        common = self._common_depth_change(p, clear[0])
        # the camera's motion in depth since, as the other trocars saw it
        return clear[1] + (common[0] if common is not None else 0.0), common

    def _common_depth_change(self, p: dict, since: int) -> tuple[float, float] | None:
        """(depth change [mm], its sigma [mm]) of the other trocars seen clearly both in the last
        6 frames and within 3 frames of frame ``since`` (each side a line fitted through their
        readings there), when at least two of them moved alike and clearly more than their
        noise; else None.

        Why: trocars sit on one eye, so a camera moving in depth moves all of them alike; a held
        depth extrapolated from the trocar's own clear views missed a dolly that started during
        the hold (9 mm off at a sigma of 1.4 mm).  Only a clear change is applied: on a still
        camera the others' noisy readings would only add noise, and a camera turning (not
        moving in depth) changes their depths unlike this one's."""
        changes, sds = [], []
        for u in self.sort.tracks:
            hist = u.payload.get("clear_depths") if u.payload is not p else None
            if not hist:
                continue
            now = [(f, z) for f, z in hist if f >= self.frame_index - 6]
            then = [(f, z) for f, z in hist if abs(f - since) <= 3]
            if len(now) >= 3 and len(then) >= 3:
                changes.append(_line_at(now, self.frame_index) - _line_at(then, since))
                sds.append(DEPTH_NOISE_MM * np.sqrt(2.0 / len(now) + 2.0 / len(then)))
        if len(changes) < 2:  # one other trocar cannot tell a move in depth from a turn
            return None
        n = len(changes)
        change = float(np.median(changes))
        spread = float(np.std(changes))
        if spread > max(COMMON_DEPTH_AGREE_MM, 0.2 * abs(change)):  # they moved unalike: the view turned
            return None
        sd = max(spread, float(np.mean(sds))) / np.sqrt(n)
        return (change, sd) if abs(change) > 3.0 * sd else None

    def _drift_growth(self, p: dict, frames: int) -> np.ndarray:
        """How far [mm] (3,) a trocar may have moved in ``frames`` frames since its last clear view:
        ``frames`` x (|drift| + 2 standard errors), the drift being the least-squares slope of its
        last DRIFT_VIEWS clear positions over time (per camera axis), or its recent per-frame
        motion while it has fewer than DRIFT_MIN_VIEWS of them.

        Why a slope: a hold lasts up to ``hold_depth_frames``, and the per-frame |step| between
        raw measurements is mostly their noise (1-2 mm in depth), so over a 90-frame hold it grew
        a still trocar's sigma to 50-65 mm while its held depth was 2 mm off."""
        hist = p.get("clear_hist") or []
        if len(hist) < DRIFT_MIN_VIEWS:
            return frames * np.asarray(p.get("rate", np.zeros(3)), dtype=float)
        f = np.array([h[0] for h in hist], dtype=float)
        x = np.array([h[1] for h in hist], dtype=float)
        fc = f - f.mean()
        sxx = float((fc**2).sum())
        if sxx <= 0:
            return frames * np.asarray(p.get("rate", np.zeros(3)), dtype=float)
        slope = (fc[:, None] * (x - x.mean(axis=0))).sum(axis=0) / sxx
        resid = x - x.mean(axis=0) - fc[:, None] * slope
        se = np.sqrt((resid**2).sum(axis=0) / max(len(hist) - 2, 1) / sxx)
        return frames * (np.abs(slope) + 2.0 * se)

    def _coasting_sigma(self, p: dict, frames: int, moved: np.ndarray | None = None) -> np.ndarray | None:
        """The position sigma [mm] (3,) of a trocar coasting for ``frames`` frames: its last
        measurement's, plus ``frames`` x its recent per-frame motion per camera axis (an average of
        |step| over its measurements), so that a held pose grows less certain as fast as the trocar
        was moving; and at least as much as the reported position was moved with the predicted box
        since (``moved`` (3,) [mm]: after a camera jerk the box filter's velocity carried coasting
        poses 10-50 mm away at a sigma of under 1 mm).  Without a measured sigma (no pose
        test-time views), None.

        Why the track's own motion rather than its box filter's covariance: that filter is tuned
        wide, for association under a moving camera, and its covariance put the sigma 10x above
        the errors (demo scene, 10 dark frames: 12 mm sideways against 1.4 mm)."""
        base = p.get("pos_unc")
        if base is None:
            return None
        grow = frames * np.asarray(p.get("rate", np.zeros(3)), dtype=float)
        if moved is not None:
            grow = np.maximum(grow, np.abs(np.asarray(moved, dtype=float)))
        return np.sqrt(np.asarray(base, dtype=float) ** 2 + grow**2)

    def _shift_to_box(self, position: np.ndarray, old_box: np.ndarray, new_box: np.ndarray) -> np.ndarray:
        """Move a 3-D point along with its box: keep its depth and its pixel offset from the box centre."""
        if position[2] <= 0:
            return position.copy()
        # boxes are in captured pixels, so shift there (through the lens, if the camera has one)
        uv = self.camera.project(position[None])[0]
        uv = uv + (new_box[:2] + new_box[2:] / 2.0) - (old_box[:2] + old_box[2:] / 2.0)
        return self.camera.unproject(uv[None], position[2])[0]
