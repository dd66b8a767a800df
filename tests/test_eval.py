"""Evaluation: Hungarian matching with a gate, ignore semantics, metric values on known inputs,
and the ``trocarpose eval`` command end to end."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.evaluate.matching import detection_gate_px, match_by_distance, match_detections
from trocarpose.evaluate.metrics import METRIC_KEYS, compute_metrics, counts_by_visibility, pose_errors

sys.path.insert(0, str(Path(__file__).parent))


def test_hungarian_beats_greedy_and_respects_gate():
    # greedy (nearest first) would pair p0-g0 (d=1) and leave p1 with g1 at d=9 > the gate of 8
    pred = np.array([[1.0, 0.0], [-2.0, 0.0]])
    gt = np.array([[0.0, 0.0], [7.0, 0.0]])
    assert match_by_distance(pred, gt, 8.0) == [(1, 0), (0, 1)]  # total 8, both within the gate
    assert match_by_distance(pred, gt, 2.5) == [(0, 0)]  # only one pair can pass the gate: the closer
    assert match_by_distance(np.zeros((0, 2)), gt, 5) == [] and match_by_distance(pred, np.zeros((0, 2)), 5) == []
    # a pair beyond the gate never displaces a valid one
    assert match_by_distance(np.array([[0.0, 0.0]]), np.array([[0.5, 0.0], [100.0, 0.0]]), [1.0, 1000.0]) == [(0, 0)]


def test_gate_from_box_size():
    np.testing.assert_allclose(detection_gate_px(np.array([[0, 0, 20, 10], [0, 0, 3, 2]])), [10.0, 4.0])


def test_predictions_on_barely_visible_trocars_are_ignored():
    gt = np.array([[10.0, 10.0], [50.0, 50.0]])
    boxes = np.array([[5, 5, 10, 10], [45, 45, 10, 10]], float)
    counted = np.array([True, False])
    pred = np.array([[11.0, 10.0], [50.0, 51.0], [90.0, 90.0]])
    pairs, ignored = match_detections(pred, gt, boxes, counted)
    assert pairs == [(0, 0)] and ignored == [(1, 1)]  # pred 2 is a false positive


def test_pose_errors_against_scipy():
    rng = np.random.default_rng(3)
    R1 = Rotation.random(20, random_state=1)
    R2 = Rotation.from_rotvec(rng.normal(0, 0.05, (20, 3))) * R1
    a1, a2 = R1.as_matrix()[:, :, 2], R2.as_matrix()[:, :, 2]
    t1 = rng.normal(0, 10, (20, 3)) + [0, 0, 150]
    t2 = t1 + rng.normal(0, 1, (20, 3))
    e = pose_errors(a1, a2, t1, t2)
    ref = np.degrees(np.arccos(np.clip(np.sum(a1 * a2, 1), -1, 1)))
    np.testing.assert_allclose(e["axis_deg"], ref, atol=1e-6)
    np.testing.assert_allclose(e["t_signed"], t2 - t1)
    np.testing.assert_allclose(e["t_euclid"], np.linalg.norm(t2 - t1, axis=1))


def test_compute_metrics_known_values():
    axis = np.array([1.0, 3.0, 6.0, 12.0])
    t = np.array([[1.0, -2.0, 0.5], [-1.0, 2.0, -0.5], [3.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    m = compute_metrics(n_gt=5, n_pred=6, n_tp=4, axis_deg=axis, t_signed=t, ms_detect=np.array([8.0, 10.0]),
                        ms_pose=np.array([2.0, 4.0]))
    assert tuple(m) == METRIC_KEYS
    assert m["n_gt"] == 5 and m["n_pred"] == 6
    assert m["detection_recall"] == pytest.approx(0.8) and m["detection_precision"] == pytest.approx(4 / 6)
    assert m["rot_err_deg"] == pytest.approx({"mean": 5.5, "std": np.std(axis), "median": 4.5})
    assert (m["acc_lt_5deg"], m["acc_lt_10deg"], m["acc_lt_15deg"]) == (0.5, 0.75, 1.0)
    assert m["trans_abs_err_mm"]["x"] == pytest.approx({"mean": 1.25, "std": np.std([1, 1, 3, 0])})
    assert m["trans_abs_err_mm"]["z"]["mean"] == pytest.approx(1.25)
    eu = np.linalg.norm(t, axis=1)
    assert m["trans_err_mm_euclid"] == pytest.approx({"mean": eu.mean(), "rmse": np.sqrt(np.mean(eu**2))})
    assert m["ms_per_image"] == pytest.approx({"detect": 9.0, "pose": 3.0, "total": 12.0})
    json.dumps(m, allow_nan=False)


def test_compute_metrics_empty_is_valid_json():
    m = compute_metrics(0, 0, 0, np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    assert m["detection_recall"] is None and m["rot_err_deg"]["mean"] is None
    json.dumps(m, allow_nan=False)


def test_labels_and_threshold_counts_follow_the_matching():
    from trocarpose.evaluate.matching import counts_at_thresholds, label_detections

    gt = np.array([[10.0, 10.0], [50.0, 50.0], [90.0, 90.0]])
    boxes = np.array([[0, 0, 20, 20], [40, 40, 20, 20], [80, 80, 20, 20]], float)
    counted = np.array([True, True, False])
    pred = np.array([[11.0, 10.0], [12.0, 9.0], [50.0, 51.0], [91.0, 90.0], [200.0, 200.0]])
    scores = np.array([0.9, 0.8, 0.3, 0.7, 0.6])
    # the duplicate on trocar 0 and the far peak are false positives, the one on trocar 2 is ignored
    assert label_detections(pred, gt, boxes, counted).tolist() == [1, 0, 1, -1, 0]
    c = counts_at_thresholds(pred, scores, gt, boxes, counted, [0.2, 0.65, 0.95])
    assert c == {0.2: (2, 4), 0.65: (1, 2), 0.95: (0, 0)}


def test_pose_figures_by_bin_against_a_direct_count():
    from trocarpose.evaluate.metrics import bin_masks, pose_figures_by_bin, visibility_bins

    rng = np.random.default_rng(4)
    v = np.concatenate([rng.uniform(0.1, 1.0, 200), [1.0, 0.5, 0.9]])
    e = rng.gamma(2.0, 2.0, len(v))
    t = rng.normal(0, 2.0, (len(v), 3))
    bins = visibility_bins(0.1)
    assert bins == [(0.1, 0.5), (0.5, 0.9), (0.9, 1.0)]
    masks = bin_masks(v, bins)
    assert np.all(np.sum(masks, axis=0) == 1)  # every value in exactly one bin, 1.0 in the last
    rows = pose_figures_by_bin(v, bins, e, t)
    for (lo, hi), r in zip(bins, rows):
        sel = [i for i in range(len(v)) if lo <= v[i] < hi or (hi == 1.0 and v[i] == 1.0)]
        assert r["n"] == len(sel) and r["range"] == [lo, hi]
        assert r["axis_mean_deg"] == pytest.approx(np.mean(e[sel]))
        assert r["axis_median_deg"] == pytest.approx(np.median(e[sel]))
        assert r["acc_lt_5deg"] == pytest.approx(np.mean(e[sel] < 5))
        assert r["abs_z_mm"] == pytest.approx(np.mean(np.abs(t[sel, 2])))
    empty = pose_figures_by_bin(v, [(2.0, 3.0)], e, t)[0]
    assert empty["n"] == 0 and empty["axis_mean_deg"] is None and empty["abs_x_mm"] is None
    assert visibility_bins(0.6) == [(0.6, 0.9), (0.9, 1.0)] and visibility_bins(1.0) == [(1.0, 1.0)]


def test_counts_by_visibility():
    c = counts_by_visibility(np.array([0.05, 0.2, 0.6, 1.0, 0.95]), np.array([False, True, False, True, True]))
    assert [b["n_gt"] for b in c] == [1, 1, 1, 2] and c[3]["recall"] == 1.0 and c[2]["recall"] == 0.0
    assert [b["counted"] for b in c] == [False, True, True, True]
    # --min-visib 0.3 splits the 0.1-0.5 bin, so that no bin mixes counted and uncounted trocars
    c = counts_by_visibility(np.array([0.05, 0.2, 0.4, 0.6, 1.0]), np.ones(5, bool), min_visib=0.3)
    assert [b["visib_fract"] for b in c] == [[0.0, 0.1], [0.1, 0.3], [0.3, 0.5], [0.5, 0.9], [0.9, 1.0]]
    assert [b["n_gt"] for b in c] == [1, 1, 1, 1, 1] and [b["counted"] for b in c] == [False, False, True, True, True]
    c = counts_by_visibility(np.array([0.95, 1.0, 1.0]), np.array([True, True, False]), min_visib=1.0)
    assert c[-1] == {"visib_fract": [1.0, 1.0], "counted": True, "n_gt": 2, "n_detected": 1, "recall": 0.5}
    assert c[-2]["n_gt"] == 1 and not c[-2]["counted"]


@pytest.fixture(scope="module")
def toy_eval(tmp_path_factory):
    from test_detect_data import make_toy_bop
    from test_predict import untrained_models

    root = tmp_path_factory.mktemp("ev")
    return make_toy_bop(root / "ds", n_images=6, seed=9, split="test"), untrained_models(root / "models")


def test_eval_with_ground_truth_boxes_is_perfect_detection(toy_eval, tmp_path, capsys):
    """The plumbing (matching, metrics.json, plots) with boxes that must match exactly.  The CLI
    refuses --gt-boxes with --detect-only, a perfect detector by construction that a user could
    mistake for a result; the Python API keeps it for this check."""
    from trocarpose.cli import main
    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    out = tmp_path / "e"
    rc = main(["eval", str(data), "--split", "test", "--out", str(out), "--models", str(models),
               "--gt-boxes", "--detect-only"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "exclude each other" in err[0] and not out.exists()
    evaluate_dataset(data, "test", out, models, gt_boxes=True, detect_only=True, progress=False)
    m = json.loads((out / "metrics.json").read_text())
    assert tuple(m) == METRIC_KEYS
    assert m["detection_recall"] == 1.0 and m["detection_precision"] == 1.0 and m["n_gt"] > 0
    for f in ("axis_error.png", "translation_error.png", "timing.png", "per_sample.csv", "details.json"):
        assert (out / f).stat().st_size > 0
    d = json.loads((out / "details.json").read_text())
    assert sum(b["n_gt"] for b in d["counts_by_visibility"]) >= m["n_gt"]


def test_ground_truth_doubts_are_counted_and_the_first_named(toy_eval, tmp_path, capsys):
    import shutil

    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    ds = tmp_path / "ds"
    shutil.copytree(data, ds)
    scene = next((ds / "test").iterdir())
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    im = next(k for k in gt if gt[k])
    gt[im].append(gt[im][0])  # the same trocar listed twice
    info[im].append(dict(info[im][0]))
    del info[im][0]["visib_fract"]
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(info))
    evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False)
    err = capsys.readouterr().err
    n = len(gt[im])
    assert f"1 ground-truth instance(s) repeat another of their image (same object and pose, scene_gt.json): " \
           f"each copy counts as a trocar to find (scene {int(scene.name)} image {int(im)} gt {n - 1})" in err
    assert f"1 ground-truth instance(s) have no visib_fract (scene_gt_info.json): counted as fully visible " \
           f"(scene {int(scene.name)} image {int(im)} gt 0)" in err


def test_eval_cli_detector(toy_eval, tmp_path):
    from trocarpose.cli import main

    data, models = toy_eval
    out = tmp_path / "e"
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--detect-only"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_pred"] > 0 and m["ms_per_image"]["detect"] > 0 and m["rot_err_deg"]["mean"] is None


def test_eval_threshold_scan_counts_like_separate_runs(toy_eval, tmp_path, capsys):
    """The scan at the detector's own threshold equals the main figures; the main metrics do not change."""
    import shutil

    from trocarpose.cli import main

    data, shared = toy_eval
    models = tmp_path / "models"
    shutil.copytree(shared, models)
    cfg = json.loads((models / "detector.json").read_text())
    own = 0.3
    (models / "detector.json").write_text(json.dumps({**cfg, "score_threshold": own}))
    plain, scanned = tmp_path / "a", tmp_path / "b"
    assert main(["eval", str(data), "--out", str(plain), "--models", str(models), "--detect-only"]) == 0
    assert main(["eval", str(data), "--out", str(scanned), "--models", str(models), "--detect-only",
                 "--threshold-scan", f"0.05,{own},0.9"]) == 0
    m0, m1 = (json.loads((d / "metrics.json").read_text()) for d in (plain, scanned))
    assert (m0["n_gt"], m0["n_pred"], m0["detection_recall"]) == (m1["n_gt"], m1["n_pred"], m1["detection_recall"])
    rows = json.loads((scanned / "details.json").read_text())["detection_by_threshold"]
    assert [r["threshold"] for r in rows] == sorted([0.05, own, 0.9])
    at_own = next(r for r in rows if r["threshold"] == own)
    assert at_own["n_pred"] == m0["n_pred"] and at_own["recall"] == m0["detection_recall"]
    assert rows[0]["n_pred"] >= at_own["n_pred"] >= rows[-1]["n_pred"]
    assert "score >=" in capsys.readouterr().err
    assert main(["eval", str(data), "--out", str(tmp_path / "c"), "--models", str(models), "--detect-only",
                 "--threshold-scan", "0.3,x"]) == 2
    assert "--threshold-scan" in capsys.readouterr().err


