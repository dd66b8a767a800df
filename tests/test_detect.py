"""Detector: heatmap encoding/decoding, network shapes, a tiny training run, ONNX export parity,
and inference that never imports torch."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trocarpose.detect.heatmap import decode, encode_targets, extract_peaks, gaussian_radius, target_centers

sys.path.insert(0, str(Path(__file__).parent))
from test_detect_data import make_toy_bop  # noqa: E402


def test_gaussian_radius_reference_values_and_scaling():
    """Values of CenterNet's reference implementation (computed by hand from its three roots)."""
    import math

    w, h, o = 4.0, 4.0, 0.7
    r1 = (8 + math.sqrt(64 - 4 * 16 * 0.3 / 1.7)) / 2
    r2 = (16 + math.sqrt(256 - 16 * 0.3 * 16)) / 2
    r3 = (-2 * o * 8 + math.sqrt((2 * o * 8) ** 2 + 4 * 4 * o * 0.3 * 16)) / 2
    assert gaussian_radius(w, h, o) == pytest.approx(min(r1, r2, r3))
    for w, h in [(4.0, 4.0), (10.0, 5.0), (3.0, 7.0)]:
        assert gaussian_radius(2 * w, 2 * h) == pytest.approx(2 * gaussian_radius(w, h))
        assert gaussian_radius(w + 1, h) > gaussian_radius(w, h) > 0


def test_encode_targets_peaks_and_regression():
    boxes = np.array([[10.0, 20.0, 12.0, 8.0], [40.0, 5.0, 6.0, 6.0]])
    t = encode_targets(boxes, 64, 48, stride=4)
    assert t["heat"].shape == (1, 12, 16) and t["reg"].shape == (6, 12, 16)
    c = target_centers(boxes, 64, 48)
    for (cx, cy), (x, y, w, h) in zip(c, boxes):
        i, j = int(cx // 4), int(cy // 4)
        assert t["heat"][0, j, i] == 1.0 and t["reg_mask"][0, j, i] == 1.0
        off = t["reg"][4:, j, i]
        np.testing.assert_allclose((np.array([i, j]) + off) * 4, [cx, cy], atol=1e-5)
        l, tp, r, b = np.exp(t["reg"][:4, j, i])
        np.testing.assert_allclose([cx - l + 0.5, cy - tp + 0.5, cx + r + 0.5, cy + b + 0.5],
                                   [x, y, x + w, y + h], atol=1e-4)
    assert t["heat"].sum() > 2  # Gaussian spread, not only the two peaks
    assert t["ignore"].sum() == 0


def test_truncated_box_keeps_peak_in_image_and_amodal_box():
    box = np.array([[-8.0, 10.0, 14.0, 12.0]])  # more than half outside the left border
    t = encode_targets(box, 64, 48, stride=4)
    j, i = np.unravel_index(np.argmax(t["heat"][0]), t["heat"][0].shape)
    assert i == 0
    out = np.zeros((7, 12, 16), np.float32)
    out[0], out[1:5], out[5:7] = t["heat"][0], t["reg"][:4], t["reg"][4:]
    boxes, centers, scores = decode(out, 4, 0.5)
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes[0], box[0], atol=1e-4)  # the full, amodal box


def test_ignore_boxes_switch_off_the_loss_there():
    t = encode_targets(np.zeros((0, 4)), 64, 48, ignore_boxes=np.array([[20.0, 20.0, 8.0, 8.0]]))
    assert t["ignore"].sum() > 0 and t["heat"].sum() == 0


def test_extract_peaks_recovers_known_centres():
    rng = np.random.default_rng(0)
    h, w = 60, 80
    yy, xx = np.mgrid[0:h, 0:w]
    truth = [(10, 12, 0.9), (50, 30, 0.7), (52, 33, 0.5), (79, 59, 0.8), (0, 0, 0.6)]  # adjacent pair, corners
    heat = np.zeros((h, w), np.float32)
    for x, y, s in truth:
        heat = np.maximum(heat, s * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.8**2)))
    heat += rng.uniform(0, 0.05, heat.shape).astype(np.float32)
    cells, scores = extract_peaks(heat, threshold=0.3)
    got = {tuple(c) for c in cells}
    assert got == {(x, y) for x, y, _ in truth}
    assert np.all(np.diff(scores) <= 0)
    cells, _ = extract_peaks(heat, threshold=0.75)
    assert {tuple(c) for c in cells} == {(10, 12), (79, 59)}
    assert len(extract_peaks(heat, threshold=0.3, max_peaks=2)[0]) == 2
    assert len(extract_peaks(np.zeros((10, 10), np.float32), 0.3)[0]) == 0


