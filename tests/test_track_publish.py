"""`track --publish`: the end-of-stream message, on a real ZeroMQ PUB socket and a SUB that was
connected before the stream started, however the stream ends (normally, by an exception, by
Ctrl-C, before the first frame, a stalled live camera), and still delivered when the publishing
process exits right after closing the socket."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import pytest

zmq = pytest.importorskip("zmq")

from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera  # noqa: E402
from trocarpose.errors import Terminated, TrocarposeError  # noqa: E402
from trocarpose.track import Tracker  # noqa: E402
from trocarpose.track.publish import ZmqPublisher  # noqa: E402
from trocarpose.track.stream import end_reason, run_stream  # noqa: E402


def subscriber(endpoint: str, **opts):
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for k, v in opts.items():
        sub.setsockopt(getattr(zmq, k), v)
    sub.setsockopt_string(zmq.SUBSCRIBE, "")
    sub.connect(endpoint)
    return sub


def joined(pub: ZmqPublisher):
    """A SUB connected to ``pub`` whose subscription has reached it (the slow joiner: PUB drops
    everything before), probed rather than slept for, and the probes drained."""
    sub = subscriber(pub.endpoint)
    for _ in range(200):
        pub.send('{"probe": true}')
        if sub.poll(20):
            break
    else:
        raise AssertionError("the subscriber never joined")
    while sub.poll(50):
        sub.recv_string()
    return sub


def received(sub, timeout_ms=2000) -> list[dict]:
    """Every message until the end message (or ``timeout_ms`` of silence)."""
    got = []
    while sub.poll(timeout_ms):
        got.append(json.loads(sub.recv_string()))
        if got[-1].get("end"):
            break
    sub.close()
    return got


def frames(n=6):
    return [SimpleNamespace(index=i, timestamp_s=i / 30, image=draw_frame([(60 + 2 * i, 80), (220, 150)]),
                            name=f"f{i}", error=None) for i in range(n)]


def tracker():
    return Tracker(small_camera(), (BlobDetector(), DepthPose()))


def check_end(end: dict, reason: str, n: int, last: int | None):
    # Never mistaken for a frame: no "frame", no "trocars" (a consumer that reads the poses of
    # every message fails on it instead of seeing "no trocars").
    assert set(end) == {"end", "reason", "frames", "errors", "last_frame", "timestamp_s", "wall_time_s", "run_id"}, end
    assert end["end"] is True and end["reason"] == reason and end["frames"] == n
    assert end["last_frame"] == last
    assert end["timestamp_s"] == (None if last is None else pytest.approx(last / 30, abs=1e-6))


def test_a_normal_end_is_the_last_message_on_the_socket():
    pub = ZmqPublisher("tcp://127.0.0.1:*")
    sub = joined(pub)
    out = io.StringIO()
    stats = run_stream(frames(6), tracker(), out, publisher=pub)
    pub.close()  # right after the end message: it must still arrive
    got = received(sub)
    assert [m["frame"] for m in got[:-1]] == list(range(6))
    assert all([t["track_id"] for t in m["trocars"]] == [1, 2] for m in got[:-1])
    check_end(got[-1], "end of input", 6, 5)
    assert got[-1]["errors"] == 0 and stats.frames == 6
    # one run, one id, on the frames and on the end (a restarted tracker's frame 0 differs)
    assert {m["run_id"] for m in got} == {stats.run_id} and re.fullmatch(r"[0-9a-f]{12}", stats.run_id)
    # the JSON-lines output is frames only
    assert [json.loads(s)["frame"] for s in out.getvalue().splitlines()] == list(range(6))


class Boom(RuntimeError):
    pass


@pytest.mark.parametrize("exc, reason", [(Boom("tracker crashed\nsecond line"), "error: Boom: tracker crashed"),
                                         (KeyboardInterrupt(), "interrupted"), (Terminated(), "terminated")])
def test_an_exception_inside_the_loop_still_ends_the_stream(exc, reason):
    tr = tracker()
    real = tr.update

    def update(image, timestamp_s, name=None):  # frames 0-2 tracked, then the loop is broken
        if name == "f3":
            raise exc
        return real(image, timestamp_s, name=name)

    tr.update = update
    pub = ZmqPublisher("tcp://127.0.0.1:*")
    sub = joined(pub)
    try:
        with pytest.raises(type(exc)):  # the error still goes up, after the end was sent
            run_stream(frames(6), tr, None, publisher=pub)
    finally:
        pub.close()
    got = received(sub)
    assert [m["frame"] for m in got[:-1]] == [0, 1, 2]
    check_end(got[-1], reason, 3, 2)


def test_an_error_before_the_first_frame_is_published_too(tmp_path, monkeypatch):
    """Ctrl-C (or a failure) while the models load: the socket is already bound, so a waiting
    subscriber is told rather than left waiting for frames."""
    import cv2

    from trocarpose.track import tracker as tracker_module
    from trocarpose.track.cli import track_video

    d = tmp_path / "frames"
    d.mkdir()
    cv2.imwrite(str(d / "0000.png"), draw_frame([(60, 80)]))

    def slow_interrupted_load(*a, **k):
        time.sleep(0.6)  # the subscriber (connected before the bind) joins meanwhile
        raise KeyboardInterrupt

    monkeypatch.setattr(tracker_module, "Tracker", slow_interrupted_load)
    address = f"ipc://{tmp_path}/pub.ipc"
    sub = subscriber(address)  # ipc: connect before the bind, as a controller started first does
    with pytest.raises(KeyboardInterrupt):
        track_video(str(d), small_camera(), str(tmp_path / "p.jsonl"), models=(BlobDetector(), DepthPose()),
                    publish=address, quiet=True)
    got = received(sub)
    assert len(got) == 1
    check_end(got[0], "interrupted", 0, None)
    assert re.fullmatch(r"[0-9a-f]{12}", got[0]["run_id"])


class Recorder:
    def __init__(self):
        self.lines = []

    def send(self, line):
        self.lines.append(json.loads(line))


def test_end_reasons_of_the_other_ways_to_stop():
    pub = Recorder()
    run_stream(frames(6), tracker(), None, publisher=pub, max_frames=2)
    check_end(pub.lines[-1], "max frames", 2, 1)

    class Preview:  # the user closes the window on the second frame
        def __init__(self):
            self.n = 0

        def show(self, image):
            self.n += 1
            return self.n < 2

    pub = Recorder()
    run_stream(frames(6), tracker(), None, publisher=pub, preview=Preview())
    check_end(pub.lines[-1], "preview closed", 2, 1)
    assert [m.get("frame") for m in pub.lines] == [0, 1, None]

    pub = Recorder()
    run_stream([], tracker(), None, publisher=pub)  # `track` then fails: so does the end message
    check_end(pub.lines[-1], "error: the source gave no frames", 0, None)
    # one line, whatever the exception says
    assert end_reason(ValueError("a\nb")) == "error: ValueError: a" and end_reason(OSError()) == "error: OSError"
    assert len(end_reason(ValueError("x" * 1000))) < 320


def test_a_stalled_live_camera_says_so():
    from test_live_source import Device
    from trocarpose.io import CameraSource

    class Still:
        last_timing = {"detect": 0.0, "pose": 0.0, "track": 0.0, "total": 1.0}

        def update(self, image, timestamp_s, name=None):
            return []

    src = CameraSource("rtsp://example/x", capture=Device(rate=1000.0, block_after=3), stall_s=0.3)
    pub = Recorder()
    try:
        stats = run_stream(src, Still(), None, publisher=pub)
    finally:
        src.close()
    end = pub.lines[-1]
    assert end["reason"] == "source failed: camera rtsp://example/x: no frame for 0.3 s; stream ended"
    assert end["frames"] == stats.frames and end["errors"] == 1 and end["last_frame"] == pub.lines[-2]["frame"]


CHILD = textwrap.dedent("""
    import json, time
    from types import SimpleNamespace
    from trocarpose.track.publish import ZmqPublisher
    from trocarpose.track.stream import run_stream

    pub = ZmqPublisher("tcp://127.0.0.1:*")
    print(pub.endpoint, flush=True)
    time.sleep(0.5)  # the slow joiner: the parent connects meanwhile
    pad = "x" * 100000  # 9 MB in all, more than the kernel buffers hold, fewer lines than the hwm
    for k in range(90):
        pub.send(json.dumps({"frame": k, "trocars": [], "pad": pad}))
    print("ending", flush=True)
    gone = [SimpleNamespace(index=90, timestamp_s=3.0, image=None, name="f90", error="cannot read f90")]
    run_stream(gone, None, None, publisher=pub)
    pub.close()
    # ... and the process exits at once, as `trocarpose track` does
