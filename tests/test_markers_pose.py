"""Marker detection, per-marker IPPE + ambiguity, joint PnP and its covariance, Kalman filter,
and the whole tracker on a small rendered sequence."""

from __future__ import annotations

import numpy as np
import pytest

from trocarpose.camera import Camera
from trocarpose.errors import TrocarposeError
from trocarpose.geometry import angle_between_deg, rvec_to_R
from trocarpose.markers.detect import ArucoMarkerDetector, MarkerDetection
from trocarpose.markers.kalman import ConstantVelocityKalman
from trocarpose.markers.layout import MarkerLayout, layout_from_dict
from trocarpose.markers.pose import MarkerPoseEstimator, marker_candidates


def _camera():
    return Camera(K=[[400, 0, 319.5], [0, 400, 239.5], [0, 0, 1]], width=640, height=480)


def _pose(tilt_deg=25.0, dist=28.0):
    """A camera looking down at the trocar plane, tilted, ``dist`` mm away: (R_m2c, t_m2c)."""
    R = rvec_to_R(np.array([np.pi, 0, 0])) @ rvec_to_R(np.array([np.radians(tilt_deg), np.radians(10), 0]))
    return R, np.array([1.0, -0.5, dist])


def _detections(layout, cam, R, t, noise, rng):
    out = []
    for m in layout.markers:
        uv = cam.project(m.corners_trocar() @ R.T + t)
        out.append(MarkerDetection(m.id, uv + rng.normal(0, noise, uv.shape)))
    return out


def test_joint_pnp_accuracy_subsets_and_covariance():
    cam, layout = _camera(), MarkerLayout.default()
    R, t = _pose()
    rng = np.random.default_rng(0)
    est = MarkerPoseEstimator(layout, cam, corner_sigma_px=0.1)
    m = est.estimate(_detections(layout, cam, R, t, 0.0, rng))
    np.testing.assert_allclose(m.position_mm, t, atol=1e-6)
    assert angle_between_deg(m.axis, R[:, 2]) < 1e-4 and m.markers_used == [2, 3]
    # Monte Carlo: the Gauss–Newton covariance predicts the scatter of the position.
    for subset in ([2, 3], [2]):
        lay = MarkerLayout([layout.get(i) for i in subset])
        e = MarkerPoseEstimator(lay, cam, corner_sigma_px=0.1)
        P, C = [], []
        for _ in range(150):
            mm = e.estimate(_detections(lay, cam, R, t, 0.1, rng), prior_R=R)
            P.append(mm.position_mm)
            C.append(mm.cov_mm)
        P = np.array(P)
        emp = np.trace(np.cov(P.T))
        pred = np.trace(np.mean(C, axis=0))
        assert 0.5 < pred / emp < 2.0, (subset, pred, emp)
        assert np.sqrt(np.mean(np.sum((P - t) ** 2, 1))) < (0.05 if len(subset) == 2 else 0.2)


def test_ippe_two_solutions_and_prior_resolves_ambiguity():
    cam = _camera()
    layout = MarkerLayout.default().without(3)
    R, t = _pose(tilt_deg=12.0, dist=38.0)  # small, nearly fronto-parallel: strongly ambiguous
    rng = np.random.default_rng(1)
    dets = _detections(layout, cam, R, t, 0.15, rng)
    spec = layout.get(2)
    cands = marker_candidates(dets[0], spec.size_mm, cam)
    assert len(cands) == 2
    est = MarkerPoseEstimator(layout, cam, corner_sigma_px=0.15, ambiguity_chi2=1e9)  # always "tied"
    m = est.estimate(dets, prior_R=R)
    assert angle_between_deg(m.axis, R[:, 2]) < 5.0
    assert not m.ambiguous
    flipped = est.estimate(dets, prior_R=rvec_to_R(np.array([0.0, np.radians(30), 0])) @ R)
    assert flipped is not None  # a misleading prior picks a valid fit, never a failure
    assert est.estimate(dets, prior_R=None).ambiguous


