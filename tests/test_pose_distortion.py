"""Lens distortion in the pose stage: rectified crops are exact pinhole views, so a trocar seen
through a distorting lens gets the pose it gets in the pinhole image (the shipped ONNX model)."""

import cv2
import numpy as np
import pytest

from trocarpose.camera import Camera
from trocarpose.datasets.bop import calc_2d_bbox
from trocarpose.geometry import R_from_axis
from trocarpose.pose.crop import CropBox, crop_box_from_bbox, ideal_bbox, rectified_crop, warp_crop
from trocarpose.types import Detection

K = np.array([[1010.0, 0.0, 652.3], [0.0, 1015.0, 470.8], [0.0, 0.0, 1.0]])
DIST = np.array([-0.20, 0.08, 0.0005, -0.0003, 0.0])  # a strong barrel lens, as on a wide webcam
CAM = Camera(K=K, width=1280, height=960, dist=DIST)
PIN = CAM.undistorted()


def test_ideal_and_raw_pixels_match_opencv_and_invert():
    uv = np.array([[5.0, 7.0], [640.0, 480.0], [1270.0, 950.0], [300.5, 820.25]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, DIST, None, None, K, crit).reshape(-1, 2)
    np.testing.assert_allclose(CAM.ideal_pixels(uv), ref, atol=1e-6)
    np.testing.assert_allclose(CAM.raw_pixels(CAM.ideal_pixels(uv)), uv, atol=1e-6)
    # a lens on which OpenCV's default 5 iterations are pixels off in the corners
    hard = Camera(K=K, width=1280, height=960, dist=np.array([-0.2, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(hard.raw_pixels(hard.ideal_pixels(uv)), uv, atol=1e-6)
    np.testing.assert_array_equal(PIN.ideal_pixels(uv), uv)
    # the box of an outline: every mapped edge point lies inside it, and it is tight
    b = ideal_bbox(CAM, np.array([100.0, 60.0, 30.0, 24.0]))
    edge = np.array([[100.0 + 30 * s, 60.0] for s in np.linspace(0, 1, 11)] + [[100.0, 60 + 24 * s] for s in np.linspace(0, 1, 11)])
    q = CAM.ideal_pixels(edge)
    assert np.all(q[:, 0] >= b[0] - 0.05) and np.all(q[:, 1] >= b[1] - 0.05)
    assert q[:, 0].min() == pytest.approx(b[0], abs=0.05) and q[:, 1].min() == pytest.approx(b[1], abs=0.05)


def test_rectified_crop_is_the_pinhole_view():
    img = (np.random.default_rng(3).random((960, 1280, 3)) * 255).astype(np.uint8)
    box = CropBox(300.2, 700.7, 50.0, 48)
    # no distortion: the same pixels as the affine crop
    np.testing.assert_array_equal(rectified_crop(img, PIN, box), warp_crop(img, box))
    # with distortion: a dot placed where the lens images a 3-D point (OpenCV's projectPoints) lands
    # in the crop where the pinhole camera of the crop projects that point
    p = np.array([[-45.0, 38.0, 140.0]])
    raw = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, DIST)[0].reshape(2)
    yy, xx = np.mgrid[0:960, 0:1280]
    dot = np.exp(-((xx - raw[0]) ** 2 + (yy - raw[1]) ** 2) / (2 * 1.5 ** 2)).astype(np.float32)
    uv_pin = PIN.project(p)[0]
    box = crop_box_from_bbox(np.array([uv_pin[0] - 12, uv_pin[1] - 12, 24, 24]), 48)
    c = rectified_crop(dot, CAM, box)
    g = np.arange(48.0)
    peak = np.array([(c.sum(axis=0) * g).sum(), (c.sum(axis=1) * g).sum()]) / c.sum()
    np.testing.assert_allclose(peak, box.camera(PIN).project(p)[0], atol=0.15)
    # where the crop was not rectified, the dot would sit elsewhere: the check above is not vacuous
    assert np.linalg.norm(raw - uv_pin) > 5.0


def _render(camera_pin, R, t, size):
    from trocarpose.render.renderer import Renderer, RenderObject
    from trocarpose.trocar.model import make_trocar_mesh

    bg = np.full((size[1], size[0], 3), 205, np.uint8)
    with Renderer(*size) as ren:
        ren.add_mesh("trocar", make_trocar_mesh())
        res = ren.render(camera_pin.K, [RenderObject("trocar", R, t)], background=bg)
    return cv2.cvtColor(res.rgb, cv2.COLOR_RGB2BGR)


def _distort(img_pin):
    """What the lens makes of the pinhole image: pixel (u, v) shows the pinhole image at K undistort(u, v)."""
    h, w = img_pin.shape[:2]
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    src = CAM.ideal_pixels(np.stack([uu, vv], axis=-1)).astype(np.float32)
    return cv2.remap(img_pin, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_a_distorted_view_gets_the_pinhole_pose():
    from trocarpose.pose import PoseEstimator
    from trocarpose.trocar.model import make_trocar_mesh

    est = PoseEstimator.from_dir(None, recrop=False)
    axis = np.array([0.35, -0.25, -0.90])
    axis /= np.linalg.norm(axis)
    R, t = R_from_axis(axis), np.array([-52.0, 40.0, 140.0])  # half-way to the corner
    verts = np.asarray(make_trocar_mesh().vertices) @ R.T + t
    img_pin = _render(PIN, R, t, (1280, 960))
    img_raw = _distort(img_pin)

    def pose(img, cam):
        uv = cam.project(verts)
        b = calc_2d_bbox(uv[:, 0], uv[:, 1])
        det = Detection(bbox=np.array([b[0], b[1], b[2] + 1, b[3] + 1], float), score=1.0,
                        center_px=cam.project(t[None])[0])
        return est.estimate(img, cam, [det])[0], det

    p_pin, _ = pose(img_pin, PIN)
    p_raw, det_raw = pose(img_raw, CAM)
    # the lens shrinks the hub by several % here, which an unrectified crop would read as depth
    shrink = det_raw.bbox[2:].mean() / ideal_bbox(CAM, det_raw.bbox)[2:].mean()
    assert shrink < 0.93
    assert abs(p_raw.position_mm[2] - p_pin.position_mm[2]) < 0.015 * t[2]
    assert np.linalg.norm(p_raw.position_mm[:2] - p_pin.position_mm[:2]) < 0.6
    assert np.degrees(np.arccos(np.clip(p_raw.axis @ p_pin.axis, -1, 1))) < 3.0
    # the reported visible centre is in the raw image, next to where the lens images the trocar
    centre_raw = np.asarray(p_raw.extras["center_px"])
    assert np.linalg.norm(centre_raw - CAM.project(t[None] + 0.6 * axis[None])[0]) < 3.0


def _drawn_model(position, axis):
    """Pixels (N,2) (x, y) where the overlay draws a model at (position, axis) on a black frame."""
    from types import SimpleNamespace

    from trocarpose.track.overlay import Overlay

    ov = Overlay(CAM, insets=False)
    if ov.renderer is None:
        pytest.skip(f"no renderer: {ov.render_error}")
    try:
        out = np.zeros((960, 1280, 3), np.uint8)
        ov._blend_models(out, [SimpleNamespace(position_mm=position, axis=axis, track_id=1)])
    finally:
        ov.close()
    ys, xs = np.nonzero(out.max(axis=2) > 0)
    return np.column_stack([xs, ys])


def test_overlay_draws_the_model_where_the_lens_images_it():
    """The overlay renders pinhole and passes the model through the lens, so it lands on the
    trocar in the captured image (here ~40 px from where a pinhole drawing would put it)."""
    axis = np.array([0.2, -0.1, -0.97])
    axis /= np.linalg.norm(axis)
    t = np.array([-80.0, 55.0, 130.0])
    drawn = _drawn_model(t, axis).mean(axis=0)
    centre = t + 0.88 * axis  # half the hub's height up the axis
    lens = CAM.project(centre[None])[0]
    assert np.linalg.norm(lens - PIN.project(centre[None])[0]) > 20.0
    assert np.linalg.norm(drawn - lens) < 2.0
    # a trocar the lens sees in the corner, outside the undistorted camera's frame, is drawn too
    corner = CAM.unproject(np.array([[12.0, 10.0]]), 120.0)[0]
    assert CAM.undistorted().project(corner[None])[0][0] < 0
    px = _drawn_model(corner, axis)
    assert len(px) > 20 and np.linalg.norm(px.mean(axis=0) - [12.0, 10.0]) < 12.0


def test_a_coasting_track_moves_with_its_box_in_captured_pixels():
    """While a track is predicted, its 3-D point keeps its depth and follows the box: the shift is
    applied where the box lives, in the captured image (through the lens)."""
    from trocarpose.track.tracker import Tracker

    trk = Tracker(CAM)
    p = np.array([-60.0, 45.0, 130.0])
    old, new = np.array([200.0, 700.0, 24.0, 24.0]), np.array([231.0, 688.0, 24.0, 24.0])
    q = trk._shift_to_box(p, old, new)
    assert q[2] == pytest.approx(p[2])
    np.testing.assert_allclose(CAM.project(q[None])[0] - CAM.project(p[None])[0], [31.0, -12.0], atol=1e-6)
