"""Benchmark plumbing with test-double models: JPEG pool -> decode -> Tracker timing, the JSON
summary contract, axis jitter and memory sampling."""

import cv2
import numpy as np

from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
from trocarpose.track import Tracker
from trocarpose.track.bench import axis_jitter, rss_mb, summarize, time_pipeline


def test_time_pipeline_and_summary_contract():
    pool = [cv2.imencode(".jpg", draw_frame([(60 + 3 * i, 80), (220, 150 - i)]))[1] for i in range(10)]
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()))
    seen = []
    res = time_pipeline(tr, pool, 30, warmup=5, memory=True, quiet=True, on_tracks=lambda i, t: seen.append(len(t)))
    assert set(res["stages"]) == {"decode", "detect", "pose", "track", "total"}
    assert all(len(v) == 25 for v in res["stages"].values())
    assert seen[-1] == 2 and len(res["memory"]) == 1 and res["memory"][0]["frame"] == 30
    s = summarize(res)
    assert set(s) == {"fps", "ms_median", "ms_p99", "stages"}
    assert s["ms_p99"] >= s["ms_median"] > 0 and s["fps"] > 0
    parts = sum(s["stages"][k] for k in ("decode", "detect", "pose", "track"))
    assert parts <= s["stages"]["total"] * 1.5


def test_ctrl_c_ends_the_timing_with_the_frames_done():
    import pytest

    pool = [cv2.imencode(".jpg", draw_frame([(60 + 3 * i, 80)]))[1] for i in range(4)]
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()))

    def ctrl_c_at_20(i, tracks):
        if i == 19:
            raise KeyboardInterrupt

    res = time_pipeline(tr, pool, 100, warmup=5, memory=True, quiet=True, on_tracks=ctrl_c_at_20, keep_on_interrupt=True)
    assert res["interrupted_after"] == 19 and all(len(v) == 14 for v in res["stages"].values())
    assert res["memory"][-1]["frame"] == 19 and summarize(res)["fps"] > 0
    tr.reset()  # a new stream: its timestamps start again at 0
    with pytest.raises(KeyboardInterrupt):  # by default (the jitter passes) Ctrl-C still stops
        time_pipeline(tr, pool, 100, warmup=5, quiet=True, on_tracks=ctrl_c_at_20)


def test_axis_jitter():
    a = np.array([0.0, 0.0, -1.0])
    b = np.array([0.0, np.sin(np.radians(1.0)), -np.cos(np.radians(1.0))])
    j = axis_jitter({1: [(0, a), (1, b), (2, a), (3, b)], 2: [(0, a), (5, b)]})  # the gap 0 -> 5 is skipped
    assert j["n"] == 3 and abs(j["mean_deg"] - 1.0) < 1e-6 and j["std_deg"] < 1e-6
    assert axis_jitter({})["std_deg"] is None


def test_rss():
    cur, peak = rss_mb()
    assert 10 < cur <= peak * 1.01
