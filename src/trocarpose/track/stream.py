"""The streaming loop behind ``trocarpose track``: frames in, one JSON line per frame out.

Line format (one JSON object per frame, in frame order)::

    {"frame": i, "timestamp_s": t,
     "trocars": [{"track_id": k, "status": "new|tracked|predicted", "score": s,
                  "bbox": [x, y, w, h], "position_mm": [x, y, z], "axis": [ax, ay, az],
                  "axis_uncertainty_deg": u,
                  "position_uncertainty_mm": [sx, sy, sz],
                  "visible_fraction": f}],  # + "jump" / "depth_held" / "axis_held": true when so
     "ms": {"detect": …, "pose": …, "track": …, "total": …},
     "wall_time_s": w, "read_wall_time_s": r, "run_id": "3f9c0a1b2c4d"}

``wall_time_s``: the host's Unix time when the line left; ``read_wall_time_s``: when the frame was
got (a live camera's grab, else the moment the loop took it from the source), so
``wall_time_s - read_wall_time_s`` is how long the pipeline held it; ``run_id``: the same in every
line of one run (``--run-id``, else random), so that a restarted tracker's frame 0 is not read as
the last run's.
``position_uncertainty_mm``: the pose's 1-sigma position uncertainty (null without one), widened
for partly hidden hubs; ``visible_fraction``: the pose network's estimate of how much of the hub is
in view (null where the estimator gives none); ``depth_held``: a partly hidden hub measured along
its viewing ray at its last clear view's depth (``TrackerOptions.hold_depth_below``); ``axis_held``:
such a hub whose codebook similarity read low, reported with its last clear view's axis (moved
with its viewing ray, its uncertainty grown a step a frame: ``TrackerOptions.hold_axis_below``).  A "predicted" trocar carries its last
measurement's, its position sigma grown each frame by the trocar's recent per-frame motion and its
axis uncertainty by a fixed step.

A frame that cannot be used (unreadable, wrong size) gets ``"error": "<why>"`` and an empty
``"trocars"`` list, and the stream goes on.  Non-finite numbers are written as ``null``.

End of stream (``--publish`` only; the JSON-lines file has no such line): however the stream ends,
its last message on the socket is::

    {"end": true, "reason": r, "frames": n, "errors": m, "last_frame": i, "timestamp_s": t,
     "wall_time_s": w, "run_id": id}

reason: ``"end of input"`` (the video, folder or bag is done), ``"max frames"`` (``--max-frames``),
``"preview closed"`` (q or Esc in ``--preview``), ``"source failed: <why>"`` (a live camera that
stalled or stopped delivering: the status of the stream's last frame), ``"interrupted"``
(Ctrl-C), ``"terminated"`` (SIGTERM: systemd, a ROS launch file, ``kill``), or ``"error: <one line>"`` (an error that stopped the run, also one before the first
frame, e.g. while the models load); frames, errors: the frame lines the stream produced and
how many of them were error lines (a subscriber that got fewer frame lines missed some);
last_frame, timestamp_s: the last frame line's ``"frame"`` and ``"timestamp_s"`` (null before
the first).  A subscriber should stop acting on the last pose when it gets this message.  It has
neither ``"frame"`` nor ``"trocars"``: a consumer that reads ``msg["trocars"]`` from every message
fails on it rather than taking it for a frame in which no trocar was seen.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, TextIO

import numpy as np

from ..datasets.jsonio import json_number
from ..errors import Terminated, TrocarposeError, tell, to_devnull
from ..io.images import shown_name

MS_KEYS = ("detect", "pose", "track", "total")


def frame_record(index: int, timestamp_s: float, tracks: list, ms: dict) -> dict:
    """The JSON object of one processed frame (tracks: TrocarTrack list; ms: stage times)."""
    return {
        "frame": int(index),
        "timestamp_s": json_number(timestamp_s, 6),
        "trocars": [t.to_json() for t in tracks],
        "ms": {k: round(float(ms.get(k, 0.0)), 3) for k in MS_KEYS},
    }


def error_record(index: int, timestamp_s: float, error: str, ms: dict | None = None) -> dict:
    """The JSON object of a frame that could not be processed."""
    return {
        "frame": int(index),
        "timestamp_s": json_number(timestamp_s, 6),
        "error": str(error),
        "trocars": [],
        "ms": {k: round(float((ms or {}).get(k, 0.0)), 3) for k in MS_KEYS},
    }


def end_record(reason: str, stats: "StreamStats", last: dict | None = None) -> dict:
    """The stream's last message (``--publish``): why it ended, what it had sent.

    Deliberately without ``"frame"`` and ``"trocars"`` (rather than ``"trocars": []``): an empty
    list means "no trocar seen in this frame", and a controller that reads the poses from every
    message would take the end for one more (empty) frame and might keep acting on the pose it
    holds, exactly what this message is there to stop.  Without the key, such a consumer fails
    loudly (KeyError) at the end instead; one that checks for ``"end"`` stops cleanly."""
    return {
        "end": True,
        "reason": str(reason),
        "frames": int(stats.frames),
        "errors": int(stats.errors),
        "last_frame": None if last is None else last.get("frame"),
        "timestamp_s": None if last is None else last.get("timestamp_s"),
        "wall_time_s": round(time.time(), 6),
        "run_id": stats.run_id,
    }


def end_reason(exc: BaseException) -> str:
    """The end message's ``reason`` for a run stopped by ``exc``: "interrupted" or "error: <one line>"."""
    if isinstance(exc, Terminated):
        return "terminated"
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    msg = lines[0] if lines else ""
    if not isinstance(exc, TrocarposeError):  # a bug or an OS error: say what kind
        msg = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
    if len(msg) > 300:
        msg = msg[:297] + "..."
    return f"error: {msg}"