""")


def test_the_end_leaves_before_the_process_exits_behind_a_lagging_subscriber():
    """A subscriber a little behind (its queues full of big lines) when the stream ends and the
    publishing process exits right after closing the socket: ZeroMQ sends from a background
    thread, so what was still queued, the end message included, would die with the process."""
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True)
    try:
        sub = subscriber(child.stdout.readline().strip(), RCVHWM=10, RCVBUF=65536)
        assert child.stdout.readline().strip() == "ending"
        time.sleep(0.1)  # lagging: nothing read until the end has been sent
        got = received(sub, timeout_ms=3000)
        assert child.wait(timeout=10) == 0
    finally:
        if child.poll() is None:
            child.kill()
    assert [m.get("frame") for m in got] == list(range(91)) + [None]
    assert got[-1]["end"] is True and got[-1]["reason"] == "error: no frame could be processed (cannot read f90)"
    assert got[-1]["frames"] == 1 and got[-1]["last_frame"] == 90  # the one line run_stream sent


def test_sigterm_stops_track_like_ctrl_c_and_ends_the_stream(tmp_path):
    """systemd, ROS launch files and `kill` stop a process with SIGTERM: the lines done are kept,
    subscribers get the end message, and the exit status is 143 with one line on stderr."""
    import signal

    import cv2
    import numpy as np

    from trocarpose.camera import Camera, save_camera

    save_camera(Camera.default(320, 240, 300.0), tmp_path / "cam.json")
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(300):
        img = np.full((240, 320, 3), 90 + i % 7, np.uint8)
        img[:, ::2] += 8  # a picture, not a blank frame
        cv2.imwrite(str(d / f"{i:04d}.png"), img)
    address, out = f"ipc://{tmp_path}/pub.ipc", tmp_path / "poses.jsonl"
    sub = subscriber(address)  # before the bind: it joins as soon as the socket is up
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from trocarpose.cli import main; sys.exit(main())",
                             "track", str(d), "--camera", str(tmp_path / "cam.json"), "--out", str(out), "--quiet",
                             "--publish", address], stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(600):  # until a few frames are done
            if out.exists() and len(out.read_text().splitlines()) >= 3:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
    assert proc.returncode == 143 and err.strip().splitlines()[-1] == "trocarpose track: terminated"
    n = len(out.read_text().splitlines())
    assert 3 <= n < 300
    got = received(sub)
    assert got and got[-1]["end"] is True and got[-1]["reason"] == "terminated" and got[-1]["frames"] == n


def test_every_interface_is_refused_by_what_was_bound_not_what_was_typed():
    from trocarpose.errors import TrocarposeError

    for addr in ("tcp://0:*", "tcp://0.0:*", "tcp://000.000.000.000:*", "tcp://*:*"):
        with pytest.raises(TrocarposeError, match="binds to every network interface"):
            ZmqPublisher(addr)
    pub = ZmqPublisher("tcp://0:*", allow_any=True)  # asked for
    assert pub.endpoint.startswith("tcp://0.0.0.0:")
    pub.close(0)


def test_a_failing_out_file_leaves_the_robot_stream_going_and_lines_carry_the_host_time(caplog):
    class Full(io.StringIO):
        name = "poses.jsonl"

        def write(self, s):
            raise OSError(28, "No space left on device")

    class Collect:
        def __init__(self):
            self.lines = []

        def send(self, line):
            self.lines.append(json.loads(line))

    pub = Collect()
    tracker = Tracker(small_camera(), (BlobDetector(), DepthPose()), min_hits=1)
    frames = [SimpleNamespace(index=i, timestamp_s=i / 30, image=draw_frame([(60, 80)]), name=f"f{i}", error=None)
              for i in range(4)]
    t0 = time.time()
    stats = run_stream(frames, tracker, Full(), publisher=pub)
    assert stats.frames == 4 and [m.get("frame") for m in pub.lines] == [0, 1, 2, 3, None]
    assert "--out poses.jsonl: No space left on device; the poses go on over --publish only" in caplog.text
    assert all(t0 - 1 <= m["wall_time_s"] <= time.time() + 1 for m in pub.lines)
    # the frame's read time comes first: the difference is what the pipeline took
    assert all(t0 - 1 <= m["read_wall_time_s"] <= m["wall_time_s"] for m in pub.lines[:-1])
    with pytest.raises(OSError):  # without a publisher the file is the output: its failure ends the run
        run_stream(frames[:1], Tracker(small_camera(), (BlobDetector(), DepthPose())), Full())


def test_run_ids_are_one_per_run_and_can_be_named():
    a, b = Recorder(), Recorder()
    sa = run_stream(frames(3), tracker(), None, publisher=a)
    sb = run_stream(frames(3), tracker(), None, publisher=b, run_id="eye-07_session:2")
    assert {m["run_id"] for m in a.lines} == {sa.run_id}
    assert {m["run_id"] for m in b.lines} == {"eye-07_session:2"} == {sb.run_id}
    assert run_stream(frames(1), tracker(), None).run_id != sa.run_id
    for bad in ("", "two words", "x" * 65, "a/b"):
        with pytest.raises(TrocarposeError, match="--run-id"):
            run_stream(frames(1), tracker(), None, run_id=bad)


def test_a_live_grab_time_is_the_lines_read_time():
    """A frame that waited (a slow pipeline) carries when the camera gave it, not when it was taken."""
    stamped = [SimpleNamespace(index=0, timestamp_s=0.0, image=draw_frame([(60, 80)]), name="f0", error=None,
                               wall_time_s=1000.25)]
    rec = Recorder()
    run_stream(stamped, tracker(), None, publisher=rec)
    assert rec.lines[0]["read_wall_time_s"] == 1000.25 and rec.lines[0]["wall_time_s"] > 1e9
