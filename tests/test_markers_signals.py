"""Time-series CSV I/O, NaN removal, Savitzky–Golay, clock synchronisation, error tables."""

from __future__ import annotations

import numpy as np
import pytest

from trocarpose.errors import TrocarposeError
from trocarpose.markers.metrics import error_table, format_table
from trocarpose.markers.signals import (
    TimeSeries,
    common_grid,
    drop_nan,
    estimate_clock_offset,
    read_timeseries,
    resample,
    savgol,
    synchronise,
    write_timeseries,
)


def test_csv_roundtrip_keeps_extra_columns_and_nans(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("frame,timestamp_s,x_mm,y_mm,z_mm,status\n0,0.0,1,2,3,measured\n1,0.1,,,,lost\n2,0.2,nan,5,6,predicted\n")
    ts = read_timeseries(p)
    assert len(ts) == 3 and list(ts.extra) == ["frame", "status"]
    assert np.isnan(ts.xyz[1]).all() and np.isnan(ts.xyz[2, 0])
    clean, dropped = drop_nan(ts)
    assert dropped == 2 and len(clean) == 1 and clean.extra["status"][0] == "measured"
    write_timeseries(ts, tmp_path / "b.csv")
    back = read_timeseries(tmp_path / "b.csv")
    assert back.columns == ts.columns
    np.testing.assert_array_equal(np.isnan(back.xyz), np.isnan(ts.xyz))
    assert list(back.extra["status"]) == ["measured", "lost", "predicted"]


def test_csv_errors_name_file_line_and_column(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("timestamp_s,x_mm,y_mm\n0,1,2\n")
    with pytest.raises(TrocarposeError, match="missing column.*z_mm"):
        read_timeseries(p)
    p.write_text("timestamp_s,x_mm,y_mm,z_mm\n0,1,2,3\n0.1,1,abc,3\n")
    with pytest.raises(TrocarposeError, match="line 3.*y_mm"):
        read_timeseries(p)
    with pytest.raises(TrocarposeError, match="not found"):
        read_timeseries(tmp_path / "missing.csv")


def test_savgol_matches_scipy_and_keeps_quadratics():
    from scipy.signal import savgol_filter

    t = np.linspace(0, 1, 101)
    quad = np.column_stack([t**2, 1 - 3 * t, 2 * t**2 - t])
    np.testing.assert_allclose(savgol(quad, 11, 2), quad, atol=1e-10)
    rng = np.random.default_rng(0)
    noisy = quad + rng.normal(0, 0.1, quad.shape)
    np.testing.assert_allclose(savgol(noisy, 11, 2), savgol_filter(noisy, 11, 2, axis=0, mode="interp"))
    # NaN runs split the series; finite parts are smoothed, NaNs stay.
    noisy[50:53] = np.nan
    out = savgol(noisy, 11, 2)
    assert np.isnan(out[50:53]).all() and np.isfinite(out[:50]).all()


def _motion(t):
    return np.column_stack([10 * np.sin(1.3 * t) + 3 * np.sin(4.1 * t + 1), 5 * np.cos(0.7 * t), 30 + 4 * np.sin(2.3 * t)])


@pytest.mark.parametrize("signal", ["position", "speed"])
def test_synchronisation_recovers_known_clock_offset(signal):
    rng = np.random.default_rng(4)
    offset = 2.3456
    ta = np.arange(0, 12, 1 / 30)  # camera, 30 Hz
    tb = np.arange(-1, 13, 1 / 40)  # EM, 40 Hz, own clock
    a = TimeSeries(ta, _motion(ta) + rng.normal(0, 0.05, (len(ta), 3)))
    b = TimeSeries(tb + offset, _motion(tb) + rng.normal(0, 0.28, (len(tb), 3)))
    b.xyz[::37] = np.nan  # dropouts
    est, corr = estimate_clock_offset(a, b, signal=signal)
    assert corr > 0.5
    assert abs(est - offset) < (0.003 if signal == "position" else 0.02)
    grid, pa, pb = synchronise(a, b, est, dt=0.01)
    np.testing.assert_allclose(np.diff(grid), 0.01, atol=1e-12)
    ok = np.all(np.isfinite(pa), 1) & np.all(np.isfinite(pb), 1)
    assert ok.mean() > 0.95
    assert np.sqrt(np.mean(np.sum((pa[ok] - pb[ok]) ** 2, 1))) < 0.6


def test_clock_offset_of_a_short_recording_is_refined_on_the_positions():
    """2 s of a 30-Hz camera: the correlation peak sat 0.11 s off, and the position refinement
    never ran (it asked for more samples than a 30-Hz stream has on the 0.01-s grid)."""
    rng = np.random.default_rng(5)
    offset = 3.1244
    ta = np.arange(0, 2, 1 / 30)
    tb = np.arange(-0.25, 2.25, 1 / 40)
    a = TimeSeries(ta, _motion(ta) + rng.normal(0, 0.05, (len(ta), 3)))
    b = TimeSeries(tb + offset, _motion(tb) + rng.normal(0, 0.28, (len(tb), 3)))
    est, _ = estimate_clock_offset(a, b, signal="position")
    assert abs(est - offset) < 0.01


def test_clock_offset_of_30_and_40_hz_streams_is_not_pulled_to_sample_coincidences():
    """A 30-Hz camera against a noisy 40-Hz EM tracker: at the true offset every third frame
    lands on an EM sample, where linear interpolation averages no noise; unsmoothed, the position
    cost had its minima 3-12 ms to either side (sd 5 ms over noise seeds)."""
    from trocarpose.markers.signals import TimeSeries, estimate_clock_offset

    def traj(t):
        return np.column_stack([8 * np.sin(2 * np.pi * t / 5.0), 6 * np.sin(2 * np.pi * t / 4.3 + 1),
                                25 + 5 * np.sin(2 * np.pi * t / 7.0)])

    ta = np.arange(300) / 30.0
    tb = np.arange(-0.25, 10.25, 1 / 40.0)
    errs = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        b = TimeSeries(tb + 5.8045, traj(tb) + rng.normal(0, 0.28, (len(tb), 3)))
        errs.append(estimate_clock_offset(TimeSeries(ta, traj(ta)), b, signal="position")[0] - 5.8045)
    errs = 1000 * np.array(errs)
    assert abs(errs.mean()) < 1.5 and np.abs(errs).max() < 5.0, errs


def test_conflicting_repeated_timestamps_are_refused(tmp_path):
    from trocarpose.markers.signals import sort_unique

    t = np.array([0.0, 0.1, 0.1, 0.2])
    same = TimeSeries(t, np.array([[0, 0, 0], [1, 1, 1], [1, 1, 1], [2, 2, 2]], float))
    assert len(sort_unique(same)) == 3  # an exact repeat is dropped
    with pytest.raises(TrocarposeError, match="1 timestamp.*given twice with different positions, first at 0.100000"):
        sort_unique(TimeSeries(t, np.array([[0, 0, 0], [1, 1, 1], [51, 1, 1], [2, 2, 2]], float), name="em.csv"))
    p = tmp_path / "t.csv"
    p.write_text("timestamp_s,x_mm,y_mm,z_mm\n0.0x,1,2,3\n")
    with pytest.raises(TrocarposeError, match="line 2: '0.0x' in column timestamp_s"):
        read_timeseries(p)


def test_resample_marks_gaps_and_span():
    ts = TimeSeries([0.0, 0.1, 0.2, 1.0, 1.1], np.arange(15.0).reshape(5, 3))
    g = common_grid(0.0, 1.2, 0.05)
    out = resample(ts, g, max_gap_s=0.15)
    assert np.isfinite(out[g <= 0.2 + 1e-9]).all()
    assert np.isnan(out[(g > 0.25) & (g < 0.95)]).all()
    assert np.isnan(out[g > 1.1 + 1e-9]).all()
    np.testing.assert_allclose(out[1], [1.5, 2.5, 3.5])


def test_error_table_values():
    truth = np.zeros((4, 3))
    est = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0], [0, 0, np.nan]])
    r = error_table(est, truth)
    assert r["n"] == 3 and r["n_nan"] == 1
    assert r["x"]["mbe"] == 0.0 and np.isclose(r["x"]["mad"], 2 / 3) and np.isclose(r["x"]["rmse"], np.sqrt(2 / 3))
    assert np.isclose(r["euclidean"]["rmse"], np.sqrt(6 / 3)) and np.isclose(r["euclidean"]["mbe"], 4 / 3)
    assert np.isclose(r["within_1p4mm"], 2 / 3)
    assert "RMSE" in format_table(r)