def test_eval_cli_errors(toy_eval, tmp_path, capsys):
    from trocarpose.cli import main

    data, models = toy_eval
    assert main(["eval", str(tmp_path / "none"), "--out", str(tmp_path / "e"), "--detect-only"]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    assert main(["eval", str(data), "--split", "val", "--out", str(tmp_path / "e"), "--models", str(models),
                 "--detect-only"]) == 2
    assert "split not found" in capsys.readouterr().err


def test_eval_cli_pose_options(toy_eval, tmp_path, capsys):
    """--refine forces the refinement the model's config may switch off; --tta is recorded."""
    from trocarpose.cli import main

    import shutil

    from trocarpose.models import default_model_dir

    data, toy = toy_eval
    models = tmp_path / "models"
    shutil.copytree(toy, models)
    for f in ("pose.onnx", "pose.json", "pose_codebook.npz"):
        shutil.copy(default_model_dir() / f, models / f)
    out = tmp_path / "e"
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--gt-boxes", "--refine",
                 "--tta", "flip4"]) == 0
    d = json.loads((out / "details.json").read_text())
    assert d["refine"] is True and d["refine_requested"] is True and d["pose_tta"] == "flip4"
    # the breakdowns cover every matched trocar once, and their plot is written
    rows = [r for r in csv.DictReader(open(out / "per_sample.csv")) if r["counted"] == "True" and r["axis_err_deg"]]
    n_matched = len(rows)
    assert rows and all(0.0 <= float(r["pred_visible_fraction"]) <= 1.0 and float(r["sigma_z_mm"]) > 0 for r in rows)
    assert sum(b["n"] for b in d["pose_by_visibility"]) == n_matched == sum(b["n"] for b in d["pose_by_depth_mm"])
    assert (out / "errors_by_condition.png").stat().st_size > 0
    assert "by depth: " in capsys.readouterr().err
    assert d["pose_recrop"] is True  # the shipped pose.json asks for the re-crop pass
    assert d["position_uncertainty"]["n"] > 0 and (out / "position_uncertainty.png").stat().st_size > 0
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--gt-boxes", "--no-recrop"]) == 0
    assert json.loads((out / "details.json").read_text())["pose_recrop"] is False
    assert json.loads((out / "metrics.json").read_text())["rot_err_deg"]["mean"] is not None
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--refine", "--no-refine"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--detect-only",
                 "--detector-tta", "flip"]) == 0
    assert json.loads((out / "details.json").read_text())["detector_flip_tta"] is True


