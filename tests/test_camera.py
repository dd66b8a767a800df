"""Camera model and calibration file formats."""

import json

import cv2
import numpy as np
import pytest

from trocarpose.camera import Camera, load_camera, save_camera
from trocarpose.errors import TrocarposeError


def cam_with_dist():
    K = np.array([[1070.0, 0.0, 641.3], [0.0, 1068.0, 478.9], [0.0, 0.0, 1.0]])
    return Camera(K=K, width=1280, height=960, dist=np.array([-0.12, 0.05, 0.001, -0.0005, 0.01]))


def test_project_matches_opencv_and_unprojects():
    cam = cam_with_dist()
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-30, 30, 100), rng.uniform(-20, 20, 100), rng.uniform(80, 200, 100)])
    uv = cam.project(p)
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(uv, uv_cv.reshape(-1, 2), atol=1e-9)
    back = cam.unproject(uv, p[:, 2])
    np.testing.assert_allclose(back, p, atol=1e-3)
    pin = Camera.default()
    np.testing.assert_allclose(pin.unproject(pin.project(p), p[:, 2]), p, atol=1e-9)
    # Points on or behind the camera plane have no pixel, with or without distortion.
    for c in (cam, pin):
        uv2 = c.project(np.array([[1.0, 2.0, -50.0], [1.0, 2.0, 0.0], [1.0, 2.0, 100.0]]))
        assert np.isnan(uv2[:2]).all() and np.isfinite(uv2[2]).all()


def test_scaled_and_cropped_cameras_are_consistent():
    cam = Camera.default()
    p = np.array([[5.0, -3.0, 150.0]])
    uv = cam.project(p)[0]
    half = cam.scaled(640, 480)
    np.testing.assert_allclose(half.project(p)[0], (uv + 0.5) / 2 - 0.5, atol=1e-9)
    crop = cam.cropped(x0=600, y0=400, scale=2.0, size=128)
    np.testing.assert_allclose(crop.project(p)[0], (uv - [600, 400] + 0.5) * 2 - 0.5, atol=1e-9)


@pytest.mark.parametrize("fmt,suffix", [("json", ".json"), ("opencv", ".yaml"), ("ros", ".yaml")])
def test_roundtrip_formats(tmp_path, fmt, suffix):
    cam = cam_with_dist()
    path = tmp_path / f"cam{suffix}"
    save_camera(cam, path, fmt)
    back = load_camera(path)
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)
    assert back.size == (1280, 960)


def test_public_dataset_format(tmp_path):
    path = tmp_path / "camera_calibration.json"
    path.write_text(json.dumps({"Camera Matrix": [[1075, 0, 640], [0, 1075, 480], [0, 0, 1]], "Disortion": [[0.1, 0, 0, 0, 0]]}))
    cam = load_camera(path)
    assert cam.size == (1280, 960) and cam.fx == 1075 and cam.dist[0] == 0.1


@pytest.mark.parametrize(
    "content,needle",
    [
        ("", "empty"),
        ("{not json", "invalid JSON"),
        ('{"K": [[1,0,0],[0,1,0]], "width": 10, "height": 10}', "shape"),
        ('{"K": [[1,0,0],[0,1,0],[0,0,1]]}', "image size"),
        ('{"foo": 1}', "no camera matrix"),
        ('{"K": [[NaN,0,0],[0,1,0],[0,0,1]], "width": 10, "height": 10}', "NaN"),
        ("image_width: [unclosed", "invalid YAML"),
        ('{"K": [[1000,0,640],[0,1000,480],[0,0,1]], "dist": [0.1,0,0], "width": 1280, "height": 960}',
         "3 coefficients"),
        ('{"K": [[1000,0,5000],[0,1000,480],[0,0,1]], "width": 1280, "height": 960}', "principal point"),
        ("image_width: 1280\nimage_height: 960\ncamera_matrix: {rows: 3, cols: 3, data: [1000, 0, 640, 0, 1000, "
         "480, 0, 0, 1]}\ndistortion_model: equidistant\ndistortion_coefficients: {rows: 1, cols: 4, data: [0.1, 0, 0, 0]}",
         "'equidistant' is not supported"),
        ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1., 0.\n",
         "not a valid OpenCV FileStorage file (OpenCV's parser"),
    ],
)
def test_malformed_files_give_one_line_errors(tmp_path, content, needle):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(TrocarposeError) as err:
        load_camera(path)
    msg = str(err.value)
    assert needle in msg and str(path) in msg and "\n" not in msg


def test_missing_file_and_wrong_image_size(tmp_path):
    with pytest.raises(TrocarposeError, match="not found"):
        load_camera(tmp_path / "nope.yaml")
    with pytest.raises(TrocarposeError, match="640x480 but the camera was calibrated for 1280x960"):
        Camera.default().check_image(np.zeros((480, 640, 3), np.uint8), "frame.png")


