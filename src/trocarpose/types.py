"""Result types shared by the detector, the pose estimator and the tracker.

Each stage is swappable: anything that returns these dataclasses can replace the shipped
detector, pose estimator or tracker.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import TrocarposeError


@dataclass
class Detection:
    """One trocar found in a full image.

    bbox: (x, y, w, h) [px, full image]; score in [0, 1]; center_px: (u, v) estimated projection
    of the trocar's visible centre [px].
    """

    bbox: np.ndarray
    score: float
    center_px: np.ndarray | None = None

    def __post_init__(self):
        b = np.asarray(self.bbox, dtype=float)
        if b.size != 4:
            raise TrocarposeError(f"Detection.bbox: expected (x, y, w, h), got {b.size} value(s)")
        self.bbox = b.reshape(4)
        if self.center_px is None:
            self.center_px = self.bbox[:2] + self.bbox[2:] / 2.0
        self.center_px = np.asarray(self.center_px, dtype=float).reshape(2)


@dataclass
class TrocarPose:
    """A 5-DoF trocar pose in the camera frame with its quality figures.

    position_mm: (3,) trocar origin (entry point) [mm]; axis: (3,) unit symmetry axis;
    score: detection x pose confidence in [0, 1]; axis_uncertainty_deg: 1-sigma axis uncertainty;
    detection: the detection it came from; track_id / status are set by a tracker
    ("new" | "tracked" | "predicted"); extras: stage-specific diagnostics (JSON-serialisable);
    position_uncertainty_mm: (3,) 1-sigma per camera axis [mm], or None where not estimated.
    rotation: (3,3) the whole R_m2c, from a pose model with an ``so3`` codebook (an object without
    the trocar's symmetry; its z column is ``axis``), else None; roll_uncertainty_deg: its 1-sigma
    about the model z-axis (NaN without a rotation).
    """

    position_mm: np.ndarray
    axis: np.ndarray
    score: float
    axis_uncertainty_deg: float = float("nan")
    detection: Detection | None = None
    track_id: int | None = None
    status: str = "measured"
    extras: dict = field(default_factory=dict)
    position_uncertainty_mm: np.ndarray | None = None
    rotation: np.ndarray | None = None
    roll_uncertainty_deg: float = float("nan")

    def __post_init__(self):
        self.position_mm = np.asarray(self.position_mm, dtype=float).reshape(3)
        if self.position_uncertainty_mm is not None:
            self.position_uncertainty_mm = np.asarray(self.position_uncertainty_mm, dtype=float).reshape(3)
        a = np.asarray(self.axis, dtype=float).reshape(3)
        self.axis = a / np.linalg.norm(a)
        if self.rotation is not None:
            self.rotation = np.asarray(self.rotation, dtype=float).reshape(3, 3)

    def to_T(self) -> np.ndarray:
        """4x4 T_cam_trocar (R_m2c, t_m2c): the whole ``rotation`` where there is one, else a
        conventional roll about the (unobservable) symmetry axis that turns smoothly with every
        axis facing the camera (:func:`trocarpose.geometry.R_facing_axis`)."""
        from .geometry import Pose5D, Rt_to_T

        if self.rotation is not None:
            return Rt_to_T(self.rotation, self.position_mm)
        return Pose5D(self.position_mm, self.axis).to_T()

    def rotation_record(self, nd: int = 12) -> dict:
        """``{"R_m2c": 3x3 rows, "roll_uncertainty_deg": u}`` for the JSON outputs where there is a
        whole rotation, else {}: a symmetric trocar's roll is not observable, so none is claimed
        for it.  ``nd``: decimals of the matrix entries; non-finite values are null."""
        if self.rotation is None:
            return {}
        from .datasets.jsonio import json_number

        R = self.rotation
        return {"R_m2c": [[json_number(v, nd) for v in row] for row in R] if np.all(np.isfinite(R)) else None,
                "roll_uncertainty_deg": json_number(self.roll_uncertainty_deg, 3)}


@runtime_checkable
class DetectorLike(Protocol):
    """What :class:`trocarpose.track.Tracker` (and ``eval``) need of a detector.

    ``detect`` gets a BGR uint8 image: the full frame, or (in a tracker, between full-frame
    searches) a square region around a track or a horizontal band of the frame; it returns the
    trocars in *that* image's pixels, best first.  ``threshold``: a lower score threshold the
    tracker asks for near a known track (None: the detector's own).  Optional: a
    ``score_threshold`` attribute (the score a new track needs) and ``for_camera(camera)``
    (a copy tuned to a camera's focal length)."""

    def detect(self, image_bgr: np.ndarray, threshold: float | None = None) -> list[Detection]: ...


@runtime_checkable
class PoseEstimatorLike(Protocol):
    """What :class:`trocarpose.track.Tracker` needs of a pose estimator: one :class:`TrocarPose`
    per detection, in order.  ``prior_axes``: per detection None or the track's previous axis (3,)
    (for an estimator whose ``mode`` is "so3", its whole previous rotation (3,3)); ``knn``: how
    many codebook neighbours of it to search; ``prior_sigma_deg``: the width of a Gaussian prior
    around it; ``refine``: the geometric refinement (None: the model's choice).  A
    :class:`~trocarpose.errors.TrocarposeError` marks a frame whose poses failed: the tracks
    coast and the stream line says ``"pose_error"``.  Read by the tracker when present:
    ``extras["similarity"]`` (the full-search test), ``extras["low_contrast"]`` (a crop with
    nothing in it), ``extras["visible_fraction"]`` (depth holds); and the attribute ``symmetry``
    (a :class:`trocarpose.geometry.symmetry.Symmetry`: a track keeps one of an object's look-alike
    readings)."""

    def estimate(self, image_bgr: np.ndarray, camera, detections: list[Detection], prior_axes=None,
                 knn: int | None = None, refine: bool | None = True,
                 prior_sigma_deg: float | None = None) -> list[TrocarPose]: ...