def test_plateau_gives_one_peak():
    heat = np.zeros((10, 10), np.float32)
    heat[4:6, 4:6] = 0.8
    cells, _ = extract_peaks(heat, 0.3)
    assert len(cells) == 1


torch = pytest.importorskip("torch")


def test_network_shapes_and_size():
    from trocarpose.detect.network import CenterNetTiny, count_parameters

    net = CenterNetTiny().eval()
    with torch.no_grad():
        y = net(torch.zeros(2, 3, 480, 640))
    assert y.shape == (2, 7, 120, 160)
    assert 0.08e6 < count_parameters(net) < 0.3e6
    p = CenterNetTiny.postprocess(y)
    assert float(p[:, 0].max()) < 0.05  # CenterNet's prior: almost no object anywhere before training


def test_losses_are_zero_for_perfect_predictions():
    from trocarpose.detect.network import focal_loss, regression_loss

    t = encode_targets(np.array([[10.0, 10.0, 8.0, 8.0]]), 32, 32)
    heat = torch.from_numpy(t["heat"])[None]
    logits = torch.where(heat >= 1, torch.tensor(20.0), torch.tensor(-20.0))
    assert float(focal_loss(logits, heat, torch.zeros_like(heat))) < 1e-3
    raw = torch.zeros(1, 7, 8, 8)
    reg = torch.from_numpy(t["reg"])[None]
    raw[:, 1:5] = reg[:, :4]
    raw[:, 5:7] = torch.logit(reg[:, 4:].clamp(1e-4, 1 - 1e-4))
    lb, lo = regression_loss(raw, reg, torch.from_numpy(t["reg_mask"])[None])
    assert float(lb) < 1e-6 and float(lo) < 1e-3


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A few training epochs on a tiny dataset of 160x120 images."""
    from trocarpose.cli import main

    root = tmp_path_factory.mktemp("det")
    data = make_toy_bop(root / "ds", n_images=24, seed=4)
    run = root / "run"
    rc = main(["train", "detector", "--data", str(data), "--out", str(run), "--epochs", "3", "--batch", "8",
               "--crop", "64", "--lr", "3e-3", "--seed", "1", "--steps-per-epoch", "6"])
    assert rc == 0
    return root, data, run


def test_tiny_training_run_decreases_loss_and_writes_run(tiny_run):
    _, _, run = tiny_run
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 4
    losses = [float(r.split(",")[2]) for r in rows[1:]]
    assert losses[-1] < losses[0]
    assert (run / "training.png").stat().st_size > 1000
    assert json.loads((run / "config.json").read_text())["kind"] == "detector"
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["kind"] == "detector" and ck["epoch"] == 3


def test_rerun_without_resume_refuses_and_resume_continues(tiny_run, capsys):
    from trocarpose.cli import main

    _, data, run = tiny_run
    assert main(["train", "detector", "--data", str(data), "--out", str(run), "--epochs", "3"]) == 2
    assert "--resume" in capsys.readouterr().err
    rc = main(["train", "detector", "--data", str(data), "--out", str(run), "--epochs", "4", "--batch", "8",
               "--crop", "64", "--seed", "1", "--steps-per-epoch", "2", "--resume"])
    assert rc == 0
    assert len((run / "metrics.csv").read_text().strip().splitlines()) == 5
    # the run started at --lr 3e-3; this command left --lr out: the run keeps its own, and says so
    err = capsys.readouterr().err
    assert "train detector: resuming with the run's own --lr 0.003 (left out of this command)" in err
    assert "warning: resuming with --lr" not in err
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["scheduler"]["base_lrs"] == [0.003]
    assert json.loads(ck["config"])["train"]["lr"] == 0.003
    # a resumed run keeps its hold-out, whatever --seed now draws
    held = json.loads((run / "config.json").read_text())["train"]["holdout"]
    assert len(held) == 1
    assert main(["train", "detector", "--data", str(data), "--out", str(run), "--epochs", "5", "--batch", "8",
                 "--crop", "64", "--lr", "2e-3", "--seed", "7", "--steps-per-epoch", "2", "--resume"]) == 0
    err = capsys.readouterr().err
    assert "--seed 7 (the run so far: 1)" in err and "new 5 % hold-out" not in err
    assert "warning: resuming with --lr 0.002 (the run so far: 0.003)" in err  # typed: followed, and said
    assert torch.load(run / "last.pt", weights_only=True)["scheduler"]["base_lrs"] == [0.002]
    # `--resume` alone: finished at its own --epochs; with a new one, every other setting is the run's
    assert main(["train", "detector", "--data", str(data), "--out", str(run), "--resume"]) == 0
    assert "already trained for 5 epochs" in capsys.readouterr().err
    assert main(["train", "detector", "--data", str(data), "--out", str(run), "--epochs", "6", "--resume"]) == 0
    err = capsys.readouterr().err
    assert [ln.split(" (")[0] for ln in err.splitlines() if "warning: resuming" in ln] == [
        "warning: resuming with --epochs 6"]  # the one typed
    assert "--crop 64" in err and "--batch 8" in err and "--seed 7" in err and "--steps-per-epoch 2" in err
    t = json.loads((run / "config.json").read_text())["train"]
    assert (t["lr"], t["crop"], t["batch"], t["seed"], t["steps_per_epoch"], t["epochs"]) == (0.002, 64, 8, 7, 2, 6)
    assert json.loads((run / "config.json").read_text())["train"]["holdout"] == held
    # validating on the training images is refused, not done
    assert main(["train", "detector", "--data", str(data), "--val", str(data), "--out", str(run.parent / "r2"),
                 "--epochs", "1"]) == 2
    assert "--val: 24 of its 24 images are training images too" in capsys.readouterr().err


def test_hard_negative_mining_and_resume(tiny_run, tmp_path):
    """Mined false positives are saved, pulled into the epoch's crops, and re-used by a resumed run."""
    import shutil

    from trocarpose.cli import main
    from trocarpose.detect.data import POS_VISIB, load_detection_samples, read_image
    from trocarpose.detect.network import CenterNetTiny
    from trocarpose.detect.heatmap import box_centers
    from trocarpose.detect.train import mine_hard_examples

    _, data, run = tiny_run
    samples = load_detection_samples(data, "train")
    net = CenterNetTiny()  # untrained: low peaks everywhere, so there is something to mine of both kinds
    cfg = {**json.loads((run / "config.json").read_text())["detector"]}
    hard, missed = mine_hard_examples(net, samples, cfg, tmp_path, 6, 0.01, seed=3, threads=1,
                                      positive_threshold=0.9)
    assert hard and all(v.ndim == 2 and v.shape[1] == 2 for v in hard.values())
    assert set(hard) <= set(range(len(samples)))
    assert not (tmp_path / "mine_tmp.onnx").exists()
    # no peak reaches 0.9 yet: every trocar visible enough to be a training positive is a hard positive
    mined_images = set(hard) | set(missed)
    for i in mined_images:
        s = samples[i]
        h, w = read_image(s.image_path).shape[:2]
        want = box_centers(s.boxes, w, h)[s.visib >= POS_VISIB]
        np.testing.assert_allclose(missed.get(i, np.zeros((0, 2))), want)

    run2 = tmp_path / "run2"
    shutil.copytree(run, run2)
    args = ["train", "detector", "--data", str(data), "--out", str(run2), "--batch", "8", "--crop", "64",
            "--seed", "1", "--steps-per-epoch", "2", "--hard-negatives", "12", "--mine-threshold", "0.02",
            "--hard-fraction", "0.5", "--mine-every", "1", "--resume"]
    e0 = int(torch.load(run2 / "last.pt", weights_only=True)["epoch"])  # 3 or 4: other tests resume tiny_run
    assert main(args + ["--epochs", str(e0 + 1), "--keep-every", "1"]) == 0
    kept = torch.load(run2 / f"epoch_{e0 + 1:03d}.pt", weights_only=True)
    assert kept["epoch"] == e0 + 1
    saved = json.loads((run2 / "hard_negatives.json").read_text())
    assert saved["epoch"] == e0 and saved["n_fp"] == sum(len(p) for _, p in saved["items"])
    assert saved["n_missed"] == sum(len(p) for _, p in saved["positives"])
    header = (run2 / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "hard_negatives" in header
    # resuming at the epoch it was mined re-uses the file instead of mining again
    (run2 / "hard_negatives.json").write_text(json.dumps({**saved, "epoch": e0 + 1, "items": saved["items"][:1]}))
    assert main(args + ["--epochs", str(e0 + 2)]) == 0
    assert json.loads((run2 / "hard_negatives.json").read_text())["items"] == saved["items"][:1]
    assert main(args + ["--epochs", str(e0 + 3), "--hard-fraction", "1.5"]) == 2
    assert main(args + ["--epochs", str(e0 + 3), "--hard-positive-fraction", "0.5"]) == 2  # 0.5 + 0.5 >= 1
    no_mining = [a if a != "12" else "0" for a in args]  # (left out, the run's own 12 would be kept)
    assert main(no_mining + ["--epochs", str(e0 + 3), "--hard-positive-fraction", "0.1"]) == 2
    # hard positives: mined with a threshold the tiny model cannot reach, saved, and crops centred on them
    assert main(args + ["--epochs", str(e0 + 3), "--hard-fraction", "0.3", "--hard-positive-fraction", "0.3",
                        "--positive-threshold", "0.99"]) == 0
    saved = json.loads((run2 / "hard_negatives.json").read_text())
    assert saved["epoch"] == e0 + 2 and saved["positive_threshold"] == 0.99 and saved["n_missed"] > 0
    rows = list(csv.DictReader((run2 / "metrics.csv").open()))
    assert float(rows[-1]["hard_positives"]) == saved["n_missed"]


def test_an_interrupted_run_with_mining_resumes_bitwise(tiny_run, tmp_path, capsys):
    """Mining runs on the run's own schedule (every K epochs from its first): a run stopped after
    epoch 3 of 4 (its epoch_003.pt as last.pt) resumes with the set mined before epoch 3 and ends
    with the uninterrupted run's weights, bit for bit.  A resume with other --threads says so."""
    import shutil

    from trocarpose.cli import main

    _, data, _ = tiny_run
    ref = tmp_path / "ref"
    args = ["train", "detector", "--data", str(data), "--batch", "8", "--crop", "64", "--seed", "1",
            "--steps-per-epoch", "2", "--hard-negatives", "8", "--mine-threshold", "0.02", "--hard-fraction",
            "0.5", "--mine-every", "2", "--epochs", "4", "--threads", "1"]
    assert main(args + ["--out", str(ref), "--keep-every", "1"]) == 0
    assert json.loads((ref / "hard_negatives.json").read_text())["epoch"] == 2  # mined before epochs 1 and 3
    cut = tmp_path / "cut"
    shutil.copytree(ref, cut)
    shutil.copyfile(ref / "epoch_003.pt", cut / "last.pt")
    capsys.readouterr()
    assert main(args + ["--out", str(cut), "--keep-every", "1", "--resume"]) == 0
    assert "resuming with" not in capsys.readouterr().err
    a, b = (torch.load(d / "last.pt", weights_only=True)["model"] for d in (ref, cut))
    assert all(torch.equal(a[k], b[k]) for k in a)
    shutil.copyfile(ref / "epoch_003.pt", cut / "last.pt")
    assert main(args[:-1] + ["2", "--out", str(cut), "--resume"]) == 0  # --threads 2
    assert "--threads 2 (the run so far: 1): floating-point sums run in another order" in capsys.readouterr().err


def test_export_parity_and_detector_inference(tiny_run):
    from trocarpose.detect import Detector
    from trocarpose.detect.export import export_detector, parity_error
    from trocarpose.detect.network import CenterNetTiny, ExportWrapper

    root, data, run = tiny_run
    out = root / "models" / "detector.onnx"
    export_detector(run, out)
    cfg = json.loads(out.with_suffix(".json").read_text())
    assert cfg["kind"] == "detector" and cfg["stride"] == 4 and cfg["parity_max_abs_err"] <= 1e-4
    assert cfg["input_scale"] == 0.5 and "training" in cfg
    ck = torch.load(run / "best.pt", weights_only=True)
    net = CenterNetTiny()
    net.load_state_dict(ck["model"])
    x = torch.randn(1, 3, 96, 128)
    assert parity_error(ExportWrapper(net).eval(), out, [x]) <= 1e-4  # another input size: dynamic axes

    det = Detector.from_dir(out.parent)
    import cv2

    img = cv2.imread(str(next((data / "train" / "000000" / "rgb").iterdir())))
    dets = det.detect(img, threshold=0.0)  # threshold 0: every local maximum, to exercise the decoding
    assert len(dets) > 0
    for d in dets:
        assert d.bbox.shape == (4,) and 0.5 <= d.center_px[0] <= 159.5 and 0.5 <= d.center_px[1] <= 119.5
        assert 0.0 <= d.score <= 1.0
    assert det.detect(np.zeros((120, 160, 3), np.uint8), threshold=0.99) == []

    # a second pyramid level (close-ups searched at half the input scale) merges into one list
    export_detector(run, root / "models2" / "detector.onnx", threshold=0.0, pyramid=[(0.25, 8.0)])
    det2 = Detector.from_dir(root / "models2")
    assert [lv["scale"] for lv in det2.pyramid] == [0.5, 0.25] and det2.score_threshold == 0.0
    d2 = det2.detect(img)
    assert d2 and all(d2[i].score >= d2[i + 1].score for i in range(len(d2) - 1))

    # the test-time flip: the heat map of a mirrored image is the mirror of the image's (160 px at
    # scale 0.5 is a multiple of the input padding, so the cells line up exactly)
    export_detector(run, root / "models3" / "detector.onnx", flip=True)
    det3 = Detector.from_dir(root / "models3")
    assert det3.flip and json.loads((root / "models3" / "detector.json").read_text())["flip_tta"] is True
    assert not Detector.from_dir(root / "models3", flip=False).flip and not det.flip
    h, _, _ = det3.raw(img)
    hm, _, _ = det3.raw(np.ascontiguousarray(img[:, ::-1]))
    np.testing.assert_allclose(hm[0], h[0][:, ::-1], atol=1e-6)
    h0, _, _ = det.raw(img)
    h0m, _, _ = det.raw(np.ascontiguousarray(img[:, ::-1]))
    np.testing.assert_allclose(h[0], 0.5 * (h0[0] + h0m[0][:, ::-1]), atol=2e-3)  # the padding side differs


def test_export_with_calibration(tiny_run, capsys):
    from trocarpose.cli import main
    from trocarpose.detect import Detector
    from trocarpose.detect.export import export_detector

    root, data, run = tiny_run
    out = root / "models4" / "detector.onnx"
    export_detector(run, out, threshold=0.0, calibrate=data, calibrate_split="train", calibrate_min_pairs=3)
    cal = json.loads(out.with_suffix(".json").read_text())["calibration"]
    assert cal["n_pairs"] >= 3 and cal["split"] == "train" and len(cal["center_offset"]) == 2
    assert Detector.from_dir(out.parent).calibration == cal
    # the CLI: a missing calibration set is a one-line error, and so is --calibrate for a non-detector run
    assert main(["export", str(run), "--out", str(root / "m5" / "detector.onnx"), "--calibrate",
                 str(root / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    # a calibration split without a calibration set would be ignored: refused
    assert main(["export", str(run), "--out", str(root / "m5" / "detector.onnx"), "--calibrate-split", "train"]) == 2
    assert "give --calibrate DATASET too" in capsys.readouterr().err
    # a calibration that fails after the network is written leaves the folder's models as they were
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.parent.iterdir()}
    assert main(["export", str(run), "--out", str(out), "--calibrate", str(data), "--calibrate-split", "nosuch"]) == 2
    capsys.readouterr()
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.parent.iterdir()} == before  # not even rewritten
    # an output that is not .onnx would be overwritten by its own JSON config
    assert main(["export", str(run), "--out", str(root / "m8" / "detector.json")]) == 2
    assert "the output must be a .onnx file (e.g. MODELDIR/detector.onnx)" in capsys.readouterr().err
    (root / "pose_run").mkdir(exist_ok=True)
    (root / "pose_run" / "config.json").write_text('{"kind": "pose"}')
    assert main(["export", str(root / "pose_run"), "--out", str(root / "m6" / "pose.onnx"), "--calibrate", str(data)]) == 2
    assert "--calibrate apply to detector runs only" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(root / "m7" / "detector.onnx"), "--tta", "d4"]) == 2
    assert "--tta applies to pose runs only" in capsys.readouterr().err


