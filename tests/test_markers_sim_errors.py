"""`markers simulate`'s rig errors (calibration, lens, print scale, placement): off by default, with
every output as before; seeded, recorded, and rendered where they say."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from trocarpose.camera import Camera, load_camera
from trocarpose.cli import main
from trocarpose.markers.detect import ArucoMarkerDetector
from trocarpose.markers.layout import layout_from_dict, load_layout
from trocarpose.markers.simulate import Motion, Renderer, SimConfig, SimErrors, make_texture

SMALL = ["--seed", "3", "--frames", "24", "--width", "320", "--height", "240", "--clock-drift-ppm", "100", "--no-progress"]
# sha256 of the side files of `simulate` + SMALL, written by the simulator before the rig errors existed
BEFORE = {
    "camera.json": "2730826d8065012607a593232020e1e00fb1738839b44c2719689451722362b6",
    "layout.json": "4f03f5178984bbb9461bdb37dd7ffc255cf6fe137d3ffa9eaa6809d8440c0252",
    "ground_truth.csv": "bcbe3c2104a3e4112176e510e424d03079dd5e251ca465051147bcfe6f06b9ad",
    "em_tracker.csv": "d9099d800c920ee48ecd61ffe577ef6bb4edddc609714537a4d69603b46af7a5",
    "fiducials_camera.csv": "cd10a5a03beacdd5721396c3084821123b3b476c68f3e0405113132b9e85eb6e",
    "fiducials_tracker.csv": "d2ecda27dabf6794d50f21be3a8dd46eba5a20a51f1472a0033e4c8affe98b78",
    "T_tracker_from_camera.json": "022fbb884970ae04892389e716cff5e763aa79d265b3129303d0c66af7f8b614",
    "frames/timestamps.csv": "7da78a8e245ce9f9af9b00c61ee32828b4f6b1fd305fb9cb98d7636589ade8b9",
}


def _hashes(folder) -> dict:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _sim(folder, *extra, frames: int | None = None) -> None:
    args = list(SMALL) if frames is None else [a if a != "24" else str(frames) for a in SMALL]
    assert main(["markers", "simulate", "--out", str(folder), *args, *extra]) == 0


def _first_frame_corners(folder) -> dict:
    img = cv2.imread(str(folder / "frames" / "000000.png"))
    return {d.id: d.corners for d in ArucoMarkerDetector("DICT_4X4_50").detect(img)}


def _true_pose(seed: int, frames: int, width: int, height: int):
    """The simulator's camera pose at t = 0 (its draws replayed: texture, then motion)."""
    cfg = SimConfig(frames=frames, width=width, height=height, seed=seed)
    rng = np.random.default_rng(seed)
    make_texture(cfg, rng)
    return Motion(cfg.motion, frames / cfg.fps, rng).pose(0.0)


def test_defaults_and_explicit_zeros_keep_every_output(tmp_path):
    _sim(tmp_path / "a")
    h = _hashes(tmp_path / "a")
    for name, digest in BEFORE.items():
        assert h[name] == digest, name
    assert "simulated_errors.json" not in h
    _sim(tmp_path / "b", "--errors", "none", "--calib-error-pct", "0", "--distortion", "0", "--print-scale-pct", "0",
         "--placement-mm", "0", "--placement-deg", "0")
    assert _hashes(tmp_path / "b") == h  # the frames too


def test_calibration_error_is_in_the_written_camera_and_recorded(tmp_path):
    _sim(tmp_path, "--calib-error-pct", "1", frames=2)
    rec = json.loads((tmp_path / "simulated_errors.json").read_text())
    K_true = np.asarray(rec["camera_rendered"]["K"])
    K = load_camera(tmp_path / "camera.json").K
    np.testing.assert_allclose(K, np.asarray(rec["camera_written"]["K"]))
    assert abs(K[0, 0] / K_true[0, 0] - 1) == pytest.approx(0.01)  # P % in size, the sign drawn
    assert abs(K[1, 1] / K[0, 0] - 1) <= 0.002 + 1e-12
    assert np.hypot(*(K[:2, 2] - K_true[:2, 2])) == pytest.approx(0.01 * K_true[0, 0])
    assert K_true[0, 0] == 200.0 and rec["calib_error_pct"] == 1.0 and rec["seed"] == 3
    assert load_layout(tmp_path / "layout.json").to_dict() == layout_from_dict(
        {"markers": rec["markers_as_built"]}).to_dict()  # the markers as designed


