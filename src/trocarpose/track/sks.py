"""A scikit-surgery-style tracker over a camera or a recording: ``start_tracking()``,
``get_frame()``, ``stop_tracking()``, ``close()``, ``get_tool_descriptions()``.

``get_frame()`` returns what scikit-surgery's trackers (``SKSBaseTracker``, e.g.
scikit-surgerynditracker) return, one entry per trocar in view: ``(port_handles, time_stamps,
frame_numbers, tracking, tracking_quality)``, where a port handle is the trocar's track id, the
time stamp the frame's time [s], the tracking a 4x4 T_cam_trocar (model to camera, mm; BOP's
R_m2c and t_m2c: :meth:`~trocarpose.types.TrocarPose.to_T`, with a conventional roll about the
trocar's unobservable symmetry axis that turns smoothly with it, or an so3 model's whole rotation) and the quality its score
in [0, 1].  So a pipeline written for an optical or EM tracker can read
trocars the same way.  ``last_tracks`` holds the frame's full :class:`TrocarTrack` results
(status, uncertainties), ``last_error`` why the last frame gave nothing, if it failed, and
``last_frame`` its (frame number, time [s]) even when it gave nothing.  Time stamps are the
source's by default (a recording's own times; a live camera's: seconds since its first frame);
``time_stamps="host"`` gives the host's Unix time when the frame was got instead (a live camera:
its grab), as scikit-surgery's trackers stamp theirs with ``time.time()``, so that trocars and
another tracker's tools read in one loop share a clock.  ``last_wall_time_s`` holds that host time
for the last frame either way.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import TrocarposeError
from .tracker import Tracker, TrocarTrack


class TrocarTrackerSource:
    """The trocars of a frame source, tracked, read like a scikit-surgery tracker.

    source: what ``trocarpose track`` takes (an image folder, a video file, a camera index (int or
    str) or device, a stream URL, ``BAG:TOPIC``) or an already opened :class:`~trocarpose.io.frames.FrameSource`;
    camera: its calibration; models and options: as for :class:`Tracker`.  ``fps``: frame rate
    of a folder without timestamps.csv, or the video's (overriding its container's timing).
    ``time_stamps``: ``"source"`` (the frame's time in the source) or ``"host"`` (Unix time).
    """

    def __init__(self, source, camera: Camera, models=None, fps: float | None = None, time_stamps: str = "source",
                 **options):
        if time_stamps not in ("source", "host"):
            raise TrocarposeError(f"time_stamps: 'source' or 'host', got {time_stamps!r}")
        if options.get("channel_order", "bgr") != "bgr":  # it reads its frames itself, as BGR
            raise TrocarposeError(f"channel_order {options['channel_order']!r}: TrocarTrackerSource reads its frames "
                                  "itself, in OpenCV's BGR order; channel_order is for Tracker.update's own frames")
        self.tracker = Tracker(camera, models, **options)  # checks the camera and the options first
        self.time_stamps = time_stamps
        self.last_wall_time_s: float | None = None
        self._spec, self._fps = source, fps
        self._source = None
        self._frames = None
        self._used = False
        self.last_tracks: list[TrocarTrack] = []
        self.last_error: str | None = None
        # (frame number, time [s]) of the last frame get_frame read: a frame with no trocar in view
        # (or one that failed) returns empty lists, and a controller still learns which frame that was
        self.last_frame: tuple[int, float] | None = None

    # -- scikit-surgery's tracker interface ----------------------------------------------
    def start_tracking(self) -> None:
        """Open the source (a second call while tracking does nothing).  A source given by its
        path or spec starts again from its beginning after :meth:`stop_tracking`; an opened
        FrameSource object can be tracked once."""
        if self._frames is not None:
            return
        if isinstance(self._spec, (str, Path, int)) and not isinstance(self._spec, bool):
            from ..io.frames import open_camera_source

            # the camera file's size asked of a live camera, and a video of another size refused now
            self._source = open_camera_source(self._spec, self.tracker.camera, fps=self._fps)
        elif self._used:
            raise TrocarposeError("start_tracking: this source was given as an opened FrameSource, which can be "
                                  "read once; give its path (or a camera index) to track it again")
        else:
            self._source = self._spec
        self._used = True
        self._frames = iter(self._source)
        # a restart must not hand the ids of the trocars before it to others: a controller keyed
        # on port handles would take a new trocar for one it knew
        self.tracker.reset(keep_ids=True)

    def stop_tracking(self) -> None:
        """Close the source (an opened FrameSource given to the constructor too); ``start_tracking``
        opens a path or spec again from its start (a new video)."""
        self._frames = None
        if self._source is not None:
            self._source.close()
        self._source = None

    def close(self) -> None:
        self.stop_tracking()

    def get_tool_descriptions(self) -> list[str]:
        """One description per port handle of the last frame."""
        return [f"trocar {t.track_id}" for t in self.last_tracks]

    def get_frame(self) -> tuple[list[int], list[float], list[int], list[np.ndarray], list[float]]:
        """The next frame's trocars: (port_handles, time_stamps, frame_numbers, tracking,
        tracking_quality), lists of equal length, empty when none is in view or the frame could
        not be used (``last_error`` says why; the tracker goes on with the next frame).  Raises
        TrocarposeError before ``start_tracking`` and once the source has no more frames."""
        if self._frames is None:
            raise TrocarposeError("get_frame: call start_tracking() first")
        fr = next(self._frames, None)
        if fr is None:
            raise TrocarposeError(f"get_frame: {self._spec}: no more frames")
        self.last_tracks, self.last_error = [], None
        self.last_frame = (int(fr.index), float(fr.timestamp_s))
        wall = getattr(fr, "wall_time_s", None)
        self.last_wall_time_s = time.time() if wall is None else float(wall)
        if fr.image is None:
            self.last_error = fr.error or f"{fr.name}: cannot read frame"
        else:
            try:
                self.last_tracks = self.tracker.update(fr.image, fr.timestamp_s, name=fr.name)
            except TrocarposeError as exc:
                self.last_error = str(exc)
            else:
                self.last_error = self.tracker.last_pose_error
        n = len(self.last_tracks)
        stamp = self.last_wall_time_s if self.time_stamps == "host" else float(fr.timestamp_s)
        return ([int(t.track_id) for t in self.last_tracks], [stamp] * n, [int(fr.index)] * n,
                [t.to_T() for t in self.last_tracks], [float(t.score) for t in self.last_tracks])

    def __enter__(self) -> "TrocarTrackerSource":
        self.start_tracking()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
