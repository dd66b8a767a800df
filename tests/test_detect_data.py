"""Detector training data: BOP reading, crops/augmentation keep boxes on their trocars.

Also hosts ``make_toy_bop``: a tiny BOP dataset of drawn dark "spools" (small images, fast,
exact ground truth) used by the detector, predict and eval tests.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from trocarpose.datasets.bop import BopWriter
from trocarpose.detect.data import load_detection_samples
from trocarpose.errors import TrocarposeError
from trocarpose.geometry import R_from_axis


def make_toy_bop(root: Path, n_images: int = 12, seed: int = 0, width: int = 160, height: int = 120,
                 split: str = "train", max_trocars: int = 3, radius=(5.0, 9.0)) -> Path:
    """Write a BOP dataset of dark discs on textured backgrounds with consistent R, t and boxes."""
    from trocarpose.camera import Camera

    rng = np.random.default_rng(seed)
    cam = Camera.default(width, height)
    K = cam.K
    with BopWriter(root, split, camera=cam) as w:
        for _ in range(n_images):
            img = np.full((height, width, 3), rng.integers(150, 230, 3), np.uint8)
            noise = cv2.GaussianBlur(rng.normal(0, 25, (height, width)).astype(np.float32), (0, 0), 4)
            img = np.clip(img + noise[..., None], 0, 255).astype(np.uint8)
            cv2.line(img, tuple(int(v) for v in rng.integers(0, width, 2)), tuple(int(v) for v in rng.integers(0, height, 2)),
                     (80, 60, 160), 2)
            insts, masks = [], []
            for _ in range(int(rng.integers(0, max_trocars + 1))):
                r = rng.uniform(*radius)
                u, v = rng.uniform(-r * 0.5, width - 1 + r * 0.5), rng.uniform(-r * 0.5, height - 1 + r * 0.5)
                tilt = rng.uniform(0, 1.0)
                ax2 = max(r * np.cos(tilt), 2.0)
                ang = rng.uniform(0, 180)
                m = np.zeros((height, width), np.uint8)
                cv2.ellipse(m, ((u, v), (2 * r, 2 * ax2), ang), 1, -1)
                if not m.any():
                    continue
                col = rng.integers(20, 70, 3)
                img[m > 0] = col
                cv2.circle(img, (int(round(u)), int(round(v))), max(int(r * 0.35), 1), tuple(int(c) for c in col + 80), -1)
                pts = cv2.boxPoints(((u, v), (2 * r, 2 * ax2), ang))
                x0, y0 = np.floor(pts.min(0))
                x1, y1 = np.floor(pts.max(0))
                z = K[0, 0] * 1.2 / r
                t = cam.unproject(np.array([[u, v]]), z)[0]
                phi = rng.uniform(0, 2 * np.pi)
                axis = np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), -np.cos(tilt)])
                insts.append({"obj_id": 1, "R": R_from_axis(axis), "t": t,
                              "bbox_obj": [int(x0), int(y0), int(x1 - x0), int(y1 - y0)]})
                masks.append(m > 0)
            for i, inst in enumerate(insts):  # later discs occlude earlier ones
                vis = masks[i].copy()
                for j in range(i + 1, len(insts)):
                    vis &= ~masks[j]
                inst["mask"], inst["mask_visib"] = masks[i], vis
            w.add_image(img, K, insts, bgr=True)
    return root


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_bop(tmp_path_factory.mktemp("toy") / "ds", n_images=10, seed=1)


def test_load_detection_samples(toy):
    from trocarpose.detect.data import load_detection_samples

    s = load_detection_samples(toy, "train")
    assert len(s) == 10
    n = sum(len(x.boxes) for x in s)
    assert n > 5
    for x in s:
        assert x.boxes.shape == (len(x.visib), 4) and np.all((x.visib >= 0) & (x.visib <= 1))


def test_training_example_targets_sit_on_dark_trocars(toy):
    """Without augmentation the crop's heatmap peaks land on the drawn discs."""
    from trocarpose.detect.data import load_detection_samples, training_example

    samples = [s for s in load_detection_samples(toy, "train") if (s.visib > 0.8).any()]
    rng = np.random.default_rng(0)
    checked = 0
    for s in samples:
        img, t = training_example(s, rng, crop=64, input_scale=0.5, stride=4, augment=False)
        assert img.shape == (64, 64, 3) and t["heat"].shape == (1, 16, 16) and t["reg"].shape == (6, 16, 16)
        ys, xs = np.nonzero(t["heat"][0] == 1.0)
        for x, y in zip(xs, ys):
            off = t["reg"][4:, y, x]
            c = ((np.array([x, y]) + off) * 4).round().astype(int)
            if 2 <= c[0] < 62 and 2 <= c[1] < 62:
                assert img[c[1], c[0]].mean() < 150  # on a dark disc (or its lighter lumen), not background
                checked += 1
    assert checked > 0


