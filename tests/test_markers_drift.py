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


def _motion(t):
    """A hand's pivoting (mm): a few incommensurate periods, 10-30 mm/s."""
    return np.stack([8 * np.sin(2 * np.pi * t / 5.1) + 3 * np.sin(2 * np.pi * t / 1.7 + 1),
                     6 * np.sin(2 * np.pi * t / 7.3 + 2) + 2 * np.sin(2 * np.pi * t / 2.3),
                     30 + 4 * np.sin(2 * np.pi * t / 3.1 + 0.5)], -1)


def _streams(ppm, duration_s, seed=1, offset_s=3.21, still_after_s=None):
    """A 30-Hz camera and a 40-Hz tracker of one motion, the tracker's clock t_em = (1 + d) t_cam + offset."""
    rng = np.random.default_rng(seed)
    ta, tb = np.arange(0, duration_s, 1 / 30), np.arange(-1, duration_s + 1, 1 / 40)  # both on the camera's clock
    pa, pb = _motion(ta), _motion(tb)
    if still_after_s is not None:
        pa = _motion(np.minimum(ta, still_after_s))
        pb = _motion(np.minimum(tb, still_after_s))
    a = TimeSeries(ta, pa + rng.normal(0, 0.1, pa.shape))
    b = TimeSeries((1 + ppm * 1e-6) * tb + offset_s, pb + rng.normal(0, 0.28, pb.shape))
    return a, b


def test_a_200_ppm_drift_over_3_minutes_is_recovered_and_its_error_removed():
    """36 ms over 3 minutes: offset only, the ends are 18 ms off and the RMSE grows (0.362 mm
    against 0.335); the drift comes back within 20 ppm and the RMSE to that of the same streams
    without drift."""
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(200, 180)
    rep, _ = evaluate_em(a, b, np.eye(4))
    assert abs(rep["clock_drift_ppm"] - 200) < 20 and 0 < rep["clock_drift_sigma_ppm"] < 20
    assert abs(rep["clock_offset_s"] - 3.21) < 0.003 and rep["clock_reference_s"] == 0.0
    assert rep["clock_drift_windows"][0] >= 10 and rep["clock_drift_note"] is None
    assert not any("clock" in w for w in rep["warnings"]), rep["warnings"]
    fixed, _ = evaluate_em(a, b, np.eye(4), drift=False)
    assert fixed["clock_drift_ppm"] is None and fixed["clock_drift_note"] == "--no-drift" and fixed["warnings"] == []
    assert fixed["clock_offset_s"] == rep["clock_offset_constant_s"]
    clean, _ = evaluate_em(*_streams(0, 180), np.eye(4), drift=False)
    e, e_fixed, e_clean = (r["euclidean"]["rmse"] for r in (rep, fixed, clean))
    assert e_fixed > 1.05 * e_clean and abs(e - e_clean) < 0.01 * e_clean, (e, e_fixed, e_clean)


def test_no_drift_is_found_as_none_and_leaves_the_errors_as_they_were():
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(0, 180, seed=2)
    rep, _ = evaluate_em(a, b, np.eye(4))
    fixed, _ = evaluate_em(a, b, np.eye(4), drift=False)
    assert abs(rep["clock_drift_ppm"]) < 20 and abs(rep["clock_drift_ppm"]) < 3 * rep["clock_drift_sigma_ppm"]
    assert abs(rep["euclidean"]["rmse"] - fixed["euclidean"]["rmse"]) < 0.005 * fixed["euclidean"]["rmse"]
    assert abs(rep["clock_offset_s"] - 3.21) < 0.003


def test_a_recording_too_short_to_tell_falls_back_to_the_offset_quietly():
    """40 s: the figures are those of the constant offset, to the last digit, and the report says
    why; no warning (200 ppm over 60 s is 12 ms: the README's 10-s quick start is not warned of)."""
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(200, 40)
    rep, _ = evaluate_em(a, b, np.eye(4))
    fixed, _ = evaluate_em(a, b, np.eye(4), drift=False)
    assert rep["clock_drift_ppm"] is None and rep["clock_drift_sigma_ppm"] is None
    assert rep["clock_drift_note"] == "the streams share 40 s, under the 60 s it needs"
    assert not any("clock drift" in x for x in rep["warnings"]), rep["warnings"]
    for k in ("x", "y", "z", "euclidean", "n", "within_1p4mm", "clock_offset_s"):
        assert rep[k] == fixed[k], k


def test_a_recording_lying_still_falls_back_to_the_offset_with_a_warning():
    """90 s of which the last 70 s hold still: the offset is found on the first 20, but most
    windows have no motion to time, and no drift is made up from the few that do."""
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(200, 90, still_after_s=20.0)
    rep, _ = evaluate_em(a, b, np.eye(4))
    assert rep["clock_drift_ppm"] is None and "windows move enough to time" in rep["clock_drift_note"]
    assert any(w.startswith("clock drift not estimated (only ") for w in rep["warnings"]), rep["warnings"]
    # wholly still (the published static trial): no window moves, so no timing error to warn of
    from trocarpose.markers.signals import estimate_clock_drift

    c, d = _streams(200, 90, still_after_s=0.0)
    assert estimate_clock_drift(c, d, 3.21)["why"] == "still"
    assert estimate_clock_drift(a, b, 3.21)["why"] == "few"


def test_a_drift_beyond_any_crystal_is_applied_and_warned_of():
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(1500, 120)
    rep, _ = evaluate_em(a, b, np.eye(4))
    assert abs(rep["clock_drift_ppm"] - 1500) < 30
    w = [x for x in rep["warnings"] if "ppm against the camera's" in x]
    assert len(w) == 1 and "more than the 500 ppm" in w[0] and "--no-drift" in w[0], rep["warnings"]