def test_export_cli_errors(tmp_path, capsys):
    from trocarpose.cli import main

    assert main(["export", str(tmp_path / "none"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text('{"kind": "detector"}')
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "m.onnx")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    # its config.json side file would replace the run's own (its data and hold-out)
    assert main(["export", str(tmp_path / "run"), "--out", str(tmp_path / "run" / "config.onnx")]) == 2
    assert "its config.json would replace the run's own" in capsys.readouterr().err
    assert (tmp_path / "run" / "config.json").read_text() == '{"kind": "detector"}'


def test_inference_does_not_import_torch():
    code = ("import sys, numpy as np; from trocarpose.detect import Detector; "
            "from trocarpose.detect.detector import preprocess; from trocarpose.detect import predict; "
            "from trocarpose.evaluate import run, metrics, matching; "
            "preprocess(np.zeros((48, 64, 3), np.uint8), 0.5, 16, [0.5]*3, [0.25]*3); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("kind", ["detector", "pose", "verifier", None])
def test_training_and_export_without_torch_name_the_extra(tmp_path, kind):
    """A runtime install (no [train] extra): one line naming the extra, exit 2, no folder made."""
    run = tmp_path / "run"
    run.mkdir()
    if kind:
        (run / "config.json").write_text(json.dumps({"kind": kind}))
    (run / "best.pt").write_bytes(b"")
    argvs = [["export", str(run), "--out", str(tmp_path / "ex" / "m.onnx")]]
    if kind:
        argvs.append(["train", kind, "--data", str(tmp_path), "--out", str(tmp_path / "r2")]
                     + (["--detector", str(tmp_path)] if kind == "verifier" else []))
    for argv in argvs:
        code = ("import sys; sys.modules['torch'] = None; from trocarpose.cli import main; "
                f"sys.exit(main({argv!r}))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1, (argv, r.stderr)
        assert err[0].endswith("needs PyTorch: pip install 'trocarpose[train]'"), err
    assert not (tmp_path / "ex").exists()


def test_missing_model_dir_is_clear(tmp_path):
    from trocarpose.detect import Detector
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match="model file not found"):
        Detector.from_dir(tmp_path)


def test_preprocess_fast_path_equals_reference():
    from trocarpose.detect.detector import preprocess

    img = np.random.default_rng(0).integers(0, 256, (100, 130, 3), dtype=np.uint8)
    x, sx, sy = preprocess(img, 0.5, 16, [0.5, 0.4, 0.3], [0.25, 0.25, 0.25])
    y, _, _ = preprocess(img, 0.5, 16, [0.5, 0.4, 0.3], [0.25, 0.25, 0.2500001])  # numpy path
    assert x.shape == (1, 3, 64, 80) and (sx, sy) == (65 / 130, 50 / 100)
    np.testing.assert_allclose(x, y, atol=1e-4)
    assert np.all(x[:, :, 50:, :] == 0) and np.all(x[:, :, :, 65:] == 0)


def test_merge_detections_keeps_best_of_each_trocar():
    from trocarpose.detect.detector import merge_detections
    from trocarpose.types import Detection

    d = [Detection([90, 90, 20, 20], 0.6), Detection([92, 91, 18, 18], 0.9), Detection([10, 10, 16, 16], 0.5),
         Detection([40, 10, 16, 16], 0.4)]
    m = merge_detections(d)
    assert [q.score for q in m] == [0.9, 0.5, 0.4]


def test_training_focal_length_from_each_images_camera(tmp_path):
    """detector.json's train_focal_px (what rescales another camera's images) comes from the images'
    own K, in whatever form the dataset keeps it: a BOP-toolkit camera file (fx, fy, cx, cy), or
    none at the root at all (only scene_camera.json's cam_K), once silently no train_focal_px."""
    from test_detect_data import make_toy_bop

    from trocarpose.camera import Camera
    from trocarpose.detect.export import _training_focal_px

    root = make_toy_bop(tmp_path / "ds", n_images=3, seed=1)
    f = Camera.default(160, 120).fx
    assert _training_focal_px([root], "train") == pytest.approx(f)
    cam = json.loads((root / "camera.json").read_text())
    K = np.asarray(cam["K"])
    (root / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                                  "width": cam["width"], "height": cam["height"], "depth_scale": 1.0}))
    assert _training_focal_px([root], "train") == pytest.approx(f)
    (root / "camera.json").unlink()
    assert _training_focal_px([root], "train") == pytest.approx(f)
    assert _training_focal_px([tmp_path / "gone"], "train") is None


def test_a_copied_shipped_detector_keeps_its_training_focal_length(tmp_path):
    """A fine-tuning folder holds a copy of the shipped detector: known by its hash, it keeps the
    focal-length rescaling the shipped folder gets (a copy lost it: recall 0.975 -> 0.825 at 640x480)."""
    import shutil

    from trocarpose.detect import Detector
    from trocarpose.detect.detector import SHIPPED_TRAIN_FOCAL_PX
    from trocarpose.models import default_model_dir

    for f in ("detector.onnx", "detector.json"):
        shutil.copy(default_model_dir() / f, tmp_path / f)
    assert Detector.from_dir(tmp_path, verify=False).config["train_focal_px"] == SHIPPED_TRAIN_FOCAL_PX


def test_resuming_without_keep_every_is_a_change_said(tmp_path):
    from trocarpose.detect.train import _changed_settings

    old = {"detector": {"input_scale": 0.5}, "train": {"lr": 1e-3, "keep_every": 1}}
    new = {"detector": {"input_scale": 0.5}, "train": {"lr": 1e-3, "keep_every": 0}}
    assert any(c.startswith("--keep-every 0 (the run so far: 1)") for c in _changed_settings(json.dumps(old), new))


def test_training_asks_which_object_is_the_trocar(tmp_path, capsys):
    """Detector, verifier and pose training scored every object in scene_gt.json as a trocar (an
    instrument a user's data also labels would be learnt as one); like eval, they now ask which
    object is the trocar when there are several, and take the others as background."""
    import shutil

    from trocarpose.cli import main
    from trocarpose.detect.data import load_detection_samples
    from trocarpose.detect.verify import DEFAULTS as VERIFY_DEFAULTS
    from trocarpose.detect.verify_train import mine
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.data import build_cache, crop_ids

    data = make_toy_bop(tmp_path / "ds", n_images=6, seed=4)
    ds = tmp_path / "two"
    shutil.copytree(data, ds)
    scene = ds / "train" / "000000"
    gt = json.loads((scene / "scene_gt.json").read_text())
    info = json.loads((scene / "scene_gt_info.json").read_text())
    im = next(k for k in gt if gt[k])
    gt[im].append(dict(gt[im][0], obj_id=2))  # an instrument, labelled where the first trocar is
    info[im].append(dict(info[im][0]))
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    (scene / "scene_gt_info.json").write_text(json.dumps(info))
    for m in ("mask", "mask_visib"):  # (its masks: the first trocar's)
        shutil.copy(scene / m / f"{int(im):06d}_000000.png", scene / m / f"{int(im):06d}_{len(gt[im]) - 1:06d}.png")
    base = ["train", "detector", "--data", str(ds), "--epochs", "1", "--batch", "4", "--crop", "64",
            "--steps-per-epoch", "1"]
    assert main(base + ["--out", str(tmp_path / "r0")]) == 2
    assert "lists objects 1, 2: pass --obj-id with the trocar's (every other object would count as a trocar " \
           "to find)" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "r9"), "--obj-id", "9"]) == 2
    assert "--obj-id 9: no instance of it" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "r1"), "--obj-id", "1"]) == 0
    t = json.loads((tmp_path / "r1" / "config.json").read_text())["train"]
    plain = sum(len(s.boxes) for s in load_detection_samples(data, "train"))
    assert t["obj_id"] == 1 and t["n_train_instances"] + 0 <= plain  # (one image is held out)
    assert sum(len(s.boxes) for s in load_detection_samples(ds, "train", 1)) == plain
    assert sum(len(s.boxes) for s in load_detection_samples(ds, "train", 2)) == 1
    # the pose crops and the verifier's mining read the same choice
    with pytest.raises(TrocarposeError, match="pass --obj-id"):
        crop_ids(ds, "train")
    assert len(crop_ids(ds, "train", 0.0, 1)) == len(crop_ids(data, "train", 0.0))
    assert len(crop_ids(ds, "train", 0.0, 2)) == 1
    c1, c2 = build_cache(ds, "train", tmp_path / "cache", 0.0, False, 1), build_cache(ds, "train", tmp_path / "cache", 0.0, False, 2)
    assert c1 != c2 and len(np.load(c2)["img"]) == 1
    with pytest.raises(TrocarposeError, match="pass --obj-id"):
        mine([str(ds)], "train", None, dict(VERIFY_DEFAULTS, candidate_threshold=0.1), progress=False)
    # a models_info.json of the trocar alone: the other object, left out, needs no entry (read
    # unfiltered first, it was "unknown obj_id 2")
    (ds / "models").mkdir(exist_ok=True)
    (ds / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 2.43}}))
    assert sum(len(s.boxes) for s in load_detection_samples(ds, "train", 1)) == plain