def test_skew_is_kept_with_distortion():
    # cv2.projectPoints / undistortPoints read fx, fy, cx, cy only; the skew must not vanish the
    # moment a distortion coefficient is non-zero.
    K = np.array([[1000.0, 2.0, 640.0], [0.0, 1010.0, 480.0], [0.0, 0.0, 1.0]])
    P = np.array([[40.0, 30.0, 100.0], [-55.0, 20.0, 150.0]])
    pin = Camera(K, 1280, 960, np.zeros(5))
    tiny = Camera(K, 1280, 960, np.array([1e-12, 0, 0, 0, 0]))
    ref = (P / P[:, 2:]) @ K.T
    assert np.allclose(pin.project(P), ref[:, :2]) and np.allclose(tiny.project(P), ref[:, :2], atol=1e-6)
    assert np.allclose(tiny.unproject(ref[:, :2], P[:, 2]), P, atol=1e-6)
    # A real lens: the skew applies to the distorted normalised coordinates (x_d, y_d).
    cam = Camera(K, 1280, 960, np.array([-0.2, 0.05, 0.001, -0.001, 0.0]))
    xd, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), np.eye(3), cam.dist)
    xd = xd.reshape(-1, 2)
    expect = np.c_[1000 * xd[:, 0] + 2.0 * xd[:, 1] + 640, 1010 * xd[:, 1] + 480]
    assert np.allclose(cam.project(P), expect, atol=1e-9)
    assert np.allclose(cam.unproject(cam.project(P), P[:, 2]), P, atol=1e-6)
    assert np.allclose(cam.raw_pixels(cam.ideal_pixels(expect)), expect, atol=1e-6)


def test_filestorage_yaml_without_its_directive_line(tmp_path):
    """An OpenCV YAML whose "%YAML:1.0" line was dropped is still OpenCV's (cv2.FileStorage reads it)."""
    p = tmp_path / "cam.yaml"
    p.write_text("image_width: 1280\nimage_height: 960\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n"
                 "   dt: d\n   data: [ 1075., 0., 639.5, 0., 1078., 479.5, 0., 0., 1. ]\n")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    ref = fs.getNode("camera_matrix").mat()
    fs.release()
    cam = load_camera(p)
    np.testing.assert_allclose(cam.K, ref)
    assert (cam.width, cam.height) == (1280, 960)


def test_filestorage_yaml_with_plain_lists(tmp_path):
    # cv2.FileStorage reads matrices written as plain lists too (hand-written files do this)
    p = tmp_path / "cam.yaml"
    p.write_text("%YAML:1.0\n---\nimage_width: 1280\nimage_height: 960\n"
                 "camera_matrix: [[1075., 0., 645.3], [0., 1078., 476.8], [0., 0., 1.]]\n"
                 "distortion_coefficients: [ -0.12, 0.09, 0.0005, -0.0007, 0.0 ]\n")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    d = fs.getNode("distortion_coefficients")
    ref = [d.at(i).real() for i in range(d.size())]
    fs.release()
    cam = load_camera(p)
    np.testing.assert_allclose(cam.dist[:5], ref)
    np.testing.assert_allclose(cam.K, [[1075.0, 0, 645.3], [0, 1078.0, 476.8], [0, 0, 1]])
    p.write_text("%YAML:1.0\n---\nimage_width: 1280\nimage_height: 960\ncamera_matrix: 7\n")
    with pytest.raises(TrocarposeError, match="camera_matrix must be an !!opencv-matrix or a list of numbers"):
        load_camera(p)


def test_bop_toolkit_and_ros2_camera_files_are_read(tmp_path):
    """The BOP toolkit's camera.json (fx, fy, cx, cy; what public BOP datasets ship) and a ROS 2
    CameraInfo as `ros2 topic echo` writes it (lower-case k, d) give the same camera as K."""
    import yaml

    K = [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]
    (tmp_path / "bop.json").write_text(json.dumps({"cx": 325.2611, "cy": 242.04899, "depth_scale": 1.0,
                                                   "fx": 572.4114, "fy": 573.57043, "height": 480, "width": 640}))
    cam = load_camera(tmp_path / "bop.json")
    assert np.allclose(cam.K, K) and (cam.width, cam.height) == (640, 480) and not np.any(cam.dist)
    ros2 = {"header": {"frame_id": "cam"}, "height": 480, "width": 640, "distortion_model": "plumb_bob",
            "d": [-0.1, 0.05, 0.0, 0.0, 0.0], "k": [v for row in K for v in row],
            "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [572.4114, 0, 325.2611, 0, 0, 573.57043, 242.04899, 0, 0, 0, 1, 0]}
    (tmp_path / "ros2.yaml").write_text(yaml.safe_dump(ros2) + "---\n")  # as `ros2 topic echo --once` ends
    cam = load_camera(tmp_path / "ros2.yaml")
    assert np.allclose(cam.K, K) and np.allclose(cam.dist, ros2["d"]) and (cam.width, cam.height) == (640, 480)
    (tmp_path / "bad.json").write_text(json.dumps({"fx": "572", "fy": 1, "cx": 1, "cy": 1, "width": 4, "height": 4}))
    with pytest.raises(TrocarposeError, match="'fx', 'fy', 'cx' and 'cy' must be numbers"):
        load_camera(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(TrocarposeError, match="holds one JSON object, not a list"):
        load_camera(tmp_path / "list.json")