def test_a_given_offset_is_kept_constant():
    from trocarpose.markers.evaluate import evaluate_em

    a, b = _streams(200, 90)
    rep, _ = evaluate_em(a, b, np.eye(4), offset_s=3.21)
    assert rep["clock_offset_s"] == 3.21 and rep["clock_drift_ppm"] is None
    assert rep["clock_drift_note"] == "--offset given" and rep["warnings"] == []


def test_clock_line_fit_drops_a_window_matched_at_a_wrong_lag():
    from trocarpose.markers.signals import fit_clock_line, to_clock_of_a

    rng = np.random.default_rng(0)
    t = np.arange(5.0, 180, 10)
    off = 2.0 + 300e-6 * (t - 1.0) + rng.normal(0, 1e-3, len(t))
    off[4] += 0.35  # a window that matched a quasi-period away
    d, c, sigma, used = fit_clock_line(t, off, reference_s=1.0)
    assert not used[4] and used.sum() == len(t) - 1
    keep = np.arange(len(t)) != 4  # the line through the others, and its textbook standard error
    (d0, c0), res, *_ = np.polyfit(t[keep] - 1.0, off[keep], 1, full=True)
    assert abs(d - d0) < 1e-12 and abs(c - c0) < 1e-12 and abs(d - 300e-6) < 3 * sigma
    sxx = np.sum((t[keep] - t[keep].mean()) ** 2)
    assert abs(sigma - np.sqrt(res[0] / (keep.sum() - 2) / sxx)) < 1e-12
    # the model, both ways: b's clock at a's time t is t + c + d (t - ref)
    ta = np.array([1.0, 50.0, 1000.0])
    np.testing.assert_allclose(to_clock_of_a(ta + c + d * (ta - 1.0), c, d, 1.0), ta, atol=1e-12)
    assert np.array_equal(to_clock_of_a(ta, 2.0), ta - 2.0)


def test_evaluate_cli_prints_and_writes_the_drift(tmp_path, capsys):
    from trocarpose.cli import main
    from trocarpose.markers.signals import write_timeseries

    a, b = _streams(200, 120)
    write_timeseries(a, tmp_path / "est.csv")
    write_timeseries(b, tmp_path / "em.csv")
    (tmp_path / "T.json").write_text(json.dumps({"T": np.eye(4).tolist()}))
    args = ["markers", "evaluate", "--estimate", str(tmp_path / "est.csv"), "--em", str(tmp_path / "em.csv"),
            "--transform", str(tmp_path / "T.json"), "--no-plot"]
    assert main(args + ["--out", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    line = [x for x in out.splitlines() if x.startswith("clock: ")]
    assert len(line) == 1 and "at camera time 0.000 s, drift +" in line[0] and " ppm (from " in line[0], out
    r = json.loads((tmp_path / "r.json").read_text())
    assert abs(r["clock_drift_ppm"] - 200) < 25
    for k in ("clock_drift_sigma_ppm", "clock_drift_windows", "clock_drift_note", "clock_reference_s",
              "clock_offset_constant_s", "clock_offset_s", "sync_correlation"):
        assert k in r, k
    assert main(args + ["--no-drift", "--out", str(tmp_path / "r0.json")]) == 0
    cap = capsys.readouterr()
    assert "clock: EM = camera + " in cap.out and "(constant; drift not estimated: --no-drift)" in cap.out
    assert "warning" not in cap.err, cap.err
    r0 = json.loads((tmp_path / "r0.json").read_text())
    assert r0["clock_drift_ppm"] is None and r0["euclidean"]["rmse"] > r["euclidean"]["rmse"]


def test_a_camera_stamped_in_epoch_time_gives_the_same_drift():
    """Offsets of -1.7e9 s: scipy's bounded refinement, in absolute offsets, had a tolerance of
    25 s there and stopped at its first point, leaving each window up to 10 ms off (187 ppm for
    204); refined about the grid's minimum it gives what the same streams give from 0."""
    from trocarpose.markers.signals import estimate_clock_drift, estimate_clock_offset

    a, b = _streams(200, 180)
    off = estimate_clock_offset(a, b, signal="position")[0]
    c0 = estimate_clock_drift(a, b, off)
    c1 = estimate_clock_drift(TimeSeries(a.t + 1.7e9, a.xyz), b, off - 1.7e9)
    assert abs(c1["drift"] - c0["drift"]) < 1e-6 and abs(c1["offset_s"] + 1.7e9 - c0["offset_s"]) < 1e-4
    assert c1["reference_s"] == 1.7e9


def test_the_offset_search_is_as_fine_for_an_epoch_stamped_camera():
    """A camera in Unix time (1.7e9 s) against a tracker counting from its start: an offset of
    -1.7e9 s, where scipy's bounded search (a tolerance relative to |x|: 25 s) stopped at its first
    point and the sub-step refinement was lost; now the same offset as from 0, to 10 µs."""
    from trocarpose.markers.signals import estimate_clock_offset

    E = 1.7e9
    for seed in range(3):
        a, b = _streams(0, 30, seed=seed)
        at0, _ = estimate_clock_offset(a, b, signal="position")
        at_epoch, _ = estimate_clock_offset(TimeSeries(a.t + E, a.xyz), b, signal="position")
        assert abs(at0 - 3.21) < 0.003 and abs((at_epoch + E) - at0) < 1e-5, (seed, at0, at_epoch + E)
