"""BOP and COCO dataset I/O: round trips, foreign layouts (Colibri5-like), errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trocarpose.camera import Camera, load_camera
from trocarpose.datasets import BopWriter, load_bop, load_coco
from trocarpose.datasets.bop import gt_info_from_masks, mask_bbox
from trocarpose.datasets.coco import (
    bop_to_coco,
    coco_annotation_from_mask,
    mask_to_polygons,
    mask_to_rle,
    polygons_to_mask,
    rle_to_mask,
)
from trocarpose.datasets.jsonio import dumps
from trocarpose.errors import TrocarposeError

W, H = 64, 48


def _random_instances(rng, n):
    out = []
    for _ in range(n):
        full = np.zeros((H, W), bool)
        cx, cy, r = rng.uniform(5, W - 5), rng.uniform(5, H - 5), rng.uniform(2, 8)
        yy, xx = np.mgrid[:H, :W]
        full[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = True
        vis = full.copy()
        vis[:, int(cx):] = False  # half occluded
        out.append({"obj_id": 1, "R": Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                    "t": rng.uniform([-20, -20, 50], [20, 20, 200]), "mask": full, "mask_visib": vis,
                    "bbox_obj": mask_bbox(full)})
    return out


def _write_dataset(root: Path, n_images=5, per_scene=2, ext=".png", seed=0):
    rng = np.random.default_rng(seed)
    cam = Camera.default(W, H)
    written = []
    with BopWriter(root, "train", camera=cam, images_per_scene=per_scene, rgb_ext=ext) as w:
        for i in range(n_images):
            rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            inst = _random_instances(rng, i % 3)
            w.add_image(rgb, cam.K, inst)
            written.append((rgb, inst))
    return cam, written


def test_bop_round_trip(tmp_path):
    cam, written = _write_dataset(tmp_path)
    ds = load_bop(tmp_path, "train")
    assert len(ds) == 5 and ds.scene_ids == [0, 1, 2]  # 2 images per scene
    assert [(s.scene_id, s.im_id) for s in ds] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert ds.camera is not None and np.allclose(ds.camera.K, cam.K)
    for s, (rgb, insts) in zip(ds, written):
        assert (s.width, s.height) == (W, H) and np.allclose(s.K, cam.K)
        np.testing.assert_array_equal(s.load_rgb(), rgb)  # png: lossless, RGB order kept
        assert len(s.instances) == len(insts)
        for i, (got, exp) in enumerate(zip(s.instances, insts)):
            np.testing.assert_allclose(got.R, exp["R"], atol=1e-12)
            np.testing.assert_allclose(got.t, exp["t"], atol=1e-12)
            np.testing.assert_array_equal(s.load_mask(i), exp["mask_visib"])
            np.testing.assert_array_equal(s.load_mask(i, visible=False), exp["mask"])
            ys, xs = np.nonzero(exp["mask_visib"])  # BOP: w = x_max - x_min
            assert list(got.bbox_visib) == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
            assert got.visib_fract == pytest.approx(exp["mask_visib"].sum() / exp["mask"].sum())
    # the split folder and a scene folder also work as roots
    assert len(load_bop(tmp_path / "train")) == 5
    assert len(load_bop(tmp_path / "train" / "000001")) == 2
    # camera.json is readable by trocarpose and has the BOP toolkit keys
    d = json.loads((tmp_path / "camera.json").read_text())
    assert {"fx", "fy", "cx", "cy", "width", "height", "depth_scale", "K"} <= set(d)
    assert np.allclose(load_camera(tmp_path / "camera.json").K, cam.K)
    coco = load_coco(tmp_path / "train" / "coco.json")
    assert len(coco) == 5
    assert sum(len(im.annotations) for im in coco) == sum(len(i) for _, i in written)
    for im, (_, insts) in zip(coco, written):
        assert im.load_rgb().shape == (H, W, 3)
        for a, exp in zip(im.annotations, insts):
            np.testing.assert_array_equal(a.mask(H, W), exp["mask_visib"])
            ys, xs = np.nonzero(exp["mask_visib"])
            assert list(a.bbox) == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            assert a.area == exp["mask_visib"].sum() and a.category_id == 1


def test_bop_writer_is_deterministic(tmp_path):
    _write_dataset(tmp_path / "a", ext=".jpg")
    _write_dataset(tmp_path / "b", ext=".jpg")
    for p in sorted((tmp_path / "a").rglob("*")):
        if p.is_file():
            assert p.read_bytes() == (tmp_path / "b" / p.relative_to(tmp_path / "a")).read_bytes(), p


def test_foreign_layout_colibri_like(tmp_path):
    """jpg in rgb/, BOP-toolkit camera.json at the root, no scene_camera.json, no masks, no gt_info,
    several scenes, a test split next to train."""
    root = tmp_path / "colibri"
    cam = Camera(K=[[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]], width=W, height=H)
    for split in ("train", "test"):
        for scene in (3, 7):
            d = root / split / f"{scene:06d}"
            (d / "rgb").mkdir(parents=True)
            gt = {}
            for im_id in (0, 5, 12):
                cv2.imwrite(str(d / "rgb" / f"{im_id:06d}.jpg"), np.full((H, W, 3), 128, np.uint8))
                gt[str(im_id)] = [{"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [1.0, 2.0, 150.0], "obj_id": 1}]
            (d / "scene_gt.json").write_text(json.dumps(gt))
    (root / "camera.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": cam.cx, "cy": cam.cy,
                                                  "width": W, "height": H, "depth_scale": 1.0}))
    with pytest.raises(TrocarposeError, match="several splits"):
        load_bop(root)
    ds = load_bop(root, split="test")
    assert len(ds) == 6 and ds.scene_ids == [3, 7]
    s = ds[1]
    assert s.im_id == 5 and np.allclose(s.K, cam.K) and s.rgb_path.suffix == ".jpg"
    inst = s.instances[0]
    assert inst.bbox_obj is None and inst.mask_path is None and np.allclose(inst.axis, [0, 0, 1])
    assert s.load_rgb().shape == (H, W, 3)
    with pytest.raises(TrocarposeError, match="mask not in the dataset"):
        s.load_mask(0)
    # no boxes and no masks: COCO labels cannot be made for these instances, the images are kept
    out = bop_to_coco(root, split="test")
    coco = load_coco(out)
    assert len(coco) == 6 and sum(len(i.annotations) for i in coco) == 0


def test_image_size_from_image_without_camera_json(tmp_path):
    _write_dataset(tmp_path, n_images=2)
    (tmp_path / "camera.json").unlink()
    ds = load_bop(tmp_path)
    assert (ds[0].width, ds[0].height) == (W, H) and ds.camera is None


def test_zero_padded_image_ids_are_the_same_images(tmp_path):
    """Some converters write scene files keyed "000001": the same images, with their instances."""
    _write_dataset(tmp_path, n_images=2)
    ref = load_bop(tmp_path, "train")
    for f in (tmp_path / "train").glob("*/scene_*.json"):
        d = json.loads(f.read_text())
        f.write_text(json.dumps({f"{int(k):06d}": v for k, v in d.items()}))
    ds = load_bop(tmp_path, "train")
    assert [(s.scene_id, s.im_id, len(s.instances)) for s in ds] == [(s.scene_id, s.im_id, len(s.instances)) for s in ref]
    assert sum(len(s.instances) for s in ds) > 0
    f = tmp_path / "train/000000/scene_gt.json"
    d = json.loads(f.read_text())
    f.write_text(json.dumps({**d, "1": d["000001"]}))
    with pytest.raises(TrocarposeError, match="scene_gt.json: image 1 appears under two keys"):
        load_bop(tmp_path, "train")
    f.write_text(json.dumps({**d, "one": []}))
    with pytest.raises(TrocarposeError, match="scene_gt.json: image id 'one' is not an integer"):
        load_bop(tmp_path, "train")


@pytest.mark.parametrize("damage,match", [
    (lambda r: (r / "train/000000/scene_gt.json").unlink(), "scene_gt.json: scene_gt.json not found"),
    (lambda r: (r / "train/000000/scene_gt.json").write_text("{oops"), "scene_gt.json: invalid JSON"),
    (lambda r: (r / "train/000000/rgb/000001.png").unlink(), "000001.png: image not found"),
    (lambda r: (r / "camera.json").write_text("[1, 2"), "camera.json: invalid JSON"),
    (lambda r: (r / "train/000000/scene_gt.json").write_text(
        json.dumps({"0": [{"obj_id": 1, "cam_R_m2c": [1, 2], "cam_t_m2c": [0, 0, 1]}], "1": []})),
     "cam_R_m2c' must be 9 finite numbers"),
])
def test_bad_dataset_files_name_the_file(tmp_path, damage, match):
    _write_dataset(tmp_path, n_images=2)
    damage(tmp_path)
    with pytest.raises(TrocarposeError, match=match):
        load_bop(tmp_path)


def test_missing_and_corrupt_images(tmp_path):
    with pytest.raises(TrocarposeError, match="dataset folder not found"):
        load_bop(tmp_path / "nope")
    with pytest.raises(TrocarposeError, match="not a BOP dataset"):
        load_bop(tmp_path)
    _write_dataset(tmp_path, n_images=3)
    ds = load_bop(tmp_path)
    ds[1].rgb_path.write_bytes(b"not a png")
    with pytest.raises(TrocarposeError, match="000001.png: cannot read image"):
        ds[1].load_rgb()
    ds[1].instances[0].mask_visib_path.write_bytes(b"")
    with pytest.raises(TrocarposeError, match="cannot read mask"):
        ds[1].load_mask(0)
    with pytest.raises(TrocarposeError, match="no instance 5"):
        ds[1].load_mask(5)
    with pytest.raises(TrocarposeError, match="split not found"):
        load_bop(tmp_path, split="val")


def test_gt_info_matches_an_independent_count():
    rng = np.random.default_rng(3)
    full = rng.random((H, W)) < 0.3
    vis = full & (rng.random((H, W)) < 0.5)
    info = gt_info_from_masks(full, vis, [1, 2, 3, 4])
    assert info["px_count_all"] == full.sum() == info["px_count_valid"]
    assert info["px_count_visib"] == vis.sum()
    assert info["visib_fract"] == pytest.approx(vis.sum() / full.sum())
    assert gt_info_from_masks(full, np.zeros_like(full), [0, 0, 0, 0])["bbox_visib"] == [-1, -1, -1, -1]


def _pycocotools_string(counts):
    """Reference encoder of pycocotools' compressed RLE (rleToString in maskApi.c)."""
    s = []
    for i, x in enumerate(counts):
        if i > 2:
            x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            s.append(chr(c + 48))
    return "".join(s)