def test_resume_rule_units():
    """settle_resumed keeps a left-out option, follows a typed one, ties --val-split to the --val
    it belongs to; a mining option an older run did not record is no change."""
    import argparse
    import io
    from contextlib import redirect_stderr

    from trocarpose.cli.resume import left_out, settle_resumed
    from trocarpose.detect.train import _changed_settings

    opts = (("lr", "--lr"), ("val", "--val"), ("val_split", "--val-split"))
    rec = {"lr": 1e-3, "val": ["/a", "/b"], "val_split": "test"}
    for typed_val, want in ((None, (["/a", "/b"], "test")), (["/c"], (["/c"], "val")),
                            (["/a", "/b"], (["/a", "/b"], "test"))):  # (the same --val typed again)
        a = argparse.Namespace(lr=left_out(2e-3), val=typed_val, val_split=left_out("val"))
        err = io.StringIO()
        with redirect_stderr(err):
            kept = settle_resumed(a, rec, opts, "train x", tied={"val_split": "val"})
        assert (a.val, a.val_split) == want and a.lr == 1e-3 and type(a.val_split) is str
        assert ("--val /a --val /b" in err.getvalue()) == (typed_val is None) and "lr" in kept
    # a kept folder that has moved is named as the run's own; so is a library caller's short Namespace
    from trocarpose.cli.resume import check_kept
    from trocarpose.detect.verify_train import _session
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match=r"--detector /nowhere: folder not found \(the run's own"):
        check_kept(argparse.Namespace(detector="/nowhere", val=None, device="cpu"), {"detector"})
    assert _session(argparse.Namespace(val=None, detector=None))["obj_id"] is None
    old = {"train": {"hard_negatives": {"images": 5, "every": 4, "fraction": 0.2, "threshold": 0.15}}}
    new = {"detector": {}, "train": {"hard_negatives": dict(old["train"]["hard_negatives"], positive_fraction=0.0,
                                                            positive_threshold=0.5)}}
    assert _changed_settings(json.dumps(old), new) == []