def test_printed_and_placed_markers_are_rendered_as_built_and_the_layout_stays_nominal(tmp_path):
    _sim(tmp_path / "p", "--print-scale-pct", "5", "--placement-mm", "0.5", "--placement-deg", "5", frames=2)
    rec = json.loads((tmp_path / "p" / "simulated_errors.json").read_text())
    built = layout_from_dict({"markers": rec["markers_as_built"]})
    nominal = load_layout(tmp_path / "p" / "layout.json")
    for b, n in zip(built.markers, nominal.markers):
        assert b.size_mm == pytest.approx(1.05 * n.size_mm)
        assert np.linalg.norm(b.center_mm - n.center_mm) == pytest.approx(0.5)
        assert np.degrees(np.arccos(np.clip(b.rotation[0] @ n.rotation[0], -1, 1))) == pytest.approx(5.0)
    R, t = _true_pose(3, 2, 320, 240)
    cam = load_camera(tmp_path / "p" / "camera.json")
    seen = _first_frame_corners(tmp_path / "p")
    assert set(seen) == {2, 3}
    for i, c in seen.items():
        err_built = np.abs(c - cam.project(built.get(i).corners_trocar() @ R.T + t)).max()
        err_nominal = np.abs(c - cam.project(nominal.get(i).corners_trocar() @ R.T + t)).max()
        assert err_built < 0.6 < 2.0 < err_nominal, (i, err_built, err_nominal)  # 20-px markers


def test_the_draws_are_the_same_whichever_errors_are_on(tmp_path):
    _sim(tmp_path / "one", "--placement-mm", "0.3", frames=1)
    _sim(tmp_path / "all", "--errors", "typical", "--placement-mm", "0.3", frames=1)
    one = json.loads((tmp_path / "one" / "simulated_errors.json").read_text())
    every = json.loads((tmp_path / "all" / "simulated_errors.json").read_text())
    assert one["draws"] == every["draws"]
    for a, b in zip(one["markers_as_built"], every["markers_as_built"]):
        np.testing.assert_allclose(a["center_mm"], b["center_mm"])
    assert every["calib_error_pct"] == 0.75 and every["print_scale_pct"] == 1.0 and every["placement_mm"] == 0.3
    # the scene, noise and EM stream are the error-free run's
    _sim(tmp_path / "none", frames=1)
    for name in ("ground_truth.csv", "em_tracker.csv", "fiducials_camera.csv", "T_tracker_from_camera.json"):
        assert (tmp_path / "all" / name).read_bytes() == (tmp_path / "none" / name).read_bytes(), name
    assert not (tmp_path / "none" / "simulated_errors.json").exists()
    _sim(tmp_path / "all", frames=1)  # a run without errors into the folder leaves no stale record
    assert not (tmp_path / "all" / "simulated_errors.json").exists()


@pytest.mark.parametrize("known", [False, True])
def test_lens_distortion_is_written_only_when_known(tmp_path, known):
    _sim(tmp_path, "--distortion", "-0.08", *(["--distortion-known"] if known else []), frames=1)
    cam = load_camera(tmp_path / "camera.json")
    assert cam.dist[0] == (-0.08 if known else 0.0)
    rec = json.loads((tmp_path / "simulated_errors.json").read_text())
    assert rec["camera_rendered"]["dist"][0] == -0.08 and rec["distortion_known"] is known


def test_lens_distortion_is_rendered_where_the_lens_puts_the_corners():
    cfg = SimConfig(frames=1, width=320, height=240, motion="static", errors=SimErrors(distortion_k1=-0.1))
    rng = np.random.default_rng(0)
    renderer = Renderer(cfg, make_texture(cfg, rng))
    R, t = np.diag([1.0, -1.0, -1.0]), np.array([-10.0, -6.0, 25.0])  # seen from above, off-centre
    img = renderer.render(R, t, 0.0, Motion("static", 1.0, rng), rng)
    cam = cfg.camera()
    lens = Camera(K=cam.K, width=cam.width, height=cam.height, dist=[-0.1, 0, 0, 0, 0])
    seen = {d.id: d.corners for d in ArucoMarkerDetector("DICT_4X4_50").detect(img)}
    assert set(seen) == {2, 3}
    off = []
    for i, c in seen.items():
        P = cfg.layout.get(i).corners_trocar() @ R.T + t
        assert np.abs(c - lens.project(P)).max() < 0.4
        off.append(np.abs(c - cam.project(P)).max())
    assert max(off) > 2.0  # a pinhole camera would put them elsewhere


def test_bad_error_options_are_one_line(tmp_path, capsys):
    for extra in (["--distortion", "0.5"], ["--calib-error-pct", "-1"], ["--placement-mm", "nan"], ["--distortion-known"]):
        capsys.readouterr()
        assert main(["markers", "simulate", "--out", str(tmp_path), *SMALL, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert extra[0] in err[-1] and "error:" in err[-1] and not any("Traceback" in e for e in err), err