def test_rle_against_an_independent_encoding():
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = rng.random((17, 23)) < rng.uniform(0.05, 0.95)
        rle = mask_to_rle(m)
        # column-major runs starting with zeros, by brute force
        flat = m.T.ravel()
        runs, cur, n = [], False, 0
        for v in flat:
            if v != cur:
                runs.append(n)
                cur, n = v, 0
            n += 1
        runs.append(n)
        assert rle["counts"] == runs and rle["size"] == [17, 23]
        np.testing.assert_array_equal(rle_to_mask(rle), m)
        comp = {"size": rle["size"], "counts": _pycocotools_string(rle["counts"])}
        np.testing.assert_array_equal(rle_to_mask(comp), m)
        # a crop at an offset encodes the same as the full image
        full = np.zeros((30, 40), bool)
        full[5:22, 9:32] = m
        assert mask_to_rle(m, (9, 5), (40, 30)) == mask_to_rle(full)


def test_polygons_round_trip_a_disk():
    yy, xx = np.mgrid[:60, :80]
    m = (xx - 40) ** 2 + (yy - 30) ** 2 <= 15**2
    back = polygons_to_mask(mask_to_polygons(m), 60, 80)
    assert np.array_equal(back, m)
    # COCO's decoders fill the pixels whose centres (x + 0.5, y + 0.5) lie inside: a point-in-
    # polygon test on the centres must give the same mask back, also for trocar-sized masks
    for r in (0, 1, 3, 6):
        small = (xx - 40) ** 2 + (yy - 30) ** 2 <= r**2
        polys = mask_to_polygons(small)
        inside = np.zeros_like(small)
        for p in polys:
            c = np.asarray(p, np.float32).reshape(-1, 1, 2)
            inside |= np.array([[cv2.pointPolygonTest(c, (x + 0.5, y + 0.5), False) > 0 for x in range(80)]
                                for y in range(60)])
        assert np.array_equal(inside, small), r
        assert np.array_equal(polygons_to_mask(polys, 60, 80), small)
    ann = coco_annotation_from_mask(m, "polygon")
    assert ann["bbox"] == [25, 15, 31, 31] and ann["area"] == m.sum()
    with pytest.raises(TrocarposeError, match="unknown segmentation"):
        coco_annotation_from_mask(m, "bitmap")
    # A ring (a hub seen from above: the lumen) cannot be a COCO polygon, which decoders fill:
    # it gets RLE, which decodes to the ring, as its area says.
    ring = m & ((xx - 40) ** 2 + (yy - 30) ** 2 > 6**2)
    ann = coco_annotation_from_mask(ring[10:50, 20:60], "polygon", offset=(20, 10), image_size=(80, 60))
    assert isinstance(ann["segmentation"], dict) and ann["area"] == ring.sum()
    assert np.array_equal(rle_to_mask(ann["segmentation"]), ring)
    assert isinstance(coco_annotation_from_mask(m, "polygon")["segmentation"], list)  # no hole: polygons


