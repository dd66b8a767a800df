"""SORT: Simple Online and Realtime Tracking of trocar boxes with stable ids.

Bewley, Ge, Ott, Ramos & Upcroft, "Simple Online and Realtime Tracking", ICIP 2016 (reference
implementation ``sort.py``): one constant-velocity Kalman filter per object (:mod:`.kalman_box`),
Hungarian assignment of detections to predicted boxes (``scipy.optimize.linear_sum_assignment``),
birth after ``min_hits`` consecutive hits, death after ``max_age`` frames without one.

Deviations from the reference, and why:

* **Association cost.** SORT's 1 - IoU fails for trocars: a box is 15-30 px and a moving camera
  shifts it by more than its size between frames, so predicted and detected boxes often do not
  overlap at all.  The default ``metric="center"`` uses the centre distance normalised by the box
  size, d = |c_det - c_pred| / max(w, h), plus 0.5 |log(size_det / size_pred)|, gated at
  ``gate`` (default 2.5 box sizes) and at a size ratio of ``size_gate`` (2); the gate widens by
  ``gate_growth`` per frame a track has gone unmatched, because its prediction gets less certain,
  but never past a nearer track seen in the last frame.  ``metric="iou"`` restores the reference
  behaviour (gate: IoU >= ``iou_threshold``).  Trocars in one eye are several box sizes apart,
  so the normalised distance does not confuse neighbours.
* **Ids are handed out on confirmation**, not on creation, so false positives that never reach
  ``min_hits`` do not burn ids (ids are 1, 2, 3, ... in order of confirmation).
* **Re-identification.** A confirmed track that dies is remembered for ``memory_frames`` frames
  with its last measured box.  When a new track is confirmed within ``reid_gate`` box sizes of a
  remembered one of about its size, it takes the old id back, unless another remembered box is
  nearly as close (``reid_ambiguity``): then it gets a new id rather than perhaps a neighbour's.
  The choice must be the same, and clear, by the distance to the stretch from the last box along
  the track's last image velocity (up to ``reid_gate`` box sizes; see :meth:`Sort._reclaim`).
  Several trocars confirmed together (back after a gap in the feed) are matched as a layout: the
  one common shift that fits most of them onto old boxes, if no other fits as many
  (:meth:`Sort._common_shift`), so a view that moved by one trocar spacing gives no neighbour ids.
  This keeps ids stable when a trocar is occluded for longer than ``max_age`` (an instrument
  passing over it) or leaves and re-enters the view.
* **Second association stage.** Detections left over by the Hungarian step are matched to the
  confirmed tracks that have missed at least one frame, by their last *measured* box (gate
  ``reid_gate``; a box of about its size, not nearer to a trocar tracked this frame), and such a
  track's filter restarts at the measurement: when the camera stops or turns, the constant-velocity
  prediction overshoots while the trocar is still next to where it was last seen.  A new track
  confirmed next to a coasting one takes over its id as well.
* **View jumps.** When one image shift puts the confirmed tracks' predictions onto more of this
  frame's detections than no shift does, by more than ``VIEW_JUMP_MIN`` box sizes (a bumped
  microscope, a view that snaps back), every prediction follows it and its velocity restarts
  (:meth:`Sort._follow_view_jump`): a constant-velocity filter overshoots after a jerk, onto the
  neighbour's trocar.  The same shift on the next frame is a pan, not a jump: the velocity takes it.
* As in the reference, tracks born during the first ``min_hits`` frames of a stream are reported
  at once, so a stream's first frame already has output.
* A tentative track that misses a frame is dropped (its hit streak is broken anyway).
* **Weak detections** (``update(min_new_score=...)``: the lower threshold searched next to a
  tracked trocar) may continue a confirmed track measured in the last frame, but never start,
  confirm or revive one, so a faint blob beside a trocar cannot become a trocar of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import TrocarposeError
from .kalman_box import KalmanBox, KalmanBoxParams

_INVALID = 1e6
SHIFT_TOL = 0.5  # box sizes within which a shifted old trocar fits a new one (Sort._common_shift)
# A view jump (Sort._follow_view_jump) moves the layout by more than this many box sizes: smaller
# moves are the gate's to follow, and a box cut by the image border shifts its centre that much
VIEW_JUMP_MIN = 1.0


@dataclass
class SortParams:
    """Association and life-cycle settings (frames, box sizes)."""

    max_age: int = 10
    min_hits: int = 3
    metric: str = "center"  # "center" | "iou"
    gate: float = 2.5  # max normalised centre distance (metric="center")
    gate_growth: float = 0.25  # gate x (1 + gate_growth x frames unmatched)
    size_gate: float = 2.0  # max ratio of detected to predicted box size (metric="center")
    iou_threshold: float = 0.1  # min IoU (metric="iou")
    memory_frames: int = 150  # how long a dead track's id can be reclaimed
    reid_gate: float = 5.0  # max normalised distance to reclaim a dead id
    reid_ambiguity: float = 0.5  # ... and at most this fraction of the distance to the next candidate
    reid_size_ratio: float = 1.6  # ... of a box within this size ratio (also for the second stage)
    min_size_px: float = 6.0  # box-size floor of the normalisation
    confirm_at_start: bool = True  # report tracks born in the first min_hits frames at once
    kalman: KalmanBoxParams = field(default_factory=KalmanBoxParams)

    def __post_init__(self):
        if self.metric not in ("center", "iou"):
            raise TrocarposeError(f"metric: must be 'center' or 'iou', got {self.metric!r}")
        if self.max_age < 0 or self.min_hits < 1:
            raise TrocarposeError(f"max_age must be >= 0 and min_hits >= 1, got {self.max_age} and {self.min_hits}")


@dataclass
class SortTrack:
    """One tracked object.  ``track_id`` is None until the track is confirmed."""

    uid: int
    kf: KalmanBox
    track_id: int | None = None
    hits: int = 1
    hit_streak: int = 1
    age: int = 0
    time_since_update: int = 0
    confirmed: bool = False
    score: float = 0.0
    last_box: np.ndarray | None = None  # last measured (x, y, w, h)
    det_index: int | None = None  # index of the detection matched this frame
    first_output: bool = False  # True on the frame it is reported for the first time
    reidentified: bool = False  # True on the frame it reclaimed a dead track's id
    payload: dict = field(default_factory=dict)  # the pose tracker's per-track state
    sizes: list = field(default_factory=list)  # (w, h) of its last SIZE_MEMORY measured boxes

    def measured(self, box: np.ndarray) -> None:
        """Keep ``box`` (x, y, w, h) as the last measured one, and its size among the recent ones."""
        self.last_box = box.copy()
        self.sizes.append(box[2:].copy())
        del self.sizes[:-SIZE_MEMORY]

    def remembered_box(self) -> np.ndarray:
        """The last measured box at the median size of the recent ones: an instrument passing over
        a trocar shrinks its last boxes to the visible part (15 x 16 px of a 26 x 25 px hub), and
        the whole hub coming back was then too large to reclaim its id."""
        b = self.last_box.copy()
        if self.sizes:  # (used besides the last box: one cut by the image border comes back cut)
            size = np.median(np.array(self.sizes), axis=0)
            b[:2] += (b[2:] - size) / 2.0  # same centre
            b[2:] = size
        return b

    @property
    def box(self) -> np.ndarray:
        return self.kf.box

    @property
    def status(self) -> str:
        """'new' (first report of this id), 'tracked' (measured this frame), 'predicted' (coasting)."""
        if self.time_since_update > 0:
            return "predicted"
        return "new" if self.first_output else "tracked"


SIZE_MEMORY = 15  # measured box sizes a track keeps, for the size its id is remembered at


@dataclass
class DeadTrack:
    """A confirmed track that died; its id may be reclaimed until ``frame + memory_frames``.
    ``velocity``: its centre velocity when last measured [px/frame], ``last_seen``: that frame."""

    track_id: int
    last_box: np.ndarray
    frame: int
    payload: dict
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    last_seen: int = 0
    typical_box: np.ndarray | None = None  # the last box at its recent median size (SortTrack.remembered_box)

    def remembered_box(self) -> np.ndarray:
        return self.last_box if self.typical_box is None else self.typical_box


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a (n,4) and b (m,4), both (x, y, w, h) -> (n, m)."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    ax2, ay2 = a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]
    bx2, by2 = b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = np.clip(np.minimum(ax2[:, None], bx2[None]) - np.maximum(a[:, 0:1], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(ay2[:, None], by2[None]) - np.maximum(a[:, 1:2], b[None, :, 1]), 0, None)
    inter = iw * ih
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def center_distance_matrix(a: np.ndarray, b: np.ndarray, min_size: float = 6.0) -> np.ndarray:
    """Centre distance of boxes a (n,4) to b (m,4) in units of max(w, h) of b (the tracks) -> (n, m)."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    ca = a[:, :2] + a[:, 2:] / 2.0
    cb = b[:, :2] + b[:, 2:] / 2.0
    d = np.linalg.norm(ca[:, None] - cb[None], axis=-1)
    return d / _long_side(b, min_size)[None]


