"""`train pose` across sessions: a run without --val keeps the crops it held out when resumed with
other --data (data added later all trains; a run from before the hold-out was stored draws it
again and says so), and metrics.csv "minutes" counts training time over all sessions while
--max-minutes stays each session's budget.  Tiny BOP datasets from the pose pipeline tests."""

import csv
import json
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from test_pose_pipeline import make_dataset  # noqa: E402

from trocarpose.datasets.bop import load_bop  # noqa: E402
from trocarpose.errors import TrocarposeError  # noqa: E402
from trocarpose.pose.data import CropCache, build_cache, crop_ids  # noqa: E402
from trocarpose.pose.train import split_holdout, train_pose  # noqa: E402


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("pose_train")
    return make_dataset(base / "a", 8, seed=11), make_dataset(base / "b", 4, seed=12)


def _args(data: list[Path], out: Path, cache: Path, **over) -> Namespace:
    a = dict(data=[str(d) for d in data], out=str(out), epochs=1, batch=4, device="cpu", resume=False, seed=0,
             workers=0, val=None, val_split=None, val_fraction=0.25, split="train", lr=2e-3, crop_size=32,
             context=2.0, codebook="s2", codebook_spacing=8.0, codebook_size=0, codebook_cap="auto", emb_dim=16,
             temperature=0.07, pos_radius=1.5, min_visib=0.3, cache_dir=str(cache), threads=2, steps_per_epoch=1,
             max_minutes=0.0)
    a.update(over)
    return Namespace(**a)


def _minutes(run: Path) -> list[float]:
    with open(run / "metrics.csv", newline="") as f:
        return [float(r["minutes"]) for r in csv.DictReader(f)]


def test_crop_ids_name_the_cached_crops_in_order(two_sets, tmp_path):
    a, _ = two_sets
    cache = CropCache([build_cache(a, "train", tmp_path, progress=False)])
    ids = crop_ids(a, "train")
    assert len(ids) == len(cache) == len(set(ids))
    # the same names however the dataset is given (its split folder here)
    assert crop_ids(a / "train", None) == ids
    ds = load_bop(a, "train")
    by_id = {(s.scene_id, s.im_id, inst.gt_id): inst for s in ds for inst in s.instances}
    for name, bbox in zip(ids, cache.arrays["bbox"]):
        scene, image = name.split("/")[-2:]
        im, gt = image.split("_")
        np.testing.assert_allclose(by_id[(int(scene), int(im), int(gt))].bbox_obj, bbox)


def test_the_crop_cache_is_cut_again_when_only_the_images_change(two_sets, tmp_path):
    """synth with the same seed and other --backgrounds writes the same labels and new images:
    the crops must be of the new images."""
    import shutil

    import cv2

    a, _ = two_sets
    copy = tmp_path / "data"
    shutil.copytree(a, copy)
    first = build_cache(copy, "train", tmp_path / "c", progress=False)
    rgb = sorted((copy / "train").glob("*/rgb/*"))[0]
    img = cv2.imread(str(rgb))
    cv2.imwrite(str(rgb), 255 - img)  # same name, same labels, other pixels
    second = build_cache(copy, "train", tmp_path / "c", progress=False)
    assert second != first
    with np.load(first) as f, np.load(second) as g:
        assert not np.array_equal(f["img"], g["img"])
    # one scene folder given is not its whole split: a cache of its own
    scene = sorted(p for p in (copy / "train").iterdir() if p.is_dir())[0]
    assert build_cache(scene, None, tmp_path / "c", progress=False) != second


def test_validation_data_are_checked_and_stored_as_absolute_paths(two_sets, tmp_path, monkeypatch):
    """--val holding the training images is refused (best.pt and the export's calibration would be
    chosen on them); the paths are stored absolute (export reads them from any folder); a set
    without scene_gt_info.json is named as such."""
    import shutil

    a, b = two_sets
    monkeypatch.chdir(a.parent)
    with pytest.raises(TrocarposeError, match=r"--val: \d+ of its \d+ crops are training crops too"):
        train_pose(_args([Path(a.name)], tmp_path / "same", tmp_path / "c", val=[str(a)], val_split="train"))
    assert not (tmp_path / "same").exists()
    run = tmp_path / "rel"
    assert train_pose(_args([Path(a.name)], run, tmp_path / "c", val=[b.name], val_split="train")) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["data"] == [str(a.resolve())] and cfg["val"] == [str(b.resolve())]
    bare = tmp_path / "bare"
    shutil.copytree(b, bare)
    for f in bare.glob("train/*/scene_gt_info.json"):
        f.unlink()
    with pytest.raises(TrocarposeError, match="scene_gt_info.json: not found"):
        train_pose(_args([bare], tmp_path / "bare_run", tmp_path / "c"))