def test_midpoint_is_the_marker_centres_midpoint():
    cam, layout = _camera(), MarkerLayout.default()
    R, t = _pose()
    rng = np.random.default_rng(2)
    dets = _detections(layout, cam, R, t, 0.0, rng)
    m = MarkerPoseEstimator(layout, cam, method="midpoint").estimate(dets)
    np.testing.assert_allclose(m.position_mm, t, atol=1e-6)
    single = MarkerPoseEstimator(layout, cam, method="midpoint").estimate(dets[:1], prior_R=R)
    np.testing.assert_allclose(single.position_mm, t, atol=1e-5)
    assert single.markers_used == [2]


def test_misdetected_marker_is_dropped():
    cam, layout = _camera(), MarkerLayout.default()
    R, t = _pose()
    dets = _detections(layout, cam, R, t, 0.05, np.random.default_rng(3))
    dets[1].corners = dets[1].corners + [25.0, -10.0]  # the id-3 quad is somewhere else
    est = MarkerPoseEstimator(layout, cam)
    assert est.estimate(dets, prior_R=R) is None  # two markers disagree: no silent guess
    m = est.estimate(dets, prior_R=R, prior_position=t + [0.3, 0, 0])  # the tracker's prediction decides
    assert m.markers_used == [2]
    assert np.linalg.norm(m.position_mm - t) < 0.3


def test_edge_refinement_removes_the_subpix_corner_bias():
    from trocarpose.markers.simulate import Motion, Renderer, SimConfig, make_texture

    cfg = SimConfig(width=320, height=240, texture_ppm=24, plane_half_mm=15, noise_dn=1.0)
    rng = np.random.default_rng(0)
    tex = make_texture(cfg, rng)
    motion = Motion("static", 1.0, rng)
    rend = Renderer(cfg, tex)
    cam = cfg.camera()
    bias = {}
    for mode in ("subpix", "edges"):
        det = ArucoMarkerDetector(corner_refine=mode)
        radial = []
        for k in range(4):
            R, t = motion.pose(0.1 * k)
            t = t * 0.8  # closer: bigger markers
            img = rend.render(R, t, 0.1 * k, motion, np.random.default_rng(k))
            for d in det.detect(img):
                uv = cam.project(cfg.layout.get(d.id).corners_trocar() @ R.T + t)
                c = uv.mean(0)
                radial += list(np.sum((d.corners - uv) * (uv - c) / np.linalg.norm(uv - c, axis=1, keepdims=True), 1))
        assert len(radial) >= 16
        bias[mode] = float(np.mean(radial))
    assert bias["subpix"] < -0.1  # cornerSubPix pulls convex corners inwards
    assert abs(bias["edges"]) < 0.06


def test_kalman_constant_velocity_prediction_lost_and_gating():
    kf = ConstantVelocityKalman(accel_sigma=5.0, max_predict=3, max_predict_sigma_mm=50.0)
    v = np.array([3.0, -1.0, 0.5])
    for k in range(30):
        out = kf.step(k * 0.05, v * k * 0.05, np.eye(3) * 0.01)
        assert out.status == "measured"
    pred = kf.step(30 * 0.05)
    assert pred.status == "predicted"
    np.testing.assert_allclose(pred.position_mm, v * 1.5, atol=0.05)
    out = kf.step(31 * 0.05, v * 31 * 0.05 + [10.0, 0, 0], np.eye(3) * 0.01)  # a flip: gated out
    assert out.status == "predicted" and out.rejected
    statuses = [kf.step(k * 0.05).status for k in range(32, 36)]
    assert statuses == ["predicted", "lost", "lost", "lost"]
    assert kf.step(2.0, np.zeros(3), np.eye(3)).status == "measured"  # restarts


