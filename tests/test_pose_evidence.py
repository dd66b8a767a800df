"""What the shipped pose model says about trocars it cannot see well: a hub partly hidden by an
occluder gets a lower visible fraction and a wider position uncertainty, and a crop with nothing
in it (a dark or covered camera) gets score 0 and ``low_contrast`` instead of a confident guess."""

import cv2
import numpy as np
import pytest

from trocarpose.camera import Camera
from trocarpose.datasets.bop import calc_2d_bbox
from trocarpose.geometry import R_from_axis
from trocarpose.pose.estimator import CONTRAST_FULL, CONTRAST_NONE, crop_contrast
from trocarpose.pose.translation import VISIBLE_FLOOR, visibility_factor, visible_fraction
from trocarpose.types import Detection

CAM = Camera(K=np.array([[1050.0, 0.0, 320.0], [0.0, 1050.0, 240.0], [0.0, 0.0, 1.0]]), width=640, height=480)
AXIS = np.array([0.3, -0.35, -0.89]) / np.linalg.norm([0.3, -0.35, -0.89])
T = np.array([4.0, -3.0, 130.0])


@pytest.fixture(scope="module")
def scene():
    from trocarpose.pose import PoseEstimator
    from trocarpose.render.renderer import Renderer, RenderObject
    from trocarpose.trocar.model import make_trocar_mesh

    R = R_from_axis(AXIS)
    mesh = make_trocar_mesh()
    bg = np.full((480, 640, 3), 200, np.uint8)
    bg[..., 2] = 215  # a pinkish sclera
    with Renderer(640, 480) as ren:
        ren.add_mesh("trocar", mesh)
        img = cv2.cvtColor(ren.render(CAM.K, [RenderObject("trocar", R, T)], background=bg).rgb, cv2.COLOR_RGB2BGR)
    uv = CAM.project(np.asarray(mesh.vertices) @ R.T + T)
    b = calc_2d_bbox(uv[:, 0], uv[:, 1])
    det = Detection(bbox=np.array([b[0], b[1], b[2] + 1, b[3] + 1], float), score=1.0)
    return PoseEstimator.from_dir(None, recrop=False), img, det


def test_visible_fraction_and_factor_math():
    vis, full = np.zeros((8, 8)), np.zeros((8, 8))
    full[2:6, 2:6] = 1.0
    vis[2:6, 2:4] = 1.0
    assert visible_fraction(vis, full) == pytest.approx(0.5)
    assert visible_fraction(full, full) == pytest.approx(1.0)
    assert visible_fraction(vis, np.zeros((8, 8))) == 1.0  # clipped: never above 1
    assert visibility_factor(1.0, 2.0) == 1.0 and visibility_factor(0.5, 2.0) == pytest.approx(4.0)
    assert visibility_factor(0.0, 1.0) == pytest.approx(1.0 / VISIBLE_FLOOR)  # finite for a hidden hub
    assert visibility_factor(0.3, 0.0) == 1.0


def test_crop_contrast_reads_grey_levels_of_the_centre():
    mean, std = 0.5, 0.25
    x = np.zeros((2, 5, 48, 48), np.float32)
    levels = np.full((48, 48), 100.0)
    levels[24:, :] = 140.0  # a step through the centre: 40 grey levels
    x[0, :3] = (levels / 255.0 - mean) / std
    x[1, :3] = (np.full((48, 48), 3.0) / 255.0 - mean) / std  # flat, nearly black
    c = crop_contrast(x, mean, std)
    assert c[0] == pytest.approx(40.0, abs=0.5) and c[1] == pytest.approx(0.0, abs=1e-4)
    # sensor noise on a black frame is not structure: it stays under CONTRAST_NONE
    noise = np.clip(16 + np.random.default_rng(0).normal(0, 5, (1, 3, 48, 48)), 0, 255)
    assert crop_contrast(((noise / 255.0 - mean) / std).astype(np.float32), mean, std)[0] < CONTRAST_NONE


