"""``trocarpose predict``: JSON layout, per-image errors, and one-line errors for bad input."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_detect_data import make_toy_bop  # noqa: E402

from trocarpose.camera import Camera, save_camera  # noqa: E402
from trocarpose.cli import main  # noqa: E402


def untrained_models(folder: Path, seed: int = 0) -> Path:
    """detector.onnx + detector.json from a randomly initialised network (decoding is what is tested)."""
    torch = pytest.importorskip("torch")
    from trocarpose.detect.detector import DEFAULT_CONFIG
    from trocarpose.detect.network import CenterNetTiny, ExportWrapper

    torch.manual_seed(seed)
    net = CenterNetTiny().eval()
    folder.mkdir(parents=True, exist_ok=True)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(ExportWrapper(net), torch.zeros(1, 3, 64, 64), str(folder / "detector.onnx"),
                          dynamo=False, input_names=["image"], output_names=["out"], opset_version=17,
                          dynamic_axes={"image": {0: "b", 2: "h", 3: "w"}, "out": {0: "b", 2: "h", 3: "w"}})
    (folder / "detector.json").write_text(json.dumps({**DEFAULT_CONFIG, "score_threshold": 0.0}))
    return folder


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("pred")
    data = make_toy_bop(root / "ds", n_images=4, seed=7, split="test")
    models = untrained_models(root / "models")
    cam = root / "cam.json"
    save_camera(Camera.default(160, 120), cam)
    images = sorted((data / "test" / "000000" / "rgb").iterdir())
    return root, models, cam, images


def test_predict_writes_one_entry_per_image(setup):
    root, models, cam, images = setup
    out = root / "pred.json"
    rc = main(["predict", *map(str, images), "--camera", str(cam), "--out", str(out), "--models", str(models),
               "--detect-only"])
    assert rc == 0
    pred = json.loads(out.read_text())
    assert [p["image"] for p in pred] == [str(p) for p in images]
    trocars = [t for p in pred for t in p["trocars"]]
    assert trocars  # threshold 0: the untrained net yields local maxima
    for t in trocars:
        assert set(t) == {"bbox", "center_px", "score", "position_mm", "axis", "axis_uncertainty_deg",
                          "position_uncertainty_mm", "visible_fraction"}
        assert len(t["bbox"]) == 4 and len(t["center_px"]) == 2 and t["position_mm"] is None
        assert t["position_uncertainty_mm"] is None and t["visible_fraction"] is None


def test_an_interrupted_predict_keeps_the_images_done(setup, monkeypatch, capsys):
    """Ctrl-C during the third image: the JSON holds the first two, and the exit code is 130."""
    from ctrl_c import ctrl_c_on_call
    from trocarpose.detect import predict as pr

    root, models, cam, images = setup
    monkeypatch.setattr(pr, "_predict_one", ctrl_c_on_call(pr._predict_one, 3))
    out = root / "pred_int.json"
    rc = main(["predict", *map(str, images), "--camera", str(cam), "--out", str(out), "--models", str(models),
               "--detect-only"])
    assert rc == 130 and [p["image"] for p in json.loads(out.read_text())] == [str(p) for p in images[:2]]
    assert f"interrupted after 2 of {len(images)} images; the output holds those" in capsys.readouterr().err


@pytest.mark.parametrize("n_done", [2, 0])
def test_a_terminated_predict_says_so_and_exits_143(setup, monkeypatch, capsys, n_done):
    """SIGTERM (systemd, `kill`) keeps the images done as Ctrl-C does, but is named as what it was."""
    from ctrl_c import sigterm_on_call
    from trocarpose.detect import predict as pr

    root, models, cam, images = setup
    monkeypatch.setattr(pr, "_predict_one", sigterm_on_call(pr._predict_one, n_done + 1))
    out = root / f"pred_term{n_done}.json"
    rc = main(["predict", *map(str, images), "--camera", str(cam), "--out", str(out), "--models", str(models),
               "--detect-only"])
    err = capsys.readouterr().err
    assert rc == 143 and "interrupted" not in err
    if n_done:
        assert len(json.loads(out.read_text())) == n_done
        assert f"terminated after {n_done} of {len(images)} images; the output holds those" in err
    else:  # nothing done: nothing written, and the one line every command gives
        assert not out.exists() and err.strip().splitlines()[-1] == "trocarpose predict: terminated"


def test_predict_folder_argument(setup):
    root, models, cam, images = setup
    out = root / "pred_dir.json"
    assert main(["predict", str(images[0].parent), "--camera", str(cam), "--out", str(out), "--models", str(models),
                 "--detect-only"]) == 0
    assert len(json.loads(out.read_text())) == len(images)


def test_wrong_image_size_is_one_line_error_naming_both_sizes(setup, tmp_path, capsys):
    _, models, cam, _ = setup
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.zeros((480, 640, 3), np.uint8))
    out = tmp_path / "p.json"
    rc = main(["predict", str(big), "--camera", str(cam), "--out", str(out), "--models", str(models), "--detect-only"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not out.exists()
    assert len([e for e in err if "error" in e]) == 1
    assert "640x480" in err[-1] and "160x120" in err[-1] and "Traceback" not in "\n".join(err)


def test_unreadable_image_gets_an_error_entry_and_others_survive(setup, tmp_path, capsys):
    _, models, cam, images = setup
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    out = tmp_path / "p.json"
    rc = main(["predict", str(images[0]), str(bad), str(tmp_path / "missing.png"), "--camera", str(cam),
               "--out", str(out), "--models", str(models), "--detect-only"])
    assert rc == 1
    pred = json.loads(out.read_text())
    assert "error" not in pred[0] and "cannot read image" in pred[1]["error"] and "not found" in pred[2]["error"]
    assert "bad.jpg" in capsys.readouterr().err


def test_missing_camera_or_models_are_one_line_errors(setup, tmp_path, capsys):
    _, models, cam, images = setup
    assert main(["predict", str(images[0]), "--camera", str(tmp_path / "nocam.json"), "--out", str(tmp_path / "p.json"),
                 "--models", str(models)]) == 2
    assert "camera file not found" in capsys.readouterr().err
    assert main(["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
                 "--models", str(tmp_path)]) == 2
    assert "model file not found" in capsys.readouterr().err
    # a folder with the network a user trained alone (a fine-tuned pose model) says what to copy
    own = tmp_path / "own"
    own.mkdir()
    (own / "pose.onnx").write_bytes(b"")
    assert main(["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
                 "--models", str(own)]) == 2
    assert "to use the shipped detector with yours, copy detector.json, detector.onnx from" in capsys.readouterr().err
    # but never the shipped files of a network that is there: its .json belongs to its own export
    (own / "detector.onnx").write_bytes(b"")
    assert main(["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
                 "--models", str(own)]) == 2
    err = capsys.readouterr().err
    assert "detector.json: detector config (written by `trocarpose export`) not found" in err and "shipped" not in err


def test_a_model_that_takes_rgb_pixels_is_refused(setup, tmp_path, capsys):
    """Every reader hands the networks BGR pixels: a config that says its network wants RGB is an
    error naming the file, not a detector that sees red for blue."""
    import shutil

    _, models, cam, images = setup
    rgb = tmp_path / "rgb_models"
    shutil.copytree(models, rgb)
    cfg = json.loads((rgb / "detector.json").read_text())
    (rgb / "detector.json").write_text(json.dumps({**cfg, "channel_order": "RGB"}))
    assert main(["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
                 "--models", str(rgb), "--detect-only"]) == 2
    assert "detector.json: channel_order 'RGB' is not supported" in capsys.readouterr().err


def test_detector_rejects_non_images(setup):
    from trocarpose.detect import Detector
    from trocarpose.errors import TrocarposeError

    det = Detector.from_dir(setup[1])
    with pytest.raises(TrocarposeError, match="expected an HxWx3"):
        det.detect(np.zeros((10,), np.uint8))
    assert isinstance(det.detect(np.zeros((120, 160), np.uint8)), list)  # grey is accepted


def test_predict_out_under_a_file_and_a_truncated_image(setup, tmp_path, capsys):
    root, models, cam, images = setup
    (tmp_path / "x.png").write_bytes(b"a file")
    rc = main(["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "x.png" / "p.json"),
               "--models", str(models), "--detect-only"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "x.png is a file" in err[0], err
    cut = tmp_path / "cut.jpg"
    data = cv2.imencode(".jpg", cv2.imread(str(images[0])))[1].tobytes()
    cut.write_bytes(data[: len(data) // 2])
    rc = main(["predict", str(images[0]), str(cut), "--camera", str(cam), "--out", str(tmp_path / "p.json"),
               "--models", str(models), "--detect-only"])
    pred = json.loads((tmp_path / "p.json").read_text())
    assert rc == 1 and "truncated JPEG" in pred[1]["error"] and pred[1]["trocars"] == [] and "error" not in pred[0]


def test_predict_to_stdout(setup, capsys):
    root, models, cam, images = setup
    rc = main(["predict", str(images[0]), "--camera", str(cam), "--out", "-", "--models", str(models), "--detect-only"])
    captured = capsys.readouterr()
    pred = json.loads(captured.out)  # stdout holds the JSON alone; progress and the summary go to stderr
    assert rc == 0 and [p["image"] for p in pred] == [str(images[0])] and "wrote stdout" in captured.err
    assert not Path("-").exists()


def test_predict_overlay_detect_only_writes_one_png_per_image(setup, tmp_path):
    root, models, cam, images = setup
    twin = tmp_path / "other"  # same file name from another folder: its overlay must not overwrite the first
    twin.mkdir()
    (twin / images[0].name).write_bytes(images[0].read_bytes())
    ov = tmp_path / "ov"
    rc = main(["predict", str(images[0]), str(twin / images[0].name), str(images[1]), "--camera", str(cam),
               "--out", str(tmp_path / "p.json"), "--models", str(models), "--detect-only", "--overlay", str(ov)])
    assert rc == 0
    stem0, stem1 = images[0].stem, images[1].stem
    assert sorted(p.name for p in ov.iterdir()) == sorted([f"{stem0}.png", f"{stem0}_2.png", f"{stem1}.png"])
    drawn = cv2.imread(str(ov / f"{stem0}.png"))
    src = cv2.imread(str(images[0]))
    assert drawn.shape == src.shape and np.any(drawn != src)  # boxes and labels were drawn


def test_predict_option_conflicts_are_one_line_errors(setup, tmp_path, capsys):
    _, models, cam, images = setup
    base = ["predict", str(images[0]), "--camera", str(cam), "--models", str(models)]
    for extra, words in ((["--out", "-", "--refine", "--no-refine"], "exclude each other"),
                         (["--out", "-", "--detect-only", "--tta", "d4"], "--detect-only runs no pose"),
                         (["--out", "-", "--recrop", "--no-recrop"], "exclude each other"),
                         (["--out", "-", "--detect-only", "--no-recrop"], "--detect-only runs no pose"),
                         (["--out", str(tmp_path / "p.json"), "--overlay", str(tmp_path / "p.json")], "is also --out's path"),
                         (["--out", str(images[0])], "is also the input IMAGES")):
        rc = main(base + extra)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and words in err[0], (extra, err)
    (tmp_path / "f").write_text("x")
    rc = main(base + ["--out", str(tmp_path / "q.json"), "--detect-only", "--overlay", str(tmp_path / "f")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not a folder" in err[0], err


def test_predict_overlay_with_the_shipped_models_draws_the_pose(tmp_path):
    """The shipped pair on one rendered frame: the overlay shows each trocar's model in its colour."""
    from trocarpose.track.demo import render_sequence
    from trocarpose.track.overlay import id_color
    from trocarpose.track.scene import SceneConfig

    _, camera = render_sequence(SceneConfig(frames=1, trocars=2, seed=3), tmp_path / "seq", "jpg", quiet=True)
    frame = next((tmp_path / "seq" / "frames").glob("*.jpg"))
    out, ov = tmp_path / "p.json", tmp_path / "ov"
    assert main(["predict", str(frame), "--camera", str(tmp_path / "seq" / "camera.json"), "--out", str(out),
                 "--overlay", str(ov), "--tta", "none"]) == 0
    trocars = json.loads(out.read_text())[0]["trocars"]
    assert trocars and all(t["position_mm"] is not None for t in trocars)
    img = cv2.imread(str(ov / f"{frame.stem}.png")).astype(int)
    src = cv2.imread(str(frame)).astype(int)
    for k, t in enumerate(trocars):
        x, y, w, h = (int(round(v)) for v in t["bbox"])
        patch, before = img[y:y + h, x:x + w], src[y:y + h, x:x + w]
        # The blended model pulls the box's pixels towards the id colour.
        col = np.array(id_color(k + 1))
        assert np.abs(patch - col).sum(axis=2).mean() < np.abs(before - col).sum(axis=2).mean(), k


