"""Frame sources and writers: image folders, videos, ROS 1 / ROS 2 bags (written here with rosbags)."""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from trocarpose.errors import TrocarposeError
from trocarpose.io import ImageWriter, VideoWriter, open_source, open_writer, read_pose_topic, split_bag_spec


def _images(n=4, h=24, w=32, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_image_folder_order_timestamps_and_corrupt_frame(tmp_path):
    imgs = _images(4)
    for i, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), im)
    (tmp_path / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    (tmp_path / "notes.txt").write_text("ignored")
    src = open_source(str(tmp_path), fps=20)
    assert len(src) == 4
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.name for f in frames] == ["000000.png", "000001.png", "000002.png", "000003.png"]
    np.testing.assert_allclose([f.timestamp_s for f in frames], np.arange(4) / 20)
    assert frames[2].image is None and frames[2].error.startswith("cannot read 000002.png: ")
    np.testing.assert_array_equal(frames[3].image, imgs[3])  # the stream went on
    assert frames[0].image.dtype == np.uint8 and frames[0].image.shape == (24, 32, 3)


def test_image_folder_natural_sort_gray_and_timestamps_csv(tmp_path):
    for name in ("f10.png", "f2.png", "f1.png"):
        cv2.imwrite(str(tmp_path / name), np.full((8, 8), 100, np.uint8))  # gray -> BGR
    (tmp_path / "timestamps.csv").write_text("name,timestamp_s\nf1.png,0.5\nf2.png,0.75\nf10.png,1.25\n")
    frames = list(open_source(str(tmp_path)))
    assert [f.name for f in frames] == ["f1.png", "f2.png", "f10.png"]
    assert [f.timestamp_s for f in frames] == [0.5, 0.75, 1.25]
    assert frames[0].image.shape == (8, 8, 3)


def test_bad_sources_raise_clear_errors(tmp_path):
    with pytest.raises(TrocarposeError, match="no images found"):
        open_source(str(tmp_path))
    with pytest.raises(TrocarposeError, match="no such file or folder"):
        open_source(str(tmp_path / "missing"))
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"garbage")
    with pytest.raises(TrocarposeError, match="bad.mp4"):
        open_source(str(bad))
    with pytest.raises(TrocarposeError, match="bag not found"):
        open_source(str(tmp_path / "nope.bag") + ":/camera/image_raw")
    (tmp_path / "one.png").write_bytes(b"x")
    with pytest.raises(TrocarposeError, match="single image"):
        open_source(str(tmp_path / "one.png"))


def test_timestamps_csv_count_mismatch(tmp_path):
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "timestamps.csv").write_text("timestamp_s\n0.0\n")
    with pytest.raises(TrocarposeError, match="1 timestamps for 2 images"):
        open_source(str(tmp_path))


def test_video_roundtrip_and_writer_choice(tmp_path):
    imgs = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(5)]
    w = open_writer(tmp_path / "v.mp4", fps=25)
    assert isinstance(w, VideoWriter)
    with w:
        for im in imgs:
            w.write(im)
    src = open_source(str(tmp_path / "v.mp4"))
    frames = list(src)
    assert len(frames) == 5
    t = np.array([f.timestamp_s for f in frames])
    np.testing.assert_allclose(np.diff(t), 1 / 25, atol=2e-3)
    # mp4v is lossy: flat grey levels survive within a few DN
    assert abs(float(frames[3].image.mean()) - 120) < 6
    # --fps overrides the container's timing (a 120-fps recording stored as 25 fps)
    fast = [f.timestamp_s for f in open_source(str(tmp_path / "v.mp4"), fps=120.0)]
    np.testing.assert_allclose(fast, np.arange(5) / 120.0, atol=1e-12)
    folder = open_writer(tmp_path / "pngs")
    assert isinstance(folder, ImageWriter)
    folder.write(imgs[1])
    assert (tmp_path / "pngs" / "000000.png").exists()


