"""The tracker with the shipped models on a short rendered sequence, and `trocarpose track` /
`trocarpose bench --json` through trocarpose.cli.main (these need src/trocarpose/models/*.onnx)."""

import json

import numpy as np
import pytest

from trocarpose.cli import main
from trocarpose.track.demo import render_sequence
from trocarpose.track.evaluation import evaluate_tracks, load_jsonl
from trocarpose.track.scene import SceneConfig


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    d = tmp_path_factory.mktemp("seq")
    cfg = SceneConfig(frames=30, trocars=2, seed=3)
    spec, camera = render_sequence(cfg, d, "jpg", quiet=True)
    return d, spec


def test_track_cli_keeps_ids_and_survives_bad_frames(sequence, tmp_path, capsys):
    d, spec = sequence
    frames = sorted((d / "frames").glob("*.jpg"))
    bad = tmp_path / "frames"
    bad.mkdir()
    for i, f in enumerate(frames):
        (bad / f.name).write_bytes(f.read_bytes() if i != 12 else b"\xff\xd8 broken")
    out = tmp_path / "poses.jsonl"
    rc = main(["track", str(bad), "--camera", str(d / "camera.json"), "--out", str(out), "--quiet"])
    assert rc == 0
    lines = load_jsonl(out)
    assert len(lines) == 30 and "error" in lines[12] and "error" not in lines[13]
    for x in lines:
        assert set(x) >= {"frame", "timestamp_s", "trocars", "ms"}
        for t in x["trocars"]:
            assert set(t) >= {"track_id", "status", "score", "bbox", "position_mm", "axis", "axis_uncertainty_deg"}
            assert t["status"] in ("new", "tracked", "predicted")
    rep = evaluate_tracks(lines, load_jsonl(d / "ground_truth.jsonl"))
    assert rep["id_switches"] == 0
    assert all(r["coverage"] > 0.8 for r in rep["trocars"].values()), rep["trocars"]
    # Accuracy is measured by `trocarpose demo` / `trocarpose eval`, not by unit tests; here only
    # that every reported pose is well-formed.
    for x in lines:
        for t in x["trocars"]:
            assert abs(np.linalg.norm(t["axis"]) - 1.0) < 1e-6 and np.all(np.isfinite(t["position_mm"]))


def test_bench_json_stdout_is_only_json(capsys):
    rc = main(["bench", "--frames", "12", "--pool", "4", "--warmup", "2", "--json"])
    assert rc == 0
    out = capsys.readouterr().out
    d = json.loads(out)
    assert set(d) == {"fps", "ms_median", "ms_p99", "stages"}
    assert set(d["stages"]) == {"decode", "detect", "pose", "track", "total"}


def test_a_track_whose_axis_the_image_contradicts_is_read_again_without_it(sequence):
    """A track holding another trocar's axis (as after an id taken over at the border): the kNN
    search around it would return an axis near the wrong one at a small uncertainty; the whole
    codebook matches the crop clearly better, so the crop is read again without the prior."""
    import cv2

    from trocarpose.camera import load_camera
    from trocarpose.track import Tracker

    d, _ = sequence
    frames = sorted((d / "frames").glob("*.jpg"))
    gt = load_jsonl(d / "ground_truth.jsonl")
    tracker = Tracker(load_camera(d / "camera.json"))
    for i in range(10):
        tracker.update(cv2.imread(str(frames[i])), i / 30.0)
    tracks = [t for t in tracker.sort.tracks if t.confirmed]
    assert len(tracks) == 2
    for t, other in zip(tracks, tracks[::-1]):  # each holds its neighbour's axis (about 70° away)
        t.payload.update(axis=other.payload["axis"].copy(), need_full=False, since_full=0)
    out = tracker.update(cv2.imread(str(frames[10])), 10 / 30.0)
    for t in out:  # (each trocar's truth: the one nearest its position)
        g = min(gt[10]["trocars"], key=lambda g: np.linalg.norm(np.array(g["position_mm"]) - t.position_mm))
        err = np.degrees(np.arccos(np.clip(t.axis @ np.array(g["axis"]), -1, 1)))
        assert err < 10.0, (t.track_id, err, t.extras)
    # (a prior's flipped reading may lie near the truth: then the restricted search finds it too)
    assert "prior contradicted" in [t.extras.get("full_search") for t in out]


def test_a_reader_that_closes_stdout_stops_the_stream_quietly(sequence):
    """`track ... --out - | head -1`: the reader has its line; status 0 and no error or traceback."""
    import subprocess
    import sys

    d, _ = sequence
    cmd = (f"'{sys.executable}' -m trocarpose track '{d / 'frames'}' --camera '{d / 'camera.json'}' --out - "
           "| head -1; exit ${PIPESTATUS[0]}")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frame"] == 0
    assert "error:" not in r.stderr and "Traceback" not in r.stderr and "Exception ignored" not in r.stderr
    assert "until the reader closed stdout after" in r.stderr