def test_outlined_text_outline_hugs_the_text():
    """The outline must sit within 1 px of the glyphs along the whole line (a thicker stroke drifts)."""
    from trocarpose.track.overlay import outlined_text

    text = "frame 000123.jpg  trocars 3  41.2 ms (det 30.1, pose 11.0)"
    thin = np.zeros((40, 700, 3), np.uint8)
    cv2.putText(thin, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    both = np.full((40, 700, 3), 128, np.uint8)
    outlined_text(both, text, (10, 24), 0.6, (255, 255, 255))
    cols_thin = np.nonzero(thin.any(axis=(0, 2)))[0]
    cols_both = np.nonzero((both != 128).any(axis=(0, 2)))[0]
    assert cols_both.min() >= cols_thin.min() - 1 and cols_both.max() <= cols_thin.max() + 1


def test_insets_move_left_when_a_trocar_lies_under_the_right_column():
    from types import SimpleNamespace

    from trocarpose.camera import Camera
    from trocarpose.track.overlay import Overlay

    cam = Camera.default()
    ov = Overlay(cam, use_renderer=False)
    pos = cam.unproject(np.array([[1200.0, 100.0]]), 150.0)[0]
    t = SimpleNamespace(track_id=1, position_mm=pos, axis=np.array([0.0, 0.0, -1.0]), bbox=np.array([1190.0, 90, 20, 20]),
                        status="tracked", score=0.9)
    img = np.full((cam.height, cam.width, 3), 90, np.uint8)
    out = ov.draw(img, [t])
    side = ov.inset_px * ov.inset_zoom
    right = out[8:8 + side, cam.width - 8 - side:cam.width - 8]
    left = out[8 + 30:8 + side, 8:8 + side]  # below the header line
    assert (left != 90).any() and (out[90:110, 1190:1210] != 90).any()  # inset on the left, box still drawn
    assert (right[130 - 8:] == 90).all()  # below the trocar and its label the right column is the frame


def test_no_progress_keeps_the_bars_off_for_that_command_only(setup, tmp_path, capsys):
    """--no-progress (predict, eval, train, export): no bar redraws in a batch job's log; the
    next command, or a library call after it, draws its bars again."""
    from trocarpose.errors import no_progress

    _, models, cam, images = setup
    argv = ["predict", str(images[0]), "--camera", str(cam), "--out", str(tmp_path / "p.json"), "--models", str(models),
            "--detect-only"]
    assert main(argv + ["--no-progress"]) == 0
    assert "100%|" not in capsys.readouterr().err and not no_progress()
    assert main(argv) == 0
    assert "100%|" in capsys.readouterr().err