def test_layout_validation_messages():
    ok = layout_from_dict({"markers": [{"id": 2, "size_mm": 3, "center_mm": [-4, 0, 0]}]})
    assert ok.ids == [2] and ok.dictionary == "DICT_4X4_50"
    bad = [
        ({"markers": []}, "non-empty"),
        ({"dictionary": "DICT_9X9_1", "markers": [{"id": 1, "size_mm": 3, "center_mm": [0, 0, 0]}]}, "unknown ArUco dictionary"),
        ({"markers": [{"id": 60, "size_mm": 3, "center_mm": [0, 0, 0]}]}, "out of range"),
        ({"markers": [{"id": 1, "size_mm": -3, "center_mm": [0, 0, 0]}]}, "size_mm"),
        ({"markers": [{"id": 1, "size_mm": 3, "center_mm": [0, "a", 0]}]}, "center_mm"),
        ({"markers": [{"id": 1, "size_mm": 3, "center_mm": [0, 0, 0]}, {"id": 1, "size_mm": 3, "center_mm": [1, 0, 0]}]}, "twice"),
        ({"markers": [{"id": 1, "size_mm": 3, "center_mm": [0, 0, 0], "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}]}, "rotation"),
    ]
    for d, msg in bad:
        with pytest.raises(TrocarposeError, match=msg):
            layout_from_dict(d, "lay.json")


def test_tracker_on_rendered_sequence(tmp_path):
    from trocarpose.camera import load_camera
    from trocarpose.io import open_source
    from trocarpose.markers.layout import load_layout
    from trocarpose.markers.simulate import SimConfig, simulate
    from trocarpose.markers.track import MarkerTrocarTracker, track_source

    cfg = SimConfig(frames=20, width=320, height=240, seed=1, motion="pivot", texture_ppm=16, plane_half_mm=20)
    simulate(tmp_path, cfg, progress=False)
    gt = np.loadtxt(tmp_path / "ground_truth.csv", delimiter=",", skiprows=1)[:, 2:5]
    cam, layout = load_camera(tmp_path / "camera.json"), load_layout(tmp_path / "layout.json")
    for lay, limit in ((layout, 0.3), (layout.without(3), 0.6)):
        rows = track_source(open_source(str(tmp_path / "frames")), MarkerTrocarTracker(lay, cam), progress=False)
        P = np.array([r.position_mm for r in rows if r.position_mm is not None])
        G = gt[[r.frame for r in rows if r.position_mm is not None]]
        assert len(P) >= 18
        assert np.sqrt(np.mean(np.sum((P - G) ** 2, 1))) < limit


def test_tracker_frames_without_a_time_or_8_bit_pixels_are_per_frame_statuses(tmp_path):
    from trocarpose.camera import load_camera
    from trocarpose.io import open_source
    from trocarpose.io.frames import Frame
    from trocarpose.markers.layout import load_layout
    from trocarpose.markers.simulate import SimConfig, simulate
    from trocarpose.markers.track import MarkerTrocarTracker

    simulate(tmp_path, SimConfig(frames=6, width=320, height=240, seed=1, texture_ppm=16, plane_half_mm=20), progress=False)
    tr = MarkerTrocarTracker(load_layout(tmp_path / "layout.json"), load_camera(tmp_path / "camera.json"))
    frames = list(open_source(str(tmp_path / "frames")))
    rows = [tr.process(frames[0]), tr.process(frames[1])]
    nan_t = tr.process(Frame(2, float("nan"), frames[2].image, "x", None))
    assert nan_t.status == "lost" and "not a finite number" in nan_t.note
    as16 = frames[3].image.astype(np.uint16) * 257  # a 16-bit frame is converted, not a cv2 assertion
    rows.append(tr.process(Frame(3, frames[3].timestamp_s, as16, "z", None)))
    nan_px = tr.process(Frame(4, frames[4].timestamp_s, np.full(frames[4].image.shape, np.nan, np.float32), "y", None))
    assert "NaN or inf" in nan_px.note
    assert [r.status for r in rows] == ["measured"] * 3 and tr.process(frames[5]).status == "measured"


def test_kalman_clock_never_runs_back():
    kf = ConstantVelocityKalman(max_predict_sigma_mm=1e9)
    for k in range(30):
        kf.step(k * 0.1, np.array([1.0 * k, 0.0, 0.0]), np.eye(3) * 1e-6)  # 10 mm/s
    kf.step(2.85, None)  # a sample stamped before the last one: fused at the filter's time
    assert kf.t == pytest.approx(2.9)
    assert kf.step(3.0, None).position_mm[0] == pytest.approx(30.0, abs=1e-6)