def test_json_is_deterministic_and_numeric_keys_ordered():
    a = dumps({"10": [1.5], "2": {"b": 1, "a": np.float64(0.1)}, "1": np.arange(3)})
    b = dumps({"1": [0, 1, 2], "2": {"a": 0.1, "b": 1}, "10": [1.5]})
    assert a == b
    assert a.index('"1"') < a.index('"2"') < a.index('"10"')
    with pytest.raises(ValueError):
        dumps({"x": float("nan")})


def test_an_output_that_is_a_device_a_pipe_or_a_link_stays_one(tmp_path):
    """Rename-over writes replaced ``--out /dev/null`` with a file (as root): every program's
    /dev/null was then a file.  A pipe or device is written as a stream; a link keeps its target."""
    import os
    import stat
    import threading

    from trocarpose.datasets.jsonio import save_json, write_text_atomic

    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(open(fifo).read()), daemon=True)  # never holds pytest
    reader.start()
    save_json(fifo, {"a": 1})
    reader.join(10)
    assert got == ['{\n  "a": 1\n}\n'] and stat.S_ISFIFO(os.lstat(fifo).st_mode)
    target = tmp_path / "real" / "pred.json"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_text_atomic(link, "new\n")
    assert link.is_symlink() and target.read_text() == "new\n" and not list(tmp_path.glob("*.tmp"))
    write_text_atomic(tmp_path / "sub" / "plain.json", "x")  # a regular file: temp + rename, as before
    assert (tmp_path / "sub" / "plain.json").read_text() == "x" and not list((tmp_path / "sub").glob("*.tmp"))
    # a link into a folder that is not there (an unmounted share) makes no folder on this disk
    (tmp_path / "dangling.json").symlink_to(tmp_path / "usb" / "pred.json")
    with pytest.raises(TrocarposeError, match="broken symbolic link .*its folder does not exist"):
        write_text_atomic(tmp_path / "dangling.json", "x")
    assert not (tmp_path / "usb").exists()
    (tmp_path / "new.json").symlink_to("real/new.json")  # relative, to a file yet to be made: made there
    write_text_atomic(tmp_path / "new.json", "y")
    assert (tmp_path / "real" / "new.json").read_text() == "y"
    (tmp_path / "adir").mkdir()
    with pytest.raises(TrocarposeError, match="adir: is a folder"):
        write_text_atomic(tmp_path / "adir", "z")
    assert not list(tmp_path.glob("adir.tmp"))