class Sort:
    """Multi-object tracker over boxes.  Call :meth:`predict` then :meth:`update` once per frame
    (or :meth:`step`, which does both); both return the tracks to report this frame."""

    def __init__(self, params: SortParams | None = None, **overrides):
        self.params = params or SortParams(**overrides)
        if params is not None and overrides:
            raise ValueError("give either params or keyword overrides, not both")
        self.tracks: list[SortTrack] = []
        self.memory: list[DeadTrack] = []
        self.frame_count = 0
        self._next_uid = 0
        self._next_id = 1
        self._predicted = False
        self._dt = 1.0  # the step of the last predict [frames]
        self.last_shift: np.ndarray | None = None  # the view jump followed in the last update

    # -- per frame -------------------------------------------------------------------------
    def predict(self, dt: float = 1.0) -> list[SortTrack]:
        """Advance every live track by ``dt`` frames; returns the live tracks (with predicted boxes)."""
        self.frame_count += 1
        self._dt = float(dt)
        for t in self.tracks:
            t.kf.predict(dt)
            t.age += 1
            if t.time_since_update > 0:
                t.hit_streak = 0
            t.time_since_update += 1
            t.det_index = None
            t.first_output = False
            t.reidentified = False
        self._predicted = True
        return list(self.tracks)

    def update(self, boxes: np.ndarray, scores: np.ndarray | None = None,
               min_new_score: float | None = None) -> list[SortTrack]:
        """Associate this frame's detections (n,4) (x, y, w, h) [px]; returns the tracks to report
        (confirmed ones measured this frame, and coasting ones up to ``max_age``).

        min_new_score: detections scoring below it may continue a confirmed track measured last
        frame but neither start, confirm nor revive one (the weak peaks that a search next to a
        known trocar admits: a faint blob beside it would otherwise become a trocar of its own)."""
        if not self._predicted:
            self.predict()
        self._predicted = False
        p = self.params
        boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
        scores = np.ones(len(boxes)) if scores is None else np.asarray(scores, dtype=float).reshape(-1)
        keep = np.all(np.isfinite(boxes), axis=1) & (boxes[:, 2] > 0) & (boxes[:, 3] > 0)
        det_idx = np.flatnonzero(keep)

        weak = np.zeros(len(det_idx), bool) if min_new_score is None else scores[det_idx] < min_new_score
        self.last_shift = self._follow_view_jump(boxes[det_idx][~weak])
        matches, unmatched = self.associate(boxes[det_idx], weak)
        unmatched = [u for u in unmatched if not weak[u]]
        rematched = self._rematch_coasting(boxes[det_idx], matches, unmatched)
        unmatched = [u for u in unmatched if u not in {di for di, _ in rematched}]
        for di, ti in matches + rematched:
            t = self.tracks[ti]
            d = int(det_idx[di])
            if (di, ti) in rematched:  # its motion model was wrong: restart it at the measurement
                t.kf = KalmanBox(boxes[d], p.kalman)
            else:
                t.kf.update(boxes[d])
            t.measured(boxes[d])
            t.score = float(scores[d])
            t.det_index = d
            t.time_since_update = 0
            t.hits += 1
            t.hit_streak += 1
        for di in unmatched:
            d = int(det_idx[di])
            t = SortTrack(uid=self._next_uid, kf=KalmanBox(boxes[d], p.kalman), score=float(scores[d]))
            t.measured(boxes[d])
            t.det_index = d
            self._next_uid += 1
            self.tracks.append(t)

        # Life cycle: confirm, then retire.
        early = p.confirm_at_start and self.frame_count <= p.min_hits
        confirming = [t for t in self.tracks
                      if not t.confirmed and t.time_since_update == 0 and (t.hit_streak >= p.min_hits or early)]
        shift = self._common_shift(confirming)
        for t in confirming:
            self._confirm(t, shift)
        alive = []
        for t in self.tracks:
            if t.time_since_update == 0 or (t.confirmed and t.time_since_update <= p.max_age):
                alive.append(t)
            elif t.confirmed:
                self._remember(t)
        self.tracks = alive
        self.memory = [m for m in self.memory if self.frame_count - m.frame <= p.memory_frames]
        return self.reported()

    def _follow_view_jump(self, boxes: np.ndarray) -> np.ndarray | None:
        """Move every live track's prediction by the image shift [px] (2,) that puts the confirmed
        ones back onto this frame's detections, when the view jumped: the shift fits more of them
        than none does (and, unless the predictions race on a jerk's velocity, fewer than half
        fit unshifted), and it moves them by more than VIEW_JUMP_MIN box sizes (a bumped
        microscope or a snapped-back view).  Their velocities restart at 0, since a jump's motion
        does not go on; the same shift as on the last frame is a pan, and the velocities take it.
        Returns the shift, or None.

        Why: after a jerk of 50 px the constant-velocity predictions overshoot by as much again,
        and the nearest prediction to each trocar is its neighbour's: ids moved onto the other
        trocar for the rest of the video (in 9 of 30 audit jerks).  The layout of the trocars
        tells the jump apart from their own motion, as in re-identification."""
        p = self.params
        conf = [t for t in self.tracks if t.confirmed]
        if len(conf) < 2 or len(boxes) < 2:
            return None
        tb = np.array([t.box for t in conf])
        old, size = tb[:, :2] + tb[:, 2:] / 2.0, _long_side(tb, p.min_size_px)
        new = boxes[:, :2] + boxes[:, 2:] / 2.0
        still = _fits(new, old, size, np.zeros(2))
        if still == len(conf):  # the usual frame: every prediction fits, no shift can fit more
            return None
        shift, n = best_shift(new, old, size)
        if shift is None or np.linalg.norm(shift) <= VIEW_JUMP_MIN * float(np.median(size)):
            return None
        # Where the predictions are still (slow tracks), most of them must have missed: a trocar
        # found where it was predicted says the view did not jump, whatever a ghost one spacing
        # away suggests.  Predictions racing on a jerk's velocity may land one on a neighbour.
        racing = float(np.median([np.linalg.norm(t.kf.velocity) for t in conf])) > VIEW_JUMP_MIN * float(np.median(size))
        if n <= still or (not racing and 2 * still >= n):
            return None
        # The same shift again, a frame after the last: not a jump but a pan faster than a box a
        # frame, which a restarted velocity never caught up with (each frame jumped again, and a
        # trocar lost at the border coasted back into the image, onto its neighbour's way in)
        pan = self.last_shift is not None and (
            np.linalg.norm(shift - self.last_shift) <= SHIFT_TOL * float(np.median(size)))
        for t in self.tracks:
            t.kf.x[:2] += shift
            t.kf.x[4:6] = t.kf.x[4:6] + shift / max(self._dt, 1e-9) if pan else 0.0
        return shift

    @property
    def next_uid(self) -> int:
        """The uid the next new track will get: uids only grow, so a track born after this was
        read has one at least as large."""
        return self._next_uid

    def retire_all(self) -> None:
        """End every live track (a gap in the stream longer than ``max_age`` frames): confirmed ones
        go to the re-identification memory, so a trocar found where it was gets its id back."""
        for t in self.tracks:
            if t.confirmed:
                self._remember(t)
        self.tracks = []

    def _remember(self, t: SortTrack) -> None:
        self.memory.append(DeadTrack(t.track_id, t.last_box.copy(), self.frame_count, t.payload,
                                     t.kf.velocity, self.frame_count - t.time_since_update, t.remembered_box()))

    def step(self, boxes: np.ndarray, scores: np.ndarray | None = None, dt: float = 1.0) -> list[SortTrack]:
        """predict + update for one frame."""
        self.predict(dt)
        return self.update(boxes, scores)

    def reported(self) -> list[SortTrack]:
        """Confirmed live tracks, sorted by id."""
        return sorted((t for t in self.tracks if t.confirmed), key=lambda t: t.track_id)

    # -- association -----------------------------------------------------------------------
    def cost_matrix(self, boxes: np.ndarray, weak: np.ndarray | None = None) -> np.ndarray:
        """(n_det, n_track) cost; entries beyond the gate are >= 1e6.  weak: (n_det,) detections
        that may only continue a confirmed track measured last frame (see :meth:`update`)."""
        p = self.params
        if not self.tracks or len(boxes) == 0:
            return np.zeros((len(boxes), len(self.tracks)))
        tb = np.array([t.box for t in self.tracks])
        if weak is not None and np.any(weak):
            fresh = np.array([t.confirmed and t.time_since_update <= 1 for t in self.tracks])
            allowed = ~np.asarray(weak, bool)[:, None] | fresh[None]
        else:
            allowed = np.ones((len(boxes), len(tb)), bool)
        if p.metric == "iou":
            iou = iou_matrix(boxes, tb)
            return np.where((iou >= p.iou_threshold) & allowed, 1.0 - iou, _INVALID)
        d = center_distance_matrix(boxes, tb, p.min_size_px)
        log_size = np.abs(np.log(_long_side(boxes, p.min_size_px)[:, None] / _long_side(tb, p.min_size_px)[None]))
        cost = d + 0.5 * log_size
        # time_since_update is already 1 for a track measured last frame
        lag = np.array([max(t.time_since_update - 1, 0) for t in self.tracks], dtype=float)
        gate = p.gate * (1.0 + p.gate_growth * lag)
        # a box twice the trocar's size (a blob on the pupil) is not that trocar, however near
        ok = (d <= gate[None]) & (log_size <= np.log(p.size_gate))
        # the widened gate of a track that missed frames must not reach past a nearer track seen
        # more recently: a ghost beside a neighbour is the neighbour's, not the hidden trocar's.
        # Among tracks lost equally long (a camera jerk lost them together) the assignment
        # decides: the nearest of them may be the wrong one (it took a neighbour's trocar and
        # left its own to a new id).
        for j in np.flatnonzero(lag > 0):
            sooner = lag < lag[j]
            if np.any(sooner):
                ok[:, j] &= d[:, j] <= d[:, sooner].min(axis=1)
        return np.where(ok & allowed, cost, _INVALID)

    def associate(self, boxes: np.ndarray, weak: np.ndarray | None = None) -> tuple[list[tuple[int, int]], list[int]]:
        """Hungarian assignment -> (matches [(det, track)], unmatched detection indices)."""
        n = len(boxes)
        if n == 0 or not self.tracks:
            return [], list(range(n))
        cost = self.cost_matrix(boxes, weak)
        rows, cols = linear_sum_assignment(cost)
        matches = [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] < _INVALID]
        matched = {r for r, _ in matches}
        return matches, [i for i in range(n) if i not in matched]

    def _rematch_coasting(self, boxes, matches, unmatched) -> list[tuple[int, int]]:
        """Second stage: unmatched detections vs coasting confirmed tracks by their last *measured*
        box, gated at ``reid_gate``.  The constant-velocity prediction of a coasting track drifts
        away when the camera stops or turns, while the trocar itself stays where it was last seen.

        A wide gate needs two guards, or an occluded trocar's id latches onto whatever turns up:
        the box must have about the trocar's size (within ``reid_size_ratio``), and it must not lie
        nearer to a trocar tracked this frame than to the coasting one (a ghost beside a neighbour)."""
        p = self.params
        matched_t = {ti for _, ti in matches}
        # only tracks that already missed a frame: a fresh miss is more often a false positive nearby
        cand = [i for i, t in enumerate(self.tracks)
                if t.confirmed and t.time_since_update >= 2 and i not in matched_t]
        if not cand or not unmatched:
            return []
        lb = np.array([self.tracks[i].last_box for i in cand])
        ub = boxes[unmatched]
        d = center_distance_matrix(ub, lb, p.min_size_px)
        ok = (d <= p.reid_gate) & _similar_size(ub, lb, p.reid_size_ratio, p.min_size_px)
        if matches:
            mb = np.array([self.tracks[ti].kf.box for _, ti in matches])
            ok &= center_distance_matrix(ub, mb, p.min_size_px).min(axis=1)[:, None] > d
        cost = np.where(ok, d, _INVALID)
        rows, cols = linear_sum_assignment(cost)
        return [(unmatched[r], cand[c]) for r, c in zip(rows, cols) if cost[r, c] < _INVALID]

    # -- ids -------------------------------------------------------------------------------
    def _confirm(self, t: SortTrack, shift: np.ndarray | None = None) -> None:
        t.confirmed = True
        t.first_output = True
        m = self._reclaim(t, shift)
        if m is not None:
            t.track_id = m.track_id
            t.reidentified = True
            t.first_output = False  # the id is known to the consumer already
            # one level, the dead track's own state: the tracker reads no deeper, and a chain of them
            # would grow with every re-identification of a long run
            past = dict(m.payload)
            past.pop("memory", None)
            t.payload.setdefault("memory", past)
            if isinstance(m, SortTrack):  # a coasting track lost its object to this one
                self.tracks.remove(m)
            else:
                self.memory.remove(m)
        else:
            t.track_id = self._next_id
            self._next_id += 1

    def _common_shift(self, tracks: list[SortTrack]) -> np.ndarray | None:
        """The one image shift [px] (2,) that carries the remembered trocars onto several trocars
        confirmed together (a view that moved during a gap in the feed), or None.

        Trocars keep their layout on the eye, so the shift is voted for by every pair (new box,
        old box): the one under which most new trocars land within ``SHIFT_TOL`` box sizes of a
        distinct old one, at least two, with no other shift as good.  A move of one trocar spacing
        makes each returning trocar sit on its neighbour's old box, which the nearest-box rule
        cannot tell from no move at all; the whole layout can (one trocar fewer fits)."""
        if len(tracks) < 2 or len(self.memory) < 2:
            return None
        new = np.array([t.box[:2] + t.box[2:] / 2.0 for t in tracks])
        mb = np.array([m.last_box for m in self.memory])
        return best_shift(new, mb[:, :2] + mb[:, 2:] / 2.0, _long_side(mb, self.params.min_size_px))[0]

    def _reclaim(self, t: SortTrack, shift: np.ndarray | None = None) -> "DeadTrack | SortTrack | None":
        """The dead or coasting confirmed track nearest to ``t``'s box within ``reid_gate``, when
        that choice is clear: of about its size, and less than ``reid_ambiguity`` x as far as the
        next candidate.  Trocars sit a few box sizes apart, so after a gap in which the view moved,
        the nearest old box may be a neighbour's; a new id is then safer than a wrong one.

        Where an old trocar is now: at its last box if the view stopped (or came back), or along
        its last image velocity if the view kept going.  So the choice must be clear both by the
        distance to the last boxes and by the distance to those stretches (last box -> last box +
        velocity x frames since, up to ``reid_gate`` box sizes), and the same trocar: after a slow
        pan a returning trocar can sit on a neighbour's old box (by boxes alone it took that id),
        and after a pan back a neighbour's stretch can sweep over it.

        ``shift``: the common shift of the remembered trocars (:meth:`_common_shift`) when several
        come back together; the choice is then made among the remembered boxes moved by it."""
        p = self.params
        if shift is not None:
            mb = np.array([m.last_box for m in self.memory])
            d = (np.linalg.norm(mb[:, :2] + mb[:, 2:] / 2.0 + shift - (t.box[:2] + t.box[2:] / 2.0), axis=1)
                 / _long_side(mb, p.min_size_px))
            i = self._clear_choice(d, t.box, mb, np.array([m.remembered_box() for m in self.memory]))
            return None if i is None else self.memory[i]
        live = [c for c in self.tracks if c.confirmed and c.time_since_update > 0 and c is not t]
        cand: list = live + self.memory
        if not cand:
            return None
        mb = np.array([c.last_box for c in cand])
        size = _long_side(mb, p.min_size_px)
        # how far each could have drifted since last measured [px]
        seg = np.array([c.kf.velocity * c.time_since_update if isinstance(c, SortTrack)
                        else c.velocity * (self.frame_count - c.last_seen) for c in cand]).reshape(-1, 2)
        seg[np.linalg.norm(seg, axis=1) > p.reid_gate * size] = 0.0
        centre = t.box[:2] + t.box[2:] / 2.0
        typical = np.array([c.remembered_box() for c in cand])
        chosen = {self._clear_choice(d, t.box, mb, typical)
                  for d in (np.linalg.norm(mb[:, :2] + mb[:, 2:] / 2.0 - centre, axis=1) / size,
                            _segment_distance(centre, mb[:, :2] + mb[:, 2:] / 2.0, seg) / size)}
        return cand[chosen.pop()] if len(chosen) == 1 and None not in chosen else None

    def _clear_choice(self, d: np.ndarray, box: np.ndarray, boxes: np.ndarray,
                      typical: np.ndarray | None = None) -> int | None:
        """Index of the clearly nearest of ``boxes`` by normalised distances ``d`` (n,): within
        ``reid_gate``, of about ``box``'s size (or of its ``typical`` box's: the last one may have
        been shrunk by an instrument over it), and under ``reid_ambiguity`` x the next one."""
        p = self.params
        order = np.argsort(d)
        i = int(order[0])
        same = _similar_size(box[None], boxes[i:i + 1], p.reid_size_ratio, p.min_size_px)[0, 0]
        if typical is not None and not same:
            same = _similar_size(box[None], typical[i:i + 1], p.reid_size_ratio, p.min_size_px)[0, 0]
        if d[i] > p.reid_gate or not same:
            return None
        if len(d) > 1 and d[i] >= p.reid_ambiguity * d[order[1]]:
            return None
        return i