def test_savgol_even_window_is_taken_down_to_odd():
    # scipy would centre an even window between two samples: a ramp shifted by half a sample.
    from trocarpose.markers.signals import savgol
    from scipy.signal import savgol_filter

    t = np.arange(50.0)
    ramp = np.c_[t, 2 * t, -t]
    assert np.allclose(savgol(ramp, 10, 2), ramp, atol=1e-9)
    assert np.allclose(savgol(ramp, 10, 2), savgol_filter(ramp, 9, 2, axis=0, mode="interp"))


def test_resample_keeps_a_gap_of_exactly_max_gap():
    tt = np.round(np.arange(0, 1.0001, 0.1), 10)  # a 10-Hz stream
    r = resample(TimeSeries(tt, np.c_[tt, tt, tt]), common_grid(0, 1, 0.01), max_gap_s=0.1)
    assert not np.isnan(r).any()
    assert np.allclose(r[:, 0], np.interp(common_grid(0, 1, 0.01), tt, tt))
    gapped = np.delete(tt, 5)  # a 0.2-s gap is longer and still opens a hole
    r = resample(TimeSeries(gapped, np.c_[gapped, gapped, gapped]), common_grid(0, 1, 0.01), max_gap_s=0.1)
    assert np.isnan(r[41:60, 0]).all() and not np.isnan(r[:40]).any()


