"""Bad input across the toolkit: each case is a one-line error naming the problem (or, in a
stream, a per-frame status), never a traceback or a silently different result."""

from __future__ import annotations

import json
import re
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


def test_multi_frame_files_are_refused_not_cut_to_their_first_frame(tmp_path):
    imgs = [np.full((20, 30, 3), 80 * i, np.uint8) for i in range(3)]
    for ext in (".gif", ".tiff", ".png", ".webp"):
        assert cv2.imwritemulti(str(tmp_path / f"anim{ext}"), imgs)
        img, reason = read_image_file(tmp_path / f"anim{ext}")
        assert img is None and reason.startswith("3 frames in one file"), ext
        assert cv2.imwritemulti(str(tmp_path / f"one{ext}"), imgs[:1])
        img, reason = read_image_file(tmp_path / f"one{ext}")
        assert reason is None and img.shape == (20, 30, 3), ext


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
                                        (["--jump-depth-mm", "0"], "--jump-depth-mm: must"),
                                        (["--hold-depth-below", "1.5"], "--hold-depth-below: must"),
                                        (["--hold-axis-below", "-0.1"], "--hold-axis-below: must"),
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
    rc = main(["bench", "--frames", "10", "--jitter", "--no-knn"])  # its kNN arm would run anyway
    one_line_error(capsys, rc, "--no-knn leaves nothing to compare")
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
    # the same kind of network from another export, beside this export's config
    d = _model_copy(tmp_path / "c")
    data = bytearray((d / "detector.onnx").read_bytes())
    data[-1] ^= 1  # still a loadable detector graph, but not the bytes detector.json was written for
    (d / "detector.onnx").write_bytes(bytes(data))
    with pytest.raises(TrocarposeError, match="not the network detector.json was exported with"):
        Detector.from_dir(d)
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
    # a path as the split would evaluate another dataset while the reports name this one
    rc = main(["eval", str(data), "--split", "../ds/test", "--out", str(tmp_path / "e")])
    one_line_error(capsys, rc, "a split is a folder name inside")


def test_eval_notes_images_that_no_scene_file_lists(tmp_path, capsys):
    data, scene, im = _toy_dataset(tmp_path)
    shutil.copy(next((scene / "rgb").iterdir()), scene / "rgb" / "000099.jpg")
    assert main(["eval", str(data), "--split", "test", "--out", str(tmp_path / "e"), "--detect-only"]) == 0
    assert "1 image(s) have no scene_gt.json entry and are not evaluated" in capsys.readouterr().err


def test_eval_says_why_nothing_was_counted(tmp_path, capsys):
    data, scene, im = _toy_dataset(tmp_path)
    info = json.loads((scene / "scene_gt_info.json").read_text())
    for entries in info.values():
        for e in entries:
            e["visib_fract"] = 0.05
    (scene / "scene_gt_info.json").write_text(json.dumps(info))
    assert main(["eval", str(data), "--split", "test", "--out", str(tmp_path / "e"), "--detect-only"]) == 0
    assert "ground-truth trocars are less visible than --min-visib 0.1" in capsys.readouterr().err


def _toy_dataset(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_detect_data import make_toy_bop

    data = make_toy_bop(tmp_path / "ds", n_images=4, seed=3, split="test")
    scene = data / "test" / "000000"
    gt = json.loads((scene / "scene_gt.json").read_text())
    im = next(k for k, v in gt.items() if v)  # an image with a trocar
    return data, scene, im


@pytest.mark.parametrize("case, needle", [
    ("truncated_image", "truncated JPEG"),
    ("zero_rotation", "cam_R_m2c is not a rotation matrix"),
    ("behind_camera", "behind the camera"),
    ("unknown_obj_id", "unknown obj_id 99 (models_info.json lists 1)"),
    ("nan_visib_fract", "'visib_fract' must be a finite number"),
    ("fewer_info_entries", "entries for the"),
    ("no_gt_info", "needs bbox_obj"),
    ("camera_entry_not_an_object", "expected an object with cam_K"),
    ("camera_matrix_layout", "camera matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"),
    ("focal_in_mm", "cam_K: focal lengths fx=4.2, fy=4.2 px are implausible"),
])
def test_impossible_ground_truth_and_cut_images_are_named(tmp_path, capsys, case, needle):
    """`eval` scored these before (an all-zero R as 0.8° off, a cut JPEG as an image without
    trocars); each is now a one-line error naming the file, before any work."""
    data, scene, im = _toy_dataset(tmp_path)

    def edit(name, fn):
        p = scene / name
        d = json.loads(p.read_text())
        fn(d)
        p.write_text(json.dumps(d))

    if case == "truncated_image":
        p = scene / "rgb" / f"{int(im):06d}.jpg"
        p.write_bytes(p.read_bytes()[:-200])
    elif case == "zero_rotation":
        edit("scene_gt.json", lambda d: d[im][0].update(cam_R_m2c=[0.0] * 9))
    elif case == "behind_camera":
        edit("scene_gt.json", lambda d: d[im][0].update(cam_t_m2c=[0.0, 0.0, -100.0]))
    elif case == "unknown_obj_id":
        (data / "models").mkdir(exist_ok=True)
        (data / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 2.8}}))
        edit("scene_gt.json", lambda d: d[im][0].update(obj_id=99))
    elif case == "nan_visib_fract":
        p = scene / "scene_gt_info.json"
        p.write_text(p.read_text().replace('"visib_fract": ', '"visib_fract": NaN, "x": ', 1))
    elif case == "fewer_info_entries":
        edit("scene_gt_info.json", lambda d: d[im].append(dict(d[im][0])))
    elif case == "no_gt_info":
        (scene / "scene_gt_info.json").unlink()
    elif case == "camera_entry_not_an_object":
        edit("scene_camera.json", lambda d: d.update({im: 5}))
    elif case == "camera_matrix_layout":
        edit("scene_camera.json", lambda d: d[im].update(cam_K=d[im]["cam_K"][:8] + [5.0]))
    elif case == "focal_in_mm":
        edit("scene_camera.json", lambda d: d[im].update(cam_K=[4.2, 0, d[im]["cam_K"][2], 0, 4.2, d[im]["cam_K"][5], 0, 0, 1]))
    rc = main(["eval", str(data), "--split", "test", "--out", str(tmp_path / "e"), "--detect-only"])
    lines = capsys.readouterr().err.strip().splitlines()
    # the images are read as the evaluation goes, so a cut one ends the progress bar's lines
    err = [ln for ln in lines if not ln.startswith("eval:")]
    assert rc == 2 and len(err) == 1 and needle in err[0] and "Traceback" not in "".join(lines), lines
    assert "scene" in err[0] or "rgb" in err[0]  # names the file
    assert not (tmp_path / "e" / "metrics.json").exists()


