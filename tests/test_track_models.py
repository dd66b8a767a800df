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