def send_end(publisher, record: dict) -> None:
    """Send the end message on ``publisher``; never raises, so that it cannot hide the error
    that ended the stream."""
    try:
        publisher.send(dumps(record))
    except Exception as exc:
        tell(f"trocarpose track: --publish: could not send the end of stream ({exc})")


def dumps(record: dict) -> str:
    """One line of strict JSON (no NaN)."""
    return json.dumps(record, allow_nan=False, separators=(", ", ": "))


def new_run_id() -> str:
    """A run's id: 12 random hex digits (48 bits: two runs share one about once in 10^14 pairs)."""
    import uuid

    return uuid.uuid4().hex[:12]


def checked_run_id(run_id: str) -> str:
    """``--run-id`` as given, if it fits a JSON line and a file name: 1-64 of ``A-Za-z0-9._:-``."""
    import re

    if not isinstance(run_id, str) or not re.fullmatch(r"[A-Za-z0-9._:-]{1,64}", run_id):
        raise TrocarposeError(f"--run-id {run_id!r}: use 1-64 letters, digits or . _ : -")
    return run_id


TIMES_KEPT = 100_000  # frame times a run keeps for its median (about 55 minutes at 30 frames/s)
IDS_LISTED = 20  # the summary lists this many track ids at most


@dataclass
class StreamStats:
    """What a run did: frame counts, ids seen, per-frame total times [ms], wall time [s]."""

    frames: int = 0
    errors: int = 0
    ids: set = field(default_factory=set)
    # every frame's time, up to TIMES_KEPT; after that a uniform sample of the whole run (a
    # reservoir, Vitter's algorithm R), so that a day-long stream holds 0.8 MB, not 80
    total_ms: list = field(default_factory=list)
    timed: int = 0
    _draw: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0), repr=False)
    wall_s: float = 0.0
    out_failed: str | None = None  # why --out stopped being written (the stream went on over --publish)
    reader_closed: str | None = None  # set when the reader of --out - closed it: the stream stopped there
    first_error: str | None = None
    dropped: int = 0  # live frames skipped to stay current
    pose_errors: int = 0  # frames whose pose stage failed (their trocars coasted)
    last: dict | None = field(default=None, repr=False)  # the last frame line's record
    # every line's "run_id": a restarted tracker's frame 0 is not taken for the last run's
    run_id: str = field(default_factory=new_run_id)

    def add_time(self, ms: float) -> None:
        """One frame's pipeline time [ms] into ``total_ms`` (the run's sample of them)."""
        self.timed += 1
        if len(self.total_ms) < TIMES_KEPT:
            self.total_ms.append(float(ms))
        else:
            j = int(self._draw.integers(self.timed))
            if j < TIMES_KEPT:
                self.total_ms[j] = float(ms)

    def summary(self) -> str:
        ms = np.asarray(self.total_ms) if self.total_ms else np.zeros(1)
        fps = self.frames / self.wall_s if self.wall_s > 0 else float("nan")
        seen = sorted(self.ids)
        ids = ", ".join(str(i) for i in seen) or "none"
        if len(seen) > IDS_LISTED:  # a long run's false tracks: their count, not a wall of numbers
            ids = f"{len(seen)} ids ({', '.join(map(str, seen[:IDS_LISTED // 2]))}, ..., {seen[-1]})"
        s = (f"{self.frames} frames ({self.errors} with errors), track ids: {ids}; "
             f"pipeline median {np.median(ms):.1f} ms/frame, {fps:.1f} frames/s overall")
        if self.dropped:
            s += f"; {self.dropped} live frames skipped to keep up (--every-frame keeps them)"
        if self.pose_errors:
            s += f"; the pose estimator failed on {self.pose_errors} frames (\"pose_error\" in their lines)"
        if self.first_error:
            s += f"; first error: {self.first_error}"
        return s