def test_uncertainty_calibration_of_gaussian_errors():
    from trocarpose.evaluate.metrics import uncertainty_calibration

    rng = np.random.default_rng(3)
    sigma = rng.uniform(0.5, 5.0, (20000, 3))
    err = sigma * rng.standard_normal((20000, 3))
    cal = uncertainty_calibration(err, sigma)
    assert cal["n"] == 20000
    for a in "xyz":
        assert abs(cal["within_1sigma"][a] - 0.6827) < 0.01 and abs(cal["within_2sigma"][a] - 0.9545) < 0.005
        assert cal["spearman_abs_err_vs_sigma"][a] > 0.3  # larger sigma, larger errors
    # sigma twice too small: the 1-sigma band holds only P(|N| < 0.5) = 38 % of the errors
    assert abs(uncertainty_calibration(err, sigma / 2)["within_1sigma"]["z"] - 0.383) < 0.01
    # rows without an uncertainty are left out, and none at all gives None
    sig_nan = sigma.copy()
    sig_nan[:100] = np.nan
    assert uncertainty_calibration(err, sig_nan)["n"] == 19900
    assert uncertainty_calibration(err[:3], np.full((3, 3), np.nan)) is None


def test_position_uncertainty_plot_needs_a_finite_sigma(tmp_path):
    from trocarpose.evaluate.plots import plot_position_uncertainty

    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.2, 3.0, (50, 3))
    assert plot_position_uncertainty(sigma * rng.standard_normal((50, 3)), sigma, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 0
    assert not plot_position_uncertainty(np.ones((4, 3)), np.full((4, 3), np.nan), tmp_path / "q.png")
    assert not (tmp_path / "q.png").exists()


def test_a_prediction_without_a_pixel_does_not_break_matching():
    # A pose behind the camera projects to NaN; the other prediction still matches.
    assert match_by_distance(np.array([[np.nan, 1.0], [3.0, 3.0]]), np.array([[3.0, 3.0]]), 5.0) == [(1, 0)]
    assert match_by_distance(np.array([[np.nan, np.nan]]), np.array([[3.0, 3.0]]), 5.0) == []


def test_metrics_and_intervals_use_the_same_rows():
    from trocarpose.evaluate.bootstrap import evaluation_cis

    ax = np.array([1.0, 2.0, 3.0])
    ts = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [np.nan, 0.0, 0.0]])
    m = compute_metrics(3, 3, 3, ax, ts, np.ones(3), np.ones(3))
    assert m["rot_err_deg"]["mean"] == pytest.approx(1.5) and m["trans_abs_err_mm"]["x"]["mean"] == pytest.approx(1.5)
    assert m["trans_err_mm_euclid"]["mean"] == pytest.approx(np.sqrt(3) * 1.5)
    ci = evaluation_cis(3, np.ones(3), np.ones(3), np.ones(3), np.arange(3), ax, ts, n_resamples=200)
    lo, hi = ci["axis_mean_deg"]
    assert 1.0 <= lo <= 1.5 <= hi <= 2.0


