"""``--camera BAG:TOPIC``: the camera of a ROS 1 / ROS 2 bag's sensor_msgs/CameraInfo topic
(bags written with rosbags: tests/rosbag_writer.py)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbag_writer import typestore, write_bag
from trocarpose.camera import load_camera
from trocarpose.errors import TrocarposeError

K = [800.0, 0.0, 319.5, 0.0, 810.0, 239.5, 0.0, 0.0, 1.0]
D = [-0.1, 0.02, 0.001, -0.002, 0.0]
INFO = "sensor_msgs/msg/CameraInfo"
IMAGE = "sensor_msgs/msg/Image"


def _header(store, ros1: bool, t: float):
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    st = Time(sec=int(t), nanosec=round((t - int(t)) * 1e9))
    return Header(seq=0, stamp=st, frame_id="cam") if ros1 else Header(stamp=st, frame_id="cam")


def camera_info(store, ros1: bool, t: float = 10.0, k=K, d=D, width=640, height=480, model="plumb_bob",
                binning=(0, 0), roi=(0, 0, 0, 0)):
    """A CameraInfo message in the bag's own field names (ROS 1: K, D, R, P; ROS 2: k, d, r, p)."""
    Info = store.types[INFO]
    Roi = store.types["sensor_msgs/msg/RegionOfInterest"]
    mats = {"d": np.asarray(d, float), "k": np.asarray(k, float), "r": np.eye(3).ravel(),
            "p": np.hstack([np.asarray(k, float).reshape(3, 3), np.zeros((3, 1))]).ravel()}
    mats = {(key.upper() if ros1 else key): v for key, v in mats.items()}
    return Info(header=_header(store, ros1, t), height=height, width=width, distortion_model=model,
                binning_x=binning[0], binning_y=binning[1],
                roi=Roi(x_offset=roi[0], y_offset=roi[1], height=roi[3], width=roi[2], do_rectify=False), **mats)


def image(store, ros1: bool, t: float = 10.0, width=640, height=480):
    Image = store.types[IMAGE]
    return Image(header=_header(store, ros1, t), height=height, width=width, encoding="mono8", is_bigendian=0,
                 step=width, data=np.zeros(width * height, np.uint8))


def _bag(tmp_path, ros1: bool, name="rec", **topics):
    return write_bag(tmp_path / (f"{name}.bag" if ros1 else name), ros1, topics)


ROS = pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])


@ROS
def test_camera_from_bag_topic_and_alone(tmp_path, ros1):
    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, [camera_info(s, ros1, 10.0), camera_info(s, ros1, 10.1)]),
                                  "/cam/image_raw": (IMAGE, [image(s, ros1)])})
    for spec in (f"{bag}:/cam/camera_info", f"{bag}:cam/camera_info", str(bag)):
        cam = load_camera(spec)
        np.testing.assert_allclose(cam.K.ravel(), K)
        np.testing.assert_allclose(cam.dist, D)
        assert cam.size == (640, 480)
    if not ros1:  # a ROS 2 storage file names its folder's bag
        db = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
        assert load_camera(f"{db}:/cam/camera_info").size == (640, 480)


@ROS
def test_bag_camera_errors_name_bag_and_topic(tmp_path, ros1):
    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/a/camera_info": (INFO, [camera_info(s, ros1)]),
                                  "/b/camera_info": (INFO, [camera_info(s, ros1)]),
                                  "/cam/image_raw": (IMAGE, [image(s, ros1)]),
                                  "/empty/camera_info": (INFO, [])})
    with pytest.raises(TrocarposeError, match=r"give the camera_info topic as BAG:TOPIC \(3 camera_info topics; "
                                              r"topics: /a/camera_info .*/b/camera_info"):
        load_camera(str(bag))
    with pytest.raises(TrocarposeError, match="no topic /nope .*topics: /a/camera_info"):
        load_camera(f"{bag}:/nope")
    with pytest.raises(TrocarposeError, match="topic /cam/image_raw is sensor_msgs/msg/Image, not a camera_info topic"):
        load_camera(f"{bag}:/cam/image_raw")
    with pytest.raises(TrocarposeError, match=f"^{bag}:/empty/camera_info: topic has no messages$"):
        load_camera(f"{bag}:/empty/camera_info")
    missing = tmp_path / "gone.bag"
    with pytest.raises(TrocarposeError, match=f"^{missing}: bag not found"):
        load_camera(f"{missing}:/cam/camera_info")
    # a trailing ':' names no topic; a bag with no camera_info at all says so, not "give the topic"
    with pytest.raises(TrocarposeError, match="an empty topic after ':'"):
        load_camera(f"{bag}:")
    images_only = _bag(tmp_path, ros1, name="imgs", **{"/cam/image_raw": (IMAGE, [image(s, ros1)])})
    with pytest.raises(TrocarposeError, match="the bag has no camera_info topic .*topics: /cam/image_raw"):
        load_camera(str(images_only))
    with pytest.raises(TrocarposeError, match=f"^{missing}: bag not found$"):
        load_camera(missing)
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(TrocarposeError, match=f"^{broken}: cannot read bag"):
        load_camera(broken)


