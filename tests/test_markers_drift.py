"""Clock drift between the camera and the EM tracker: simulated (`markers simulate
--clock-drift-ppm`) and estimated (`markers evaluate --em`)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from trocarpose.errors import TrocarposeError
from trocarpose.markers.signals import TimeSeries, read_timeseries


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_simulate_without_drift_writes_the_files_it_wrote_before(tmp_path):
    """The option's default leaves every file byte-identical (hashes from the simulator before
    it had the option; the EM stream and transform come from numpy alone, not from rendering)."""
    from trocarpose.markers.simulate import SimConfig, simulate

    simulate(tmp_path, SimConfig(frames=6, width=160, height=120, seed=3), progress=False)
    assert _sha(tmp_path / "em_tracker.csv") == "4442fdcb00eac975edbf9ec224e481fd6e2be67aa1b35be06311c960bae5b800"
    assert _sha(tmp_path / "T_tracker_from_camera.json") == \
        "cdd75af8a0ffb675788b7f760eeb3e24f9f58130ee33182ad8c87008ab609844"
    assert _sha(tmp_path / "ground_truth.csv") == "2764324768408fd030f3d274bf86cf160cb56bef0b1fa910e5f491ef4d0a2445"
    assert "clock_drift_ppm" not in json.loads((tmp_path / "T_tracker_from_camera.json").read_text())


def test_simulated_drift_runs_the_em_clock_fast_by_the_ppm_given(tmp_path):
    """t_em = (1 + d) t_cam + offset: the EM rows sit on the camera-frame truth at the camera time
    (t_em - offset) / (1 + d), and 1/rate apart on the EM's own clock; 5 % makes the model's
    direction plain (ignoring it puts rows 0.27 mm off the truth within a second)."""
    from trocarpose.markers.simulate import SimConfig, simulate

    d = 0.05
    a, b = tmp_path / "a", tmp_path / "b"
    simulate(a, SimConfig(frames=30, width=160, height=120, seed=4, em_noise_rms_mm=0.0), progress=False)
    info = simulate(b, SimConfig(frames=30, width=160, height=120, seed=4, em_noise_rms_mm=0.0,
                                 clock_drift_ppm=d * 1e6), progress=False)
    assert info["em_clock_drift_ppm"] == 5e4
    truth = json.loads((b / "T_tracker_from_camera.json").read_text())
    assert truth["clock_drift_ppm"] == 5e4 and truth["clock_offset_s"] == info["em_clock_offset_s"]
    # the camera side of the recording does not change with the tracker's clock
    for name in ("ground_truth.csv", "fiducials_camera.csv", "fiducials_tracker.csv", "frames/timestamps.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    em = read_timeseries(b / "em_tracker.csv")
    np.testing.assert_allclose(np.diff(em.t), 1 / 40, atol=2e-6)
    gt = read_timeseries(b / "ground_truth.csv")
    T = np.asarray(truth["T"])
    cam_mm = (em.xyz - T[:3, 3]) @ T[:3, :3]  # back into the camera frame

    def off_truth(t_cam):
        ok = (t_cam >= gt.t[0]) & (t_cam <= gt.t[-1]) & np.all(np.isfinite(cam_mm), axis=1)
        ref = np.column_stack([np.interp(t_cam[ok], gt.t, gt.xyz[:, k]) for k in range(3)])
        return np.linalg.norm(cam_mm[ok] - ref, axis=1).max()

    assert off_truth((em.t - truth["clock_offset_s"]) / (1 + d)) < 0.05
    assert off_truth(em.t - truth["clock_offset_s"]) > 0.2


def test_simulate_refuses_a_drift_beyond_any_clock(tmp_path, capsys):
    from trocarpose.cli import main

    assert main(["markers", "simulate", "--out", str(tmp_path), "--clock-drift-ppm", "2e6", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "argument --clock-drift-ppm: must be a number in [-100000, 100000]" in err.splitlines()[-1], err
    from trocarpose.markers.simulate import SimConfig, simulate

    with pytest.raises(TrocarposeError, match="--clock-drift-ppm"):
        simulate(tmp_path, SimConfig(frames=2, width=160, height=120, clock_drift_ppm=float("nan")), progress=False)