def run_stream(frames: Iterable, tracker, out: TextIO | None = None, *, overlay=None, publisher=None,
               preview=None, max_frames: int | None = None, progress=None,
               on_record: Callable[[dict, list], None] | None = None, run_id: str | None = None) -> StreamStats:
    """Track every frame of ``frames`` (objects with index, timestamp_s, image, name, error).

    out: text stream for the JSON lines (flushed per line, so a consumer can follow the file);
    overlay: object with ``write(image, tracks, record)``; publisher: object with ``send(line)``,
    which gets every line and then, however the stream ends (an exception included), the end
    message (:func:`end_record`);
    preview: object with ``show(image) -> bool`` (False = the user closed it: stop);
    progress: a tqdm-like object with ``update(n)``; on_record: callback(record, tracks);
    run_id: every line's ``"run_id"`` (:func:`new_run_id` when None).
    """
    stats = StreamStats() if run_id is None else StreamStats(run_id=checked_run_id(run_id))
    t_start = time.perf_counter()
    reason = "end of input"
    try:
        reason = _stream(frames, tracker, out, overlay, publisher, preview, max_frames, progress, on_record, stats)
    except _ReaderClosed:
        reason = stats.reader_closed = "the reader closed stdout"
        with contextlib.suppress(OSError, ValueError):  # else Python's exit fails flushing it, with a traceback
            to_devnull(sys.stdout.fileno())
    except BaseException as exc:  # Ctrl-C included: subscribers are told, then it goes on up
        reason = end_reason(exc)
        raise
    finally:
        stats.wall_s = time.perf_counter() - t_start
        stats.dropped = int(getattr(frames, "dropped", 0) or 0)
        if publisher is not None:
            send_end(publisher, end_record(reason, stats, stats.last))
    return stats


class _ReaderClosed(Exception):
    """The reader of ``--out -`` closed the pipe."""


def _record_line(rec: dict, line: str, stats: StreamStats, out, publisher):
    """Counts one frame's line and writes it to ``out``; returns ``out``, or None once writing
    it failed while --publish carries the stream on."""
    stats.frames += 1
    stats.last = rec
    if "error" in rec:
        stats.errors += 1
        stats.first_error = stats.first_error or rec["error"]
    if out is not None:
        try:
            out.write(line + "\n")
            out.flush()
        except OSError as exc:
            if publisher is None and isinstance(exc, BrokenPipeError) and out is sys.stdout:
                raise _ReaderClosed from None  # `track ... --out - | head`: the reader has what it wanted
            if publisher is None:
                if exc.filename is None and isinstance(getattr(out, "name", None), str):
                    exc.filename = out.name  # "No space left on device" names the output it is about
                raise
            stats.out_failed = f"{getattr(out, 'name', '')}: {exc.strerror or exc}"
            tell(f"trocarpose track: warning: --out {stats.out_failed}; the poses go on over --publish only")
            return None
    return out