def test_an_interrupted_eval_keeps_the_images_done(toy_eval, tmp_path, monkeypatch, capsys):
    """Ctrl-C in the 4th pose call (its work done, that image's rows not yet kept): the figures
    are those of the images before it, exactly as --max-images gives them, and say so."""
    import shutil

    from ctrl_c import ctrl_c_on_call
    from trocarpose.cli import main
    from trocarpose.models import default_model_dir
    from trocarpose.pose import estimator as est

    data, toy = toy_eval
    models = tmp_path / "models"
    shutil.copytree(toy, models)
    for f in ("pose.onnx", "pose.json", "pose_codebook.npz"):
        shutil.copy(default_model_dir() / f, models / f)
    real = est.PoseEstimator.estimate
    monkeypatch.setattr(est.PoseEstimator, "estimate", ctrl_c_on_call(real, 4, after=True))
    out = tmp_path / "cut"
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--gt-boxes", "--tta", "none"]) == 130
    d = json.loads((out / "details.json").read_text())
    n = d["n_images"]
    assert d["interrupted"] and 3 <= n < 6 and d["n_images_in_split"] == 6
    err = capsys.readouterr().err
    assert f"interrupted after {n} of 6 images" in err and f"holds the figures of the first {n} of 6 images" in err
    monkeypatch.setattr(est.PoseEstimator, "estimate", real)
    first = tmp_path / "first"
    assert main(["eval", str(data), "--out", str(first), "--models", str(models), "--gt-boxes", "--tta", "none",
                 "--max-images", str(n)]) == 0
    a, b = (json.loads((f / "metrics.json").read_text()) for f in (first, out))
    a.pop("ms_per_image"), b.pop("ms_per_image")
    assert a == b and a["n_gt"] > 0
    assert (out / "per_sample.csv").read_text() == (first / "per_sample.csv").read_text()
    capsys.readouterr()
    assert main(["compare", str(first), str(out)]) == 2
    assert f"was interrupted after {n} of 6 images; run it to the end to compare" in capsys.readouterr().err


