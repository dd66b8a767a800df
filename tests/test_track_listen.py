"""`trocarpose listen`: the subscriber's side of `track --publish`, over a real ZeroMQ socket."""

from __future__ import annotations

import io
import json
import threading

import pytest

zmq = pytest.importorskip("zmq")

from test_track_doubles import BlobDetector, DepthPose, small_camera  # noqa: E402
from test_track_publish import frames  # noqa: E402
from trocarpose.cli import main  # noqa: E402
from trocarpose.errors import TrocarposeError  # noqa: E402
from trocarpose.track import Tracker  # noqa: E402
from trocarpose.track.listen import listen  # noqa: E402
from trocarpose.track.publish import ZmqPublisher  # noqa: E402
from trocarpose.track.stream import run_stream  # noqa: E402


def listening(address: str, pub: ZmqPublisher, **kw):
    """A listen() in a thread, joined to ``pub`` (probed: the slow joiner drops what comes before)."""
    got, heard, box = io.StringIO(), threading.Event(), {}

    def run():
        try:
            box["stats"] = listen(address, got, on_message=lambda m: heard.set(), **kw)
        except Exception as exc:  # the test reads it
            box["error"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    for _ in range(200):
        pub.send('{"probe": true}')
        if heard.wait(0.02):
            break
    else:
        raise AssertionError("the listener never joined")
    return th, got, box


def tracker():
    return Tracker(small_camera(), (BlobDetector(), DepthPose()))


def test_a_run_arrives_whole_with_its_ages_and_end(tmp_path):
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    sent = run_stream(frames(6), tracker(), None, publisher=pub)
    pub.close()
    th.join(5)
    st = box["stats"]
    assert st.frames == 6 and st.missed == 0 and st.ok() and st.other >= 1  # the probes: not frame lines
    assert st.runs == [sent.run_id] and st.end["reason"] == "end of input"
    lines = [json.loads(s) for s in got.getvalue().splitlines()]
    assert [x["frame"] for x in lines] == list(range(6))  # the format of `track --out`
    assert len(st.age_ms) == 6 and all(0 <= a < 5000 for a in st.age_ms)
    assert "6 frame lines (0 with errors) from run" in st.summary() and "end: end of input, 6" in st.summary()


def test_a_restarted_tracker_and_lost_lines_are_said(tmp_path):
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    first = run_stream(frames(3), tracker(), None, publisher=pub, run_id="first")
    # the end of the first run ends listening: a second listener sees the restart within one run
    th.join(5)
    assert box["stats"].runs == ["first"] and box["stats"].ok()
    th, got, box = listening(address, pub)
    for line in ('{"frame": 0, "run_id": "a", "trocars": []}', '{"frame": 1, "run_id": "a", "trocars": []}',
                 '{"frame": 0, "run_id": "b", "trocars": []}',
                 '{"end": true, "reason": "end of input", "frames": 4, "run_id": "b"}'):
        pub.send(line)
    th.join(5)
    pub.close()
    st = box["stats"]
    assert st.runs == ["a", "b"] and st.missed == 3 and not st.ok()  # b sent 4, 1 came; a never ended
    assert "from 2 runs (a, b: the tracker restarted 1 time without an end message" in st.summary()
    assert "3 of them not received" in st.summary()
    assert first.run_id == "first"


def test_a_restart_under_the_same_run_id_is_seen_by_its_frame_numbers(tmp_path):
    """`--run-id exp1` restarted after a crash: the frame numbers start again, and only the lines
    of the run that ended count against its end's "frames"."""
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    for i in list(range(5)) + list(range(3)):
        pub.send(json.dumps({"frame": i, "run_id": "exp1", "trocars": []}))
    pub.send(json.dumps({"end": True, "reason": "end of input", "frames": 4, "run_id": "exp1"}))
    th.join(5)
    pub.close()
    st = box["stats"]
    assert st.frames == 8 and st.restarts == 1 and st.missed == 1 and not st.ok()


@pytest.mark.parametrize("payload, what", [(b"\xff\xfe\x00", "not JSON"), (b'[1, 2]', "not a JSON object")])
def test_odd_publishers_get_one_line(tmp_path, payload, what):
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    pub._sock.send(payload)
    th.join(5)
    pub.close()
    assert isinstance(box.get("error"), TrocarposeError) and what in str(box["error"])


def test_a_run_id_of_another_type_is_shown_not_a_crash(tmp_path):
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    pub.send('{"frame": 0, "run_id": ["a"], "trocars": []}')
    pub.send('{"frame": 1, "run_id": 7, "trocars": []}')
    pub.send('{"end": true, "reason": "end of input", "frames": 1, "run_id": 7}')
    th.join(5)
    pub.close()
    assert box["stats"].runs == ["['a']", "7"] and "7" in box["stats"].summary()


def test_silence_and_bad_input(tmp_path, capsys):
    # nobody publishing: --timeout stops it, status 1, and the summary says why
    rc = main(["listen", f"ipc://{tmp_path}/none.ipc", "--timeout", "0.5", "--out", str(tmp_path / "o.jsonl")])
    assert rc == 1 and "no end message (nothing for 0.5 s)" in capsys.readouterr().err
    assert (tmp_path / "o.jsonl").read_text() == ""
    for argv, what in ((["listen", "nonsense://x"], "expected tcp://HOST:PORT"), (["listen", "--timeout", "-1"], "--timeout"),
                       (["listen", "--max-frames", "0"], "--max-frames"),
                       (["listen", "tcp://127.0.0.1:99999"], "not in 1-65535"),
                       (["listen", "tcp://nohost.invalid:5555"], "cannot be resolved"),
                       (["listen", "tcp://0.0.0.0:5555"], "every interface")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert what in err and len(err.splitlines()) == 1, err
    # a refused address leaves the --out file as it was
    keep = tmp_path / "keep.jsonl"
    keep.write_text('{"frame": 0}\n')
    assert main(["listen", "bogus", "--out", str(keep)]) == 2 and keep.read_text() == '{"frame": 0}\n'
    capsys.readouterr()
    # a publisher of something else: named, not a traceback
    address = f"ipc://{tmp_path}/other.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    pub.send("hello")
    th.join(5)
    pub.close()
    assert isinstance(box["error"], TrocarposeError) and "not JSON" in str(box["error"])


def test_listen_into_a_closed_pipe_stops_quietly(tmp_path):
    """`trocarpose listen | head -1`: as `track --out - | head`, status 0 and no "Broken pipe"."""
    import os
    import shlex
    import subprocess
    import sys
    import time

    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    code = "import sys; from trocarpose.cli import main; sys.exit(main(sys.argv[1:]))"
    cmd = f"set -o pipefail; {shlex.quote(sys.executable)} -c {shlex.quote(code)} listen {address} --timeout 20 | head -1"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen(["bash", "-c", cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    k, t0 = 0, time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < 30:  # until the listener has joined and stopped
        pub.send(json.dumps({"frame": k, "run_id": "r", "trocars": []}))
        k += 1
        time.sleep(0.01)
    out, err = proc.communicate(timeout=10)
    pub.close()
    assert proc.returncode == 0 and "Broken pipe" not in err.decode() and "Traceback" not in err.decode(), err
    assert json.loads(out.decode().splitlines()[0])["run_id"] == "r"


def test_a_publisher_without_run_ids_restarting_is_seen(tmp_path):
    address = f"ipc://{tmp_path}/p.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    for i in list(range(3)) + list(range(3)):
        pub.send(json.dumps({"frame": i, "trocars": []}))
    pub.send(json.dumps({"end": True, "reason": "end of input", "frames": 3}))
    th.join(5)
    pub.close()
    st = box["stats"]
    assert st.runs == ["?", "?"] and st.restarts == 1 and st.missed == 0 and not st.ok()