def _fits(new: np.ndarray, old: np.ndarray, size: np.ndarray, shift: np.ndarray) -> int:
    """How many of the points ``new`` (k,2) lie within SHIFT_TOL x ``size`` (m,) of a distinct
    one of ``old`` (m,2) moved by ``shift`` (2,) [px]."""
    d = np.linalg.norm(new[:, None] - (old[None] + shift), axis=-1) / size[None]
    r, c = linear_sum_assignment(np.where(d < SHIFT_TOL, d, _INVALID))
    return int(np.sum(d[r, c] < SHIFT_TOL))


def best_shift(new: np.ndarray, old: np.ndarray, size: np.ndarray) -> tuple[np.ndarray | None, int]:
    """The image shift [px] (2,) that carries most of the points ``old`` (m,2) (boxes of long
    side ``size`` (m,)) onto distinct points of ``new`` (k,2), and how many it fits; None when no
    shift fits two, or two different shifts fit as many (the layout does not decide).  Voted for
    by every pair (new, old): trocars keep their layout on the eye when the view moves."""
    if len(new) < 2 or len(old) < 2:
        return None, 0
    hyps = (new[:, None] - old[None]).reshape(-1, 2)
    fits = np.array([_fits(new, old, size, h) for h in hyps])
    n = int(fits.max())
    best = hyps[fits == n]
    if n < 2 or np.linalg.norm(best - best.mean(axis=0), axis=1).max() > SHIFT_TOL * float(np.median(size)):
        return None, n
    return best.mean(axis=0), n


def _segment_distance(point: np.ndarray, start: np.ndarray, step: np.ndarray) -> np.ndarray:
    """(n,) distance [px] of a point (2,) to the segments start (n,2) -> start + step (n,2)."""
    rel = np.asarray(point, float)[None] - start
    L2 = np.maximum(np.einsum("ij,ij->i", step, step), 1e-12)
    s = np.clip(np.einsum("ij,ij->i", rel, step) / L2, 0.0, 1.0)
    return np.linalg.norm(rel - s[:, None] * step, axis=1)


def _long_side(boxes: np.ndarray, min_size: float) -> np.ndarray:
    """(n,) max(w, h) of boxes (n,4) [px], at least ``min_size``."""
    return np.maximum(np.asarray(boxes, float).reshape(-1, 4)[:, 2:].max(axis=1), min_size)


def _similar_size(a: np.ndarray, b: np.ndarray, ratio: float, min_size: float) -> np.ndarray:
    """(n, m) True where the long sides of boxes a (n,4) and b (m,4) differ by at most ``ratio`` x."""
    return np.abs(np.log(_long_side(a, min_size)[:, None] / _long_side(b, min_size)[None])) <= np.log(ratio)