@pytest.mark.parametrize("content, needle", [
    ({"width": "abc"}, "'width' must be a positive whole number of pixels (at most 100000), got 'abc'"),
    ({"width": [320]}, "'width' must be a positive whole number"),
    ({"K": [[300, 0, 160], [0, 300, 120], [0, 0, 0]]}, "camera matrix must be"),
    ({"K": [[300, 0, 160], [2, 300, 120], [0, 0, 1]]}, "camera matrix must be"),
    ({"dist": [1e6, 0, 0, 0, 0]}, "are not a lens of this camera"),
    ({"K": {"rows": 2, "cols": 2, "data": [300, 0, 160, 0, 300, 120, 0, 0, 1]}}, "says rows=2 and cols=2 but holds 9"),
])
def test_camera_files_with_impossible_values_are_refused(tmp_path, content, needle):
    from trocarpose.camera import load_camera

    base = {"K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]], "dist": [-0.2, 0.08, 5e-4, -3e-4, 0], "width": 320,
            "height": 240}
    (tmp_path / "ok.json").write_text(json.dumps(base))
    assert load_camera(tmp_path / "ok.json").width == 320  # a strong but real barrel lens passes
    (tmp_path / "bad.json").write_text(json.dumps({**base, **content}))
    with pytest.raises(TrocarposeError, match="bad.json: ") as e:
        load_camera(tmp_path / "bad.json")
    assert needle in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "cv.yaml").write_text("%YAML:1.0\n---\nimage_width: abc\nimage_height: 240\ncamera_matrix: !!opencv-matrix\n"
                                      "   rows: 3\n   cols: 3\n   dt: d\n   data: [300., 0., 160., 0., 300., 120., 0., 0., 1.]\n")
    with pytest.raises(TrocarposeError, match=r"'image_width' must be a positive whole number of pixels \(at most 100000\), got 'abc'"):
        load_camera(tmp_path / "cv.yaml")


@pytest.mark.parametrize("argv, needle", [
    (["train", "detector", "--data", "D", "--out", "R", "--lr", "nan"], "argument --lr: must be a number > 0"),
    (["train", "pose", "--data", "D", "--out", "R", "--temperature", "0"], "argument --temperature: must be a number > 0"),
    (["train", "pose", "--data", "D", "--out", "R", "--codebook-cap", "abc"], "'auto' or a half-angle"),
    (["train", "verifier", "--data", "D", "--out", "R", "--candidate-threshold", "2"], "must be a number in [0, 1)"),
    (["synth", "--out", "S", "--count", "1", "--seed", "-1"], "argument --seed: must be a whole number in [0, 4294967295]"),
    (["export", "R", "--out", "m/detector.onnx", "--threshold", "2"], "argument --threshold: must be a number in [0, 1)"),
    (["markers", "track", "F", "--camera", "C", "--layout", "L", "--out", "o.csv", "--accel-sigma", "nan"],
     "argument --accel-sigma"),
    (["markers", "board", "--layout", "L", "--out", "b.png", "--dpi", "100000"], "argument --dpi"),
])
def test_nonsense_numbers_are_refused_before_any_work(capsys, monkeypatch, argv, needle):
    import sys

    monkeypatch.setattr(sys, "argv", ["trocarpose", *argv])  # `train pose` adds its options for that command line
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and needle in err[-1] and "Traceback" not in "\n".join(err)


def test_training_errors_are_the_real_ones(tmp_path, capsys, monkeypatch):
    import sys

    data, scene, im = _toy_dataset(tmp_path)
    argv = ["train", "pose", "--data", str(data), "--split", "test", "--out", str(tmp_path / "p"), "--epochs", "1",
            "--codebook", "so3", "--codebook-spacing", "0.5", "--min-visib", "0.0"]
    monkeypatch.setattr(sys, "argv", ["trocarpose", *argv])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "entries (at most 200000)" in err[-1] and "Traceback" not in "\n".join(err)  # not a 100-GiB allocation
    assert not (tmp_path / "p" / "cache").exists()  # an SO(3) size does not depend on the data: refused before the cache
    rc = main(["train", "detector", "--data", str(data), "--split", "test", "--out", str(tmp_path / "r"), "--resume"])
    one_line_error(capsys, rc, "no checkpoint to resume from")
    # a broken --val set is reported as what it is, not as a missing fallback split
    edit = scene / "scene_gt.json"
    bad = json.loads(edit.read_text())
    bad[im][0]["cam_t_m2c"] = [0.0, float("nan"), 100.0]
    shutil.copytree(data, tmp_path / "val")
    (tmp_path / "val" / "test" / "000000" / "scene_gt.json").write_text(json.dumps(bad))
    rc = main(["train", "detector", "--data", str(data), "--split", "test", "--out", str(tmp_path / "r2"),
               "--val", str(tmp_path / "val"), "--val-split", "test", "--epochs", "1"])
    one_line_error(capsys, rc, "'cam_t_m2c' must be 3 finite numbers")


def test_outputs_below_a_file_fail_before_the_work(tmp_path, capsys):
    data, _, _ = _toy_dataset(tmp_path)
    (tmp_path / "f.png").write_bytes(b"a file")
    rc = main(["eval", str(data), "--split", "test", "--out", str(tmp_path / "f.png" / "e"), "--detect-only"])
    one_line_error(capsys, rc, "--out", "cannot write there", "f.png is a file")
    rc = main(["synth", "--out", str(tmp_path / "s"), "--count", "1", "--width", "64", "--height", "48",
               "--contact-sheet", str(tmp_path / "sheet.xyz")])
    one_line_error(capsys, rc, "give a .png or .jpg")
    assert not (tmp_path / "s").exists()