def test_resumed_run_keeps_its_holdout_and_added_data_all_trains(two_sets, tmp_path):
    a, b = two_sets
    run, cache = tmp_path / "run", tmp_path / "cache"
    ids_a, ids_b = crop_ids(a, "train"), crop_ids(b, "train")
    assert train_pose(_args([a], run, cache, epochs=2)) == 0
    cfg1 = json.loads((run / "config.json").read_text())
    held = cfg1["holdout"]
    assert held == sorted(held) and set(held) <= set(ids_a)
    assert len(held) == cfg1["n_val"] == round(0.25 * len(ids_a)) and cfg1["n_train"] == len(ids_a) - len(held)
    assert torch.load(run / "last.pt", weights_only=True)["minutes"] == pytest.approx(_minutes(run)[-1])

    # another --data list (a set added, the order changed) and another --seed: a fresh draw would
    # move crops between training and validation
    assert sorted(np.asarray(ids_b + ids_a)[split_holdout(ids_b + ids_a, 0.25, 3)[0]].tolist()) != held
    assert train_pose(_args([b, a], run, cache, epochs=3, resume=True, seed=3)) == 0
    cfg2 = json.loads((run / "config.json").read_text())
    assert cfg2["holdout"] == held and cfg2["n_val"] == len(held)
    assert cfg2["n_train"] == len(ids_a) + len(ids_b) - len(held)  # every crop of the added set trains
    # one epoch this session after two before: cumulative, it cannot fall below the last row
    minutes = _minutes(run)
    assert len(minutes) == 3 and minutes == sorted(minutes) and minutes[2] > minutes[1]
    assert torch.load(run / "last.pt", weights_only=True)["minutes"] == pytest.approx(minutes[-1])

    # without the held-out crops' dataset there is nothing left to validate on the same crops
    with pytest.raises(TrocarposeError, match="none of the run's .* held-out crops"):
        train_pose(_args([b], run, cache, epochs=4, resume=True))
    assert json.loads((run / "config.json").read_text())["holdout"] == held  # refused: the run is untouched


def test_run_from_before_the_stored_holdout_resumes(two_sets, tmp_path, capsys):
    a, _ = two_sets
    run, cache = tmp_path / "run", tmp_path / "cache"
    assert train_pose(_args([a], run, cache)) == 0
    held = json.loads((run / "config.json").read_text())["holdout"]
    # make it a run of the earlier trainer: no "holdout" in config.json, no "minutes" in the checkpoint
    # (its CSV rows counted their own session only; say that one took 50 minutes)
    cfg = json.loads((run / "config.json").read_text())
    del cfg["holdout"]
    (run / "config.json").write_text(json.dumps(cfg))
    ck = torch.load(run / "last.pt", weights_only=True)
    del ck["minutes"]
    ck["history"][-1]["minutes"] = 50.0
    torch.save(ck, run / "last.pt")
    capsys.readouterr()

    # --max-minutes is this session's budget: far below the run's 50 minutes, it still trains one epoch
    assert train_pose(_args([a], run, cache, epochs=5, resume=True, max_minutes=1e-4)) == 0
    err = capsys.readouterr().err
    assert sum("no stored hold-out" in line for line in err.splitlines()) == 1
    assert "stopping after" in err
    assert json.loads((run / "config.json").read_text())["holdout"] == held  # same data and seed: drawn as before
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and ck["minutes"] == pytest.approx(_minutes(run)[-1])
    assert 50.0 < _minutes(run)[-1] < 51.0

    # stored now: the next session keeps it without a word
    assert train_pose(_args([a], run, cache, epochs=3, resume=True)) == 0
    assert "hold-out" not in capsys.readouterr().err
    assert json.loads((run / "config.json").read_text())["holdout"] == held
    assert _minutes(run)[1:] == sorted(_minutes(run)[1:])


def test_a_session_without_part_of_the_holdout_keeps_its_names(two_sets, tmp_path, capsys):
    a, b = two_sets
    run, cache = tmp_path / "run", tmp_path / "cache"
    assert train_pose(_args([a, b], run, cache, epochs=1, val_fraction=0.5)) == 0
    held = json.loads((run / "config.json").read_text())["holdout"]
    in_b = [h for h in held if h in set(crop_ids(b, "train"))]
    assert in_b and len(in_b) < len(held)
    # a session without set b validates on a's part and keeps b's names...
    assert train_pose(_args([a], run, cache, epochs=2, resume=True)) == 0
    assert "not in --data any more" in capsys.readouterr().err
    assert json.loads((run / "config.json").read_text())["holdout"] == held
    # ...so that with b back, its held-out crops validate again instead of training
    assert train_pose(_args([a, b], run, cache, epochs=3, resume=True)) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["holdout"] == held and cfg["n_val"] == len(held)


def test_masks_removed_in_place_rebuild_the_crops_and_no_crops_is_named(two_sets, tmp_path):
    import shutil

    a, _ = two_sets
    d = tmp_path / "a"
    shutil.copytree(a, d)
    cache = tmp_path / "cache"
    n0 = len(CropCache([build_cache(d, "train", cache, progress=False)]))
    next((d / "train").glob("*/mask_visib/*.png")).unlink()  # an instance loses its visible mask
    assert len(CropCache([build_cache(d, "train", cache, progress=False)])) == n0 - 1 == len(crop_ids(d, "train"))
    assert train_pose(_args([d], tmp_path / "run", cache, epochs=1)) == 0  # no "labels changed" refusal
    for m in (d / "train").glob("*/mask_visib/*.png"):
        m.unlink()
    with pytest.raises(TrocarposeError, match="no instance with visib_fract >= 0.3 and masks"):
        train_pose(_args([d], tmp_path / "run2", cache, epochs=1))
