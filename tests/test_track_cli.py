"""`trocarpose track` error paths through trocarpose.cli.main, and the streaming code path
(track_video: image folder -> JSON lines + overlay + ZeroMQ) with test-double models."""

import json

import cv2
import numpy as np
import pytest

from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
from trocarpose.camera import save_camera
from trocarpose.cli import main
from trocarpose.errors import TrocarposeError
from trocarpose.track import Tracker
from trocarpose.track.cli import track_video
from trocarpose.track.publish import ZmqPublisher, check_address


@pytest.fixture
def cam_file(tmp_path):
    p = tmp_path / "cam.json"
    save_camera(small_camera(), p)
    return p


def frames_dir(tmp_path, n=8, corrupt=(3,), wrong=(5,)):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(n):
        p = d / f"{i:04d}.png"
        if i in corrupt:
            p.write_bytes(b"not a png at all")
        elif i in wrong:
            cv2.imwrite(str(p), np.zeros((120, 160, 3), np.uint8))
        else:
            cv2.imwrite(str(p), draw_frame([(60 + 2 * i, 80), (220, 150)]))
    return d


def one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], err
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


def test_missing_camera(tmp_path, capsys):
    d = frames_dir(tmp_path)
    rc = main(["track", str(d), "--camera", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o.jsonl")])
    one_line_error(capsys, rc, "nope.yaml", "camera file not found")


def test_wrong_camera_file(tmp_path, capsys):
    d = frames_dir(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": [[1, 0], [0, 1]], "width": 320}')
    rc = main(["track", str(d), "--camera", str(bad), "--out", str(tmp_path / "o.jsonl")])
    one_line_error(capsys, rc, "bad.json")


def test_empty_folder_and_missing_source(tmp_path, cam_file, capsys):
    (tmp_path / "empty").mkdir()
    rc = main(["track", str(tmp_path / "empty"), "--camera", str(cam_file), "--out", str(tmp_path / "o.jsonl")])
    one_line_error(capsys, rc, "no images found")
    rc = main(["track", str(tmp_path / "missing.mp4"), "--camera", str(cam_file), "--out", str(tmp_path / "o.jsonl")])
    one_line_error(capsys, rc, "missing.mp4")


def test_missing_models(tmp_path, cam_file, capsys):
    d = frames_dir(tmp_path)
    (tmp_path / "nomodels").mkdir()
    for cmd in (["track", str(d), "--camera", str(cam_file), "--out", str(tmp_path / "o.jsonl")],
                ["demo", "--out", str(tmp_path / "demo")], ["bench"]):
        rc = main(cmd + ["--models", str(tmp_path / "nomodels")])
        one_line_error(capsys, rc, "detector.onnx", "not found")
    assert not (tmp_path / "demo").exists()  # refused before rendering anything


def test_publish_to_every_interface_is_refused(tmp_path, cam_file, capsys):
    d = frames_dir(tmp_path)
    rc = main(["track", str(d), "--camera", str(cam_file), "--out", str(tmp_path / "o.jsonl"),
               "--publish", "tcp://0.0.0.0:5555"])
    one_line_error(capsys, rc, "--publish-any")
    assert check_address("tcp://*:6000", allow_any=True) == "tcp://*:6000"
    rc = main(["track", str(d), "--camera", str(cam_file), "--out", str(tmp_path / "o.jsonl"), "--run-id", "my run"])
    one_line_error(capsys, rc, "--run-id 'my run'")
    assert not (tmp_path / "o.jsonl").exists()  # refused before anything was written
    for bad in ("udp://1.2.3.4:5", "tcp://localhost", "tcp://[::]:5555"):
        with pytest.raises(TrocarposeError):
            check_address(bad)


def test_stream_of_an_image_folder_with_bad_frames(tmp_path):
    d = frames_dir(tmp_path)
    tracker = Tracker(small_camera(), (BlobDetector(), DepthPose()))
    out = tmp_path / "poses.jsonl"
    stats = track_video(str(d), small_camera(), str(out), tracker=tracker, overlay=str(tmp_path / "ov"), quiet=True)
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert [x["frame"] for x in lines] == list(range(8)) and stats.errors == 2
    assert "0003.png" in lines[3]["error"]
    assert "160x120" in lines[5]["error"] and "320x240" in lines[5]["error"]
    ok = [x for x in lines if "error" not in x]
    assert all(set(x) == {"frame", "timestamp_s", "trocars", "ms", "image", "wall_time_s", "read_wall_time_s", "run_id"} for x in ok)
    assert [x["image"] for x in lines] == sorted(p.name for p in d.iterdir() if p.suffix == ".png")  # the file of each line
    assert all([t["track_id"] for t in x["trocars"]] == [1, 2] for x in ok)
    assert lines[1]["timestamp_s"] == pytest.approx(1 / 30, abs=1e-6)
    # overlay: one PNG per frame, with the tracks drawn where the trocars are
    pngs = sorted((tmp_path / "ov").glob("*.png"))
    assert len(pngs) == 8
    ov = cv2.imread(str(pngs[0]))
    assert ov.shape == (240, 320, 3)
    assert np.abs(ov.astype(int) - draw_frame([(60, 80), (220, 150)]).astype(int)).sum() > 1000


def test_zmq_publisher_roundtrip_and_what_it_queued_before_closing():
    import zmq

    pub = ZmqPublisher("tcp://127.0.0.1:*")
    assert pub.endpoint.startswith("tcp://127.0.0.1:")
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt_string(zmq.SUBSCRIBE, "")
    sub.connect(pub.endpoint)
    got = None
    for k in range(100):  # PUB drops until the subscription has propagated
        pub.send(json.dumps({"probe": k}))
        if sub.poll(20):
            got = json.loads(sub.recv_string())
            break
    assert got is not None and "probe" in got
    # the frames queued just before close still arrive (the socket lingers)
    for k in range(50):
        pub.send(json.dumps({"frame": k}))
    pub.close()
    frames = []
    while sub.poll(500):
        m = json.loads(sub.recv_string())
        if "frame" in m:
            frames.append(m["frame"])
    sub.close()
    assert frames == list(range(50))


def test_preview_without_gui_says_so_and_goes_on(tmp_path, caplog):
    d = frames_dir(tmp_path, n=3, corrupt=(), wrong=())
    tracker = Tracker(small_camera(), (BlobDetector(), DepthPose()))
    stats = track_video(str(d), small_camera(), str(tmp_path / "p.jsonl"), tracker=tracker, preview=True, quiet=True)
    assert stats.frames == 3
    try:
        cv2.namedWindow("probe")
        cv2.destroyWindow("probe")
    except cv2.error:  # opencv-python-headless: the user is told once, the stream is not stopped
        assert caplog.text.count("no GUI support") == 1  # a library call: the logger's (a command prints it)


def test_video_of_the_wrong_size_and_unknown_overlay_type_fail_at_once(tmp_path, cam_file, capsys):
    video = tmp_path / "small.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (160, 120))
    for _ in range(3):
        w.write(np.zeros((120, 160, 3), np.uint8))
    w.release()
    out = tmp_path / "o.jsonl"
    rc = main(["track", str(video), "--camera", str(cam_file), "--out", str(out)])
    one_line_error(capsys, rc, "160x120", "320x240")
    assert not out.exists()  # refused before the first frame
    d = frames_dir(tmp_path)
    rc = main(["track", str(d), "--camera", str(cam_file), "--out", str(out), "--overlay", str(tmp_path / "ov.gif")])
    one_line_error(capsys, rc, "ov.gif", ".mp4")
    assert not (tmp_path / "ov.gif").exists()