def test_marker_files_cut_or_garbled_are_named(tmp_path):
    from trocarpose.markers.evaluate import _status
    from trocarpose.markers.horn import load_transform
    from trocarpose.markers.signals import read_timeseries

    head = "frame,timestamp_s,x_mm,y_mm,z_mm,markers_used,status\n"
    p = tmp_path / "est.csv"
    p.write_text(head + "0,0.0,1,2,3,2;3,measured\n1,0.033,1,2,3,2;")  # a recording stopped mid-row
    with pytest.raises(TrocarposeError, match="line 3: the file ends in the middle of a row"):
        read_timeseries(p)
    # cut inside its last number, which still reads as one (166.123456 -> 16): 3 mm off, silently
    em = "timestamp_s,x_mm,y_mm,z_mm\n" + "".join(f"{k / 40:.6f},1.000000,2.000000,166.{k:06d}\n" for k in range(5))
    p.write_text(em + "0.125000,1.000000,2.000000,16")
    with pytest.raises(TrocarposeError, match="line 7: the file ends in the middle of a row"):
        read_timeseries(p)
    p.write_text(em.rstrip("\n"))  # a whole last row without its line end is fine
    assert len(read_timeseries(p)) == 5
    f = tmp_path / "fid.csv"
    f.write_text("id,x_mm,y_mm,z_mm\n" + "".join(f"{k},1.000000,2.000000,30.{k:06d}\n" for k in range(4)) + "4,1.000000,2.0")
    from trocarpose.markers.horn import read_fiducials_counted

    with pytest.raises(TrocarposeError, match="fid.csv: line 6: the file ends in the middle of a row"):
        read_fiducials_counted(f)
    p.write_text(head + "0,0.0,1,2,3,2;3,measured\n1,0.033,,,,,lost\n")  # a lost row is short, and fine
    assert len(read_timeseries(p)) == 2
    p.write_text(head + "0,0.0,1,2,3,2;0,0.0,1,2,3,2;3,measured\n")  # two rows run together
    with pytest.raises(TrocarposeError, match="line 2: 12 fields, the header has 7"):
        read_timeseries(p)
    p.write_text(head + "0,0.0,1,2,3,2;3,banana\n")
    with pytest.raises(TrocarposeError, match="unknown status 'banana'"):
        _status(read_timeseries(p))
    T = np.eye(4)
    T[:3, :3] = 0.0
    (tmp_path / "T.json").write_text(json.dumps({"T": T.tolist()}))
    with pytest.raises(TrocarposeError, match="not a \\(scaled\\) rotation"):
        load_transform(tmp_path / "T.json")
    T[:3, :3] = 2.0 * np.diag([1.0, 1.0, -1.0])  # a scaled reflection (left-handed source) is a valid Horn result
    (tmp_path / "T.json").write_text(json.dumps({"T": T.tolist()}))
    assert np.allclose(load_transform(tmp_path / "T.json"), T)
    from trocarpose.markers.layout import layout_from_dict

    m = [{"id": 2, "size_mm": 3.0, "center_mm": [-4.0, 0, 0]}, {"id": 3, "size_mm": 3.0, "center_mm": [-4.0, 0, 0]}]
    with pytest.raises(TrocarposeError, match="marker 3: 'center_mm' lies 0 mm from marker 2's"):
        layout_from_dict({"dictionary": "DICT_4X4_50", "markers": m})
    m[1]["center_mm"] = [-4.0 + 1.5, 0, 1.5]  # adjacent faces of a 3-mm block: closer than the size, and fine
    assert len(layout_from_dict({"dictionary": "DICT_4X4_50", "markers": m}).markers) == 2
    m[1]["center_mm"] = [-3.0, 0, 0]  # in one plane, 1 mm apart: one 3-mm square would cover the other
    with pytest.raises(TrocarposeError, match="marker 3: overlaps marker 2"):
        layout_from_dict({"dictionary": "DICT_4X4_50", "markers": m})


def test_contradictory_or_unsafe_stream_options(tmp_path):
    import argparse

    from trocarpose.cli.options import pose_kwargs
    from trocarpose.datasets.bop import check_split_name
    from trocarpose.track.publish import check_address

    with pytest.raises(TrocarposeError, match="port 99999 is not in 1-65535"):
        check_address("tcp://127.0.0.1:99999")
    assert check_address("tcp://127.0.0.1:5555") == "tcp://127.0.0.1:5555"
    args = argparse.Namespace(refine=False, no_refine=False, recrop=True, no_recrop=False, tta="none")
    with pytest.raises(TrocarposeError, match="--recrop needs a multi-view --tta"):
        pose_kwargs(args)
    for bad in ("../x", "a/b", "..", "models", ""):
        with pytest.raises(TrocarposeError, match="not a valid split name"):
            check_split_name(bad)
    assert check_split_name("train_real") == "train_real"


def test_a_cut_background_photo_is_named_before_rendering(tmp_path):
    from trocarpose.synth.backgrounds import load_user_backgrounds

    data = cv2.imencode(".jpg", np.full((40, 60, 3), 120, np.uint8))[1].tobytes()
    (tmp_path / "a.jpg").write_bytes(data)
    assert load_user_backgrounds(tmp_path) == [tmp_path / "a.jpg"]
    (tmp_path / "b.jpg").write_bytes(data[:-50])
    with pytest.raises(TrocarposeError, match="b.jpg: cannot use this background \\(truncated JPEG"):
        load_user_backgrounds(tmp_path)


@pytest.mark.parametrize("content, needle", [
    ({"K": [[1e-6, 0, 160], [0, 300, 120], [0, 0, 1]]}, "are implausible for a 320x240 image"),
    ({"K": [[300, 0, 160], [0, 15000, 120], [0, 0, 1]]}, "pixels are not that far from square"),
    ({"K": [[300, 150, 160], [0, 300, 120], [0, 0, 1]]}, "skew K[0][1] = 150 px is implausible"),
    ({"fx": 500}, "'fx' (500) disagrees with K (300)"),
])
def test_implausible_intrinsics_are_refused(tmp_path, content, needle):
    from trocarpose.camera import load_camera

    base = {"K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]], "dist": [], "width": 320, "height": 240,
            "fx": 300, "fy": 300, "cx": 160, "cy": 120}
    (tmp_path / "ok.json").write_text(json.dumps(base))
    assert load_camera(tmp_path / "ok.json").fx == 300
    (tmp_path / "bad.json").write_text(json.dumps({**base, **content}))
    with pytest.raises(TrocarposeError) as e:
        load_camera(tmp_path / "bad.json")
    assert needle in str(e.value)


def test_a_16_bit_stream_keeps_its_brightness_through_a_dark_frame(tmp_path):
    """A 12-bit camera's frames: one whose pixels all stay under 1024 is still read as 12-bit
    after a brighter one (per frame it read as 10-bit, four times brighter: the scene flashed)."""
    import cv2

    from trocarpose.io.frames import BitDepth, ImageFolderSource, to_bgr8

    bright, dark = np.full((8, 8), 4000, np.uint16), np.full((8, 8), 1000, np.uint16)
    for i, img in enumerate((bright, dark, bright)):
        cv2.imwrite(str(tmp_path / f"{i}.png"), img)
    got = [int(f.image.max()) for f in ImageFolderSource(tmp_path)]
    assert got == [4000 >> 4, 1000 >> 4, 4000 >> 4]
    assert to_bgr8(dark).max() == 1000 >> 2  # an image alone (predict) by its own depth
    depth = BitDepth()
    assert [int(to_bgr8(a, depth).max()) for a in (dark, bright, dark)] == [1000 >> 2, 4000 >> 4, 1000 >> 4]