def test_frame_pairing_is_checked_against_the_timestamps():
    from trocarpose.markers.evaluate import evaluate_truth, frame_time_warnings

    t = np.arange(100) / 30.0
    assert frame_time_warnings(t, t) == [] and frame_time_warnings(t, t + 7.25) == []  # another clock
    w = frame_time_warnings(t, t + 1 / 30.0)
    assert len(w) == 1 and "1 frame(s) apart in time (+0.0333 s)" in w[0]
    drift = t * 1.25  # truth at 24 fps numbered like a 30-fps estimate
    assert "are the frames numbered alike in both files?" in frame_time_warnings(t, drift)[0]
    xyz = np.c_[t, t, t]
    frames = {"frame": np.arange(100).astype(str)}
    est = TimeSeries(t, xyz, {**frames, "status": np.array(["measured"] * 100)}, name="est")
    truth = TimeSeries(t + 1 / 30.0, xyz, {"frame": (np.arange(100) - 1).astype(str)}, name="truth")  # numbered from -1
    rep, _ = evaluate_truth(est, truth)
    assert rep["paired_by"] == "frame" and any("apart in time" in w for w in rep["warnings"])
    rep, _ = evaluate_truth(est, TimeSeries(t, xyz, frames, name="truth"))
    assert rep["warnings"] == []


def test_lagged_correlation_matches_a_loop_over_the_lags():
    """The FFT form of the clock search's correlation equals the direct one, lag by lag, with a
    constant channel (counted 0) and windows cut at either end."""
    from trocarpose.markers.signals import lagged_correlation

    rng = np.random.default_rng(0)
    sa = np.cumsum(rng.normal(size=(300, 3)), axis=0) + 100.0
    sb = np.cumsum(rng.normal(size=(200, 3)), axis=0) - 50.0
    sb[:, 1] = 3.0
    shifts = np.arange(-190, 290)
    direct = []
    for s in shifts:
        i0, i1 = max(0, s), min(len(sa), len(sb) + s)
        A, B = sa[i0:i1] - sa[i0:i1].mean(0), sb[i0 - s:i1 - s] - sb[i0 - s:i1 - s].mean(0)
        den = np.sqrt((A ** 2).sum(0) * (B ** 2).sum(0))
        direct.append(np.mean(np.where(den > 0, (A * B).sum(0) / np.where(den > 0, den, 1), 0.0)))
    np.testing.assert_allclose(lagged_correlation(sa, sb, shifts), direct, atol=1e-10)