def test_out_dev_stdout_appends_to_what_stdout_is_redirected_to(tmp_path):
    import subprocess
    import sys

    log = tmp_path / "log.jsonl"
    log.write_text("an earlier run\n")
    code = ("from trocarpose.datasets.jsonio import write_text_atomic; print('before', flush=True); "
            "write_text_atomic('/dev/stdout', 'JSON\\n'); print('after')")
    with open(log, "a") as f:
        subprocess.run([sys.executable, "-c", code], stdout=f, check=True, timeout=60)
    assert log.read_text() == "an earlier run\nbefore\nJSON\nafter\n"
    with open(log, "a") as f:  # another spelling of the same descriptor
        subprocess.run([sys.executable, "-c", code.replace("'/dev/stdout'", "'//dev/../dev/stdout'")],
                       stdout=f, check=True, timeout=60)
    assert log.read_text().endswith("after\nbefore\nJSON\nafter\n")
    # started with stdout closed: a one-line error naming the path, not a traceback
    code = ("import sys\nfrom trocarpose.datasets.jsonio import write_text_atomic\nfrom trocarpose.errors import TrocarposeError\n"
            "try:\n    write_text_atomic('/dev/stdout', 'x')\nexcept TrocarposeError as e:\n    sys.stderr.write(str(e))")
    r = subprocess.run(["sh", "-c", f'"{sys.executable}" -c "$0" >&-', code], capture_output=True, text=True, timeout=60)
    assert r.stderr.startswith("/dev/stdout: cannot write (standard output is closed)"), r.stderr
    # a link to /dev/stdout, as a `>> log` redirect's target: appended to, not renamed over
    (tmp_path / "out.json").symlink_to("/dev/stdout")
    code = ("from trocarpose.datasets.jsonio import write_text_atomic; "
            f"write_text_atomic({str(tmp_path / 'out.json')!r}, 'LINKED\\n')")
    with open(log, "a") as f:
        subprocess.run([sys.executable, "-c", code], stdout=f, check=True, timeout=60)
    assert log.read_text().startswith("an earlier run\n") and log.read_text().endswith("LINKED\n")


