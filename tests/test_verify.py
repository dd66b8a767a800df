"""Detector verifier: mining labels, a tiny training run on rendered images with the shipped
detector, ONNX export parity, and the detector's two-stage output."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from trocarpose.types import Detection

torch = pytest.importorskip("torch")


def test_aux_features_and_crops_are_centred():
    from trocarpose.detect.verify import aux_features, verifier_crops

    dets = [Detection(np.array([100.0, 50.0, 24.0, 12.0]), 0.5), Detection(np.array([0.0, 0.0, 48.0, 48.0]), 0.9)]
    a = aux_features(dets, 24.0)
    np.testing.assert_allclose(a[:, 0], [0.0, np.log(9.0)], atol=1e-4)
    np.testing.assert_allclose(a[:, 1], [0.0, np.log(2.0)], atol=1e-6)
    img = np.zeros((200, 300, 3), np.uint8)
    img[54:58, 110:114] = 255  # a bright square at the first box's centre (112, 56)
    x = verifier_crops(img, dets[:1], 32, 2.0, 16.0, 0.5, 0.25)
    assert x.shape == (1, 3, 32, 32)
    peak = np.unravel_index(np.argmax(x[0, 0]), (32, 32))
    assert abs(peak[0] - 15.5) <= 2 and abs(peak[1] - 15.5) <= 2


def test_operating_points_count_missed_ground_truth():
    from trocarpose.detect.verify_train import operating_points

    p = np.array([0.9, 0.8, 0.7, 0.2, 0.1])
    lab = np.array([1, 1, 0, 1, 0])
    op = operating_points(p, lab, n_gt=4)  # one trocar was never proposed
    assert op["max_recall"] == pytest.approx(0.75)
    # at 0.75 < t <= 0.8: 2 TP of 2 kept -> recall 0.5, precision 1; at t <= 0.2: recall .75, precision .75
    assert op["recall"] <= 0.75 and op["precision"] >= 0.75
    assert op["ap"] == pytest.approx((1.0 + 1.0 + 0.75) / 4)


@pytest.fixture(scope="module")
def tiny_verifier(tmp_path_factory):
    from trocarpose.cli import main

    root = tmp_path_factory.mktemp("verif")
    assert main(["synth", "--out", str(root / "data"), "--count", "10", "--seed", "9", "--workers", "1",
                 "--no-progress"]) == 0
    run = root / "run"
    rc = main(["train", "verifier", "--data", str(root / "data"), "--out", str(run), "--epochs", "2",
               "--batch", "16", "--threads", "1", "--seed", "0"])
    assert rc == 0
    return root, run


def test_training_writes_a_resumable_run(tiny_verifier, capsys):
    from trocarpose.cli import main

    root, run = tiny_verifier
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["kind"] == "verifier" and cfg["n_train"]["positive"] > 0 and cfg["n_train"]["negative"] > 0
    assert len((run / "metrics.csv").read_text().strip().splitlines()) == 3
    assert (run / "training.png").stat().st_size > 1000
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["kind"] == "verifier" and ck["epoch"] == 2
    assert main(["train", "verifier", "--data", str(root / "data"), "--out", str(run), "--epochs", "2"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "verifier", "--data", str(root / "data"), "--out", str(run), "--epochs", "3", "--batch",
                 "16", "--threads", "1", "--resume"]) == 0  # the mined crops come from the cache
    assert len((run / "metrics.csv").read_text().strip().splitlines()) == 4
    # `--resume` alone keeps the run's own --batch 16 (the default 256 is more than these candidates)
    capsys.readouterr()
    assert main(["train", "verifier", "--data", str(root / "data"), "--out", str(run), "--epochs", "4",
                 "--lr", "1e-3", "--resume"]) == 0
    err = capsys.readouterr().err
    assert "resuming with the run's own --batch 16, --threads 1 (left out of this command)" in err
    assert "warning: resuming with --lr 0.001 (the run so far: 0.003)" in err
    assert torch.load(run / "last.pt", weights_only=True)["session"]["batch"] == 16
    assert main(["train", "verifier", "--data", str(root / "data"), "--out", str(run), "--epochs", "4",
                 "--candidate-threshold", "0.3", "--resume"]) == 0
    assert "--candidate-threshold 0.3 ignored" in capsys.readouterr().err
    # the default batch (256) is more than these 10 images' candidates: said, not an empty epoch
    assert main(["train", "verifier", "--data", str(root / "data"), "--out", str(root / "run_big_batch"),
                 "--epochs", "1", "--threads", "1"]) == 2
    assert "fewer than --batch 256" in capsys.readouterr().err.strip().splitlines()[-1]
    # validating on the training images is refused (the threshold would be chosen on them)
    assert main(["train", "verifier", "--data", str(root / "data"), "--val", str(root / "data"), "--val-split",
                 "train", "--out", str(root / "run_same"), "--epochs", "1", "--threads", "1"]) == 2
    assert "--val: 10 of its images are training images too" in capsys.readouterr().err


def test_export_and_two_stage_detection(tiny_verifier):
    import cv2

    from trocarpose.detect import Detector
    from trocarpose.models import default_model_dir

    root, run = tiny_verifier
    models = root / "models"
    models.mkdir()
    for f in ("detector.onnx", "detector.json"):
        shutil.copy(default_model_dir() / f, models / f)
    from trocarpose.cli import main

    assert main(["export", str(run), "--out", str(models / "verifier.onnx"), "--threshold", "0.3"]) == 0
    cfg = json.loads((models / "verifier.json").read_text())
    assert cfg["kind"] == "verifier" and cfg["parity_max_abs_err"] <= 1e-4 and cfg["threshold"] == 0.3
    det = Detector.from_dir(models)
    assert det.verifier is not None and det.score_threshold == 0.3
    raw = Detector.from_dir(models, verify=False)
    assert raw.verifier is None
    img = cv2.imread(str(sorted((root / "data" / "train" / "000000" / "rgb").iterdir())[0]))
    dets = det.detect(img)
    assert all(d.score >= 0.3 for d in dets)
    assert all(dets[i].score >= dets[i + 1].score for i in range(len(dets) - 1))
    # every verified detection is one of the raw candidates (same box), rescored
    cand = raw.detect(img, threshold=det.verifier.candidate_threshold)
    for d in dets:
        assert any(np.allclose(d.bbox, c.bbox) for c in cand)
    p = det.verifier.probabilities(img, cand)
    assert sorted(np.round(p[p >= 0.3], 6).tolist(), reverse=True) == [round(d.score, 6) for d in dets][: len(p)]
    assert det.verifier.probabilities(img, []).shape == (0,)


def test_export_rejects_a_wrong_checkpoint(tmp_path, capsys):
    from trocarpose.cli import main

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "verifier"}))
    torch.save({"kind": "pose"}, run / "last.pt")
    assert main(["export", str(run), "--out", str(tmp_path / "v.onnx")]) == 2
    assert "not a verifier checkpoint" in capsys.readouterr().err


def test_no_candidate_at_the_threshold_is_one_line(tiny_verifier, capsys):
    from trocarpose.cli import main

    root, _ = tiny_verifier
    rc = main(["train", "verifier", "--data", str(root / "data"), "--out", str(root / "run_none"), "--epochs", "1",
               "--threads", "1", "--candidate-threshold", "0.9999"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "the detector found no candidate at or above --candidate-threshold 0.9999" in err[-1]


def test_a_resumed_verifier_says_what_changed_and_a_refused_one_changes_nothing(tiny_verifier, tmp_path, capsys):
    """Other validation data restart the choice of best.pt (as in the other trainers); a session
    refused before training leaves config.json as it was (it is an older run's only record); a
    detector other than the run's is said."""
    from trocarpose.cli import main

    root, run0 = tiny_verifier
    run = tmp_path / "run"
    shutil.copytree(run0, run, ignore=shutil.ignore_patterns("cache"))
    before = (run / "config.json").read_bytes()
    data = ["train", "verifier", "--data", str(root / "data"), "--out", str(run)]
    assert main(data + ["--epochs", "9", "--batch", "256", "--lr", "0.01", "--resume"]) == 2
    assert "fewer than --batch 256" in capsys.readouterr().err
    assert (run / "config.json").read_bytes() == before
    ck = torch.load(run / "last.pt", weights_only=True)
    epoch = int(ck["epoch"])
    ck["session"]["detector_sha256"] = "0" * 64  # as if mined by another detector
    torch.save(ck, run / "last.pt")
    assert main(["synth", "--out", str(tmp_path / "val"), "--count", "4", "--seed", "11", "--split", "val",
                 "--workers", "1", "--no-progress"]) == 0
    assert main(data + ["--epochs", str(epoch + 1), "--val", str(tmp_path / "val"), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "warning: resuming with another detector" in err
    assert "warning: resuming with --val" in err and "the validation data changed: best.pt is chosen afresh" in err
    assert json.loads((run / "config.json").read_text())["lr"] != 0.01  # the refused session's was not kept
