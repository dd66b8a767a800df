"""Marker-based trocar tracking over a frame stream: detect -> joint PnP -> Kalman filter."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import TrocarposeError
from ..io.frames import BitDepth, Frame, FrameSource, to_bgr8
from .detect import ArucoMarkerDetector, MarkerDetection
from .kalman import STATUS_LOST, STATUS_MEASURED, STATUS_PREDICTED, ConstantVelocityKalman, is_time
from .layout import MarkerLayout
from .pose import MarkerPoseEstimator, TrocarMeasurement

TRACK_COLUMNS = ["frame", "timestamp_s", "x_mm", "y_mm", "z_mm", "markers_used", "status"]
DIAGNOSTIC_COLUMNS = ["axis_x", "axis_y", "axis_z", "reproj_px", "sigma_mm", "raw_x_mm", "raw_y_mm", "raw_z_mm", "note"]


@dataclass
class TrackRow:
    """One output row.  position_mm: filtered (or raw with filtering off) position, None when
    lost; measurement: this frame's PnP result, if any; note: why there was no measurement."""

    frame: int
    timestamp_s: float
    position_mm: np.ndarray | None
    status: str
    markers_used: list[int] = field(default_factory=list)
    measurement: TrocarMeasurement | None = None
    detections: list[MarkerDetection] = field(default_factory=list)
    note: str = ""


SPACINGS_KEPT = 5000
# How far the median single-marker spacing may sit from the layout's before it is said: a 3-mm
# marker's own depth noise averages out over frames; 0.8 mm in 8 mm cost 1.7 mm of error.
SPACING_TOLERANCE_MM, SPACING_TOLERANCE_REL = 0.25, 0.04


