"""Marker-based trocar localisation: ArUco markers beside the trocar seen by a camera on the
instrument, Horn registration to an EM tracker, signal processing and error tables."""

from .detect import ArucoMarkerDetector, MarkerDetection
from .horn import Registration, horn_absolute_orientation, mad_inliers, register_fiducials
from .kalman import ConstantVelocityKalman
from .layout import MarkerLayout, MarkerSpec, load_layout, save_layout
from .metrics import error_table, format_table
from .pose import MarkerPoseEstimator, TrocarMeasurement
from .signals import (TimeSeries, estimate_clock_drift, estimate_clock_offset, read_timeseries, savgol, synchronise,
                      write_timeseries)
from .track import MarkerTrocarTracker

__all__ = [
    "ArucoMarkerDetector", "MarkerDetection", "Registration", "horn_absolute_orientation", "mad_inliers",
    "register_fiducials", "ConstantVelocityKalman", "MarkerLayout", "MarkerSpec", "load_layout", "save_layout",
    "error_table", "format_table", "MarkerPoseEstimator", "TrocarMeasurement", "TimeSeries",
    "estimate_clock_drift", "estimate_clock_offset", "read_timeseries", "savgol", "synchronise", "write_timeseries",
    "MarkerTrocarTracker",
]