def test_a_terminated_eval_keeps_the_images_done_and_says_so(toy_eval, tmp_path, monkeypatch, capsys):
    """A real SIGTERM in the 3rd pose call: the outputs are written as for Ctrl-C, named as a
    SIGTERM (message and details.json), and the exit status is 143."""
    import shutil

    from ctrl_c import sigterm_on_call
    from trocarpose.cli import main
    from trocarpose.models import default_model_dir
    from trocarpose.pose import estimator as est

    data, toy = toy_eval
    models = tmp_path / "models"
    shutil.copytree(toy, models)
    for f in ("pose.onnx", "pose.json", "pose_codebook.npz"):
        shutil.copy(default_model_dir() / f, models / f)
    monkeypatch.setattr(est.PoseEstimator, "estimate", sigterm_on_call(est.PoseEstimator.estimate, 3, after=True))
    out = tmp_path / "term"
    assert main(["eval", str(data), "--out", str(out), "--models", str(models), "--gt-boxes", "--tta", "none"]) == 143
    d = json.loads((out / "details.json").read_text())
    assert d["interrupted"] and d["stopped_by"] == "terminated" and d["n_images"] < 6
    err = capsys.readouterr().err
    assert f"terminated after {d['n_images']} of 6 images" in err and "warning: terminated:" in err
    assert "interrupted" not in err