@ROS
def test_uncalibrated_and_fisheye_camera_info(tmp_path, ros1):
    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/raw/camera_info": (INFO, [camera_info(s, ros1, k=[0.0] * 9, d=[], model="")]),
                                  "/fish/camera_info": (INFO, [camera_info(s, ros1, d=[0.1, 0.01, 0, 0],
                                                                           model="equidistant")])})
    with pytest.raises(TrocarposeError, match=f"^{bag}:/raw/camera_info: the camera_info is uncalibrated"):
        load_camera(f"{bag}:/raw/camera_info")
    # as a camera file naming that model is refused (cv2's pinhole model would read it wrongly)
    with pytest.raises(TrocarposeError, match=f"^{bag}:/fish/camera_info: distortion_model 'equidistant' is not supported"):
        load_camera(f"{bag}:/fish/camera_info")


@ROS
def test_calibration_changed_mid_recording_is_warned_once(tmp_path, ros1, capsys):
    s = typestore(ros1)
    k2 = list(K)
    k2[0] = 900.0
    msgs = [camera_info(s, ros1, 10.0), camera_info(s, ros1, 10.5), camera_info(s, ros1, 11.25, k=k2),
            camera_info(s, ros1, 12.0, k=k2, width=320)]
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, msgs)})
    from trocarpose.errors import CLI_RUNNING

    CLI_RUNNING["depth"] += 1  # as inside a command: notes on stderr
    try:
        for _ in range(2):
            cam = load_camera(f"{bag}:/cam/camera_info")
    finally:
        CLI_RUNNING["depth"] -= 1
    assert cam.fx == 800.0  # the first message's
    err = capsys.readouterr().err
    assert err.count("warning:") == 1, err
    assert "the calibration changes at t = 11.250 s (K differ" in err and f"{bag}:/cam/camera_info" in err


@ROS
def test_binned_region_of_interest_camera_info(tmp_path, ros1):
    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, [camera_info(s, ros1, binning=(2, 2),
                                                                          roi=(100, 40, 400, 300))])})
    cam = load_camera(f"{bag}:/cam/camera_info")
    assert cam.size == (200, 150)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [400.0, 405.0, (319.5 - 100) / 2, (239.5 - 40) / 2])


@ROS
def test_bag_images_of_another_size_are_refused_before_reading(tmp_path, ros1):
    from trocarpose.io import open_camera_source

    s = typestore(ros1)
    Compressed = s.types["sensor_msgs/msg/CompressedImage"]
    import cv2

    jpg = cv2.imencode(".jpg", np.zeros((240, 320, 3), np.uint8))[1]
    comp = Compressed(header=_header(s, ros1, 10.0), format="jpeg", data=jpg.ravel())
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, [camera_info(s, ros1)]),
                                  "/cam/image_raw": (IMAGE, [image(s, ros1, width=320, height=240)] * 3),
                                  "/cam/image_raw/compressed": ("sensor_msgs/msg/CompressedImage", [comp])})
    cam = load_camera(f"{bag}:/cam/camera_info")
    for topic in ("/cam/image_raw", "/cam/image_raw/compressed"):
        with pytest.raises(TrocarposeError, match=f"^{bag}:{topic}: the topic's images are 320x240 but the camera "
                                                  "file was calibrated for 640x480$"):
            open_camera_source(f"{bag}:{topic}", cam)
    with open_camera_source(f"{bag}:/cam/image_raw", cam.scaled(320, 240)) as src:
        assert len(list(src)) == 3  # the size was peeked at, and every frame is still read


def _bag_of_frames(folder, camera_json, path, ros1: bool):
    """A recording of ``folder``'s PNG frames (bgr8) and the camera file's CameraInfo."""
    import json

    import cv2

    s = typestore(ros1)
    cam = json.loads(camera_json.read_text())
    imgs = []
    for i, f in enumerate(sorted(folder.glob("*.png"))):
        im = cv2.imread(str(f))
        imgs.append(s.types[IMAGE](header=_header(s, ros1, 10 + i / 30), height=im.shape[0], width=im.shape[1],
                                   encoding="bgr8", is_bigendian=0, step=3 * im.shape[1], data=im.ravel()))
    info = camera_info(s, ros1, k=np.ravel(cam["K"]).tolist(), d=cam["dist"], width=cam["width"], height=cam["height"])
    return write_bag(path, ros1, {"/camera/image_raw": (IMAGE, imgs), "/camera/camera_info": (INFO, [info])})


