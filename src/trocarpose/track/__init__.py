"""Real-time multi-trocar tracking: SORT ids, temporal codebook search, streaming I/O, overlay.

``Tracker(camera, models).update(image, timestamp) -> list[TrocarTrack]``; see
:mod:`trocarpose.track.tracker` for the per-frame steps and the detection policy,
:mod:`trocarpose.track.sort` for the association and id rules, and :mod:`trocarpose.track.stream`
for the JSON-lines format of ``trocarpose track``.
"""

from .kalman_box import KalmanBox, KalmanBoxParams
from .sort import Sort, SortParams, SortTrack
from .stream import StreamStats, run_stream
from .tracker import STATUSES, Tracker, TrackerOptions, TrocarTrack

__all__ = ["KalmanBox", "KalmanBoxParams", "Sort", "SortParams", "SortTrack", "STATUSES", "StreamStats", "Tracker",
           "TrackerOptions", "TrocarTrack", "run_stream"]
