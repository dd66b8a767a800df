"""`trocarpose listen`: the subscriber's side of `track --publish`, over a real ZeroMQ socket."""

from __future__ import annotations

import io
import json
import threading

import pytest

zmq = pytest.importorskip("zmq")

from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera  # noqa: E402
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
    assert st.runs == ["a", "b"] and st.missed == 3 and not st.ok()  # b sent 4, 1 came
    assert "from 2 runs (a, b: the tracker restarted)" in st.summary() and "3 of them not received" in st.summary()
    assert first.run_id == "first"


def test_silence_and_bad_input(tmp_path, capsys):
    # nobody publishing: --timeout stops it, status 1, and the summary says why
    rc = main(["listen", f"ipc://{tmp_path}/none.ipc", "--timeout", "0.5", "--out", str(tmp_path / "o.jsonl")])
    assert rc == 1 and "no end message (nothing for 0.5 s)" in capsys.readouterr().err
    assert (tmp_path / "o.jsonl").read_text() == ""
    for argv, what in ((["listen", "nonsense://x"], "cannot connect"), (["listen", "--timeout", "-1"], "--timeout"),
                       (["listen", "--max-frames", "0"], "--max-frames")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert what in err and len(err.splitlines()) == 1, err
    # a publisher of something else: named, not a traceback
    address = f"ipc://{tmp_path}/other.ipc"
    pub = ZmqPublisher(address)
    th, got, box = listening(address, pub)
    pub.send("hello")
    th.join(5)
    pub.close()
    assert isinstance(box["error"], TrocarposeError) and "not JSON" in str(box["error"])
