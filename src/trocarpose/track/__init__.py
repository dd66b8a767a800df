"""Real-time multi-trocar tracking: SORT ids, temporal codebook search, streaming I/O, overlay.

``Tracker(camera, models).update(image, timestamp) -> list[TrocarTrack]``; see
:mod:`trocarpose.track.tracker` for the per-frame steps and the detection policy,
:mod:`trocarpose.track.sort` for the association and id rules, and :mod:`trocarpose.track.stream`
for the JSON-lines format of ``trocarpose track``; :class:`TrocarTrackerSource` reads a camera or
a recording like a scikit-surgery tracker (``start_tracking``, ``get_frame``).
"""

from .kalman_box import KalmanBox, KalmanBoxParams
from .sort import Sort, SortParams, SortTrack
from .sks import TrocarTrackerSource
from .stream import StreamStats, run_stream
from .tracker import STATUSES, Tracker, TrackerOptions, TrocarTrack

__all__ = ["KalmanBox", "KalmanBoxParams", "Sort", "SortParams", "SortTrack", "STATUSES", "StreamStats", "Tracker",
           "TrackerOptions", "TrocarTrack", "TrocarTrackerSource", "run_stream"]
