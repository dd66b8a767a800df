"""Demo pieces that need no models: the rendered eye scene's ground truth, and the tracking
error report (matching, axis/translation errors, id switches, table, plot)."""

import json

import numpy as np
import pytest

from trocarpose.track.evaluation import evaluate_tracks, format_table, plot_report
from trocarpose.track.scene import EyeScene, SceneConfig


@pytest.fixture(scope="module")
def scene():
    with EyeScene(SceneConfig(width=640, height=480, frames=40, trocars=3, seed=1)) as s:
        yield s


def test_scene_ground_truth_is_consistent(scene):
    img, gt = scene.render(0)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert [g["trocar"] for g in gt] == [1, 2, 3]
    for g in gt:
        assert g["visible"] and g["visib_px"] > 20
        # the model box from projected vertices and the rendered visible mask agree
        np.testing.assert_allclose(g["bbox_visib"][:2], g["bbox_obj"][:2], atol=2.0)
        np.testing.assert_allclose(g["bbox_visib"][2:], g["bbox_obj"][2:], atol=3.0)
        assert np.linalg.norm(g["axis"]) == pytest.approx(1.0)
        assert 100 < g["position_mm"][2] < 160
        # the trocar is darker than the sclera around it
        x, y, w, h = np.round(g["bbox_obj"]).astype(int)
        inside = img[y:y + h, x:x + w].mean()
        around = img[max(y - h, 0):y + 2 * h, max(x - w, 0):x + 2 * w].mean()
        assert inside < around


def test_scene_is_deterministic_and_moves(scene):
    a, ga = scene.render(5)
    b, gb = scene.render(5)
    assert np.array_equal(a, b)
    _, gc = scene.render(15)
    assert np.linalg.norm(gc[0]["bbox_obj"][:2] - ga[0]["bbox_obj"][:2]) > 2.0  # the camera orbits
    # the motion is periodic over `frames`, so a bench pool can be cycled without a jump
    np.testing.assert_allclose(scene.ground_truth(40)[0]["position_mm"], scene.ground_truth(0)[0]["position_mm"], atol=1e-9)


def test_instrument_enters_a_trocar(scene):
    ins = [scene.tool_insertion(i) for i in range(40)]
    assert ins[0] is None and any(v is not None and v > 0 for v in ins)  # absent, then inside the eye
    i = int(np.nanargmax([np.nan if v is None else v for v in ins]))
    with_tool, _ = scene.render(i)
    scene.cfg.instrument = False
    try:
        without, _ = scene.render(i)
    finally:
        scene.cfg.instrument = True
    assert np.abs(with_tool.astype(int) - without.astype(int)).sum() > 2000


def _truth(frames=30):
    truth = []
    for f in range(frames):
        tro = []
        for k, x in ((1, 100.0), (2, 300.0)):
            tro.append({"trocar": k, "position_mm": [x / 10, 0.0, 120.0], "axis": [0.0, 0.0, -1.0],
                        "bbox_obj": [x + f, 200.0, 20.0, 20.0], "visible": True})
        truth.append({"frame": f, "trocars": tro})
    return truth