def test_augmentation_is_deterministic(toy):
    from trocarpose.detect.data import load_detection_samples, training_example

    s = load_detection_samples(toy, "train")[3]
    a = training_example(s, np.random.default_rng([5, 1, 3]), crop=64)
    b = training_example(s, np.random.default_rng([5, 1, 3]), crop=64)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1]["heat"], b[1]["heat"])


def test_focus_puts_the_crop_around_a_hard_negative(toy, tmp_path):
    """A mined point lands inside the crop, wherever the trocars are (hard-negative mining)."""
    from trocarpose.detect.data import load_detection_samples, training_example

    s = load_detection_samples(toy, "train")[2]
    for k, focus in enumerate([(10.0, 12.0), (150.0, 100.0), (80.0, 5.0)]):
        rng = np.random.default_rng(k)
        img, _ = training_example(s, rng, crop=32, input_scale=0.5, augment=False, focus=np.array(focus))
        # the same crop drawn again with the focus painted white: the mark must show in it
        marked = _copy_with_white_dot(s, focus, tmp_path)
        img2, _ = training_example(marked, np.random.default_rng(k), crop=32, input_scale=0.5, augment=False,
                                   focus=np.array(focus))
        assert np.abs(img2.astype(int) - img.astype(int)).max() > 60


def _copy_with_white_dot(sample, uv, folder):
    import cv2
    from dataclasses import replace

    img = cv2.imread(str(sample.image_path))
    cv2.circle(img, (int(round(uv[0])), int(round(uv[1]))), 4, (255, 255, 255), -1)
    out = folder / f"dot_{int(uv[0])}_{int(uv[1])}{sample.image_path.suffix}"
    cv2.imwrite(str(out), img)
    return replace(sample, image_path=out)


def test_missing_dataset_is_one_line_error(tmp_path):
    from trocarpose.detect.data import load_detection_samples
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match="not found"):
        load_detection_samples(tmp_path / "nope", "train")


def test_an_image_of_another_size_than_its_camera_is_refused_in_training(tmp_path):
    """eval and the pose training refuse it; the detector trained on boxes beside the trocars."""
    root = make_toy_bop(tmp_path / "ds", n_images=2, seed=3)
    p = load_detection_samples(root, "train")[0].image_path
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (320, 240)))
    # found when the samples are listed, before any epoch (it came at epoch 7, or as a worker's traceback)
    with pytest.raises(TrocarposeError, match=r"000000.(png|jpg): image is 320x240 but the camera is 160x120"):
        load_detection_samples(root, "train")


def test_a_scene_without_its_image_folder_is_named(tmp_path):
    import shutil

    from trocarpose.datasets.bop import load_bop

    root = make_toy_bop(tmp_path / "ds", n_images=2, seed=3)
    scene = next((root / "train").iterdir())
    shutil.rmtree(scene / "rgb")
    with pytest.raises(TrocarposeError, match="no rgb/ .or gray/. folder with the scene's images"):
        load_bop(root, "train")