@ROS
def test_markers_track_with_the_bags_camera(tmp_path, ros1, capsys):
    import json

    from trocarpose.cli import main

    sim = tmp_path / "sim"
    assert main(["markers", "simulate", "--out", str(sim), "--frames", "3", "--width", "320", "--height", "240",
                 "--no-progress"]) == 0
    bag = _bag_of_frames(sim / "frames", sim / "camera.json", tmp_path / ("rec.bag" if ros1 else "rec"), ros1)
    base = ["--layout", str(sim / "layout.json"), "--no-progress"]
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"),
                 "--out", str(tmp_path / "a.csv"), *base]) == 0
    assert main(["markers", "track", str(bag), "--camera", str(bag), "--out", str(tmp_path / "b.csv"), *base]) == 0
    cols = [[ln.split(",")[2:] for ln in (tmp_path / n).read_text().splitlines()] for n in ("a.csv", "b.csv")]
    assert cols[0] == cols[1]  # the same positions as with the camera file
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"K": [[400, 0, 319.5], [0, 400, 239.5], [0, 0, 1]], "dist": [], "width": 640, "height": 480}))
    capsys.readouterr()
    assert main(["markers", "track", str(bag), "--camera", str(big), "--out", str(tmp_path / "c.csv"),
                 "--overlay", str(tmp_path / "ov"), *base]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("the topic's images are 320x240 but the camera file was calibrated for 640x480"), err
    assert not (tmp_path / "ov").exists() and not (tmp_path / "c.csv").exists()


@ROS
def test_an_output_over_the_bag_read_is_refused(tmp_path, ros1, capsys):
    from trocarpose.cli import main

    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, [camera_info(s, ros1)]),
                                  "/cam/image_raw": (IMAGE, [image(s, ros1)])})
    target = bag if ros1 else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    before = target.read_bytes()
    layout = tmp_path / "layout.json"
    layout.write_text('{"markers": [{"id": 2, "size_mm": 3, "center_mm": [-4, 0, 0]}]}')
    for source, camera in ((f"{target}:/cam/image_raw", str(tmp_path / "none.json")),
                           (str(tmp_path / "frames"), f"{target}:/cam/camera_info")):
        capsys.readouterr()
        assert main(["markers", "track", source, "--camera", camera, "--layout", str(layout),
                     "--out", str(target), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "is also the input" in err and "would destroy it" in err, err
    assert target.read_bytes() == before


@ROS
def test_calibrate_from_camera_writes_the_bags_camera(tmp_path, ros1, capsys):
    from trocarpose.cli import main

    s = typestore(ros1)
    bag = _bag(tmp_path, ros1, **{"/cam/camera_info": (INFO, [camera_info(s, ros1)]),
                                  "/raw/camera_info": (INFO, [camera_info(s, ros1, k=[0.0] * 9, d=[], model="")])})
    for name in ("cam.yaml", "cam.json"):
        out = tmp_path / name
        assert main(["calibrate", "--from-camera", f"{bag}:/cam/camera_info", "--out", str(out)]) == 0
        cam = load_camera(out)
        np.testing.assert_allclose(cam.K.ravel(), K)
        np.testing.assert_allclose(cam.dist, D)
        assert cam.size == (640, 480)
    assert f"wrote {tmp_path / 'cam.json'}" in capsys.readouterr().out

    def refused(argv, needle):
        capsys.readouterr()
        assert main(["calibrate", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err

    refused(["--from-camera", f"{bag}:/raw/camera_info", "--out", str(tmp_path / "raw.yaml")], "uncalibrated")
    refused(["--from-camera", f"{bag}:/cam/camera_info", "--board", "colibri5", "--fix-k3", "--out",
             str(tmp_path / "x.yaml")], "--board, --fix-k3 are for calibrating from a board")
    refused(["--out", str(tmp_path / "x.yaml")], "give the board images and --board SPEC (or --from-camera CAM")
    target = bag if ros1 else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    refused(["--from-camera", f"{target}:/cam/camera_info", "--out", str(target)], "is also the input --from-camera")
    assert not (tmp_path / "raw.yaml").exists() and not (tmp_path / "x.yaml").exists()