def test_a_symmetric_object_is_scored_against_its_nearest_equivalent_pose(toy_eval, tmp_path, capsys):
    """models_info.json's symmetries_discrete (BOP): a spool with equal ends, turned over about
    z = 1.25 mm, looks the same in both poses.  Ground truth that lists every other trocar turned
    over scores exactly as the original, with the symmetry stated, and 180° off without it."""
    import shutil

    from trocarpose.evaluate.run import evaluate_dataset

    data, _ = toy_eval
    F, up = np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 2.5])
    turned = tmp_path / "turned"
    shutil.copytree(data, turned)
    n_turned = 0
    for scene in (q for q in (turned / "test").iterdir() if (q / "scene_gt.json").is_file()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        for insts in gt.values():
            for k, g in enumerate(insts):
                if k % 2 == 0:
                    R, t = np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"], float)
                    g["cam_R_m2c"], g["cam_t_m2c"] = (R @ F).reshape(9).tolist(), (R @ up + t).tolist()
                    n_turned += 1
        (scene / "scene_gt.json").write_text(json.dumps(gt))
    stated = tmp_path / "stated"
    shutil.copytree(turned, stated)
    (stated / "models").mkdir(exist_ok=True)
    (stated / "models" / "models_info.json").write_text(json.dumps({"1": {
        "diameter": 2.43, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 2.5, 0, 0, 0, 1]]}}))
    for name, d in (("plain", data), ("turned", turned), ("stated", stated)):  # the shipped pose model
        evaluate_dataset(d, "test", tmp_path / f"e_{name}", None, gt_boxes=True, progress=False, tta="none")
    assert "scored against the nearest of its 2 equivalent poses" in capsys.readouterr().err
    rows = {e: list(csv.DictReader(open(tmp_path / f"e_{e}" / "per_sample.csv"))) for e in ("plain", "turned", "stated")}
    n = 0
    for a, b, c in zip(rows["plain"], rows["turned"], rows["stated"]):
        if not a["axis_err_deg"]:
            continue
        n += 1
        for k in ("axis_err_deg", "dx_mm", "dy_mm", "dz_mm"):
            assert float(c[k]) == pytest.approx(float(a[k]), abs=1e-6)
        # the tilt is that of the nearer end whichever the listing (so it slices every model alike)
        assert float(c["gt_tilt_deg"]) == pytest.approx(min(float(a["gt_tilt_deg"]), 180 - float(a["gt_tilt_deg"])), abs=1e-6)
        if int(a["gt_id"]) % 2 == 0:
            assert float(b["axis_err_deg"]) == pytest.approx(180.0 - float(a["axis_err_deg"]), abs=1e-6)
    assert n > 0 and n_turned > 0
    m = {e: json.loads((tmp_path / f"e_{e}" / "metrics.json").read_text())["rot_err_deg"]["mean"] for e in rows}
    assert m["stated"] == pytest.approx(m["plain"], abs=1e-9) and m["turned"] > m["plain"] + 30
    d = json.loads((tmp_path / "e_stated" / "details.json").read_text())
    assert d["symmetries"] == {"1": {"continuous_z": True, "equivalent_poses": 2}} and d["model_symmetry"] is None