def test_split_bag_spec(tmp_path):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    assert split_bag_spec(f"{bag}:/camera/image_raw") == (str(bag), "/camera/image_raw")
    assert split_bag_spec(f"{bag}:camera/image_raw") == (str(bag), "/camera/image_raw")  # the slash forgotten
    assert split_bag_spec("folder") == ("folder", None)


# ---------------------------------------------------------------------------------------------
def _image_msgs(store, ros1: bool):
    ts = store
    Image = ts.types["sensor_msgs/msg/Image"]
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]

    def header(k):
        stamp = Time(sec=100 + k, nanosec=250_000_000)
        return Header(seq=k, stamp=stamp, frame_id="cam") if ros1 else Header(stamp=stamp, frame_id="cam")

    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (6, 5, 3), dtype=np.uint8)
    gray = rng.integers(0, 256, (6, 5), dtype=np.uint8)
    bgra = np.dstack([bgr, np.full((6, 5), 255, np.uint8)])
    msgs, expect = [], []
    for k, (enc, arr, out) in enumerate([
        ("bgr8", bgr, bgr),
        ("rgb8", bgr[:, :, ::-1].copy(), bgr),
        ("mono8", gray, cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)),
        ("bgra8", bgra, bgr),
    ]):
        ch = 1 if arr.ndim == 2 else arr.shape[2]
        msgs.append(("sensor_msgs/msg/Image", Image(header=header(k), height=6, width=5, encoding=enc, is_bigendian=0,
                                                   step=5 * ch, data=np.ascontiguousarray(arr).reshape(-1))))
        expect.append(out)
    ok, png = cv2.imencode(".png", bgr)
    msgs.append(("sensor_msgs/msg/CompressedImage", Compressed(header=header(4), format="png", data=png.reshape(-1))))
    expect.append(bgr)
    msgs.append(("sensor_msgs/msg/Image", Image(header=header(5), height=6, width=5, encoding="yuv422", is_bigendian=0,
                                               step=10, data=np.zeros(60, np.uint8))))
    expect.append(None)
    return msgs, expect


def _pose_msgs(store, ros1: bool):
    PoseStamped = store.types["geometry_msgs/msg/PoseStamped"]
    Pose = store.types["geometry_msgs/msg/Pose"]
    Point = store.types["geometry_msgs/msg/Point"]
    Quat = store.types["geometry_msgs/msg/Quaternion"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    out = []
    for k in range(3):
        st = Time(sec=10, nanosec=k * 100_000_000)
        h = Header(seq=k, stamp=st, frame_id="em") if ros1 else Header(stamp=st, frame_id="em")
        out.append(PoseStamped(header=h, pose=Pose(position=Point(x=0.001 * k, y=0.002, z=-0.5), orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0))))
    return out


