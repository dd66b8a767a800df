"""Inputs at the edges of what readers, cameras and the detector take: damaged JPEGs, names that
are not UTF-8, blank frames, odd image sizes, lens files that say too little."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from trocarpose.camera import Camera, load_camera
from trocarpose.errors import TrocarposeError
from trocarpose.io import open_source
from trocarpose.io.frames import blank_problem, to_bgr8
from trocarpose.io.images import opencv_path, read_image_file


def _photo(h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), np.uint8), (0, 0), 3)
    cv2.circle(img, (w // 2, h // 2), 12, (40, 50, 60), -1)
    return img


def test_a_jpeg_damaged_in_the_middle_is_refused_and_one_with_bytes_after_its_end_is_read(tmp_path):
    data = cv2.imencode(".jpg", _photo(480, 640), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    bad = bytearray(data)
    k = int(len(bad) * 0.3)
    bad[k:k + 64] = bytes([0xFF]) * 64  # a damaged run: libjpeg decodes the rest as garbage, with a warning only
    (tmp_path / "rot.jpg").write_bytes(bytes(bad))
    img, why = read_image_file(tmp_path / "rot.jpg")
    assert img is None and why == "corrupt JPEG data (libjpeg: premature end of data segment)"
    # a phone's motion photo (a video after the end marker), a stray newline and an encoder's padding
    # before the end marker are whole images
    for name, blob in (("motion.jpg", data + b"\x00\x00\x00\x18ftypmp42" + bytes(500)), ("nl.jpg", data + b"\n"),
                       ("pad.jpg", data[:-2] + bytes(100) + b"\xff\xd9")):
        (tmp_path / name).write_bytes(blob)
        img, why = read_image_file(tmp_path / name)
        assert why is None and np.array_equal(img, cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    # the damage check does not need a stderr (a daemon started with 2>&-) or a temporary folder
    import subprocess
    import sys

    code = ("import sys; from trocarpose.io.images import read_image_file; "
            f"sys.stdout.write(str(read_image_file({str(tmp_path / 'rot.jpg')!r})[1]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=False, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                       env={**os.environ, "TMPDIR": "/proc"}, text=True, timeout=60)
    assert r.stdout == "corrupt JPEG data (libjpeg: premature end of data segment)"
    r = subprocess.run(["sh", "-c", f"{sys.executable} -c \"{code}\" 2>&-"], stdout=subprocess.PIPE, text=True, timeout=60)
    assert r.stdout == "corrupt JPEG data (libjpeg: premature end of data segment)"
    # in a stream the damaged frame is a per-frame error, and the frames around it come
    d = tmp_path / "frames"
    d.mkdir()
    for i, blob in enumerate((data, bytes(bad), data)):
        (d / f"{i}.jpg").write_bytes(blob)
    frames = list(open_source(str(d)))
    assert [f.error is None for f in frames] == [True, False, True] and "corrupt JPEG data" in frames[1].error


def test_names_that_are_not_utf8_are_refused_before_opencv_crashes_on_them(tmp_path):
    bad = os.fsdecode(os.path.join(os.fsencode(tmp_path), b"caf\xe9.avi"))
    with pytest.raises(TrocarposeError, match=r"caf\\xe9.avi: the file name is not valid UTF-8"):
        opencv_path(bad)
    assert opencv_path(tmp_path / "ü 名前.png").endswith("ü 名前.png")
    Path(bad).write_bytes(b"not a video")
    with pytest.raises(TrocarposeError, match="not valid UTF-8"):
        list(open_source(bad))
    cam = os.fsdecode(os.path.join(os.fsencode(tmp_path), b"cam\xe9.yaml"))
    Path(cam).write_text("%YAML:1.0\n---\nimage_width: 64\n")
    with pytest.raises(TrocarposeError, match="not valid UTF-8"):
        load_camera(cam)


def test_names_that_are_not_utf8_are_valid_text_in_json_lines_and_predict_entries(tmp_path):
    import io

    from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
    from trocarpose.detect.predict import _predict_one
    from trocarpose.io.images import shown_name
    from trocarpose.track import Tracker
    from trocarpose.track.stream import run_stream

    assert shown_name(os.fsdecode(b"/d/caf\xe9.jpg")) == "/d/caf\\xe9.jpg" and shown_name("ü.png") == "ü.png"
    d = tmp_path / "frames"
    d.mkdir()
    cv2.imwrite(str(d / "0001.png"), draw_frame([(60, 80)]))
    (d / os.fsdecode(b"0002caf\xe9.png")).write_bytes(cv2.imencode(".png", draw_frame([(62, 80)]))[1].tobytes())
    (d / os.fsdecode(b"0003caf\xe9.png")).write_bytes(b"not a png")
    buf = io.StringIO()
    run_stream(open_source(str(d)), Tracker(small_camera(), (BlobDetector(), DepthPose()), min_hits=1), buf)
    lines = buf.getvalue().splitlines()
    lines[-1].encode("utf-8")  # a lone surrogate would not encode (strict JSON readers refuse it)
    recs = [json.loads(x) for x in lines[:3]]
    for x in lines[:3]:
        x.encode("utf-8")
    assert [r.get("image") for r in recs] == ["0001.png", "0002caf\\xe9.png", "0003caf\\xe9.png"]
    assert recs[1]["trocars"] and "0003caf\\xe9.png" in recs[2]["error"]
    entries, errors = [], []
    missing = Path(os.fsdecode(os.path.join(os.fsencode(tmp_path), b"gone\xe9.jpg")))
    _predict_one(missing, "x.png", None, None, None, False, None, None, entries, errors)
    assert entries[0]["image"].endswith("gone\\xe9.jpg") and errors[0].endswith("gone\\xe9.jpg: image not found")
    json.dumps(entries, ensure_ascii=False).encode("utf-8")


def test_overlay_names_are_distinct_and_writable():
    from trocarpose.detect.predict import overlay_names

    paths = [Path("A/img.jpg"), Path("B/img.jpg"), Path("C/img_2.jpg"), Path("D/IMG.png"),
             Path(os.fsdecode(b"caf\xe9.jpg"))]
    names = overlay_names(paths)
    assert names == ["img.png", "img_3.png", "img_2.png", "IMG_4.png", "caf_.png"]
    assert len({n.lower() for n in names}) == len(names)


def test_float_images_that_overshoot_1_are_0_1_data():
    f = np.full((4, 4), 0.5, np.float32)
    f[0, 0] = 1.02  # a highlight after a colour step: not 0-255 data (an all-black frame)
    out = to_bgr8(f)
    assert out[1, 1, 0] == 128 and out[0, 0, 0] == 255
    assert to_bgr8(np.full((4, 4), 3.0, np.float32)).max() == 3  # clearly 0-255 data


def test_blank_frames_have_a_status_and_the_tracks_keep_their_ids():
    from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
    from trocarpose.track import Tracker

    assert blank_problem(np.zeros((48, 64, 3), np.uint8)) == "blank frame (every pixel 0): no picture from the camera?"
    assert "every pixel 127-129" in blank_problem(np.random.default_rng(0).integers(127, 130, (48, 64, 3)).astype(np.uint8))
    assert blank_problem(draw_frame([])) is None and blank_problem(_photo()) is None
    blue = np.zeros((48, 64, 3), np.uint8)
    blue[..., 0] = 255  # a grabber's "no signal" screen
    assert blank_problem(blue) == "blank frame (every pixel the colour (255, 0, 0)): no picture from the camera?"
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), min_hits=1)
    img = draw_frame([(60, 80), (220, 150)])
    for i in range(3):
        ids = sorted(t.track_id for t in tr.update(img, i / 30))
    with pytest.raises(TrocarposeError, match="blank frame"):
        tr.update(np.full(img.shape, 255, np.uint8), 3 / 30)
    assert sorted(t.track_id for t in tr.update(img, 4 / 30)) == ids


def test_a_broken_link_in_a_folder_is_an_unreadable_frame_not_a_missing_one(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    cv2.imwrite(str(d / "0001.png"), _photo())
    os.symlink(tmp_path / "nowhere" / "0002.png", d / "0002.png")
    cv2.imwrite(str(d / "0003.png"), _photo())
    frames = list(open_source(str(d)))
    assert [f.name for f in frames] == ["0001.png", "0002.png", "0003.png"]
    assert frames[1].image is None and "broken symbolic link (to " in frames[1].error and "nowhere/0002.png)" in frames[1].error
    assert frames[2].timestamp_s == pytest.approx(2 / 30)


def test_a_video_whose_first_frame_is_damaged_goes_on(tmp_path):
    from test_bad_input import write_mjpg_avi

    path = tmp_path / "v.avi"
    write_mjpg_avi(path, 6)
    data = bytearray(path.read_bytes())
    starts = [k for k in range(len(data) - 1) if data[k:k + 2] == b"\xff\xd8"]
    half = (starts[1] - starts[0]) // 2
    data[starts[0]:starts[0] + half] = bytes(half)
    (tmp_path / "d.avi").write_bytes(bytes(data))
    frames = list(open_source(str(tmp_path / "d.avi")))
    assert frames[0].image is None and "frame 0 could not be decoded" in frames[0].error
    assert [f.index for f in frames] == list(range(6)) and all(f.error is None for f in frames[1:])


def _write_json(path, d):
    path.write_text(json.dumps(d))
    return path


def test_camera_files_that_say_too_little_get_a_note_or_a_refusal(tmp_path, caplog):
    K = [[1075.0, 0, 639.5], [0, 1075.0, 479.5], [0, 0, 1]]
    # a 640x480 calibration with the size edited to 1280x960: accepted (cropped sensors exist), with a note
    load_camera(_write_json(tmp_path / "k640.json", {"K": [[537.5, 0, 319.75], [0, 537.5, 239.75], [0, 0, 1]],
                                                     "width": 1280, "height": 960}))
    assert "principal point (319.75, 239.75) is -25 % / -25 %" in _said(caplog)
    # a lens that is nearly folded at the corners
    load_camera(_write_json(tmp_path / "near.json", {"K": K, "dist": [-0.26, 0, 0, 0, 0], "width": 1280, "height": 960}))
    err = _said(caplog)
    assert "squeezes the image border" in err and "radial derivative 0.19" in err
    load_camera(tmp_path / "near.json")
    assert _said(caplog) == ""  # said once
    load_camera(_write_json(tmp_path / "barrel.json", {"K": K, "dist": [-0.3, 0.1, 0, 0, 0], "width": 1280, "height": 960}))
    assert _said(caplog) == ""
    # cv2.fisheye's layout: 4 coefficients under D; named by "model", refused; unnamed, a note
    with pytest.raises(TrocarposeError, match="'fisheye' is not supported"):
        load_camera(_write_json(tmp_path / "fe.json", {"K": K, "D": [0.05, -0.01, 0.002, -0.001], "width": 1280,
                                                       "height": 960, "model": "fisheye"}))
    load_camera(_write_json(tmp_path / "d4.json", {"K": K, "D": [0.05, -0.01, 0.002, -0.001], "width": 1280, "height": 960}))
    assert "not cv2.fisheye's k1-k4" in _said(caplog)
    for make in ("acA1920-40uc", "OmniVision OV9281", "wide-FOV", "Kameinfo", "Basler atan-2"):  # not lens models
        load_camera(_write_json(tmp_path / "make.json", {"K": K, "width": 1280, "height": 960, "model": make}))
    with pytest.raises(TrocarposeError, match="camera_model 'Kannala-Brandt' is not supported"):
        load_camera(_write_json(tmp_path / "kb.json", {"K": K, "width": 1280, "height": 960,
                                                       "camera_model": "Kannala-Brandt"}))
    # an OpenCV FileStorage file with K and D nodes
    fs = cv2.FileStorage(str(tmp_path / "kd.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.write("K", np.array(K))
    fs.write("D", np.array([[-0.2, 0.05, 0.0, 0.0, 0.0]]))
    fs.release()
    cam = load_camera(tmp_path / "kd.yaml")
    assert cam.fx == 1075.0 and cam.dist[0] == -0.2


def test_the_detector_stretches_instead_of_padding_and_follows_the_camera_scale(caplog):
    from trocarpose.detect import Detector
    from trocarpose.detect.detector import preprocess

    x, sx, sy = preprocess(np.zeros((960, 1280, 3), np.uint8), 0.5, 16, [0.5] * 3, [0.25] * 3)
    assert x.shape == (1, 3, 480, 640) and (sx, sy) == (0.5, 0.5)
    # 1280x720 at 0.5 is 640x360: stretched to 368 rows (2 %), no grey band under the image
    x, sx, sy = preprocess(np.full((720, 1280, 3), 255, np.uint8), 0.5, 16, [0.5] * 3, [0.25] * 3)
    assert x.shape == (1, 3, 368, 640) and sx == 0.5 and sy == pytest.approx(368 / 720)
    assert np.allclose(x, 2.0)
    # a tiny image would be stretched by far more: padded as before
    x, sx, sy = preprocess(np.full((40, 40, 3), 255, np.uint8), 0.5, 16, [0.5] * 3, [0.25] * 3)
    assert x.shape == (1, 3, 32, 32) and sx == 0.5 and np.allclose(x[0, :, 20:], 0.0)

    det = Detector.from_dir()
    assert det.match_camera(Camera.default()) == 0.5
    assert det.match_camera(Camera.default(1280, 960, f=1000.0)) == 0.5  # inside the training jitter
    assert _said(caplog) == ""
    assert det.match_camera(Camera.default(640, 480)) == 1.0  # f 537.5 px: trocars half the trained size
    assert _said(caplog) == ""  # said with the first detection (after any option's error)
    det.detect(np.zeros((480, 640, 3), np.uint8))
    assert "images are fed to it at scale 1 (not 0.5)" in _said(caplog)
    assert det.match_camera(Camera.default()) == 0.5
    det.detect(np.zeros((960, 1280, 3), np.uint8))
    assert "not 0.5" not in _said(caplog)  # back at the trained scale: nothing to say

    # Two trackers on cameras of different focal lengths share one loaded pair: each has its own
    # input scale, and the shared detector keeps its own (one used to retune the other's).
    from trocarpose.pose import PoseEstimator
    from trocarpose.track import Tracker

    pose = PoseEstimator.from_dir()
    big = Tracker(Camera.default(), (det, pose))
    small = Tracker(Camera.default(640, 480), (det, pose))
    assert big.detector.config["input_scale"] == 0.5 and small.detector.config["input_scale"] == 1.0
    assert det.config["input_scale"] == 0.5 and big.detector.session is small.detector.session is det.session


def test_an_empty_threshold_scan_is_an_error():
    from trocarpose.evaluate.run import _parse_thresholds

    assert _parse_thresholds(None) is None and _parse_thresholds("0.3, 0.4") == [0.3, 0.4]
    for text in ("", " ", ",", "0.3,x"):
        with pytest.raises(TrocarposeError, match="expected comma-separated numbers"):
            _parse_thresholds(text)


def test_distorted_synth_labels_count_the_whole_silhouette_of_a_trocar_cut_by_the_border(tmp_path):
    """With --distort the amodal box and the pinhole silhouette lie tens of pixels apart at the
    border, so px_count_all must come from the silhouette as the lens captures it: visib_fract
    was 1.0 for trocars 2-44 % in view."""
    from trocarpose.camera import save_camera
    from trocarpose.cli import main
    from trocarpose.datasets.bop import load_bop

    lens = Camera(K=np.array([[270.0, 0, 159.5], [0, 270.0, 119.5], [0, 0, 1]]), width=320, height=240,
                  dist=np.array([0.2, 0, 0, 0, 0]))
    save_camera(lens, tmp_path / "lens.json")
    assert main(["synth", "--out", str(tmp_path / "d"), "--count", "16", "--seed", "2", "--camera",
                 str(tmp_path / "lens.json"), "--distort", "--workers", "1", "--no-progress", "--split", "test"]) == 0
    cut = 0
    for s in load_bop(tmp_path / "d", "test"):
        for i in s.instances:
            x, y, w, h = i.bbox_obj
            inside = max(0, min(x + w, 320) - max(x, 0)) * max(0, min(y + h, 240) - max(y, 0)) / max(w * h, 1)
            if inside < 0.9:  # the share of its box in the image bounds the share of it in view
                cut += 1
                assert i.visib_fract < inside + 0.15, (s.im_id, i.bbox_obj, i.visib_fract)
    assert cut >= 2


def test_bag_frames_backgrounds_and_multi_page_checks_read_like_files(tmp_path):
    from types import SimpleNamespace

    from trocarpose.io.bags import decode_image_msg
    from trocarpose.synth.backgrounds import load_user_backgrounds

    data = cv2.imencode(".jpg", _photo(480, 640))[1].tobytes()
    bad = bytearray(data)
    bad[len(bad) // 3:len(bad) // 3 + 64] = bytes([0xFF]) * 64
    assert decode_image_msg(SimpleNamespace(format="jpeg", data=data)).shape == (480, 640, 3)
    with pytest.raises(ValueError, match="corrupt JPEG data"):  # a ROS CompressedImage damaged on the way
        decode_image_msg(SimpleNamespace(format="jpeg", data=bytes(bad)))
    # backgrounds: a motion photo is fine, a broken link is named
    bg = tmp_path / "bg"
    bg.mkdir()
    (bg / "motion.jpg").write_bytes(data + b"\x00\x00\x00\x18ftypmp42" + bytes(300))
    assert load_user_backgrounds(bg) == [bg / "motion.jpg"]
    os.symlink(tmp_path / "gone.jpg", bg / "z.jpg")
    with pytest.raises(TrocarposeError, match="z.jpg: cannot use this background \\(a broken link\\)"):
        load_user_backgrounds(bg)
    # a multi-page TIFF whose name is not UTF-8 is still counted (cv2.imcount would crash on the name)
    name = os.fsdecode(os.path.join(os.fsencode(tmp_path), b"p\xe9ges.tiff"))
    pages = [np.full((8, 8), 40 * i, np.uint8) for i in range(3)]
    assert cv2.imwritemulti(str(tmp_path / "pages.tiff"), pages)
    Path(name).write_bytes((tmp_path / "pages.tiff").read_bytes())
    img, why = read_image_file(name)
    assert img is None and why.startswith("3 frames in one file")


def test_a_detector_that_does_not_say_its_training_focal_length_keeps_its_scale(tmp_path):
    import shutil

    from trocarpose.detect import Detector
    from trocarpose.models import default_model_dir

    shutil.copy(default_model_dir() / "detector.onnx", tmp_path / "detector.onnx")
    cfg = json.loads((default_model_dir() / "detector.json").read_text())
    cfg.pop("onnx_sha256")  # else it is known as the shipped network (a copy keeps its 1075 px)
    (tmp_path / "detector.json").write_text(json.dumps(cfg))
    det = Detector.from_dir(tmp_path)  # a user's model, trained on their own camera
    assert "train_focal_px" not in det.config and det.match_camera(Camera.default(640, 480)) == 0.5
    cfg = json.loads((tmp_path / "detector.json").read_text())
    cfg.update(train_focal_px=1075.0, pyramid=[{"scale": 0.5, "min_size_px": 0.0}, {"scale": 0.75, "min_size_px": 0.0}])
    (tmp_path / "detector.json").write_text(json.dumps(cfg))
    det = Detector.from_dir(tmp_path)
    assert det.match_camera(Camera.default(640, 480)) == 1.0
    assert [lv["scale"] for lv in det.pyramid] == [1.0, 1.0]
    assert det.match_camera(Camera.default()) == 0.5
    assert [lv["scale"] for lv in det.pyramid] == [0.5, 0.75]  # restored, not rescaled twice


def test_motion_jpeg_frames_are_decoded_here_so_damage_and_other_sizes_show(tmp_path):
    """FFmpeg conceals a damaged MJPEG frame and scales a frame of another size to the first one's;
    read as raw packets, both show: the damaged frame is a status, the other size arrives as it is."""
    import struct

    from test_bad_input import write_mjpg_avi

    path = tmp_path / "v.avi"
    write_mjpg_avi(path, 6)
    data = bytearray(path.read_bytes())
    chunks, i = [], data.find(b"movi")
    while (i := data.find(b"00dc", i)) >= 0:
        n = struct.unpack("<I", data[i + 4:i + 8])[0]
        if data[i + 8:i + 10] == b"\xff\xd8":
            chunks.append((i + 8, n))
            i += 8 + n
        else:
            i += 4
    assert len(chunks) == 6
    off, n = chunks[2]
    small = cv2.imencode(".jpg", _photo(32, 64))[1].tobytes()  # a 16:9-like crop of the sensor
    assert len(small) <= n
    data[off:off + n] = small + bytes(n - len(small))
    off, n = chunks[4]
    data[off + n // 2:off + n // 2 + 16] = bytes([0xFF]) * 16
    (tmp_path / "d.avi").write_bytes(bytes(data))
    src = open_source(str(tmp_path / "d.avi"))
    assert src.raw_jpeg
    frames = list(src)
    assert [f.index for f in frames] == list(range(6))
    assert frames[2].image.shape == (32, 64, 3) and frames[2].error is None
    assert frames[4].image is None and "could not be decoded (corrupt JPEG data" in frames[4].error
    assert all(frames[k].image.shape == (48, 64, 3) for k in (0, 1, 3, 5))


def test_a_burst_of_damaged_motion_jpeg_frames_does_not_end_the_video(tmp_path):
    from test_bad_input import write_mjpg_avi

    path = tmp_path / "v.avi"
    write_mjpg_avi(path, 40)
    data = bytearray(path.read_bytes())
    starts = [k for k in range(len(data) - 1) if data[k:k + 2] == b"\xff\xd8"]
    for k in range(5, 35):  # 30 damaged frames in a row, more than FFmpeg's failed reads may run
        half = (starts[k + 1] - starts[k]) // 2
        data[starts[k]:starts[k] + half] = bytes(half)  # its headers gone: no decoder reads it
    (tmp_path / "d.avi").write_bytes(bytes(data))
    frames = list(open_source(str(tmp_path / "d.avi")))
    assert [f.index for f in frames] == list(range(40))
    assert [f.error is None for f in frames] == [not 5 <= k < 35 for k in range(40)]


def test_eval_outputs_are_written_whole_before_a_stop_acts(tmp_path, monkeypatch):
    import signal

    import trocarpose.evaluate.run as run

    calls = []
    real = run._write_outputs

    def slow(out, *args):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C between two files
        calls.append("after the stop")
        real(out, *args)

    monkeypatch.setattr(run, "_write_outputs", slow)
    m = {"n_gt": 0}
    err = {"axis_deg": np.zeros(0), "t_signed": np.zeros((0, 3))}
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # (a pytest-xdist worker ignores SIGINT)
    try:
        with pytest.raises(KeyboardInterrupt):
            run.write_outputs(tmp_path / "e", m, err, [], [], [], {"detect_only": True}, image_rows=[])
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    finally:
        signal.signal(signal.SIGINT, before)
    assert calls == ["after the stop"] and (tmp_path / "e" / "per_image.csv").is_file()
    assert (tmp_path / "e" / "per_sample.csv").read_text().startswith("scene_id,im_id,gt_id")


def test_the_fingerprint_of_a_split_with_a_broken_link_is_made(tmp_path):
    from trocarpose.datasets.bop import dataset_fingerprint

    rgb = tmp_path / "test" / "000000" / "rgb"
    rgb.mkdir(parents=True)
    (rgb / "000000.png").write_bytes(b"x")
    os.symlink(tmp_path / "gone.png", rgb / "000001.png")
    assert len(dataset_fingerprint(tmp_path, "test")) == 12 and len(dataset_fingerprint(tmp_path, "test", mtimes=False)) == 12


def test_a_folder_with_timestamps_has_their_frame_rate(tmp_path):
    d = tmp_path / "f"
    d.mkdir()
    for i in range(4):
        cv2.imwrite(str(d / f"{i}.png"), _photo(24, 32, seed=i))
    (d / "timestamps.csv").write_text("name,timestamp_s\n" + "".join(f"{i}.png,{i / 100:.4f}\n" for i in range(4)))
    src = open_source(str(d))
    assert src.fps == pytest.approx(100.0)  # what an overlay video of it is written at
    assert [f.timestamp_s for f in src] == pytest.approx([0.0, 0.01, 0.02, 0.03])


def _said(caplog) -> str:
    """The notes given since the last call: used as a library, they are warnings of the
    "trocarpose" logger (a command prints them on stderr)."""
    text = caplog.text
    caplog.clear()
    return text


def test_datasets_are_read_as_predict_reads_frames(tmp_path):
    """A 12-bit camera's PNG and an EXIF-turned JPEG: eval and training (BOP, COCO, the detector's
    reader, at full and half size) see the pixels `predict` sees, not a near-black 16-bit image
    divided by 256, nor a turned one."""
    from PIL import Image

    from trocarpose.detect.data import read_image
    from trocarpose.io.frames import read_bgr8

    twelve = np.clip(_photo(96, 128).astype(np.uint16) * 16, 0, 4095)
    cv2.imwrite(str(tmp_path / "twelve.png"), twelve)
    seen = to_bgr8(read_image_file(tmp_path / "twelve.png", cv2.IMREAD_UNCHANGED)[0])  # predict's reading
    assert seen.max() > 100 and np.array_equal(read_bgr8(tmp_path / "twelve.png"), seen)  # not max // 256 < 16
    assert np.array_equal(read_image(tmp_path / "twelve.png"), seen)
    assert read_image(tmp_path / "twelve.png", reduce2=True).shape == (48, 64, 3)
    assert read_image(tmp_path / "twelve.png", reduce2=True).max() > 100
    im = Image.fromarray(cv2.cvtColor(_photo(40, 80), cv2.COLOR_BGR2RGB))
    exif = im.getexif()
    exif[0x0112] = 6  # "turn 90° to show": the pixel grid is still 80 x 40
    im.save(tmp_path / "turned.jpg", quality=95, exif=exif.tobytes())
    assert read_image(tmp_path / "turned.jpg").shape == (40, 80, 3)
    assert read_image(tmp_path / "turned.jpg", reduce2=True).shape == (20, 40, 3)