def _variant(data, tmp_path):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(data, ds)
    scene = next((ds / "test").iterdir())
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    return ds, scene, gt, info


def _write(scene, gt, info):
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(info))


def test_other_objects_in_the_ground_truth_need_obj_id(toy_eval, tmp_path, capsys):
    """A user's BOP data that also labels an instrument: scored as trocars, each would be a miss
    (a user's test: recall 0.975 -> 0.886, silently).  Eval asks which object is the trocar."""
    from trocarpose.cli import main

    data, models = toy_eval
    ds, scene, gt, info = _variant(data, tmp_path)
    im = next(k for k in gt if gt[k])
    gt[im].append({"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0.0, 0.0, 300.0], "obj_id": 2})
    info[im].append(dict(info[im][0]))
    _write(scene, gt, info)
    (ds / "models" / "models_info.json").unlink(missing_ok=True)
    args = ["eval", str(ds), "--split", "test", "--models", str(models), "--detect-only", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "e0")]) == 2
    assert "lists objects 1, 2: pass --obj-id" in capsys.readouterr().err
    assert main(args + ["--out", str(tmp_path / "e9"), "--obj-id", "9"]) == 2
    assert "--obj-id 9: no instance of it" in capsys.readouterr().err
    assert main(args + ["--out", str(tmp_path / "e1"), "--obj-id", "1"]) == 0
    assert main(["eval", str(data), "--split", "test", "--models", str(models), "--detect-only", "--no-progress",
                 "--out", str(tmp_path / "ref")]) == 0
    m1, ref = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("e1", "ref"))
    assert m1["n_gt"] == ref["n_gt"] and m1["detection_recall"] == ref["detection_recall"]
    with open(tmp_path / "e1" / "per_sample.csv") as f:
        assert {r["obj_id"] for r in csv.DictReader(f)} == {"1"}


