"""Live sources (camera index, /dev/video*, stream URLs): newest-frame delivery, every-frame mode,
a camera that goes away or stalls, the size the device agrees to.

The device is a stand-in with cv2.VideoCapture's interface (no camera on a CI machine); what is
tested is CameraSource's own grabbing, dropping and ending."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from trocarpose.errors import TrocarposeError
from trocarpose.io import CameraSource, open_source
from trocarpose.io.frames import FrameClock, is_live_spec


class Device:
    """A camera at ``rate`` Hz whose frames carry their number in pixel (0, 0)-(0, 1)."""

    def __init__(self, rate=200.0, size=(64, 48), accept_size=True, fail_after=None, block_after=None,
                 clock_ms=None):
        self.period = 1.0 / rate
        self.clock_ms = clock_ms  # the driver's time of frame n [ms], like V4L2's buffer time
        self.size = size
        self.accept_size = accept_size
        self.fail_after = fail_after
        self.block_after = block_after
        self.count = 0
        self.lock = threading.Lock()
        self.released = False

    def isOpened(self):
        return True

    def release(self):
        self.released = True

    def set(self, prop, value):
        if self.accept_size and prop == cv2.CAP_PROP_FRAME_WIDTH:
            self.size = (int(value), self.size[1])
        if self.accept_size and prop == cv2.CAP_PROP_FRAME_HEIGHT:
            self.size = (self.size[0], int(value))
        return self.accept_size

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 0.0 if self.clock_ms is None else self.clock_ms(self.count - 1)
        return {cv2.CAP_PROP_FRAME_WIDTH: self.size[0], cv2.CAP_PROP_FRAME_HEIGHT: self.size[1],
                cv2.CAP_PROP_FPS: 1.0 / self.period}.get(prop, 0.0)

    def read(self):
        if self.block_after is not None and self.count >= self.block_after:
            time.sleep(1.0)
            return False, None
        time.sleep(self.period)
        with self.lock:
            n = self.count
            self.count += 1
        if self.fail_after is not None and n >= self.fail_after:
            return False, None
        img = np.zeros((self.size[1], self.size[0], 3), np.uint8)
        img[0, 0, 0], img[0, 1, 0] = n % 256, n // 256
        return True, img


def number(frame) -> int:
    return int(frame.image[0, 0, 0]) + 256 * int(frame.image[0, 1, 0])


def test_newest_frame_keeps_the_stream_current():
    dev = Device(rate=200.0)
    src = CameraSource(0, capture=dev)
    got, lag = [], []
    with src:
        for fr in src:
            lag.append(dev.count - 1 - fr.index)  # frames grabbed since this one
            time.sleep(0.03)  # a pipeline six times slower than the camera
            got.append(fr)
            if len(got) == 12:
                break
    idx = [f.index for f in got]
    assert all(f.ok and number(f) == f.index for f in got)  # the index is the device's frame number
    assert idx == sorted(set(idx)) and idx[-1] - idx[0] > 2 * len(idx)  # frames were skipped, in order
    assert src.dropped > 0
    assert np.median(lag) <= 2  # it works on the newest frame, not on a queue
    ts = [f.timestamp_s for f in got]
    assert ts[0] >= 0 and np.all(np.diff(ts) > 0)
    assert not src._thread.is_alive() and dev.released  # the grabber stopped before the device was released


def test_every_frame_mode_loses_nothing():
    dev = Device(rate=500.0)
    src = CameraSource("/dev/video7", capture=dev, latest=False)
    got = []
    for fr in src:
        time.sleep(0.005)
        got.append(fr)
        if len(got) == 20:
            break
    src.close()
    assert [f.index for f in got] == list(range(20))
    assert [number(f) for f in got] == list(range(20)) and src.dropped == 0
    # each frame says when the driver gave it, on the host's Unix clock (its line's "read_wall_time_s")
    walls = [f.wall_time_s for f in got]
    assert all(b > a for a, b in zip(walls, walls[1:])) and abs(walls[-1] - time.time()) < 5


def test_frame_times_are_the_drivers_when_it_has_them():
    # Frames that waited in the driver's buffer were taken 10 ms apart, though read 25 ms apart.
    boot = 7.0e6  # V4L2 buffer times are on the monotonic clock since boot
    src = CameraSource(0, capture=Device(rate=1000.0, clock_ms=lambda n: boot + 10.0 * n), latest=False)
    ts = []
    for fr in src:
        ts.append(fr.timestamp_s)
        time.sleep(0.025)
        if len(ts) == 6:
            break
    src.close()
    assert np.allclose(ts, 0.01 * np.arange(6), atol=1e-9)


def test_frame_clock_falls_back_to_the_host_clock():
    clock = FrameClock()
    # A backend that reports 0 for the first frame and an absolute time after it.
    assert clock(0.0, 100.0) == 0.0
    assert clock(5.0e6, 100.04) == pytest.approx(0.04) and not clock.device
    assert clock(5.0e6 + 33.0, 100.07) == pytest.approx(0.07)
    # A failed grab between device times keeps the device's timeline.
    clock = FrameClock()
    assert clock(1000.0, 5.0) == 0.0
    assert clock(None, 5.05) == pytest.approx(0.05)
    assert clock(1100.0, 5.11) == pytest.approx(0.1) and clock.device
    # Times that stop advancing (a stream restarted) hand over to the host clock, still advancing.
    assert clock(1100.0, 5.2) == pytest.approx(0.19) and not clock.device


def test_a_camera_clock_that_drifts_keeps_its_own_times_for_hours():
    """A camera crystal 100 ppm fast is 1 s ahead of the host after 2.8 hours: still a camera's
    clock (its frames stay evenly spaced), where a stream served twice as fast is not."""
    clock = FrameClock()
    period, n = 1 / 30, int(6 * 3600 * 30)  # six hours at 30 frames/s
    k = np.arange(0, n, 997)  # every 997th frame, as a long run would deliver them
    host = 50.0 + k * period + 0.004 * np.sin(k)  # the host sees each frame a few ms late, unevenly
    ts = [clock(1000.0 * k_ * period * (1 + 1e-4), h) for k_, h in zip(k, host)]
    assert clock.device and ts[-1] == pytest.approx(k[-1] * period * (1 + 1e-4))
    fast = FrameClock()
    assert fast(0.0, 10.0) == 0.0
    for j in range(1, 200):
        fast(1000.0 * j * period * 2, 10.0 + j * period)
    assert not fast.device


@pytest.mark.parametrize("latest", [True, False])
def test_a_camera_that_goes_away_ends_the_stream_with_a_status(latest):
    src = CameraSource(3, capture=Device(rate=1000.0, fail_after=5), latest=latest, max_failures=4)
    frames = list(src)
    src.close()
    assert frames[0].ok and not frames[-1].ok
    assert "4 grabs failed in a row; stream ended" in frames[-1].error
    assert all(f.error == "camera 3: grab failed" for f in frames[:-1] if not f.ok)
    if not latest:  # the run of failed grabs is said once, then its end
        assert [f.ok for f in frames] == [True] * 5 + [False] * 2
        assert [f.index for f in frames] == [0, 1, 2, 3, 4, 5, 9]


def test_a_stalled_stream_ends_with_a_status():
    src = CameraSource("rtsp://example/x", capture=Device(rate=1000.0, block_after=3), stall_s=0.3)
    t0 = time.monotonic()
    frames = list(src)
    assert time.monotonic() - t0 < 3.0
    assert frames[-1].error == "camera rtsp://example/x: no frame for 0.3 s; stream ended"
    assert frames[-1].index == frames[-2].index + 1 and frames[0].ok
    src.close()


def test_the_size_is_asked_for_and_what_the_device_agreed_to_is_reported():
    assert CameraSource(0, size=(320, 240), capture=Device()).frame_size == (320, 240)
    assert CameraSource(0, size=(320, 240), capture=Device(accept_size=False)).frame_size == (64, 48)


def test_live_specs_and_devices_that_cannot_open(tmp_path, monkeypatch):
    assert is_live_spec("0") and is_live_spec("/dev/video2") and is_live_spec("rtsp://10.0.0.2:554/stream")
    assert is_live_spec("HTTP://cam.local/mjpg") and not is_live_spec("videos/run.mp4")
    with pytest.raises(TrocarposeError, match=r"^/dev/video99: cannot open$"):
        open_source("/dev/video99")
    with pytest.raises(TrocarposeError, match=r"^rtsp://127.0.0.1:1/x: cannot open$"):
        open_source("rtsp://127.0.0.1:1/x")
    # A folder that happens to be called "0" is still a folder.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "0").mkdir()
    cv2.imwrite(str(tmp_path / "0" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    assert type(open_source("0")).__name__ == "ImageFolderSource"


def test_run_stream_reports_the_frames_it_skipped():
    from trocarpose.track.stream import run_stream

    class Still:  # a tracker that takes as long as a real one and finds nothing
        last_timing = {"detect": 0.0, "pose": 0.0, "track": 0.0, "total": 25.0}

        def update(self, image, timestamp, name=None):
            time.sleep(0.025)
            return []

    src = CameraSource(0, capture=Device(rate=400.0))
    lines = []

    class Out:
        def write(self, s):
            lines.append(s)

        def flush(self):
            pass

    stats = run_stream(src, Still(), Out(), max_frames=8)
    src.close()
    assert stats.frames == 8 and stats.dropped > 0
    assert "live frames skipped to keep up (--every-frame keeps them)" in stats.summary()
