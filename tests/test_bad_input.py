"""Bad input across the toolkit: each case is a one-line error naming the problem (or, in a
stream, a per-frame status), never a traceback or a silently different result."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from test_track_cli import one_line_error
from trocarpose.cli import main
from trocarpose.errors import TrocarposeError
from trocarpose.io import open_source
from trocarpose.io.images import encoding_problem, read_image_file
from trocarpose.models import default_model_dir


def test_truncated_jpeg_and_png_are_named(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    for ext, why in ((".jpg", "truncated JPEG"), (".png", "truncated PNG")):
        data = cv2.imencode(ext, img)[1].tobytes()
        assert encoding_problem(data) is None and encoding_problem(data + b"\0" * 5) is None
        (tmp_path / f"ok{ext}").write_bytes(data)
        (tmp_path / f"cut{ext}").write_bytes(data[: len(data) // 3])
        ok, none = read_image_file(tmp_path / f"ok{ext}")
        assert none is None and ok.shape == (48, 64, 3)
        img_cut, reason = read_image_file(tmp_path / f"cut{ext}")
        assert img_cut is None and why in reason
    assert read_image_file(tmp_path / "nope.png") == (None, "image not found")
    (tmp_path / "empty.png").write_bytes(b"")
    assert read_image_file(tmp_path / "empty.png")[1] == "empty file"
    # In a stream the cut frame is a per-frame error and the next frame still comes.
    d = tmp_path / "frames"
    d.mkdir()
    shutil.copy(tmp_path / "ok.jpg", d / "0.jpg")
    shutil.copy(tmp_path / "cut.jpg", d / "1.jpg")
    shutil.copy(tmp_path / "ok.jpg", d / "2.jpg")
    frames = list(open_source(str(d)))
    assert frames[1].image is None and "truncated JPEG" in frames[1].error and frames[2].image is not None


def test_frame_rate_and_timestamps_are_checked(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    for fps in (0.0, -5.0, float("nan")):
        with pytest.raises(TrocarposeError, match="fps must be a positive number"):
            open_source(str(d), fps=fps)
    (d / "timestamps.csv").write_text("timestamp_s\n0.0\n0.5\n0.1\n")
    with pytest.raises(TrocarposeError, match=r"timestamps go backwards at 2.png \(0.1 s after 0.5 s\)"):
        open_source(str(d))
    (d / "timestamps.csv").write_text("timestamp_s\n0.0\nnan\n0.1\n")
    with pytest.raises(TrocarposeError, match="timestamp of 1.png is not a number"):
        open_source(str(d))


# The messages name the flag the user typed, not the option's field name.
@pytest.mark.parametrize("opt,needle", [(["--max-age", "-1"], "--max-age must"), (["--min-hits", "0"], "--min-hits >= 1"),
                                        (["--knn", "0"], "--knn: must"), (["--threads", "0"], "--threads: must"),
                                        (["--expected", "0"], "--expected: must"),
                                        (["--prior-sigma", "-1"], "--prior-sigma: must"),
                                        (["--fps", "nan"], "fps must be a positive number")])
def test_bad_tracker_options_fail_before_any_work(tmp_path, capsys, opt, needle):
    from trocarpose.camera import Camera, save_camera

    save_camera(Camera.default(320, 240, 300.0), tmp_path / "cam.json")
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "0.png"), np.zeros((240, 320, 3), np.uint8))
    rc = main(["track", str(tmp_path / "frames"), "--camera", str(tmp_path / "cam.json"),
               "--out", str(tmp_path / "o.jsonl")] + opt)
    one_line_error(capsys, rc, needle)
    assert not (tmp_path / "o.jsonl").exists()


def test_odd_demo_sizes_are_refused(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path / "d"), "--frames", "10", "--width", "321", "--height", "241"])
    one_line_error(capsys, rc, "--width/--height", "even", "321 x 241")
    rc = main(["bench", "--frames", "10", "--width", "0"])
    one_line_error(capsys, rc, "--width/--height", "at least 64")
    assert not (tmp_path / "d").exists()


def test_out_inside_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "x.png").write_bytes(b"a file")
    rc = main(["markers", "simulate", "--out", str(tmp_path / "x.png" / "sim"), "--frames", "2", "--no-progress"])
    err = one_line_error(capsys, rc)
    assert "x.png" in err


def _model_copy(tmp_path, swap: str | None = None, detector_json=None):
    d = tmp_path / "models"
    shutil.copytree(default_model_dir(), d, ignore=shutil.ignore_patterns("*.md", "__init__.py", "__pycache__"))
    if swap == "pose_as_detector":
        shutil.copy(d / "pose.onnx", d / "detector.onnx")
    elif swap == "detector_as_pose":
        shutil.copy(d / "detector.onnx", d / "pose.onnx")
    if detector_json is not None:
        (d / "detector.json").write_text(json.dumps(detector_json))
    return d


def test_swapped_or_garbled_models_are_named(tmp_path):
    from trocarpose.detect import Detector
    from trocarpose.pose import PoseEstimator

    with pytest.raises(TrocarposeError, match="not a detector network"):
        Detector.from_dir(_model_copy(tmp_path / "a", "pose_as_detector"))
    with pytest.raises(TrocarposeError, match="not the pose network"):
        PoseEstimator.from_dir(_model_copy(tmp_path / "b", "detector_as_pose"))
    good = json.loads((default_model_dir() / "detector.json").read_text())
    for cfg, needle in (({}, "missing kind, input_scale"), ([1], "expected a JSON object, got list"),
                        ({**good, "input_scale": "abc"}, "input_scale must be a number > 0, got 'abc'"),
                        ({**good, "stride": 2.5}, "stride must be a whole number"),
                        ({**good, "std": [0.25, 0, 0.25]}, "std must be positive")):
        with pytest.raises(TrocarposeError, match=needle):
            Detector.from_dir(_model_copy(tmp_path / f"c{len(str(cfg))}{needle[:3]}", detector_json=cfg))
    d = _model_copy(tmp_path / "e")
    (d / "pose_codebook.npz").write_bytes(b"junk")
    with pytest.raises(TrocarposeError, match="not a readable codebook"):
        PoseEstimator.from_dir(d)


def test_unreadable_checkpoint_is_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_text("not a checkpoint")
    rc = main(["export", str(run), "--out", str(tmp_path / "m.onnx")])
    one_line_error(capsys, rc, "best.pt", "not a readable PyTorch checkpoint")
    (run / "config.json").write_text(json.dumps({"kind": "detector"}))
    rc = main(["export", str(run), "--checkpoint", str(run / "best.pt"), "--out", str(tmp_path / "m.onnx")])
    one_line_error(capsys, rc, "best.pt", "not a readable PyTorch checkpoint")


def test_marker_signal_options_are_checked():
    from trocarpose.markers.horn import robust_centroids
    from trocarpose.markers.signals import common_grid

    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(TrocarposeError, match="dt must be a positive number"):
            common_grid(0.0, 1.0, dt)
    with pytest.raises(TrocarposeError, match="MAD threshold must be a positive"):
        robust_centroids({1: np.zeros((3, 3))}, 0.0)


def test_eval_ranges(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    rc = main(["eval", str(tmp_path / "ds"), "--out", str(tmp_path / "e"), "--max-images", "0"])
    one_line_error(capsys, rc, "--max-images")
    rc = main(["eval", str(tmp_path / "ds"), "--out", str(tmp_path / "e"), "--min-visib", "5"])
    one_line_error(capsys, rc, "--min-visib")


def test_a_split_folder_given_as_the_dataset_gets_a_hint(tmp_path, capsys):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_detect_data import make_toy_bop

    data = make_toy_bop(tmp_path / "ds", n_images=1, seed=1, split="test")
    rc = main(["eval", str(data / "test"), "--out", str(tmp_path / "e")])
    one_line_error(capsys, rc, "is itself a split", "--split test")