def test_an_image_scene_gt_leaves_out_is_not_an_image_without_trocars(toy_eval, tmp_path, capsys):
    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    ds, scene, gt, info = _variant(data, tmp_path)
    im = next(k for k in gt if gt[k])
    del gt[im], info[im]  # still in scene_camera.json and rgb/: a frame nobody annotated
    _write(scene, gt, info)
    m = evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False)
    assert "1 image(s) have no scene_gt.json entry and are not evaluated" in capsys.readouterr().err
    d = json.loads((tmp_path / "e" / "details.json").read_text())
    assert d["n_images"] == len(gt) and m["detection_precision"] == 1.0


def test_a_counted_instance_without_a_box_and_a_text_obj_id_are_named(toy_eval, tmp_path):
    from trocarpose.errors import TrocarposeError
    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    ds, scene, gt, info = _variant(data, tmp_path)
    im = next(k for k in gt if gt[k])
    info[im][0].update(bbox_obj=[-1, -1, -1, -1], bbox_visib=[-1, -1, -1, -1], visib_fract=0.5)
    _write(scene, gt, info)
    with pytest.raises(TrocarposeError, match=r"bbox_obj \[-1, -1, -1, -1\] has no size, but visib_fract 0.5"):
        evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False)
    info[im][0]["visib_fract"] = 0.0  # BOP's own case: nothing seen, not counted
    gt[im][0]["obj_id"] = "trocar"
    _write(scene, gt, info)
    with pytest.raises(TrocarposeError, match="obj_id must be an integer, got 'trocar'"):
        evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False)
    gt[im][0]["obj_id"] = 1
    _write(scene, gt, info)
    evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False)


def test_text_obj_ids_an_unmodelled_object_left_out_and_unseen_instances_at_min_visib_0(toy_eval, tmp_path, capsys):
    from trocarpose.cli import main
    from trocarpose.errors import TrocarposeError
    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    ds, scene, gt, info = _variant(data, tmp_path)
    im = next(k for k in gt if gt[k])
    gt[im][0]["obj_id"] = "1"  # as some converters write it
    gt[im].append({"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0.0, 0.0, 300.0], "obj_id": 2})
    info[im].append(dict(info[im][0]))
    _write(scene, gt, info)
    mi = ds / "models" / "models_info.json"
    if mi.exists():
        d = json.loads(mi.read_text())
        mi.write_text(json.dumps({k: v for k, v in d.items() if k == "1"}))
    # object 2 has no models_info entry: left out by --obj-id 1, it needs none
    evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False, obj_id=1)
    info[im][0].update(bbox_obj=[-1, -1, -1, -1], bbox_visib=[-1, -1, -1, -1], visib_fract=0.0)
    _write(scene, gt, info)
    with pytest.raises(TrocarposeError, match="--min-visib 0 counts such instances; give --min-visib above 0"):
        evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, detect_only=True, progress=False,
                         obj_id=1, min_visib=0.0)
    (scene / "scene_gt.json").write_text("{}")
    (scene / "scene_gt_info.json").write_text("{}")
    rc = main(["eval", str(ds), "--split", "test", "--models", str(models), "--detect-only", "--no-progress",
               "--out", str(tmp_path / "e2")])
    assert rc == 2 and "has no annotated image" in capsys.readouterr().err


def test_a_counted_instance_whose_box_lies_off_the_image_is_named(toy_eval, tmp_path):
    from trocarpose.errors import TrocarposeError
    from trocarpose.evaluate.run import evaluate_dataset

    data, models = toy_eval
    ds, scene, gt, info = _variant(data, tmp_path)
    im = next(k for k in gt if gt[k])
    info[im][0].update(bbox_obj=[5000, 10, 20, 20], visib_fract=0.8)
    _write(scene, gt, info)
    with pytest.raises(TrocarposeError, match=r"instance 0: bbox_obj \[5000, 10, 20, 20\] lies off the \d+x\d+ image"):
        evaluate_dataset(ds, "test", tmp_path / "e", models, gt_boxes=True, progress=False)