def _write_bag(path, ros1: bool):
    from rosbag_writer import typestore, write_bag

    store = typestore(ros1)
    msgs, expect = _image_msgs(store, ros1)
    # One topic may carry one type only: compressed frames get their own topic.
    write_bag(path, ros1, {
        "/cam/image_raw": ("sensor_msgs/msg/Image", [m for typ, m in msgs if typ.endswith("/Image")]),
        "/cam/image_raw/compressed": ("sensor_msgs/msg/CompressedImage",
                                      [m for typ, m in msgs if typ.endswith("/CompressedImage")]),
        "/em/pose": ("geometry_msgs/msg/PoseStamped", _pose_msgs(store, ros1)),
    })
    return expect


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_bag_images_and_poses(tmp_path, ros1):
    bag = tmp_path / ("rec.bag" if ros1 else "rec2")
    expect = _write_bag(bag, ros1)
    src = open_source(f"{bag}:/cam/image_raw")
    assert len(src) == 5
    frames = list(src)
    raw_expect = [e for k, e in enumerate(expect) if k != 4]  # index 4 went to the compressed topic
    for f, e in zip(frames, raw_expect):
        if e is None:
            assert f.image is None and "yuv422" in f.error
        else:
            np.testing.assert_array_equal(f.image, e)
    np.testing.assert_allclose(frames[0].timestamp_s, 100.25)
    comp = list(open_source(f"{bag}:/cam/image_raw/compressed"))
    assert len(comp) == 1
    np.testing.assert_array_equal(comp[0].image, expect[4])
    np.testing.assert_allclose(comp[0].timestamp_s, 104.25)
    t, p, q = read_pose_topic(bag, "/em/pose")
    np.testing.assert_allclose(t, [10.0, 10.1, 10.2])
    np.testing.assert_allclose(p, [[0, 2, -500], [1, 2, -500], [2, 2, -500]])  # metres -> mm
    np.testing.assert_allclose(q[:, 3], 1.0)
    with pytest.raises(TrocarposeError, match="no topic /nope.*topics: /cam/image_raw"):
        open_source(f"{bag}:/nope")
    with pytest.raises(TrocarposeError, match="not an image topic"):
        open_source(f"{bag}:/em/pose")
    with pytest.raises(TrocarposeError, match="give the image topic"):
        open_source(str(bag))  # two image topics: ambiguous
    # a pose topic is a reference stream for `markers evaluate` (here as the truth)
    import json

    from trocarpose.cli import main

    est = tmp_path / "est.csv"
    est.write_text("timestamp_s,x_mm,y_mm,z_mm\n10.0,0,2,-500\n10.05,0.5,2,-500\n10.1,1,2,-500\n10.2,2,2,-500\n")
    out = tmp_path / "r.json"
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", f"{bag}:/em/pose", "--out", str(out),
                 "--no-plot"]) == 0
    r = json.loads(out.read_text())
    assert r["n"] == 4 and r["paired_by"] == "timestamp" and r["euclidean"]["rmse"] == pytest.approx(0.0, abs=1e-9)


def _jpeg_with_orientation(path, img, orientation):
    from PIL import Image

    im = Image.fromarray(img[:, :, ::-1].copy())
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(path, quality=95, exif=exif.tobytes())


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_display_to_stored_agrees_with_opencv(tmp_path, orientation):
    """A point found in the image as OpenCV turns it by its EXIF tag maps back to where it is stored."""
    import cv2

    from trocarpose.io.images import exif_display_to_stored, exif_orientation

    W, H = 96, 64
    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, (70, 15), 4, (255, 255, 255), -1)  # off every axis of symmetry
    path = tmp_path / f"o{orientation}.jpg"
    _jpeg_with_orientation(path, img, orientation)
    assert exif_orientation(path) == orientation
    shown = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)  # turned as a viewer turns it
    assert shown.shape == ((W, H) if orientation >= 5 else (H, W))
    m = cv2.moments((shown > 128).astype(np.uint8))
    uv_shown = np.array([[m["m10"] / m["m00"], m["m01"] / m["m00"]]])
    assert exif_display_to_stored(uv_shown, orientation, W, H) == pytest.approx(np.array([[70.0, 15.0]]), abs=0.2)
    assert exif_orientation(tmp_path / "missing.jpg") == 1


def test_photos_in_formats_opencv_cannot_read_are_named_once(tmp_path, caplog):
    import cv2

    from trocarpose.io.frames import image_files

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "IMG_0001.HEIC").write_bytes(b"\x00\x00\x00\x18ftypheic")
    (tmp_path / "notes.txt").write_text("not a photo")
    assert image_files(tmp_path) == [tmp_path / "a.png"]
    assert image_files(tmp_path) == [tmp_path / "a.png"]
    err = _said(caplog)
    assert err.count("1 photo(s) in a format that cannot be read here, left out (HEIC; e.g. IMG_0001.HEIC)") == 1
    assert "notes.txt" not in err


def _said(caplog) -> str:
    """The notes given since the last call: used as a library, they are warnings of the
    "trocarpose" logger (a command prints them on stderr)."""
    text = caplog.text
    caplog.clear()
    return text
