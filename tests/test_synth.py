"""`trocarpose synth`: acceptance (boxes vs projected model, masks), determinism across workers,
scene statistics, CLI behaviour.  Real renderer, small images."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from trocarpose.camera import Camera, save_camera
from trocarpose.cli import main
from trocarpose.datasets import load_bop, load_coco
from trocarpose.synth import SynthConfig, generate
from trocarpose.synth.cli import resolve_camera
from trocarpose.synth.scene import SceneParams, SceneSampler

_spec = importlib.util.spec_from_file_location("check_synth_acceptance", Path(__file__).with_name("check_synth_acceptance.py"))
acceptance = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(acceptance)


def _hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "s"
    cfg = SynthConfig(out=out, count=6, seed=3, camera=Camera.default(320, 240), max_trocars=2, workers=1)
    report = generate(cfg, progress=False)
    return out, report


def test_small_dataset_passes_acceptance(small):
    out, report = small
    assert report.count == 6
    problems = acceptance.check(out, "train", tol=2.0, verbose=False)
    assert problems == []
    ds = load_bop(out, "train")
    assert len(ds) == 6 and ds.camera.width == 320
    for s in ds:
        assert s.load_rgb().shape == (240, 320, 3)
        for i, inst in enumerate(s.instances):
            vis, full = s.load_mask(i), s.load_mask(i, visible=False)
            assert not np.any(vis & ~full)
            assert inst.px_count_visib == vis.sum()
            assert 40.0 <= inst.t[2] <= 200.0
    coco = load_coco(out / "train")
    assert len(coco) == 6
    n_visible = sum(1 for s in ds for i in s.instances if i.px_count_visib > 0)
    assert sum(len(im.annotations) for im in coco) == n_visible


def test_full_size_image_passes_acceptance(tmp_path):
    cfg = SynthConfig(out=tmp_path / "big", count=1, seed=11, max_trocars=3, workers=1)
    generate(cfg, progress=False)
    assert acceptance.check(tmp_path / "big", "train", verbose=False) == []
    s = load_bop(tmp_path / "big")[0]
    assert (s.width, s.height) == (1280, 960) and s.K[0, 0] == pytest.approx(1075.0)


def test_same_bytes_whatever_the_workers(small, tmp_path):
    out, _ = small
    cfg = SynthConfig(out=tmp_path / "w2", count=6, seed=3, camera=Camera.default(320, 240), max_trocars=2, workers=2)
    generate(cfg, progress=False)
    assert _hashes(out) == _hashes(tmp_path / "w2")


def test_another_seed_differs(small, tmp_path):
    out, _ = small
    cfg = SynthConfig(out=tmp_path / "other", count=6, seed=4, camera=Camera.default(320, 240), max_trocars=2)
    generate(cfg, progress=False)
    a, b = _hashes(out), _hashes(tmp_path / "other")
    assert a["train/000000/rgb/000000.jpg"] != b["train/000000/rgb/000000.jpg"]


def test_scene_statistics():
    cam = Camera.default()
    sampler = SceneSampler(cam, SceneParams(max_trocars=3, tool_fraction=0.5))
    rng = np.random.default_rng(0)
    n_img, n_empty, n_tool, depths, tilts = 400, 0, 0, [], []
    for _ in range(n_img):
        sc = sampler.sample(rng)
        n_empty += not sc.trocars
        n_tool += bool(sc.tools)
        assert len(sc.trocars) <= 3
        for i, q in enumerate(sc.trocars):
            depths.append(q.t[2])
            tilts.append(np.degrees(np.arccos(-q.R[2, 2])))
            np.testing.assert_allclose(q.R.T @ q.R, np.eye(3), atol=1e-9)
            u, v = cam.project(q.t[None])[0]
            assert 0 <= u <= cam.width - 1 and 0 <= v <= cam.height - 1
            for p in sc.trocars[i + 1:]:  # bounding spheres (radius 1.5 mm) apart
                c1, c2 = q.t + q.R[:, 2] * 0.884, p.t + p.R[:, 2] * 0.884
                assert np.linalg.norm(c1 - c2) > 3.0
        for k, tool in sc.tools:
            axis_t, axis_tool = sc.trocars[k].R[:, 2], tool.R[:, 2]
            assert np.degrees(np.arccos(np.clip(axis_t @ axis_tool, -1, 1))) <= 5.0 + 1e-6
    depths, tilts = np.array(depths), np.array(tilts)
    assert depths.min() >= 40 and depths.max() <= 200
    assert 0.6 < np.mean(depths >= 100) < 0.9  # biased towards the 100-200 mm of real use
    assert tilts.max() <= 80 + 1e-6 and tilts.max() > 60
    assert 0.01 <= n_empty / n_img <= 0.12
    assert 0.35 <= n_tool / (n_img - n_empty) <= 0.6


def test_cli_with_contact_sheet_and_rerun(tmp_path, capsys):
    out, sheet = tmp_path / "d", tmp_path / "sheet.png"
    args = ["synth", "--out", str(out), "--count", "3", "--seed", "1", "--width", "320", "--height", "240",
            "--workers", "1", "--no-progress", "--contact-sheet", str(sheet)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "3 images in" in text and "images/s" in text
    assert sheet.is_file() and sheet.stat().st_size > 1000
    first = _hashes(out)
    assert main(args[:-2]) == 0  # the same command again replaces its own output identically
    assert _hashes(out) == first
    info = json.loads((out / "train" / "synth.json").read_text())
    assert info["seed"] == 1 and info["count"] == 3 and "workers" not in info


def test_cli_errors(tmp_path, capsys):
    base = ["synth", "--count", "2", "--workers", "1", "--no-progress", "--width", "320", "--height", "240"]
    assert main(base + ["--out", str(tmp_path / "a"), "--tool-fraction", "1.5"]) == 2
    assert "--tool-fraction" in capsys.readouterr().err
    foreign = tmp_path / "b" / "train"
    foreign.mkdir(parents=True)
    (foreign / "precious.txt").write_text("x")
    assert main(base + ["--out", str(tmp_path / "b")]) == 2
    assert "not made by trocarpose synth" in capsys.readouterr().err
    assert (foreign / "precious.txt").is_file()
    assert main(base + ["--out", str(tmp_path / "c"), "--backgrounds", str(tmp_path / "none")]) == 2
    assert "backgrounds folder not found" in capsys.readouterr().err
    # its own inputs are never written over: a camera kept as OUT/camera.json, a model or photos in
    # the split folder it replaces, a contact sheet into the backgrounds
    cam = tmp_path / "d" / "camera.json"
    cam.parent.mkdir()
    save_camera(Camera(K=np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]), width=320, height=240), cam)
    before = cam.read_bytes()
    assert main(base + ["--out", str(tmp_path / "d"), "--camera", str(cam)]) == 2
    assert "synth writes the dataset's own camera.json there" in capsys.readouterr().err and cam.read_bytes() == before
    photos = tmp_path / "e" / "train"
    photos.mkdir(parents=True)
    assert main(base + ["--out", str(tmp_path / "e"), "--backgrounds", str(photos), "--overwrite"]) == 2
    assert "is the split folder" in capsys.readouterr().err and photos.is_dir()
    bgs = tmp_path / "bgs"
    bgs.mkdir()
    assert main(base + ["--out", str(tmp_path / "f"), "--backgrounds", str(bgs), "--contact-sheet",
                        str(bgs / "sheet.png")]) == 2
    assert "would be written into --backgrounds" in capsys.readouterr().err
    # another split of a dataset, with the dataset's own camera file: nothing changes there
    assert main(base + ["--out", str(tmp_path / "g")]) == 0
    before = (tmp_path / "g" / "camera.json").read_bytes()
    assert main(["synth", "--count", "2", "--workers", "1", "--no-progress", "--out", str(tmp_path / "g"),
                 "--split", "val", "--camera", str(tmp_path / "g" / "camera.json")]) == 0
    assert (tmp_path / "g" / "camera.json").read_bytes() == before


def test_camera_resolution(tmp_path):
    cam = Camera(K=[[1000.0, 0, 639.5], [0, 1000.0, 479.5], [0, 0, 1]], width=1280, height=960, dist=[0.1, 0, 0, 0, 0])
    save_camera(cam, tmp_path / "cam.json")
    c = resolve_camera(tmp_path / "cam.json", None, None)
    assert (c.width, c.height) == (1280, 960) and not c.has_distortion  # rendered undistorted
    half = resolve_camera(tmp_path / "cam.json", 640, None)
    assert (half.width, half.height) == (640, 480) and half.fx == pytest.approx(500.0)
    assert half.cx == pytest.approx(319.5)
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match="aspect ratio"):
        resolve_camera(tmp_path / "cam.json", 640, 640)
    d = resolve_camera(None, None, None)
    assert (d.width, d.height, d.fx) == (1280, 960, 1075.0)


def test_user_backgrounds(tmp_path):
    import cv2

    bgdir = tmp_path / "bg"
    bgdir.mkdir()
    cv2.imwrite(str(bgdir / "x.png"), np.full((100, 150, 3), (255, 0, 0), np.uint8))  # BGR: blue
    cfg = SynthConfig(out=tmp_path / "u", count=5, seed=0, camera=Camera.default(160, 120), backgrounds=bgdir,
                      max_trocars=1, images_per_scene=2)
    generate(cfg, progress=False)
    assert acceptance.check(tmp_path / "u", verbose=False) == []
    ds = load_bop(tmp_path / "u")
    assert ds.scene_ids == [0, 1, 2] and [s.im_id for s in ds] == [0, 1, 0, 1, 0]
    # about half the backgrounds are the (pure blue) user photo, before colour jitter
    blueish = [float(np.mean(s.load_rgb()[..., 2])) > 2 * float(np.mean(s.load_rgb()[..., 0])) for s in ds]
    assert any(blueish)


def test_cad_models_are_laid_out_by_their_own_size(tmp_path, capsys):
    """A --cad model's extent spaces the trocars (the 23G hub's let a 3x port's copies
    interpenetrate) and decides whether an instrument fits through it."""
    import trimesh

    from trocarpose.synth.generator import ImageSynthesizer
    from trocarpose.trocar import HubExtent, make_trocar_mesh

    big = make_trocar_mesh()
    big.apply_scale(3.0)
    big.export(tmp_path / "port3x.stl")
    cfg = SynthConfig(out=tmp_path / "unused", count=1, seed=0, max_trocars=6, cad=tmp_path / "port3x.stl",
                      camera=Camera.default(320, 240))
    syn = ImageSynthesizer(cfg)
    try:
        ext = syn.sampler.p.dims
        assert isinstance(ext, HubExtent) and ext.max_radius == pytest.approx(3.645, abs=1e-3)
        assert syn.sampler.p.tool_fraction == cfg.tool_fraction  # its lumen (2 mm) takes the 0.6 mm tool
        r = float(np.hypot(ext.max_radius, ext.height / 2))
        pairs = 0
        for i in range(60):
            sc = syn.sampler.sample(syn.rng(i))
            c = [q.t + q.R[:, 2] * ext.height / 2 for q in sc.trocars]
            for a in range(len(c)):
                for b in range(a + 1, len(c)):
                    pairs += 1
                    assert np.linalg.norm(c[a] - c[b]) >= 2 * r - 1e-6
        assert pairs > 20
    finally:
        syn.close()
    # a solid model with its origin at mid-height: said, and no instrument through it
    trimesh.creation.cylinder(radius=1.2, height=1.8, sections=48).export(tmp_path / "solid.stl")
    assert main(["synth", "--out", str(tmp_path / "s"), "--count", "2", "--seed", "1", "--width", "320",
                 "--height", "240", "--workers", "1", "--no-progress", "--cad", str(tmp_path / "solid.stl")]) == 0
    err = capsys.readouterr().err
    assert "lowest point is at z = -0.9 mm, not 0" in err and "no instruments through it" in err


def test_distort_renders_the_same_scenes_through_the_lens(tmp_path, capsys):
    """--distort: the pinhole scene of the same seed, resampled through the lens (masks bilinearly,
    cut at half, where the lens looks inside the pinhole frame; a barrel lens also sees past it,
    which is rendered too), boxes from the vertices projected with the distortion."""
    import cv2

    from trocarpose.trocar.model import make_trocar_mesh

    K = [[300.0, 0, 161.2], [0, 302.0, 118.7], [0, 0, 1]]
    lens = Camera(K=K, width=320, height=240, dist=[-0.25, 0.08, 0.001, -0.0005, 0.0])
    save_camera(lens, tmp_path / "lens.json")
    save_camera(lens.undistorted(), tmp_path / "pin.json")
    base = ["synth", "--count", "3", "--seed", "5", "--workers", "1", "--no-progress", "--max-trocars", "2"]
    assert main(base + ["--out", str(tmp_path / "d"), "--camera", str(tmp_path / "lens.json"), "--distort"]) == 0
    assert main(base + ["--out", str(tmp_path / "p"), "--camera", str(tmp_path / "pin.json")]) == 0
    d, p = load_bop(tmp_path / "d", "train"), load_bop(tmp_path / "p", "train")
    assert d.camera.has_distortion and not p.camera.has_distortion
    np.testing.assert_allclose(d.camera.dist, lens.dist)
    uu, vv = np.meshgrid(np.arange(320.0), np.arange(240.0))
    src = lens.ideal_pixels(np.stack([uu, vv], axis=-1)).astype(np.float32)
    inside = (src[..., 0] >= 0) & (src[..., 0] <= 319) & (src[..., 1] >= 0) & (src[..., 1] <= 239)
    assert not inside.all()  # this lens sees past the pinhole frame
    verts = np.asarray(make_trocar_mesh().vertices)
    n = 0
    for sd, sp in zip(d, p):
        assert np.allclose(sd.camera.dist, lens.dist)  # what eval and predict get
        assert len(sd.instances) == len(sp.instances)
        for i, (a, b) in enumerate(zip(sd.instances, sp.instances)):
            np.testing.assert_allclose(a.R, b.R)
            np.testing.assert_allclose(a.t, b.t)
            # the pinhole silhouette interpolated between pixel centres and cut at half
            warped = cv2.remap(sp.load_mask(i, visible=False).astype(np.uint8) * np.uint8(255), src[..., 0],
                               src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) >= 128
            full = sd.load_mask(i, visible=False)
            np.testing.assert_array_equal(full[inside], warped[inside])
            if a.visib_fract > 0:  # the mask reaches as far as the box (nothing cut at the pinhole edge)
                ys, xs = np.nonzero(full)
                x, y, w, h = a.bbox_obj
                assert xs.min() >= x - 1 and xs.max() <= x + w + 1 and ys.min() >= y - 1 and ys.max() <= y + h + 1
                inb = (x >= 0 and y >= 0 and x + w <= 319 and y + h <= 239)
                if inb:
                    assert xs.min() <= x + 2 and xs.max() >= x + w - 3 and ys.min() <= y + 2 and ys.max() >= y + h - 3
            uv = lens.project(verts @ a.R.T + a.t)
            x, y, w, h = a.bbox_obj
            assert x == np.floor(uv[:, 0].min()) and y == np.floor(uv[:, 1].min())
            assert x + w == np.ceil(uv[:, 0].max()) and y + h == np.ceil(uv[:, 1].max())
            n += 1
    assert n > 0
    capsys.readouterr()
    assert main(base + ["--out", str(tmp_path / "x"), "--distort"]) == 2
    assert "needs a --camera file with lens distortion" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "x"), "--distort", "--camera", str(tmp_path / "pin.json")]) == 2
    assert "has no lens distortion" in capsys.readouterr().err


def test_a_split_for_another_lens_needs_its_own_dataset(tmp_path, capsys):
    """camera.json is shared by a dataset's splits: a split with another lens or image size is
    refused (it would silently change the others), one with another pinhole K is not."""
    pin = Camera(K=[[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]], width=320, height=240)
    other_k = Camera(K=[[280.0, 0, 160.0], [0, 282.0, 120.0], [0, 0, 1]], width=320, height=240)
    lens = Camera(K=pin.K, width=320, height=240, dist=[-0.2, 0.05, 0, 0, 0])
    for name, cam in (("pin", pin), ("other_k", other_k), ("lens", lens)):
        save_camera(cam, tmp_path / f"{name}.json")
    out = tmp_path / "ds"
    base = ["synth", "--out", str(out), "--count", "1", "--seed", "2", "--workers", "1", "--no-progress"]
    assert main(base + ["--split", "train", "--camera", str(tmp_path / "pin.json")]) == 0
    (out / "contact_sheets").mkdir()  # not a split: ignored
    assert main(base + ["--split", "train", "--camera", str(tmp_path / "lens.json"), "--distort"]) == 0  # its own split
    assert main(base + ["--split", "val", "--camera", str(tmp_path / "pin.json")]) == 2
    assert "another camera" in capsys.readouterr().err  # train now has the lens; val would remove it
    assert main(base + ["--split", "train", "--camera", str(tmp_path / "pin.json")]) == 0
    assert main(base + ["--split", "val", "--camera", str(tmp_path / "other_k.json")]) == 0
    assert main(base + ["--split", "test", "--camera", str(tmp_path / "lens.json"), "--distort"]) == 2
    assert main(base + ["--split", "test", "--camera", str(tmp_path / "pin.json"), "--width", "160"]) == 2
    assert "another camera" in capsys.readouterr().err


def test_ctrl_c_keeps_only_labelled_images(tmp_path, monkeypatch):
    """The third image is written but Ctrl-C comes before its record: the dataset keeps the two
    labelled ones, and no file without labels."""
    from trocarpose.synth.generator import ImageSynthesizer

    from ctrl_c import ctrl_c_on_call

    monkeypatch.setattr(ImageSynthesizer, "write", ctrl_c_on_call(ImageSynthesizer.write, 3, after=True))
    out = tmp_path / "d"
    with pytest.raises(KeyboardInterrupt):
        generate(SynthConfig(out=out, count=6, seed=3, camera=Camera.default(320, 240), max_trocars=2, workers=1),
                 progress=False)
    ds = load_bop(out, split="train")
    assert len(ds) == 2 and json.loads((out / "train" / "synth.json").read_text())["count"] == 2
    scene = out / "train" / "000000"
    assert sorted(p.name[:6] for p in (scene / "rgb").iterdir()) == ["000000", "000001"]
    assert {p.name[:6] for d in ("mask", "mask_visib") for p in (scene / d).iterdir()} <= {"000000", "000001"}


def test_a_validation_set_rendered_with_the_training_seed_is_refused(tmp_path, capsys):
    """Two synth runs with the same seed and settings hold the same scenes, whatever their counts
    and split names (each image is drawn from the seed and its index): a detector validated on one
    while trained on the other is refused, naming the seed; another seed is a validation set."""
    from trocarpose.cli import main
    from trocarpose.datasets.bop import same_origin

    base = ["--width", "160", "--height", "120", "--workers", "1", "--no-progress"]
    for name, seed, count, split in (("a", 3, 3, "train"), ("b", 3, 2, "val"), ("c", 4, 2, "val")):
        assert main(["synth", "--out", str(tmp_path / name), "--count", str(count), "--seed", str(seed),
                     "--split", split] + base) == 0
    why = same_origin([tmp_path / "a"], "train", [tmp_path / "b"], "val")
    assert why and "same seed (3)" in why and "another --seed" in why
    assert same_origin([tmp_path / "a"], "train", [tmp_path / "c"], "val") is None
    capsys.readouterr()
    assert main(["train", "detector", "--data", str(tmp_path / "a"), "--val", str(tmp_path / "b"), "--val-split", "val",
                 "--out", str(tmp_path / "run"), "--epochs", "1"]) == 2
    assert "rendered by synth with the same seed (3)" in capsys.readouterr().err