def test_a_clear_view_is_untouched_and_a_dark_one_scores_zero(scene):
    est, img, det = scene
    clear = est.estimate(img, CAM, [det])[0]
    assert clear.extras["contrast"] > CONTRAST_FULL and not clear.extras["low_contrast"]
    assert clear.score > 0.5 and clear.extras["visible_fraction"] > 0.85
    assert np.degrees(np.arccos(np.clip(clear.axis @ AXIS, -1, 1))) < 6.0
    # the same frame with the light off: the network would still answer at its usual score
    dark = est.estimate((img * 0.004).astype(np.uint8), CAM, [det])[0]
    assert dark.extras["contrast"] <= CONTRAST_NONE and dark.extras["low_contrast"]
    assert dark.score == 0.0
    dim = est.estimate((img * 0.06).astype(np.uint8), CAM, [det])[0]  # very dim but visible: a lower score
    assert CONTRAST_NONE < dim.extras["contrast"] < CONTRAST_FULL and not dim.extras["low_contrast"]
    assert 0.0 < dim.score < clear.score


def test_a_half_hidden_hub_reads_as_partly_visible_with_a_wider_sigma(scene):
    est, img, det = scene
    clear = est.estimate(img, CAM, [det])[0]
    hidden = img.copy()
    x, y, w, h = det.bbox
    # an instrument shaft across the left half of the hub
    hidden[int(y) - 4:int(y + h) + 4, int(x) - 4:int(x + 0.5 * w)] = (120, 125, 130)
    part = est.estimate(hidden, CAM, [det])[0]
    assert part.extras["visible_fraction"] < clear.extras["visible_fraction"] - 0.2
    # the reported sigma is the view spread's times max(visible fraction, 0.25)^-p, p from pose.json
    power = est.visibility_power
    assert power > 0  # the shipped model is calibrated with it
    try:
        est.visibility_power = 0.0
        spread_only = est.estimate(hidden, CAM, [det])[0]
    finally:
        est.visibility_power = power
    np.testing.assert_allclose(part.position_uncertainty_mm / spread_only.position_uncertainty_mm,
                               visibility_factor(part.extras["visible_fraction"], power), rtol=1e-6)
    assert np.all(part.position_uncertainty_mm > 1.2 * spread_only.position_uncertainty_mm)


def test_position_sigma_calibration_widens_for_partly_visible_crops():
    from trocarpose.pose.export import MIN_PARTLY, calibrate_position_sigma

    rng = np.random.default_rng(0)
    n = 2000
    visible = np.where(rng.random(n) < 0.2, rng.uniform(0.4, 0.85, n), rng.uniform(0.92, 1.0, n))
    spread = rng.uniform(0.5, 2.0, (n, 3))
    # the views of a half-hidden hub agree while all being wrong: errors grow as visible^-2
    err = np.abs(rng.normal(0, 1, (n, 3))) * spread * visible[:, None] ** -2.0
    c = calibrate_position_sigma(err, spread, visible)
    assert 1.5 <= c["visibility_power"] <= 2.5
    assert abs(c["coverage_partly_visible"] - 0.68) < 0.04 and abs(c["coverage_visible"] - 0.68) < 0.04
    assert c["n_partly_visible"] == int((visible < 0.9).sum())
    # the spread alone (p = 0) would cover far fewer of the partly visible crops' errors
    k_z0 = np.quantile(err[:, 2] / spread[:, 2], 0.68)
    low = visible < 0.9
    assert (err[low, 2] <= k_z0 * spread[low, 2]).mean() < 0.5
    # too few partly visible crops to fit a power: none
    few = visible.copy()
    few[np.nonzero(low)[0][MIN_PARTLY - 1:]] = 0.95
    assert calibrate_position_sigma(err, spread, few)["visibility_power"] == 0.0