def _stream(frames, tracker, out, overlay, publisher, preview, max_frames, progress, on_record,
            stats: StreamStats) -> str:
    """run_stream's loop; returns why it ended (the end message's reason)."""
    reason = "end of input"
    for fr in frames:
        if max_frames is not None and stats.frames >= max_frames:
            return "max frames"
        tracks: list = []
        # when the frame was got (a live camera stamps its grab): with "wall_time_s" a controller
        # sees how long the pipeline held it, and the frame's age when the line arrives
        read_wall = getattr(fr, "wall_time_s", None)
        read_wall = time.time() if read_wall is None else float(read_wall)
        if fr.image is None:
            rec = error_record(fr.index, fr.timestamp_s, fr.error or f"{fr.name}: cannot read frame")
        else:
            try:
                tracks = tracker.update(fr.image, fr.timestamp_s, name=fr.name)
            except TrocarposeError as exc:
                rec = error_record(fr.index, fr.timestamp_s, str(exc))
            else:
                timing = getattr(tracker, "last_timing", None) or {}
                rec = frame_record(fr.index, fr.timestamp_s, tracks, timing)
                stats.add_time(float(timing.get("total", 0.0)))
                stats.ids.update(t.track_id for t in tracks)
                pose_error = getattr(tracker, "last_pose_error", None)
                if pose_error:  # the pose stage failed on this frame: its trocars coast, and the line says why
                    rec["pose_error"] = shown_name(str(pose_error))
                    if not stats.pose_errors:
                        tell(f"trocarpose track: warning: frame {fr.index}: the pose estimator failed ({pose_error}); "
                             "its trocars coast (the lines say \"pose_error\")")
                    stats.pose_errors += 1
        if getattr(frames, "file_names", False):  # which file each line is about (folders)
            rec["image"] = shown_name(fr.name)
        if "error" in rec:
            rec["error"] = shown_name(rec["error"])
        # the host's clock when the line left: a controller can tell a stale pose (a slow
        # subscriber's queue holds thousands of frames) from a fresh one
        rec["wall_time_s"] = round(time.time(), 6)
        rec["read_wall_time_s"] = round(read_wall, 6)
        rec["run_id"] = stats.run_id
        line = dumps(rec)
        recorded, drawn = False, False
        try:
            try:
                if publisher is not None:  # first: a stalled --out reader or a full disk must not hold the robot's stream
                    publisher.send(line)
            finally:  # a stop (Ctrl-C, SIGTERM) right after the send: the count and the file get the line too
                out = _record_line(rec, line, stats, out, publisher)
                recorded = True
            if on_record is not None:
                on_record(rec, tracks)
            vis = None
            if overlay is not None:
                vis = overlay.write(fr.image, tracks, rec)
                drawn = True
        except KeyboardInterrupt:  # and Terminated: the overlay ends at the same frame as the lines
            if recorded and overlay is not None and not drawn and getattr(overlay, "frames", stats.frames - 1) < stats.frames:
                with contextlib.suppress(Exception):
                    overlay.write(fr.image, tracks, rec)
            raise
        if preview is not None:
            if vis is None:
                vis = fr.image if fr.image is not None else np.zeros((tracker.camera.height, tracker.camera.width, 3), np.uint8)
            if not preview.show(vis):
                return "preview closed"
        if progress is not None:
            progress.update(1)
    if stats.last is not None and fr.image is None and str(stats.last.get("error", "")).endswith("stream ended"):
        reason = f"source failed: {stats.last['error']}"  # a live camera's last status (stall, lost)
    if stats.frames == 0:  # what `track` then fails with, not a normal end
        reason = "error: the source gave no frames"
    elif stats.errors == stats.frames and reason == "end of input":
        reason = f"error: no frame could be processed ({stats.first_error})"
    return reason


class Preview:
    """A cv2.imshow window; with a GUI-less OpenCV (opencv-python-headless) it says so once and
    turns itself off.  ``show`` returns False when the user pressed q or Esc."""

    def __init__(self, title: str = "trocarpose track", max_width: int = 1280):
        import cv2

        self.cv2, self.title, self.max_width = cv2, title, max_width
        self.enabled = True
        try:
            cv2.namedWindow(title, cv2.WINDOW_NORMAL)
        except cv2.error:
            self.enabled = False
            tell("trocarpose track: --preview: this OpenCV build has no GUI support "
                 "(opencv-python-headless); write an overlay with --overlay OUT.mp4 instead")

    def show(self, image: np.ndarray) -> bool:
        if not self.enabled:
            return True
        self.cv2.imshow(self.title, image)
        key = self.cv2.waitKey(1) & 0xFF
        return key not in (ord("q"), 27)

    def close(self) -> None:
        if self.enabled:
            try:
                self.cv2.destroyWindow(self.title)
            except self.cv2.error:
                pass