class MarkerTrocarTracker:
    """Per-frame trocar localisation from ArUco markers with temporal filtering.

    filter: run the constant-velocity Kalman filter (positions are then filtered, frames
    without markers are predicted for up to ``max_predict`` frames); without it each row is the
    raw measurement and frames without one are ``lost``.  Predictions stop (``lost``) after
    ``max_predict`` frames or once their 1-σ radius exceeds ``max_predict_sigma_mm``.
    """

    def __init__(
        self,
        layout: MarkerLayout,
        camera: Camera,
        method: str = "joint",
        dictionary: str | None = None,
        filter: bool = True,
        max_predict: int = 15,
        accel_sigma: float = 50.0,
        max_predict_sigma_mm: float = 2.0,
    ):
        self.layout, self.camera = layout, camera
        self.detector = ArucoMarkerDetector(dictionary or layout.dictionary)
        self.estimator = MarkerPoseEstimator(layout, camera, method=method)
        self.kf = ConstantVelocityKalman(accel_sigma=accel_sigma, max_predict=max_predict, max_predict_sigma_mm=max_predict_sigma_mm) if filter else None
        self.prior_R: np.ndarray | None = None
        self.misses = 0
        self.max_predict = max_predict
        self.seen_ids: dict[int, int] = {}
        self.unreadable = 0
        # Frames that showed two or more layout markers, and those in which they did not fit the
        # layout together (fewer used, or none), with the centre distance of the first pair
        # measured from each marker alone against the layout's: a mis-measured spacing or a board
        # not printed at 100 % silently turns every two-marker frame into a one-marker fit.
        self.multi_marker_frames = 0
        self.disagreements: list[tuple[tuple[int, int], float, float]] = []
        # every such frame's worst pair (the last SPACINGS_KEPT): a spacing a few tenths of a mm
        # off still fits the markers together within the reprojection limit, and costs mm
        self.spacings: list[tuple[tuple[int, int], float, float]] = []
        self._depth = BitDepth()  # 16-bit frames handed in directly: one depth for the stream

    def process(self, frame: Frame) -> TrackRow:
        meas, dets, note = None, [], ""
        if not is_time(frame.timestamp_s):
            # no time, no place in the filter: a per-frame status, and the filter is left as it was
            return TrackRow(frame.index, frame.timestamp_s, None, STATUS_LOST, [], None, [],
                            f"timestamp {frame.timestamp_s!r} is not a finite number of seconds")
        if frame.image is not None:
            try:  # the ArUco detector takes 8-bit images: convert as every other frame reader does
                frame = Frame(frame.index, frame.timestamp_s, to_bgr8(frame.image, self._depth), frame.name, frame.error)
            except ValueError as exc:
                frame = Frame(frame.index, frame.timestamp_s, None, frame.name, f"cannot process {frame.name}: {exc}")
        if frame.image is None:
            note = frame.error or "no image"
            self.unreadable += 1
        else:
            try:
                self.camera.check_image(frame.image, frame.name)
            except TrocarposeError as exc:  # one odd frame in a stream is a per-frame status, not the end
                frame = Frame(frame.index, frame.timestamp_s, None, frame.name, f"cannot process {exc}")
                return self.process(frame)
            dets = self.detector.detect(frame.image)
            for d in dets:
                self.seen_ids[d.id] = self.seen_ids.get(d.id, 0) + 1
            if not any(self.layout.get(d.id) for d in dets):
                note = "no layout marker visible"
            else:
                prior_p = self.kf.predicted_position(frame.timestamp_s) if self.kf is not None else None
                meas = self.estimator.estimate(dets, self.prior_R, prior_p)
                if meas is None:
                    note = "marker fit rejected"
                self._check_layout(dets, meas)
        if self.kf is None:
            if meas is None:
                return TrackRow(frame.index, frame.timestamp_s, None, STATUS_LOST, [], None, dets, note)
            self.prior_R = meas.R
            return TrackRow(frame.index, frame.timestamp_s, meas.position_mm.copy(), STATUS_MEASURED, meas.markers_used, meas, dets, note)
        out = self.kf.step(frame.timestamp_s, None if meas is None else meas.position_mm, None if meas is None else meas.cov_mm)
        if out.status == STATUS_MEASURED:
            self.prior_R = meas.R
            used = meas.markers_used
        else:
            used = []
            if out.rejected:
                note = "measurement gated out"
        if out.status == STATUS_LOST:
            self.prior_R = None
        return TrackRow(frame.index, frame.timestamp_s, out.position_mm, out.status, used, meas, dets, note)


    def _check_layout(self, dets, meas) -> None:
        from .pose import marker_candidates

        seen = {}
        for d in dets:
            if self.layout.get(d.id) is not None and d.id not in seen:
                seen[d.id] = d
        if len(seen) < 2:
            return
        self.multi_marker_frames += 1
        fitted = meas is not None and len(meas.markers_used) >= len(seen)
        # each marker's centre from itself alone; the pair whose distance is furthest from the
        # layout's names the problem (with 3 markers, the two lowest ids may agree)
        centres = {}
        for i, d in seen.items():
            c = marker_candidates(d, self.layout.get(i).size_mm, self.camera)
            if c:
                centres[i] = c[0].tvec
        ids = sorted(centres)
        pairs = [((a, b), float(np.linalg.norm(centres[a] - centres[b])),
                  float(np.linalg.norm(self.layout.get(a).center_mm - self.layout.get(b).center_mm)))
                 for k, a in enumerate(ids) for b in ids[k + 1:]]
        if pairs:
            worst = max(pairs, key=lambda q: abs(q[1] - q[2]))
            self.spacings.append(worst)
            del self.spacings[:-SPACINGS_KEPT]
            if not fitted:
                self.disagreements.append(worst)

    def layout_warning(self, min_fraction: float = 0.05) -> str | None:
        """A warning when the layout's markers, seen together, often failed to fit it together, or
        fit it with their centres measured apart by other than the layout's spacing."""
        n = len(self.disagreements)
        if n < 3 or n < min_fraction * self.multi_marker_frames:
            return self._spacing_warning()
        pairs = {p for p, _, _ in self.disagreements}
        pair = max(pairs, key=lambda p: sum(q == p for q, _, _ in self.disagreements))
        measured = float(np.median([m for q, m, _ in self.disagreements if q == pair]))
        layout = next(l for q, _, l in self.disagreements if q == pair)
        return (f"in {n} of the {self.multi_marker_frames} frames showing two or more layout markers they did not fit "
                f"the layout together (markers {pair[0]} and {pair[1]}: centres {measured:.2f} mm apart, the layout "
                f"says {layout:.2f} mm), so fewer markers or none were used: is the layout right, and the markers "
                "printed at 100 %?")

    def _spacing(self, min_frames: int = 10) -> tuple[tuple[int, int], float, float, int] | None:
        """(pair, measured [mm], layout [mm], frames) of the pair most often seen, each marker
        located alone: the median of their centres' distance; None under ``min_frames``."""
        if len(self.spacings) < min_frames:
            return None
        pairs = {p for p, _, _ in self.spacings}
        pair = max(pairs, key=lambda p: sum(q == p for q, _, _ in self.spacings))
        measured = float(np.median([m for q, m, _ in self.spacings if q == pair]))
        layout = next(l for q, _, l in self.spacings if q == pair)
        return pair, measured, layout, sum(q == pair for q, _, _ in self.spacings)

    def spacing_summary(self) -> str | None:
        """The markers' spacing as measured against the layout's, always said: under the warning's
        tolerance a 2 % shorter spacing (markers stuck 0.16 mm closer) still put the trocar 2 %
        (0.8 mm) too deep in a simulated rig, and it is the user who knows whether to measure the
        layout again."""
        got = self._spacing()
        if got is None:
            return None
        pair, measured, layout, k = got
        return (f"markers {pair[0]} and {pair[1]}, each located alone, are {measured:.2f} mm apart (median of {k} "
                f"frames); the layout says {layout:.2f} mm ({100 * (measured - layout) / layout:+.1f} %)")

    def _spacing_warning(self) -> str | None:
        got = self._spacing()
        if got is None:
            return None
        pair, measured, layout, k = got
        if abs(measured - layout) <= max(SPACING_TOLERANCE_MM, SPACING_TOLERANCE_REL * layout):
            return None
        return (f"markers {pair[0]} and {pair[1]}, each located alone, are {measured:.2f} mm apart (median of {k} "
                f"frames) where the layout says {layout:.2f} mm: the joint fit bends to the wrong spacing and can "
                "be mm off; measure the layout again, and check the markers are printed at 100 %")


