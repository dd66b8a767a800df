"""Detector box calibration: the fit recovers a known bias, inference removes it, export writes it,
and the shipped detector's calibration measured on fresh synthetic images lowers its centre error."""

import json

import numpy as np
import pytest

from trocarpose.detect.calibrate import apply_calibration, calibrate_detector, check_calibration, fit_calibration
from trocarpose.errors import TrocarposeError


def _biased(rng, n=60, shift=(0.6, -0.4), scale=(0.97, 1.02)):
    """Ground-truth boxes (full px) and detections with a known bias, noise and a few gross outliers."""
    xy = rng.uniform(50, 1200, (n, 2))
    wh = rng.uniform(14, 40, (n, 2))
    gt = np.c_[xy, wh]
    mid = xy + wh / 2.0 + np.asarray(shift) + rng.normal(0, 0.2, (n, 2))
    pwh = wh * np.asarray(scale) * np.exp(rng.normal(0, 0.02, (n, 2)))
    mid[:4] += 9.0  # mismatches must not move a median
    pred = np.c_[mid - pwh / 2.0, pwh]
    centers = mid  # the box centre, as the detector reports it (heatmap.box_centers)
    return gt, pred, centers


def test_fit_recovers_a_known_bias_and_apply_removes_it():
    rng = np.random.default_rng(0)
    gt, pred, centers = _biased(rng)
    s = 0.5
    cal = fit_calibration(pred, centers, gt, s)
    # the fit is the median residual in input px; checked against the bias that was put in
    np.testing.assert_allclose(cal["center_offset"], np.array([0.6, -0.4]) * s, atol=0.05)
    np.testing.assert_allclose(cal["box_offset"], np.array([0.6, -0.4]) * s, atol=0.05)
    np.testing.assert_allclose(cal["box_scale"], [0.97, 1.02], atol=0.01)
    # in input px, as the detector decodes: box edges scale by s, a peak c is the box centre
    # (c + 0.5) / s - 0.5 + HEAT_TARGET_SHIFT_PX, so c = centre * s - 0.5
    b_in, c_in = pred * s, centers * s - 0.5
    b2, c2 = apply_calibration(b_in, c_in, cal)
    good = slice(4, None)
    gt_c = (gt[:, :2] + gt[:, 2:] / 2.0) * s - 0.5
    assert np.median(np.abs(c2 - gt_c)[good]) < np.median(np.abs(c_in - gt_c)[good]) / 2
    np.testing.assert_allclose(np.median(b2[good, 2:] / (gt[good, 2:] * s), axis=0), [1.0, 1.0], atol=0.01)
    # no calibration: unchanged
    b3, c3 = apply_calibration(b_in, c_in, None)
    np.testing.assert_array_equal(b3, b_in)
    np.testing.assert_array_equal(c3, c_in)


def test_fit_refuses_too_few_pairs_and_bad_boxes():
    rng = np.random.default_rng(1)
    gt, pred, centers = _biased(rng, n=8)
    with pytest.raises(TrocarposeError, match="only 8 matched"):
        fit_calibration(pred, centers, gt, 0.5)
    gt[0, 2] = 0.0
    with pytest.raises(ValueError, match="positive width"):
        fit_calibration(pred, centers, gt, 0.5, min_pairs=1)


def test_garbled_calibration_in_detector_json_is_a_clear_error():
    from trocarpose.detect.detector import DEFAULT_CONFIG, check_config

    good = {"center_offset": [0.3, 0.3], "box_offset": [0.3, 0.3], "box_scale": [0.97, 1.0]}
    check_calibration(good, "detector.json")
    check_config({**DEFAULT_CONFIG, "calibration": good}, "detector.json")
    for bad, key in (({**good, "box_scale": [0.0, 1.0]}, "box_scale"), ({**good, "center_offset": [float("nan"), 0]}, "center_offset"),
                     ({**good, "box_offset": [30.0, 0.0]}, "box_offset"), ({"center_offset": [0, 0]}, "box_offset")):
        with pytest.raises(TrocarposeError, match=f"calibration.{key}"):
            check_config({**DEFAULT_CONFIG, "calibration": bad}, "detector.json")
    with pytest.raises(TrocarposeError, match="calibration must be an object"):
        check_config({**DEFAULT_CONFIG, "calibration": [1, 2]}, "detector.json")


@pytest.fixture(scope="module")
def synth_full_res(tmp_path_factory):
    """Rendered trocars at the product's resolution (1280x960), where the shipped detector works."""
    from trocarpose.camera import Camera
    from trocarpose.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("cal") / "s"
    generate(SynthConfig(out=out, count=10, seed=21, camera=Camera.default(1280, 960), max_trocars=3, workers=1),
             progress=False)
    return out


def test_shipped_detector_calibration_lowers_its_centre_error(synth_full_res):
    from trocarpose.detect import Detector

    det = Detector.from_dir(None, threads=2)
    shipped = det.calibration
    cal = calibrate_detector(det, synth_full_res, "train", progress=False, min_pairs=5)
    assert det.calibration is shipped  # measured uncalibrated, then restored
    assert cal["n_pairs"] >= 5 and cal["split"] == "train"
    e = cal["median_center_error_px"]
    assert e["after"] < e["before"]
    # the detector's bias is right and down by a fraction of a pixel (measured at export on 758 trocars)
    assert 0.0 < cal["center_offset"][0] < 0.8 and 0.0 < cal["center_offset"][1] < 0.8
    check_calibration({k: cal[k] for k in ("center_offset", "box_offset", "box_scale")}, "fit")


def test_detector_applies_the_calibration_in_its_config(tmp_path):
    """A calibration in detector.json moves the shipped network's boxes by exactly its offsets and
    scales (test_detect.test_export_with_calibration covers writing it at export)."""
    import shutil

    import cv2

    from trocarpose.detect import Detector
    from trocarpose.models import model_path

    src = model_path("detector.onnx", None)
    shutil.copy(src, tmp_path / "detector.onnx")
    cfg = json.loads(src.with_suffix(".json").read_text())
    cfg.pop("calibration", None)
    (tmp_path / "detector.json").write_text(json.dumps(cfg))
    img = np.full((960, 1280, 3), 200, np.uint8)
    cv2.circle(img, (640, 480), 11, (40, 60, 90), -1)
    cv2.circle(img, (640, 480), 5, (10, 10, 10), -1)
    raw = Detector.from_dir(tmp_path).detect(img, threshold=0.05)
    cal = {"center_offset": [0.5, -0.25], "box_offset": [0.5, -0.25], "box_scale": [0.8, 1.25]}
    (tmp_path / "detector.json").write_text(json.dumps({**cfg, "calibration": cal}))
    moved = Detector.from_dir(tmp_path).detect(img, threshold=0.05)
    assert raw and len(moved) == len(raw)
    s = cfg["input_scale"]
    for a, b in zip(raw, moved):
        np.testing.assert_allclose(b.center_px - a.center_px, [-0.5 / s, 0.25 / s], atol=1e-6)
        np.testing.assert_allclose(b.bbox[2:], a.bbox[2:] / np.array([0.8, 1.25]), rtol=1e-6)
        np.testing.assert_allclose(b.bbox[:2] + b.bbox[2:] / 2, a.bbox[:2] + a.bbox[2:] / 2 - [0.5 / s, -0.25 / s],
                                   atol=1e-6)