def test_frames_with_no_8_bit_meaning_are_refused_alike(tmp_path):
    """`predict` and `track` share one conversion: NaN, negative or HDR floats and signed pixels are
    refused (a per-frame error in a stream), 0-1 and 0-255 floats and 16-bit are converted."""
    from trocarpose.io.frames import to_bgr8

    assert to_bgr8(np.full((4, 4), 1.0, np.float32)).max() == 255
    assert to_bgr8(np.full((4, 4, 3), 200.0, np.float32)).max() == 200
    assert to_bgr8(np.full((4, 4), 65535, np.uint16)).max() == 255
    twelve = np.array([[0, 1000, 4095]], np.uint16)  # a 12-bit camera's frame in a 16-bit file
    assert to_bgr8(twelve)[0, :, 0].tolist() == [0, 62, 255]
    assert to_bgr8(np.array([[0, 200, 255]], np.uint16))[0, :, 0].tolist() == [0, 200, 255]  # 8 bits: as is
    for bad, why in ((np.full((4, 4), np.nan, np.float32), "NaN or inf"), (np.full((4, 4), 900.0), "expected 0-1 or 0-255"),
                     (np.zeros((4, 4), np.int8), "unsupported pixel type int8")):
        with pytest.raises(ValueError, match=why):
            to_bgr8(bad)
    d = tmp_path / "frames"
    d.mkdir()
    cv2.imwrite(str(d / "0.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(d / "1.tiff"), np.full((8, 8), np.nan, np.float32))
    frames = list(open_source(str(d)))
    assert frames[0].error is None and "NaN or inf" in frames[1].error


def write_mjpg_avi(path, n: int) -> None:
    """n random 64x48 frames as an MJPEG AVI at 30 fps (the test is skipped where OpenCV writes none)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build writes no MJPG AVI")
    rng = np.random.default_rng(0)
    for _ in range(n):
        w.write(rng.integers(0, 255, (48, 64, 3), np.uint8))
    w.release()


def test_a_cut_video_ends_with_a_status_line(tmp_path):
    path = tmp_path / "v.avi"
    write_mjpg_avi(path, 12)
    full = list(open_source(str(path)))
    assert len(full) == 12 and all(f.error is None for f in full)
    data = path.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    cut = list(open_source(str(tmp_path / "cut.avi")))
    assert cut[-1].image is None and "the video ended after" in cut[-1].error and "of the 12 frames" in cut[-1].error
    # the frame the cut went through is a damaged frame (FFmpeg used to hand it over half grey)
    assert cut[-2].image is None and "could not be decoded (truncated JPEG" in cut[-2].error
    assert all(f.error is None for f in cut[:-2]) and cut[-1].timestamp_s > cut[-2].timestamp_s > cut[-3].timestamp_s
    # A frame whose JPEG header is destroyed: a per-frame status in its place, the rest still come.
    starts = [k for k in range(len(data) - 1) if data[k:k + 2] == b"\xff\xd8"]
    bad = bytearray(data)
    half = (starts[6] - starts[5]) // 2
    bad[starts[5]:starts[5] + half] = bytes(half)
    (tmp_path / "damaged.avi").write_bytes(bytes(bad))
    dam = list(open_source(str(tmp_path / "damaged.avi")))
    assert [f.index for f in dam] == list(range(12))
    assert [f.error is not None for f in dam] == [k == 5 for k in range(12)]
    assert "frame 5 could not be decoded" in dam[5].error and dam[5].image is None
    ts = [f.timestamp_s for f in dam]
    assert all(b > a for a, b in zip(ts, ts[1:])) and ts[6] == pytest.approx(6 / 30.0, abs=1e-6)


@pytest.mark.parametrize("argv, needle", [
    (["markers", "evaluate", "--estimate", "e.csv", "--truth", "t.csv", "--dt", "1e-12"], "argument --dt"),
    (["train", "detector", "--data", "D", "--out", "R", "--crop", "100000"], "argument --crop: must be a whole number in [32, 2048]"),
    (["train", "detector", "--data", "D", "--out", "R", "--input-scale", "100"], "argument --input-scale"),
    (["train", "pose", "--data", "D", "--out", "R", "--context", "1e9"], "argument --context: must be a number in [1, 8]"),
    (["board-pose", "x.png", "--camera", "c.json", "--board", "aruco-grid:7x7:DICT_4X4_50:1e300:1e300", "--out", "b.json"],
     "not a printed board's"),
])
def test_extreme_values_are_refused_before_any_work(capsys, monkeypatch, argv, needle):
    import sys

    monkeypatch.setattr(sys, "argv", ["trocarpose", *argv])
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and needle in err[-1] and "Traceback" not in "\n".join(err), err


def test_pose_api_converts_like_the_detector_and_refuses_impossible_boxes():
    from trocarpose.detect import Detector
    from trocarpose.detect.predict import load_pose_estimator
    from trocarpose.track.scene import EyeScene, SceneConfig
    from trocarpose.types import Detection

    with EyeScene(SceneConfig(width=640, height=480, frames=2, trocars=1, seed=2)) as sc:
        img, _ = sc.render(0)
        cam = sc.camera
    det = Detector.from_dir()
    pe = load_pose_estimator(None, refine=False, tta="none")
    dets = det.detect(img)
    assert dets
    p8 = pe.estimate(img, cam, dets)[0]
    pf = pe.estimate(img.astype(np.float32) / 255.0, cam, det.detect(img.astype(np.float32) / 255.0))[0]
    assert np.abs(pf.position_mm - p8.position_mm).max() < 0.5  # a 0-1 float image is the same picture
    for box in ([0, 0, 1e7, 1e7], [5000, 5000, 20, 20], [10, 10, 0, 0], [np.nan, 0, 10, 10]):
        with pytest.raises(TrocarposeError, match="detection 0: "):
            pe.estimate(img, cam, [Detection(bbox=np.array(box, float), score=0.9, center_px=np.zeros(2))])
    with pytest.raises(TrocarposeError, match="pixels are NaN or inf"):
        pe.estimate(np.full(img.shape, np.nan, np.float32), cam, dets)
    with pytest.raises(TrocarposeError, match="camera: expected a trocarpose Camera"):
        pe.estimate(img, None, dets)
    # arguments out of range are named, not silently replaced (knn=0 used to mean the default)
    for kw, why in (({"knn": 0}, "knn: must be"), ({"knn": 2.5}, "knn: must be"),
                    ({"prior_sigma_deg": float("nan")}, "prior_sigma_deg: must be")):
        with pytest.raises(TrocarposeError, match=why):
            pe.estimate(img, cam, dets, **kw)
    with pytest.raises(TrocarposeError, match="expected a trocarpose Detection"):
        pe.estimate(img, cam, [list(dets[0].bbox)])
    with pytest.raises(TrocarposeError, match="score nan is not a number"):
        pe.estimate(img, cam, [Detection(bbox=dets[0].bbox, score=float("nan"), center_px=dets[0].center_px)])
    for thr in (float("nan"), -1.0, 2.0):
        with pytest.raises(TrocarposeError, match="threshold: must be a score"):
            det.detect(img, threshold=thr)


def test_registration_and_marker_filter_refuse_what_they_cannot_use():
    from trocarpose.geometry import rvec_to_R
    from trocarpose.markers.horn import horn_absolute_orientation, mad_inliers
    from trocarpose.markers.kalman import ConstantVelocityKalman

    rng = np.random.default_rng(0)
    R0 = rvec_to_R(np.array([0.3, -0.2, 0.5]))
    line = np.c_[np.linspace(0, 100, 5), np.zeros(5), np.zeros(5)] + rng.normal(size=(5, 3)) * 0.05
    with pytest.raises(TrocarposeError, match="nearly\\) collinear"):  # 43° off with an FRE of 0.08 mm before
        horn_absolute_orientation(line, line @ R0.T)
    P = rng.normal(size=(6, 3)) * 20
    with pytest.raises(TrocarposeError, match="target fiducials"):
        horn_absolute_orientation(P, np.ones((6, 3)), with_scale=True)
    with pytest.raises(TrocarposeError, match="must be an \\(N,3\\) array"):
        horn_absolute_orientation(P[:, :2], P[:, :2])
    Q = P.copy()
    Q[2, 1] = np.nan
    with pytest.raises(TrocarposeError, match="source point 2 is not finite"):
        horn_absolute_orientation(Q, P)
    R, t, _ = horn_absolute_orientation(P, P @ R0.T + 3.0)
    assert np.abs(R - R0).max() < 1e-9
    repeats = rng.normal(size=(6, 3)) * 0.1  # one fiducial measured 6 times, then a NaN repeat
    with_nan = mad_inliers(np.vstack([repeats, [[np.nan, 0.0, 0.0]]]))
    assert not with_nan[-1] and with_nan[:-1].tolist() == mad_inliers(repeats).tolist()  # the others are judged alike
    kf = ConstantVelocityKalman()
    kf.step(0.0, np.zeros(3))
    kf.step(0.1, np.array([1.0, 0, 0]))
    x = kf.x.copy()
    with pytest.raises(TrocarposeError, match="finite number of seconds"):
        kf.step(float("nan"), np.zeros(3))
    assert np.array_equal(kf.x, x) and kf.step(0.2, np.array([2.0, 0, 0])).status == "measured"


@pytest.mark.parametrize("kw,needle", [({"gate": float("nan")}, "gate: must be a finite distance"),
                                       ({"reid_gate": 0}, "reid_gate: must"),
                                       ({"roi_scale": 0.5}, "roi_scale: must"),
                                       ({"min_confidence": 1.5}, "min_confidence: must"),
                                       ({"jump_deg": 0}, "jump_deg: must"),
                                       ({"predicted_score_decay": True}, "predicted_score_decay: must"),
                                       ({"memory_frames": "150"}, "memory_frames: must"),
                                       ({"tta": "d8"}, "tta: must")])
def test_tracker_api_options_out_of_range_are_named(kw, needle):
    from trocarpose.track.tracker import TrackerOptions

    with pytest.raises(TrocarposeError, match=needle):
        TrackerOptions(**kw)
    TrackerOptions(gate=3, roi_scale=1.0, min_confidence=0.0, jump_deg=180, tta=None)


@pytest.mark.parametrize("extra, needle", [
    (["--out", "{src}"], "--out {src}: is also the input SOURCE"),
    (["--out", "{cam}"], "--out {cam}: is also the input --camera"),
    (["--out", "{d}/p.jsonl", "--overlay", "{src}"], "--overlay {src}: is also the input SOURCE"),
    (["--out", "{d}/same.mp4", "--overlay", "{d}/same.mp4"], "is also --out's path"),
])
def test_an_output_cannot_be_an_input_or_another_output(tmp_path, capsys, extra, needle):
    """`track in.mp4 --out in.mp4` replaced the video with two lines of JSON and exited 0."""
    from trocarpose.camera import Camera, save_camera

    src, cam = tmp_path / "in.avi", tmp_path / "cam.json"
    w = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build writes no MJPG AVI")
    for _ in range(3):
        w.write(np.zeros((48, 64, 3), np.uint8))
    w.release()
    save_camera(Camera.default(64, 48, 60.0), cam)
    before = (src.read_bytes(), cam.read_bytes())
    fill = dict(src=src, cam=cam, d=tmp_path)
    rc = main(["track", str(src), "--camera", str(cam), *[e.format(**fill) for e in extra]])
    one_line_error(capsys, rc, needle.format(**fill))
    assert (src.read_bytes(), cam.read_bytes()) == before


def test_a_truncated_video_is_one_line_without_ffmpegs_own_log(tmp_path):
    """FFmpeg printed "moov atom not found" (its own log, on the process's stderr) beside the
    one-line error; the command line quiets it (a subprocess: OpenCV reads the setting once)."""
    import subprocess
    import sys

    from trocarpose.camera import Camera, save_camera

    src, cam = tmp_path / "in.mp4", tmp_path / "cam.json"
    w = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build writes no MP4")
    rng = np.random.default_rng(0)
    for _ in range(30):  # (noise: a flat video is so small that half of it is not even a header)
        w.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    w.release()
    src.write_bytes(src.read_bytes()[: src.stat().st_size // 2])  # the index (moov) was at the end
    save_camera(Camera.default(64, 48), cam)
    r = subprocess.run([sys.executable, "-m", "trocarpose", "track", str(src), "--camera", str(cam), "--out",
                        str(tmp_path / "p.jsonl")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"trocarpose track: error: {src}: cannot open as a video"], r.stderr


def test_tracker_refuses_timestamps_that_do_not_advance_and_ends_tracks_after_a_long_gap():
    from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
    from trocarpose.track import Tracker

    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), min_hits=1)
    img = draw_frame([(60, 80), (220, 150)])
    for i in range(5):
        tracks = tr.update(img, i / 30)
    ids = sorted(t.track_id for t in tracks)
    for bad, why in ((4 / 30, "is not after the previous frame's"), (0.0, "is not after"),
                     (float("nan"), "finite number"), ("0.3", "finite number")):
        with pytest.raises(TrocarposeError, match=why):
            tr.update(img, bad)
    assert tr.frame_index == 4  # a refused frame changes nothing
    assert all(t.status == "tracked" for t in tr.update(img, 5 / 30))
    # an hour without frames: the tracks have ended (nothing coasts on an hour-old motion model)...
    assert tr.update(draw_frame([]), 3600.0) == []
    # ...and the trocars found where they were get their ids back
    assert sorted(t.track_id for t in tr.update(img, 3600.0 + 1 / 30)) == ids


def test_image_folders_take_every_readable_format_and_no_hidden_files(tmp_path):
    d = tmp_path / "f"
    d.mkdir()
    img = np.full((8, 8, 3), 100, np.uint8)
    for name in ("000.png", "001.webp", "002.ppm", "003.pgm", "004.jpg"):
        assert cv2.imwrite(str(d / name), img[..., 0] if name.endswith(".pgm") else img)
    (d / "._000.png").write_bytes(b"\0\5\26\7 macOS resource fork")
    cv2.imwrite(str(d / ".hidden.png"), img)
    frames = list(open_source(str(d)))
    assert [f.name for f in frames] == ["000.png", "001.webp", "002.ppm", "003.pgm", "004.jpg"]
    assert all(f.error is None for f in frames) and frames[4].timestamp_s == pytest.approx(4 / 30)
    e = tmp_path / "e"
    e.mkdir()
    (e / "notes.txt").write_text("x")
    with pytest.raises(TrocarposeError, match="no images found .*it holds notes.txt"):
        open_source(str(e))


@pytest.mark.parametrize("content, needle", [
    (b"name,timestamp_s\n0.png,0.0\n1.png,\xe9\n", "not UTF-8 text"),
    (b"name,timestamp_s\n0.png,0.0\n0.png,0.1\n1.png,0.2\n", "line 3: a second timestamp for 0.png"),
    (b"name,timestamp_s\n0.png,0.0\n1.png,0.1\nzz.png,0.2\n", "a timestamp for zz.png, which is not an image"),
    (b"name,timestamp_s\n0.png,0.0\n1.png,\n", "line 3: timestamp '' is not a number"),
    (b"timestamp_s\n0.5\n0.5\n", "timestamps repeat at 1.png"),
])
def test_timestamps_csv_problems_are_named(tmp_path, content, needle):
    d = tmp_path / "f"
    d.mkdir()
    for i in range(2):
        cv2.imwrite(str(d / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    (d / "timestamps.csv").write_bytes(content)
    with pytest.raises(TrocarposeError, match=needle):
        open_source(str(d))


def test_timestamps_csv_with_a_byte_order_mark_and_fps_note(tmp_path, caplog):
    d = tmp_path / "f"
    d.mkdir()
    for i in range(2):
        cv2.imwrite(str(d / f"{i}.png"), np.zeros((8, 8, 3), np.uint8))
    (d / "timestamps.csv").write_bytes(b"\xef\xbb\xbftimestamp_s\n0.0\n0.25\n")
    assert [f.timestamp_s for f in open_source(str(d), fps=60)] == [0.0, 0.25]
    # used as a library, a note is a warning of the "trocarpose" logger (a command prints it)
    assert [(r.name, r.levelname) for r in caplog.records] == [("trocarpose", "WARNING")]
    assert "--fps 60 is not used" in caplog.text


def test_overlay_paths_that_name_no_writable_video_or_are_empty(tmp_path, capsys):
    from trocarpose.io.writers import open_writer

    with pytest.raises(TrocarposeError, match="cannot write a .wmv video"):
        open_writer(tmp_path / "x.wmv")
    d = tmp_path / "ov"
    d.mkdir()
    for i in range(5):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.zeros((4, 4, 3), np.uint8))
    (d / "mine.txt").write_text("kept")
    w = open_writer(d)
    w.write(np.zeros((4, 4, 3), np.uint8))
    assert sorted(p.name for p in d.iterdir()) == ["000000.png", "mine.txt"]  # the longer run's frames are gone
    rc = main(["predict", "x.png", "--camera", "c.json", "--out", ""])
    one_line_error(capsys, rc, "--out: empty path")


def test_an_overlay_video_that_cannot_be_written_fails_before_the_first_frame(tmp_path):
    from trocarpose.io.writers import open_writer

    bad = tmp_path / "ov.mp4"
    bad.mkdir()  # a folder where the video file should go: no writer can open it
    with pytest.raises(TrocarposeError, match="cannot open a video writer"):
        open_writer(bad, 30.0, size=(64, 48))


def test_is_finite_number_takes_numbers_only():
    from trocarpose.errors import is_finite_number

    for ok in (0, 3, -2.5, np.float32(1.5), np.int64(7), 1e300):
        assert is_finite_number(ok), ok
    for bad in (True, np.bool_(True), None, "3", float("nan"), float("inf"), np.float64("-inf"), [1.0], np.array([1.0])):
        assert not is_finite_number(bad), bad
    # JSON allows any integer: one beyond 2**64 is a number, one no float can hold is refused (no TypeError)
    assert is_finite_number(2**64) and not is_finite_number(10**400)


def test_image_lists_from_files_and_folders(tmp_path):
    from trocarpose.io.frames import expand_image_paths

    d = tmp_path / "imgs"
    d.mkdir()
    for name in ("10.png", "2.png"):
        cv2.imwrite(str(d / name), np.zeros((4, 4, 3), np.uint8))
    gone = tmp_path / "gone.png"
    assert expand_image_paths([d, gone]) == [d / "2.png", d / "10.png", gone]  # kept: reported per image
    with pytest.raises(TrocarposeError, match="gone.png: image not found"):
        expand_image_paths([d, gone], must_exist=True)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrocarposeError, match="empty: folder holds no images"):
        expand_image_paths([tmp_path / "empty"])
    with pytest.raises(TrocarposeError, match="no images given"):
        expand_image_paths([])


def test_sigterm_inside_an_import_that_swallows_it_still_stops(tmp_path):
    """Libraries guard optional imports with `except BaseException` (trimesh does): a stop raised
    there would be lost and the command would run to the end.  It is raised again just after."""
    import subprocess
    import sys
    import textwrap

    (tmp_path / "swallow.py").write_text(textwrap.dedent("""
        import os, signal, time
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)
        except BaseException:
            pass
    """))
    code = textwrap.dedent(f"""
        import signal, sys, time
        from trocarpose.cli import _on_sigterm
        from trocarpose.errors import Terminated
        signal.signal(signal.SIGTERM, _on_sigterm)
        sys.path.insert(0, {str(tmp_path)!r})
        try:
            import swallow
            time.sleep(2.0)
            print("ran on")
        except Terminated:
            print("terminated")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "terminated", (r.stdout, r.stderr)


def test_a_second_sigterm_does_not_break_off_saving_the_work():
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import os, signal, time
        from trocarpose.cli import _on_sigterm
        from trocarpose.errors import Terminated
        signal.signal(signal.SIGTERM, _on_sigterm)
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
        except Terminated:
            os.kill(os.getpid(), signal.SIGTERM)  # systemd or an impatient user, while saving
            time.sleep(0.2)
            print("saved")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "saved", (r.stdout, r.stderr)


def test_result_and_camera_constructors_say_what_is_wrong():
    from trocarpose.camera import Camera
    from trocarpose.types import Detection

    with pytest.raises(TrocarposeError, match=r"Detection.bbox: expected \(x, y, w, h\), got 3 value"):
        Detection([1.0, 2.0, 3.0], 0.5)
    with pytest.raises(TrocarposeError, match=r"camera matrix K must be 3x3, got shape \(2, 3\)"):
        Camera(K=np.eye(3)[:2], width=64, height=48)


def test_library_notes_without_logging_set_up_go_to_stderr_unless_silenced():
    import subprocess
    import sys

    code = ("from trocarpose.errors import tell\n"
            "tell('note: one')\n"
            "import logging\n"
            "logging.getLogger('trocarpose').setLevel(logging.ERROR)\n"
            "tell('note: two')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "note: one\n" and r.stdout == ""


def test_a_camera_index_given_as_a_number_is_a_source_spec():
    from test_track_doubles import BlobDetector, DepthPose, small_camera

    from trocarpose.track import TrocarTrackerSource

    src = TrocarTrackerSource(987, small_camera(), (BlobDetector(), DepthPose()))
    with pytest.raises(TrocarposeError, match="987"):  # no such camera: said, not a TypeError
        src.start_tracking()


@pytest.mark.parametrize("argv", [["eval", "DATA"], ["compare", "DATA", "DATA2"], ["synth", "--count", "1"],
                                  ["train", "detector", "--data", "DATA"], ["train", "pose", "--data", "DATA"],
                                  ["demo"], ["markers", "simulate"]])
def test_a_folder_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys, argv):
    """eval found out only after every image (and lost the figures); now every command that writes
    a folder at --out refuses an existing file there first."""
    from trocarpose.cli import main

    blocker = tmp_path / "afile"
    blocker.write_text("keep me")
    argv = [str(tmp_path / a) if a.startswith("DATA") else a for a in argv]
    rc = main(argv + ["--out", str(blocker)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.endswith(f"--out {blocker}: exists and is not a folder (this command writes a folder there)")
    assert blocker.read_text() == "keep me"


def test_an_image_given_twice_through_a_symlink_loop_is_one_line(tmp_path, capsys):
    from trocarpose.cli import main
    from trocarpose.io.frames import expand_image_paths

    loop = tmp_path / "loop.png"
    loop.symlink_to(loop)
    assert expand_image_paths([loop, loop]) == [loop]  # read once; its reader reports it
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": [[1000, 0, 320], [0, 1000, 240], [0, 0, 1]], "width": 640, "height": 480}))
    rc = main(["predict", str(loop), str(loop), "--camera", str(cam), "--out", str(tmp_path / "p.json"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and "Traceback" not in "\n".join(err) and err[-1].startswith("trocarpose predict: error:")


def test_an_output_inside_an_input_folder_is_refused(tmp_path, capsys):
    """predict, calibrate, board-pose and track read a folder file by file: --out naming one of
    its images replaced that image (exit 0)."""
    import cv2

    from trocarpose.cli import main

    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((48, 64, 3), 100, np.uint8))
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": [[60, 0, 32], [0, 60, 24], [0, 0, 1]], "width": 64, "height": 48}))
    before = (folder / "0.png").read_bytes()
    for argv in (["predict", str(folder), "--camera", str(cam)], ["track", str(folder), "--camera", str(cam)],
                 ["calibrate", str(folder), "--board", "aruco-grid:7x7:DICT_4X4_50:2:0.5"]):
        rc = main(argv + ["--out", str(folder / "0.png")])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "is a file of the input folder" in err and len(err.splitlines()) == 1, err
    assert (folder / "0.png").read_bytes() == before


@pytest.mark.parametrize("argv, says", [
    (["synth", "--count", "0"], "--count: must be a whole number in [1, 10000000]"),
    (["synth", "--count", "2", "--max-trocars", "5000"], "--max-trocars: must be a whole number in [0, 99]"),
    (["synth", "--count", "2", "--width", "99999999"], "--width: must be a whole number <= 8192"),
    (["markers", "simulate", "--width", "99999999"], "--width: must be a whole number <= 8192"),
    (["markers", "simulate", "--focal", "0"], "--focal: must be a number in (0, 1e+06]"),
    (["bench", "--frames", "999999999"], "--frames: must be a whole number <= 10000000"),
    (["bench", "--pool", "100000"], "--pool: must be a whole number <= 1000"),
    (["demo", "--height", "100000"], "--height: must be a whole number <= 8192"),
    (["compare", "A", "B", "--resamples", "99999999"], "--resamples: must be a whole number <= 1000000"),
    (["train", "detector", "--data", "D", "--workers", "99999"], "--workers: must be a whole number in [0, 64]"),
    (["train", "detector", "--data", "D", "--threads", "99999"], "--threads: must be a whole number in [1, 256]"),
    (["train", "verifier", "--data", "D", "--threads", "0"], "--threads: must be a whole number in [1, 256]"),
])
def test_sizes_and_counts_that_would_exhaust_memory_are_refused_at_parse_time(tmp_path, capsys, argv, says):
    from trocarpose.cli import main

    needs_out = argv[0] in ("synth", "demo", "train", "compare") or argv[:2] == ["markers", "simulate"]
    rc = main(argv + (["--out", str(tmp_path / "o")] if needs_out else []))
    err = capsys.readouterr().err
    assert rc == 2 and says in err, err


def test_a_sessions_file_with_wrong_types_or_unknown_keys_is_one_line(tmp_path):
    from trocarpose.annotate.algorithm1 import load_sessions_json
    from trocarpose.errors import TrocarposeError

    f = tmp_path / "s.json"
    for sess, says in (({"images": 5, "reference": "r.png", "points": "p.json"}, '"images" must be a path (text), got a number'),
                       ({"images": "d", "reference": "r.png", "points": None}, '"points" must be a path (text), got null'),
                       ({"images": "d", "reference": "r.png", "points": "p.json", "camra": "c.yaml"},
                        'unknown key "camra" (did you mean "camera"?)')):
        f.write_text(json.dumps([sess]))
        with pytest.raises(TrocarposeError, match=re.escape(says)):
            load_sessions_json(f)
    f.write_text(json.dumps([{"images": "d", "reference": "r.png", "points": "p.json", "camera": None}]))
    assert load_sessions_json(f)[0].camera is None


def test_a_plot_path_matplotlib_cannot_write_is_refused_before_the_work(tmp_path, capsys):
    from trocarpose.cli import main

    rc = main(["calibrate", str(tmp_path), "--board", "aruco-grid:7x7:DICT_4X4_50:2:0.5", "--out",
               str(tmp_path / "c.yaml"), "--plot", str(tmp_path / "p.txt")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--plot" in err and "a plot is written as" in err and ".png" in err and "not .txt" in err
    assert not (tmp_path / "c.yaml").exists()


def test_the_demo_refuses_a_folder_whose_camera_file_it_did_not_write(tmp_path, capsys):
    from trocarpose.cli import main

    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "camera.json").write_text("{}")
    (tmp_path / "ds" / "test").mkdir()
    rc = main(["demo", "--out", str(tmp_path / "ds"), "--frames", "10", "--width", "160", "--height", "120", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "holds camera.json, but no earlier demo's ground truth" in err
    (tmp_path / "ds" / "ground_truth.jsonl").write_text('{"frame": 0}\n')  # not the demo's lines
    rc = main(["demo", "--out", str(tmp_path / "ds"), "--frames", "10", "--width", "160", "--height", "120", "--quiet"])
    assert rc == 2 and "holds camera.json" in capsys.readouterr().err
    assert (tmp_path / "ds" / "camera.json").read_text() == "{}"


def test_a_detector_config_with_a_zero_training_focal_length_is_refused():
    from trocarpose.detect.detector import DEFAULT_CONFIG, check_config
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match="train_focal_px must be a number > 0"):
        check_config({**DEFAULT_CONFIG, "train_focal_px": 0}, "detector.json")
    check_config({**DEFAULT_CONFIG, "train_focal_px": None}, "detector.json")


def test_non_finite_weights_are_named_before_an_export(tmp_path):
    import torch

    from trocarpose.errors import TrocarposeError
    from trocarpose.models import check_finite_weights

    with pytest.raises(TrocarposeError, match="1 weight tensor.s. are not finite .e.g. b.: the run diverged"):
        check_finite_weights(torch, {"a": torch.zeros(2), "b": torch.tensor([1.0, float("nan")]),
                                     "n": torch.tensor(3)}, tmp_path / "last.pt")


def test_outputs_beside_a_folder_input_are_judged_by_what_the_folder_reader_reads(tmp_path):
    """A frame folder's images and timestamps.csv are inputs; a video or a subfolder's file is not
    (a second `track frames --overlay frames/overlay.mp4` was refused)."""
    import argparse

    from trocarpose.cli import check_outputs_are_not_inputs
    from trocarpose.errors import TrocarposeError

    frames = tmp_path / "frames"
    (frames / "results").mkdir(parents=True)
    for name in ("000000.png", "timestamps.csv", "overlay.mp4", "results/overlay.mp4", "results/000001.png"):
        (frames / name).write_bytes(b"x")

    def check(**outs):
        check_outputs_are_not_inputs(argparse.Namespace(source=str(frames), **outs))

    for bad in ("000000.png", "timestamps.csv"):
        with pytest.raises(TrocarposeError, match="is a file of the input folder SOURCE"):
            check(out=str(frames / bad))
    check(out=str(frames / "results" / "poses.jsonl"), overlay=str(frames / "overlay.mp4"))
    check(overlay=str(frames / "results" / "overlay.mp4"))
    # a JSON written over somebody's photo, input or not
    with pytest.raises(TrocarposeError, match="is an existing image or video"):
        check(out=str(frames / "results" / "000001.png"))


def test_predict_overlays_never_replace_an_input(tmp_path, capsys):
    from trocarpose.cli import main

    cv2.imwrite(str(tmp_path / "a.png"), np.full((48, 64, 3), 90, np.uint8))
    before = (tmp_path / "a.png").read_bytes()
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": [[60, 0, 32], [0, 60, 24], [0, 0, 1]], "width": 64, "height": 48}))
    rc = main(["predict", str(tmp_path / "a.png"), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
               "--overlay", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "would write a.png over the input" in err and (tmp_path / "a.png").read_bytes() == before


def test_every_format_matplotlib_writes_is_a_plot_path(tmp_path):
    from trocarpose.evaluate.plots import check_plot_path

    import shutil

    from trocarpose.errors import TrocarposeError

    for name in ("p.png", "p.PNG", "p.tiff", "p.eps", "p.svg", "p.pdf"):
        check_plot_path(tmp_path / name)
    if shutil.which("xelatex") is None:  # listed by matplotlib, but written only with LaTeX
        with pytest.raises(TrocarposeError, match="a plot is written as"):
            check_plot_path(tmp_path / "p.pgf")


def test_a_demo_folder_keeps_the_users_files_and_drops_another_formats_input(tmp_path, capsys):
    from trocarpose.cli import main

    out = tmp_path / "d"
    args = ["demo", "--out", str(out), "--frames", "10", "--width", "160", "--height", "120", "--quiet"]
    assert main(args) == 0
    (out / "notes.txt").write_text("mine")
    assert main(args + ["--input-format", "jpg"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and not (out / "input.mp4").exists()
    assert main(args) == 0 and not (out / "frames").exists()


def test_the_command_lines_own_process_ignores_a_late_ctrl_c():
    """After its command, `trocarpose` (main() with no argv) only exits: a Ctrl-C landing then (just
    after track's last frame) killed it with status -2 and no message, its output complete."""
    import subprocess
    import sys

    code = ("import signal, sys; sys.argv = ['trocarpose', '--version']; from trocarpose.cli import main; "
            "rc = main(); print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "True"
    # a call with its own argv (a library, the tests) gets its handler back
    from trocarpose.cli import main
    import signal

    before = signal.getsignal(signal.SIGINT)
    main(["--version"])
    assert signal.getsignal(signal.SIGINT) is before