def track_source(source: FrameSource, tracker: MarkerTrocarTracker, progress: bool = True, overlay=None,
                 rows: list[TrackRow] | None = None) -> list[TrackRow]:
    """Run the tracker over a source; ``overlay``: an ImageWriter/VideoWriter for annotated frames;
    ``rows``: a list to append each frame's row to (so a caller keeps them when Ctrl-C stops the run)."""
    from tqdm import tqdm

    rows = [] if rows is None else rows
    for frame in tqdm(source, total=source.length, desc="markers track", unit="frame", disable=not progress):
        row = tracker.process(frame)
        rows.append(row)
        if overlay is not None:
            overlay.write(draw_overlay(frame, row, tracker))
    if not rows:
        raise TrocarposeError(f"{source.spec}: no frames")
    return rows


def draw_overlay(frame: Frame, row: TrackRow, tracker: MarkerTrocarTracker) -> np.ndarray:
    """The frame with detected markers, the trocar position/axis and the status drawn on it."""
    import cv2

    cam = tracker.camera
    if frame.image is None:
        img = np.zeros((cam.height, cam.width, 3), np.uint8)
    else:
        img = frame.image.copy()
    if row.detections:
        cv2.aruco.drawDetectedMarkers(img, [d.corners.reshape(1, 4, 2).astype(np.float32) for d in row.detections],
                                      np.array([[d.id] for d in row.detections], dtype=np.int32))
    colour = {STATUS_MEASURED: (0, 200, 0), STATUS_PREDICTED: (0, 200, 255), STATUS_LOST: (0, 0, 255)}[row.status]
    if row.position_mm is not None and row.position_mm[2] > 0:
        uv = cam.project(row.position_mm[None])[0]
        cv2.circle(img, (int(round(uv[0])), int(round(uv[1]))), 6, colour, 2, cv2.LINE_AA)
        if row.measurement is not None:
            tip = row.measurement.position_mm + 3.0 * row.measurement.axis
            if tip[2] > 0:
                uv2 = cam.project(tip[None])[0]
                cv2.line(img, (int(round(uv[0])), int(round(uv[1]))), (int(round(uv2[0])), int(round(uv2[1]))), (255, 120, 0), 2, cv2.LINE_AA)
    label = f"{row.frame} {row.status}"
    if row.position_mm is not None:
        label += " ({:.2f}, {:.2f}, {:.2f}) mm".format(*row.position_mm)
    cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return img


def _f(v) -> str:
    return f"{v:.6f}" if v is not None and np.isfinite(v) else ""


def write_track_csv(rows: list[TrackRow], path: str | Path, diagnostics: bool = False) -> None:
    """``frame,timestamp_s,x_mm,y_mm,z_mm,markers_used,status`` (lost rows: empty x/y/z);
    ``diagnostics`` appends axis, reprojection error, σ, the raw measurement and a note."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRACK_COLUMNS + (DIAGNOSTIC_COLUMNS if diagnostics else []))
        for r in rows:
            p = r.position_mm if r.position_mm is not None else [None] * 3
            line = [r.frame, _f(r.timestamp_s), _f(p[0]), _f(p[1]), _f(p[2]), ";".join(str(i) for i in r.markers_used), r.status]
            if diagnostics:
                m = r.measurement
                if m is not None:
                    line += [_f(m.axis[0]), _f(m.axis[1]), _f(m.axis[2]), _f(m.reproj_px), _f(m.sigma_mm),
                             _f(m.position_mm[0]), _f(m.position_mm[1]), _f(m.position_mm[2])]
                else:
                    line += [""] * 8
                line.append(r.note)
            w.writerow(line)


def summarize(rows: list[TrackRow]) -> dict:
    counts = {s: sum(r.status == s for r in rows) for s in (STATUS_MEASURED, STATUS_PREDICTED, STATUS_LOST)}
    single = sum(r.status == STATUS_MEASURED and len(r.markers_used) == 1 for r in rows)
    return {"frames": len(rows), **counts, "single_marker": single}