def test_coco_reader_errors(tmp_path):
    p = tmp_path / "coco.json"
    p.write_text(json.dumps({"images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 4}],
                             "annotations": [{"id": 1, "image_id": 2, "bbox": [0, 0, 1, 1]}]}))
    with pytest.raises(TrocarposeError, match="coco.json: annotation 1: unknown image"):
        load_coco(p)
    p.write_text(json.dumps({"images": []}))
    with pytest.raises(TrocarposeError, match="not a COCO file"):
        load_coco(p)
    shutil.rmtree(tmp_path)
    with pytest.raises(TrocarposeError, match="COCO file not found"):
        load_coco(tmp_path / "coco.json")


def test_dataset_fingerprint_sees_images_through_linked_scene_folders(tmp_path):
    """A split whose scene folders are symlinks (datasets assembled from others): a replaced
    image changes the fingerprint, as in a plain folder."""
    import os

    from trocarpose.datasets.bop import dataset_fingerprint

    src = tmp_path / "src"
    _write_dataset(src, n_images=2)
    linked = tmp_path / "linked" / "train"
    linked.mkdir(parents=True)
    for scene in sorted((src / "train").iterdir()):
        if scene.is_dir():
            os.symlink(scene, linked / scene.name)
    before = dataset_fingerprint(tmp_path / "linked", "train")
    rgb = sorted((src / "train").glob("*/rgb/*"))[0]
    rgb.write_bytes(rgb.read_bytes() + b"\0")
    assert dataset_fingerprint(tmp_path / "linked", "train") != before
    scene = sorted(p for p in (src / "train").iterdir() if p.is_dir())[0]
    assert dataset_fingerprint(scene, "train") != dataset_fingerprint(src, "train")  # a scene folder given