def test_report_perfect_tracks_and_id_switch(tmp_path):
    truth = _truth()
    poses = []
    for f, t in enumerate(truth):
        trs = []
        for g in t["trocars"]:
            tid = g["trocar"] if not (g["trocar"] == 2 and f >= 20) else 7  # trocar 2 switches id at frame 20
            ax = [0.0, np.sin(np.radians(2.0)), -np.cos(np.radians(2.0))]
            trs.append({"track_id": tid, "status": "tracked", "score": 0.9, "bbox": g["bbox_obj"],
                        "position_mm": list(np.add(g["position_mm"], [0.5, -0.25, 1.0])), "axis": ax,
                        "axis_uncertainty_deg": 1.0})
        trs.append({"track_id": 9, "status": "tracked", "score": 0.5, "bbox": [600, 400, 20, 20],
                    "position_mm": [0, 0, 100], "axis": [0, 0, -1], "axis_uncertainty_deg": 1.0})
        poses.append({"frame": f, "timestamp_s": f / 30, "trocars": trs, "ms": {}})
    rep = evaluate_tracks(poses, truth)
    assert rep["trocars"]["1"]["id_switches"] == 0 and rep["trocars"]["1"]["track_ids"] == [1]
    assert rep["trocars"]["2"]["id_switches"] == 1 and rep["trocars"]["2"]["track_ids"] == [2, 7]
    assert rep["id_switches"] == 1 and rep["false_tracks"] == 30
    o = rep["overall"]
    assert o["axis_err_deg"]["mean"] == pytest.approx(2.0, abs=1e-6)
    assert [o["trans_abs_err_mm"][k]["mean"] for k in "xyz"] == pytest.approx([0.5, 0.25, 1.0])
    assert rep["trocars"]["1"]["coverage"] == 1.0
    table = format_table(rep)
    assert "idsw" in table and "2,7" in table
    plot_report(rep, tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 10000
    json.dumps({k: v for k, v in rep.items() if k != "series"})


def test_report_handles_lost_and_error_frames():
    truth = _truth(10)
    poses = [{"frame": f, "timestamp_s": 0, "trocars": [], "ms": {}} for f in range(9)]
    poses[3]["error"] = "cannot read"
    rep = evaluate_tracks(poses, truth)  # frame 9 missing entirely
    assert rep["error_frames"] == 1 and rep["trocars"]["1"]["coverage"] == 0.0
    assert rep["overall"]["axis_err_deg"] is None
    assert "-" in format_table(rep)


class OracleDetector:
    """Ground-truth boxes of the current frame (full-frame calls only: detect_interval=1)."""

    def __init__(self, gt_frames):
        self.gt, self.i = gt_frames, -1

    def detect(self, image, threshold=None):
        from trocarpose.types import Detection

        self.i += 1
        return [Detection(bbox=g["bbox_obj"], score=0.95) for g in self.gt[self.i]["trocars"] if g["visible"]]


class OraclePose:
    """True pose of the detected trocar (nearest box centre), axis tilted by 1° (a known error)."""

    def __init__(self, gt_frames, det):
        self.gt, self.det = gt_frames, det

    def estimate(self, image, camera, detections, prior_axes=None, knn=None, refine=True, prior_sigma_deg=None):
        from trocarpose.geometry import R_from_axis
        from trocarpose.types import TrocarPose

        out = []
        for d in detections:
            g = min(self.gt[self.det.i]["trocars"], key=lambda g: np.linalg.norm(np.subtract(g["bbox_obj"][:2], d.bbox[:2])))
            ax = R_from_axis(np.asarray(g["axis"])) @ np.array([np.sin(np.radians(1.0)), 0.0, np.cos(np.radians(1.0))])
            out.append(TrocarPose(position_mm=g["position_mm"], axis=ax, score=0.9, axis_uncertainty_deg=1.0, detection=d))
        return out


def test_demo_pipeline_with_oracle_models(tmp_path):
    """render_sequence -> track_video (the `trocarpose track` code path) -> evaluate, on real files."""
    from trocarpose.camera import load_camera
    from trocarpose.track import Tracker
    from trocarpose.track.cli import track_video
    from trocarpose.track.demo import render_sequence
    from trocarpose.track.evaluation import load_jsonl

    cfg = SceneConfig(width=640, height=480, frames=24, trocars=2, seed=2)
    spec, camera = render_sequence(cfg, tmp_path, "jpg", quiet=True)
    assert load_camera(tmp_path / "camera.json").width == 640
    truth = load_jsonl(tmp_path / "ground_truth.jsonl")
    assert len(truth) == 24 and len(list((tmp_path / "frames").glob("*.jpg"))) == 24
    det = OracleDetector(truth)
    tracker = Tracker(camera, (det, OraclePose(truth, det)), detect_interval=1)
    track_video(spec, camera, str(tmp_path / "poses.jsonl"), tracker=tracker, quiet=True)
    rep = evaluate_tracks(load_jsonl(tmp_path / "poses.jsonl"), truth)
    assert rep["id_switches"] == 0 and rep["false_tracks"] == 0
    assert [rep["trocars"][k]["track_ids"] for k in ("1", "2")] == [[1], [2]]
    assert rep["overall"]["axis_err_deg"]["mean"] == pytest.approx(1.0, abs=0.01)
    assert rep["overall"]["trans_err_mm_euclid"]["mean"] < 1e-3


def test_the_largest_seed_renders():
    """--seed takes any unsigned 32-bit value; OpenCV's noise seed is a C int (21475 crashed)."""
    with EyeScene(SceneConfig(width=160, height=120, frames=2, trocars=1, seed=2**32 - 1)) as s:
        img, _ = s.render(1)
    assert img.shape == (120, 160, 3)