def test_an_em_evaluation_in_metres_is_warned_whichever_file_is():
    """Each file is compared in its own frame: in the tracker frame T's 200-mm translation made an
    estimate in metres as far from the origin as the EM stream, and no warning came."""
    from scipy.spatial.transform import Rotation

    from trocarpose.markers.evaluate import em_unit_warnings, evaluate_em

    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, 70, -40], degrees=True).as_matrix()
    T[:3, 3] = [-144.0, -21.6, 145.2]
    ta, tb = np.arange(0, 10, 1 / 30), np.arange(-1, 11, 1 / 40)
    cam = _motion(ta) + rng.normal(0, 0.05, (len(ta), 3))
    em = _motion(tb) @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.28, (len(tb), 3))
    assert em_unit_warnings(cam, em, T) == []
    w = em_unit_warnings(cam / 1000, em, T)
    assert len(w) == 1 and "0.00103x the EM stream's in size (in the camera frame)" in w[0] and "mm vs m" in w[0]
    w = em_unit_warnings(cam, em / 1000, T)
    assert len(w) == 1 and "in the tracker frame" in w[0] and "mm vs m" in w[0]
    rep, _ = evaluate_em(TimeSeries(ta, cam / 1000), TimeSeries(tb + 2.0, em), T)
    assert any("different units (mm vs m)" in x for x in rep["warnings"])
    rep, _ = evaluate_em(TimeSeries(ta, cam), TimeSeries(tb + 2.0, em), T)
    assert rep["warnings"] == [] and abs(rep["clock_offset_s"] - 2.0) < 0.005
    assert rep["clock_drift_note"].startswith("the streams share 9.97 s")  # too short to tell a drift: said, not warned


def _sines(t):
    return np.stack([8 * np.sin(2 * np.pi * 0.3 * t), 5 * np.sin(2 * np.pi * 0.47 * t + 1),
                     40 + 3 * np.sin(2 * np.pi * 0.21 * t)], -1)


def test_clock_offset_of_streams_sharing_8_of_18_s_is_found_and_called_short():
    """A 20-s camera recording and 18 s of tracker sharing 8 s: the search asked for half the
    shorter stream (9 s), never tried the true lag and took one 6.5 s off (8.85 s for 2.345 s)."""
    from trocarpose.markers.evaluate import evaluate_em
    from trocarpose.markers.signals import overlap_s

    rng = np.random.default_rng(5)
    ta, tb = np.arange(0, 20, 1 / 30), np.arange(12, 30, 1 / 40) + 0.0011
    a = TimeSeries(ta, _sines(ta) + rng.normal(0, 0.1, (len(ta), 3)))
    b = TimeSeries(tb + 2.345, _sines(tb) + rng.normal(0, 0.2, (len(tb), 3)))
    off, r = estimate_clock_offset(a, b, signal="position")
    assert abs(off - 2.345) < 0.003 and r > 0.99
    assert abs(overlap_s(a, b, off) - 8.0) < 0.05
    rep, _ = evaluate_em(a, b, np.eye(4))
    assert abs(rep["clock_offset_s"] - 2.345) < 0.003 and rep["euclidean"]["rmse"] < 0.4
    assert any("overlap by only 7.9" in w and "(44 % of the shorter)" in w for w in rep["warnings"]), rep["warnings"]
    # asking for the 9 s of the old rule (half the shorter) is what missed it
    assert abs(estimate_clock_offset(a, b, signal="position", min_overlap_s=9.0)[0] - 2.345) > 1.0


