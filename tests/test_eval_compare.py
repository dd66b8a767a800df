"""Bootstrap intervals of the evaluation figures and ``trocarpose compare`` (paired, over images)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from trocarpose.errors import TrocarposeError
from trocarpose.evaluate.bootstrap import evaluation_cis, per_image_sums, ratio_ci, resample_weights
from trocarpose.evaluate.compare import format_comparison, paired_comparison

sys.path.insert(0, str(Path(__file__).parent))


def test_resample_weights_draw_n_images_deterministically():
    w = resample_weights(7, 50, seed=3)
    assert w.shape == (50, 7) and np.all(w.sum(axis=1) == 7) and np.all(w >= 0)
    np.testing.assert_array_equal(w, resample_weights(7, 50, seed=3))
    assert not np.array_equal(w, resample_weights(7, 50, seed=4))


def test_one_trocar_per_image_matches_scipy_percentile_bootstrap():
    """With one trocar per image the image bootstrap is the plain bootstrap of the mean: compare the
    interval with scipy.stats.bootstrap (an independent implementation) and the normal approximation."""
    x = np.random.default_rng(0).gamma(2.0, 2.0, 400)  # skewed, like axis errors
    se = x.std(ddof=1) / np.sqrt(len(x))
    ours = ratio_ci(x, np.ones_like(x), resample_weights(len(x), 4000, seed=1))
    ref = stats.bootstrap((x,), np.mean, n_resamples=4000, confidence_level=0.95, method="percentile",
                          random_state=np.random.default_rng(2)).confidence_interval
    assert ours[0] == pytest.approx(ref.low, abs=0.12 * se) and ours[1] == pytest.approx(ref.high, abs=0.12 * se)
    assert ours[0] == pytest.approx(x.mean() - 1.96 * se, abs=0.2 * se)
    assert ours[1] == pytest.approx(x.mean() + 1.96 * se, abs=0.2 * se)


def test_images_not_trocars_are_the_unit():
    """Trocars of one image share an offset: resampling images gives the wider, honest interval."""
    rng = np.random.default_rng(5)
    n_img, per = 60, 5
    img = np.repeat(np.arange(n_img), per)
    vals = rng.normal(0, 1, n_img)[img] + rng.normal(0, 0.2, n_img * per)
    cluster = ratio_ci(per_image_sums(img, vals, n_img), np.full(n_img, per), resample_weights(n_img, 2000))
    naive = ratio_ci(vals, np.ones_like(vals), resample_weights(len(vals), 2000))
    assert cluster[1] - cluster[0] > 1.8 * (naive[1] - naive[0])


def test_ratio_ci_empty_and_evaluation_cis_keys():
    assert ratio_ci(np.zeros(0), np.zeros(0), resample_weights(0, 10)) is None
    assert ratio_ci(np.zeros(3), np.zeros(3), resample_weights(3, 10)) is None  # nothing matched
    ci = evaluation_cis(3, np.array([2, 1, 2]), np.array([2, 1, 1]), np.array([2, 1, 1]), np.array([0, 0, 1, 2]),
                        np.array([1.0, 3.0, 6.0, 12.0]), np.zeros((4, 3)), n_resamples=300)
    assert {"detection_recall", "detection_precision", "axis_mean_deg", "acc_lt_5deg", "z_abs_mean_mm"} <= set(ci)
    assert 1.0 <= ci["axis_mean_deg"][0] <= ci["axis_mean_deg"][1] <= 12.0
    assert ci["detection_precision"] == [1.0, 1.0] and ci["z_abs_mean_mm"] == [0.0, 0.0]
    json.dumps(ci, allow_nan=False)
    assert set(evaluation_cis(2, np.ones(2), np.ones(2), np.ones(2), np.zeros(0, int), None, None)) == {
        "level", "n_resamples", "unit", "detection_recall", "detection_precision"}


def _rows(axis, detected=None, dz=None):
    n = len(axis)
    detected = [True] * n if detected is None else detected
    dz = [0.0] * n if dz is None else dz
    return [{"scene_id": "0", "im_id": str(i // 2), "gt_id": str(i % 2), "counted": "True", "detected": str(d),
             "axis_err_deg": f"{a}" if d else "", "dx_mm": "0.1" if d else "", "dy_mm": "-0.1" if d else "",
             "dz_mm": f"{z}" if d else ""} for i, (a, d, z) in enumerate(zip(axis, detected, dz))]


def test_paired_comparison_tells_a_shift_from_no_change():
    a = np.random.default_rng(1).gamma(2.0, 1.5, 200)
    same = paired_comparison(_rows(a), _rows(a), n_resamples=500)
    f = same["figures"]["axis_mean_deg"]
    assert f["diff"] == 0.0 and f["ci"] == [0.0, 0.0] and f["verdict"] == "no clear difference"
    better = paired_comparison(_rows(a), _rows(a - 0.3, dz=[-0.5] * 200), n_resamples=500)
    f = better["figures"]["axis_mean_deg"]
    assert f["diff"] == pytest.approx(-0.3) and f["ci"] == pytest.approx([-0.3, -0.3]) and f["verdict"] == "B better"
    assert better["figures"]["z_abs_mean_mm"]["verdict"] == "B worse"  # |dz| 0 -> 0.5 mm
    lines = format_comparison({"a": "A", "b": "B", **better})
    assert any(line.startswith("axis error mean") and "B better" in line for line in lines)


def test_paired_comparison_pose_over_common_trocars_recall_over_all():
    a = np.full(80, 2.0)
    det_b = [i % 4 != 0 for i in range(80)]  # B misses 20 of 80, with huge errors where A found them
    res = paired_comparison(_rows(np.where(det_b, a, 50.0)), _rows(a, detected=det_b), n_resamples=300)
    assert res["n_common_matched"] == 60
    assert res["figures"]["axis_mean_deg"]["a"] == pytest.approx(2.0)  # the 50° ones are not in both
    assert res["figures"]["detection_recall"]["diff"] == pytest.approx(-0.25)
    assert res["figures"]["detection_recall"]["verdict"] == "B worse"
    detect_only = [{**r, "axis_err_deg": "", "dx_mm": "", "dy_mm": "", "dz_mm": ""} for r in _rows(a)]
    res = paired_comparison(_rows(a), detect_only, n_resamples=300, pose=False)
    assert set(res["figures"]) == {"detection_recall"} and res["pose_figures"] is False
    assert any("--detect-only" in line for line in format_comparison({"a": "A", "b": "B", **res}))
    res = paired_comparison(_rows(a), detect_only, n_resamples=300)  # no pose cells: pose figures n/a
    assert set(res["figures"]) == {"detection_recall"} and res["n_common_matched"] == 0
    assert any("no trocar has a pose" in line for line in format_comparison({"a": "A", "b": "B", **res}))
    with_nan = _rows(a)
    with_nan[0]["axis_err_deg"] = "nan"  # a non-finite error is no pose, as in metrics.json
    res = paired_comparison(with_nan, _rows(a), n_resamples=300)
    assert res["n_common_matched"] == 79 and np.isfinite(res["figures"]["axis_mean_deg"]["a"])
    with pytest.raises(TrocarposeError, match="different ground truth"):
        paired_comparison(_rows(a), _rows(a[:18]))


@pytest.fixture(scope="module")
def two_evals(tmp_path_factory):
    from test_detect_data import make_toy_bop
    from test_predict import untrained_models

    from trocarpose.evaluate.run import evaluate_dataset
    from trocarpose.models import default_model_dir

    root = tmp_path_factory.mktemp("cmp")
    data = make_toy_bop(root / "ds", n_images=6, seed=9, split="test")
    models = untrained_models(root / "models")
    for f in ("pose.onnx", "pose.json", "pose_codebook.npz"):
        shutil.copy(default_model_dir() / f, models / f)
    out = {}
    for tta in ("none", "flip4"):
        out[tta] = root / f"e_{tta}"
        evaluate_dataset(data, "test", out[tta], models, gt_boxes=True, tta=tta, progress=False)
    return data, out


def test_eval_writes_intervals_around_its_figures(two_evals):
    _, out = two_evals
    m = json.loads((out["none"] / "metrics.json").read_text())
    ci = json.loads((out["none"] / "details.json").read_text())["ci95"]
    assert ci["unit"] == "image" and ci["level"] == 0.95
    assert ci["axis_mean_deg"][0] <= m["rot_err_deg"]["mean"] <= ci["axis_mean_deg"][1]
    assert ci["z_abs_mean_mm"][0] <= m["trans_abs_err_mm"]["z"]["mean"] <= ci["z_abs_mean_mm"][1]
    assert ci["detection_recall"] == [1.0, 1.0]  # ground-truth boxes
    import csv

    with open(out["none"] / "per_sample.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and all(float(r["gt_z_mm"]) > 0 and 0 <= float(r["gt_tilt_deg"]) <= 180 and float(r["gt_box_px"]) > 0
                        for r in rows)


def test_compare_cli(two_evals, tmp_path, capsys):
    from trocarpose.cli import main

    _, out = two_evals
    assert main(["compare", str(out["none"]), str(out["flip4"]), "--out", str(tmp_path / "c"), "--resamples", "300"]) == 0
    text = capsys.readouterr().out
    assert "axis error mean" in text and "interval" in text
    res = json.loads((tmp_path / "c" / "compare.json").read_text())
    m_a = json.loads((out["none"] / "metrics.json").read_text())
    assert res["figures"]["axis_mean_deg"]["a"] == pytest.approx(m_a["rot_err_deg"]["mean"])  # all found by both
    assert (tmp_path / "c" / "compare.png").stat().st_size > 0
    # bad input: one clear line each
    assert main(["compare", str(tmp_path / "nothing"), str(out["flip4"])]) == 2
    assert "eval folder not found" in capsys.readouterr().err
    assert main(["compare", str(tmp_path / "c"), str(out["flip4"])]) == 2
    assert "not a 'trocarpose eval' output folder" in capsys.readouterr().err
    other = tmp_path / "other"
    shutil.copytree(out["flip4"], other)
    d = json.loads((other / "details.json").read_text())
    (other / "details.json").write_text(json.dumps({**d, "split": "val"}))
    assert main(["compare", str(out["none"]), str(other)]) == 2
    assert "evaluated different data" in capsys.readouterr().err
    assert main(["compare", str(out["none"]), str(out["none"])]) == 2
    assert "given as both A and B" in capsys.readouterr().err
    assert main(["compare", str(out["none"]), str(out["flip4"]), "--resamples", "10"]) == 2
    assert "--resamples" in capsys.readouterr().err
    assert main(["compare", str(out["none"]), str(out["flip4"]), "--seed", "-1"]) == 2
    assert "--seed" in capsys.readouterr().err
    bad = tmp_path / "bad"
    shutil.copytree(out["flip4"], bad)
    lines = (bad / "per_sample.csv").read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[1].split(",")
    cells[head.index("im_id")] = "x"
    (bad / "per_sample.csv").write_text("\n".join([lines[0], ",".join(cells)] + lines[2:]) + "\n")
    assert main(["compare", str(out["none"]), str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 2" in err[0] and "not a number" in err[0]
    (bad / "per_sample.csv").write_text("\n".join(lines[:-1]) + "\n")  # a copy cut short
    assert main(["compare", str(out["none"]), str(bad)]) == 2
    assert "but metrics.json says" in capsys.readouterr().err
    (bad / "per_sample.csv").write_text("\n".join(lines)[:-3])  # cut inside the last row
    assert main(["compare", str(out["none"]), str(bad)]) == 2
    assert "ends in the middle of a row" in capsys.readouterr().err
    (bad / "details.json").write_text("[1, 2]")
    assert main(["compare", str(out["none"]), str(bad)]) == 2
    assert "expected a JSON object" in capsys.readouterr().err


def test_compare_knows_the_data_by_its_files_and_every_image(two_evals, tmp_path, capsys):
    """The same data at another path (a copy) is the same; the same path holding other files is
    not; the precision and the number of images come from per_image.csv."""
    import csv

    from trocarpose.cli import main
    from trocarpose.evaluate.run import evaluate_dataset

    data, out = two_evals
    with open(out["none"] / "per_image.csv", newline="") as f:
        ims = list(csv.DictReader(f))
    assert len(ims) == 6 and set(ims[0]) == {"scene_id", "im_id", "n_counted", "n_pred", "n_tp"}
    d = json.loads((out["none"] / "details.json").read_text())
    assert d["ci95_reliable"] is False and len(d["dataset_fingerprint"]) == 12  # 6 images
    copy = tmp_path / "copy"
    shutil.copytree(data, copy)
    models = Path(d["models"])
    evaluate_dataset(copy, "test", tmp_path / "e_copy", models, gt_boxes=True, tta="flip4", progress=False)
    assert main(["compare", str(out["none"]), str(tmp_path / "e_copy"), "--resamples", "300"]) == 0
    text = capsys.readouterr().out
    assert "6 images" in text and "detection precision" in text and "too few images for a verdict (6 < 30)" in text
    img = sorted((copy / "test").rglob("rgb/*"))[0]
    img.write_bytes(img.read_bytes() + b"\0" * 10)  # the copy's images change in place
    evaluate_dataset(copy, "test", tmp_path / "e_copy2", models, gt_boxes=True, tta="flip4", progress=False)
    assert main(["compare", str(tmp_path / "e_copy"), str(tmp_path / "e_copy2")]) == 2
    assert "the dataset's files differ" in capsys.readouterr().err


def test_precision_is_compared_and_few_images_get_no_verdict():
    """A detector change that adds false positives shows in the precision row (it used to read
    "no clear difference" on recall alone), and a handful of images gives no verdict at all."""
    a = np.full(80, 2.0)
    ims = {(0, i): (2, 2, 2) for i in range(40)}
    more = {(0, i): (2, 2 + (i % 2), 2) for i in range(40)}  # B adds 20 false positives
    res = paired_comparison(_rows(a), _rows(a), n_resamples=300, images_a=ims, images_b=more)
    f = res["figures"]["detection_precision"]
    assert f["a"] == 1.0 and f["b"] == pytest.approx(80 / 100) and f["verdict"] == "B worse" and f["ci"][1] < 0
    assert res["n_images"] == 40
    few = paired_comparison(_rows(a[:6]), _rows(a[:6] - 1.0), n_resamples=300)
    assert few["figures"]["axis_mean_deg"]["verdict"] == "too few images for a verdict (3 < 30)"
    with pytest.raises(TrocarposeError, match="different images"):
        paired_comparison(_rows(a), _rows(a), images_a=ims, images_b={**ims, (0, 99): (0, 1, 0)})