def test_clock_search_skips_overlaps_where_a_stream_lies_still():
    """A tracker lying still for 30 s before the procedure: within a --max-offset that only pairs
    the camera with its still part there is nothing to find, and saying so beats an offset."""
    from trocarpose.markers.signals import window_rms

    rng = np.random.default_rng(2)
    ta, tb = np.arange(0, 10, 1 / 30), np.arange(-30, 10, 1 / 40)
    a = TimeSeries(ta, _sines(ta) + rng.normal(0, 0.1, (len(ta), 3)))
    still = np.where((tb < 0)[:, None], _sines(np.zeros_like(tb)), _sines(tb))
    b = TimeSeries(tb + 25.0, still + rng.normal(0, 0.2, (len(tb), 3)))
    assert abs(estimate_clock_offset(a, b, signal="position")[0] - 25.0) < 0.003
    with pytest.raises(TrocarposeError, match="one of them hardly moves .*give --offset"):
        estimate_clock_offset(a, b, signal="position", max_offset_s=5.0)
    # the windows' RMS is that of the rows about their mean, channels summed
    x = rng.normal(size=(50, 3)) * [1, 2, 3]
    got = window_rms(x, [0, 10, 20, 5], [50, 30, 21, 5])
    want = [np.sqrt(x[i:j].var(axis=0).sum()) if j > i else 0.0 for i, j in ((0, 50), (10, 30), (20, 21), (5, 5))]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_an_empty_coordinate_column_is_named_with_its_file(tmp_path):
    """An EM file whose z_mm is empty in every row was 'too few valid samples (300 estimate, 0
    EM)', naming neither the file nor the column."""
    from trocarpose.markers.evaluate import evaluate_em

    t = np.arange(0, 10, 1 / 30)
    est = TimeSeries(t, _sines(t), name="est.csv")
    p = tmp_path / "em_noz.csv"
    p.write_text("timestamp_s,x_mm,y_mm,z_mm\n" + "".join(f"{x + 2:.4f},{a:.4f},{b:.4f},\n" for x, (a, b, _) in
                                                            zip(t, _sines(t))))
    with pytest.raises(TrocarposeError, match=r"em_noz.csv: column z_mm has no numbers \(all 300 rows empty or NaN\)"):
        evaluate_em(est, read_timeseries(p), np.eye(4))
    est.xyz[:, 0] = np.nan
    with pytest.raises(TrocarposeError, match="est.csv: column x_mm has no numbers"):
        evaluate_em(est, TimeSeries(t + 2, _sines(t)), np.eye(4))


@pytest.mark.parametrize("refine", [True, False])
def test_clock_offset_stays_within_max_offset(refine):
    """A true offset past --max-offset: the best lag sits at the bound, and neither the position
    refinement (one dt either side, unclipped: 5.51 s for 5.5) nor the parabola may leave it."""
    rng = np.random.default_rng(1)
    ta, tb = np.arange(0, 12, 1 / 30), np.arange(-1, 13, 1 / 40)
    a = TimeSeries(ta, _motion(ta) + rng.normal(0, 0.05, (len(ta), 3)))
    for true in (5.8045, -5.8045):
        b = TimeSeries(tb + true, _motion(tb) + rng.normal(0, 0.28, (len(tb), 3)))
        off, _ = estimate_clock_offset(a, b, signal="position", max_offset_s=5.5, refine=refine)
        assert abs(off) <= 5.5 and abs(off) > 5.4, (true, off)
        assert abs(estimate_clock_offset(a, b, signal="position", refine=refine)[0] - true) < 0.02


def test_clock_search_keeps_the_procedure_of_a_tracker_carried_in_and_out():
    """An EM recording whose first and last 5 s carry the sensor 300 mm into and out of the field:
    measured against the whole recording's motion, the procedure itself looked still and the
    true lag was discarded (16.05 s for 2.345 s, RMSE 101 mm); against the noise it is kept."""
    rng = np.random.default_rng(1)

    def motion(t):
        return np.stack([8 * np.sin(0.7 * t) + 4 * np.sin(2.3 * t + 1), 6 * np.cos(0.5 * t) + 3 * np.sin(1.7 * t),
                         150 + 5 * np.sin(0.9 * t + 2)], 1)

    te = np.arange(0, 40, 1 / 40)
    away = np.clip(1 - te / 5, 0, 1) + np.clip((te - 35) / 5, 0, 1)
    em = TimeSeries(te - 10 + 2.345, motion(te) + away[:, None] * [300.0, 0, 0] + rng.normal(0, 0.2, (len(te), 3)))
    tc = np.arange(0, 20, 1 / 30)
    cam = TimeSeries(tc, motion(tc + 10) + rng.normal(0, 0.3, (len(tc), 3)))
    off, r = estimate_clock_offset(cam, em, signal="position", max_offset_s=20.0)
    assert abs(off - 2.345) < 0.003 and r > 0.99, (off, r)
    off, r = estimate_clock_offset(cam, em, signal="speed", max_offset_s=20.0)  # (a weaker signal)
    assert abs(off - 2.345) < 0.1, (off, r)
