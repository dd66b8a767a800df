"""`trocarpose markers ...` end to end on a tiny simulated sequence, and its error paths."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from trocarpose.cli import main


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    rc = main(["markers", "simulate", "--out", str(d), "--seed", "3", "--frames", "24", "--width", "320",
               "--height", "240", "--no-progress"])
    assert rc == 0
    return d


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("trocarpose markers: error:"), err
    for n in needles:
        assert n in err, err


def test_simulate_writes_the_listed_files(sim):
    for name in ("camera.json", "layout.json", "ground_truth.csv", "em_tracker.csv", "fiducials_camera.csv",
                 "fiducials_tracker.csv", "T_tracker_from_camera.json"):
        assert (sim / name).is_file(), name
    assert len(list((sim / "frames").glob("*.png"))) == 24 and (sim / "frames" / "000000.png").exists()
    with open(sim / "frames" / "timestamps.csv") as f:  # what `markers track` reads the frames' times from
        rows = list(csv.reader(f))
    assert rows[0] == ["name", "timestamp_s"] and len(rows) == 25 and rows[3] == ["000002.png", f"{2 / 30:.6f}"]
    with open(sim / "ground_truth.csv") as f:
        assert next(csv.reader(f)) == ["frame", "timestamp_s", "x_mm", "y_mm", "z_mm"]
    with open(sim / "em_tracker.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["timestamp_s", "x_mm", "y_mm", "z_mm"]
    t = np.array([float(r[0]) for r in rows[1:]])
    np.testing.assert_allclose(np.diff(t), 1 / 40, atol=1e-5)
    with open(sim / "fiducials_camera.csv") as f:
        ids = [r[0] for r in list(csv.reader(f))[1:]]
    assert len(set(ids)) == 9 and len(ids) > 9
    cam = json.loads((sim / "camera.json").read_text())
    assert set(cam) == {"K", "dist", "width", "height"} and cam["width"] == 320
    assert np.asarray(json.loads((sim / "T_tracker_from_camera.json").read_text())["T"]).shape == (4, 4)


def test_track_evaluate_register_board(sim, tmp_path, capsys):
    est = tmp_path / "est.csv"
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--out", str(est), "--no-progress"]) == 0
    with open(est) as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["frame", "timestamp_s", "x_mm", "y_mm", "z_mm", "markers_used", "status"]
    assert len(rows) == 25 and {r[6] for r in rows[1:]} <= {"measured", "predicted", "lost"}
    assert any(r[5] == "2;3" for r in rows[1:])
    rep = tmp_path / "report.json"
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(sim / "ground_truth.csv"), "--out", str(rep)]) == 0
    out = capsys.readouterr().out
    assert "RMSE" in out and "euclidean" in out
    r = json.loads(rep.read_text())
    for k in ("n", "x", "y", "z", "euclidean", "within_1p4mm", "n_lost", "n_predicted"):
        assert k in r
    assert set(r["x"]) == {"mbe", "mad", "rmse"}
    assert r["n"] + r["n_lost"] == 24 and r["euclidean"]["rmse"] < 0.5
    assert (tmp_path / "report.png").exists()
    T = tmp_path / "T.json"
    assert main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target",
                 str(sim / "fiducials_tracker.csv"), "--out", str(T), "--truth", str(sim / "T_tracker_from_camera.json")]) == 0
    d = json.loads(T.read_text())
    assert {"T", "scale", "fre_mm", "inliers", "outliers"} <= set(d) and d["outliers"] > 0
    assert d["vs_truth_mm"]["max"] < 0.5
    # 0.8 s is too short to find the clock offset by correlation (tested on long series in
    # test_markers_signals); give it, and check the paper's EM evaluation path end to end.
    true_offset = json.loads((sim / "T_tracker_from_camera.json").read_text())["clock_offset_s"]
    assert main(["markers", "evaluate", "--estimate", str(est), "--em", str(sim / "em_tracker.csv"), "--transform", str(T),
                 "--offset", str(true_offset), "--out", str(tmp_path / "em.json"), "--no-plot"]) == 0
    em = json.loads((tmp_path / "em.json").read_text())
    assert em["clock_offset_s"] == true_offset and em["euclidean"]["rmse"] < 0.6 and em["n"] > 70
    for out_name in ("board.pdf", "board.png"):
        assert main(["markers", "board", "--layout", str(sim / "layout.json"), "--out", str(tmp_path / out_name), "--dpi", "300"]) == 0
    from PIL import Image

    with Image.open(tmp_path / "board.png") as im:
        dpi = im.info["dpi"]
        assert abs(dpi[0] - 300) < 1
        width_mm = im.size[0] / dpi[0] * 25.4
    # ±4 mm markers of 3 mm + 8 mm margins: 11 + 16 = 27 mm wide, printed at true scale
    assert abs(width_mm - 27.0) < 0.2
    assert (tmp_path / "board.pdf").read_bytes().startswith(b"%PDF")


def test_single_marker_layout_and_unseen_ids(sim, tmp_path, capsys):
    lay = json.loads((sim / "layout.json").read_text())
    only2 = dict(lay, markers=[m for m in lay["markers"] if m["id"] == 2])
    (tmp_path / "l2.json").write_text(json.dumps(only2))
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(tmp_path / "l2.json"), "--out", str(tmp_path / "e2.csv"), "--no-progress"]) == 0
    with open(tmp_path / "e2.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["markers_used"] for r in rows if r["status"] == "measured"} == {"2"}
    never = dict(lay, markers=[{"id": 40, "size_mm": 3.0, "center_mm": [0, 0, 0]}])
    (tmp_path / "l40.json").write_text(json.dumps(never))
    capsys.readouterr()
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(tmp_path / "l40.json"), "--out", str(tmp_path / "e40.csv"), "--no-progress"]) == 0
    assert "marker(s) 40 never seen (detected ids: 2, 3)" in capsys.readouterr().err
    with open(tmp_path / "e40.csv") as f:
        rows = list(csv.DictReader(f))
    assert all(r["status"] == "lost" and r["x_mm"] == "" for r in rows)
    assert main(["markers", "evaluate", "--estimate", str(tmp_path / "e40.csv"), "--truth", str(sim / "ground_truth.csv"),
                 "--out", str(tmp_path / "r40.json")]) == 1  # written, but nothing to measure
    r = json.loads((tmp_path / "r40.json").read_text())
    assert r["n"] == 0 and r["n_lost"] == 24 and r["euclidean"]["rmse"] is None


def test_a_layout_whose_spacing_is_wrong_is_warned(sim, tmp_path, capsys):
    """The markers sit 8 mm apart; a layout that says 5 mm makes each two-marker frame a one-marker
    fit (or none): said, with both distances."""
    lay = json.loads((sim / "layout.json").read_text())
    xs = sorted(abs(m["center_mm"][0]) for m in lay["markers"])
    wrong = dict(lay, markers=[dict(m, center_mm=[2.5 * np.sign(m["center_mm"][0]), *m["center_mm"][1:]])
                               for m in lay["markers"]])
    (tmp_path / "l.json").write_text(json.dumps(wrong))
    capsys.readouterr()
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(tmp_path / "l.json"), "--out", str(tmp_path / "e.csv"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "did not fit the layout together (markers 2 and 3: centres " in err and "the layout says 5.00 mm" in err
    measured = float(err.split("centres ")[1].split(" mm")[0])
    assert measured == pytest.approx(2 * xs[0], abs=0.3)
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--out", str(tmp_path / "ok.csv"), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "did not fit the layout" not in cap.err and "each located alone" not in cap.err
    # within the warning's tolerance the spacing is still said, on stdout, for the user to judge
    assert f"each located alone, are" in cap.out and f"the layout says {2 * xs[0]:.2f} mm (" in cap.out
    # 10 % off (8.8 mm for 8): the joint fit still passes, 1.7 mm off; the spacing is said
    near = dict(lay, markers=[dict(m, center_mm=[1.1 * m["center_mm"][0], *m["center_mm"][1:]]) for m in lay["markers"]])
    (tmp_path / "n.json").write_text(json.dumps(near))
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(tmp_path / "n.json"), "--out", str(tmp_path / "n.csv"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "markers 2 and 3, each located alone, are" in err and f"the layout says {2.2 * xs[0]:.2f} mm" in err


def test_corrupt_frame_gets_a_row_and_a_warning(sim, tmp_path, capsys):
    import shutil

    frames = tmp_path / "frames"
    shutil.copytree(sim / "frames", frames)
    (frames / "000005.png").write_bytes(b"\x89PNG broken")
    import cv2

    cv2.imwrite(str(frames / "000009.png"), np.zeros((120, 160, 3), np.uint8))  # not the camera's size
    assert main(["markers", "track", str(frames), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--out", str(tmp_path / "e.csv"), "--no-progress", "--diagnostics"]) == 0
    err = capsys.readouterr().err
    assert "frame 5: cannot read 000005.png" in err and "frame 9: cannot process 000009.png: image is 160x120" in err
    with open(tmp_path / "e.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 24 and rows[5]["status"] == "predicted" and rows[5]["note"].startswith("cannot read 000005.png: ")
    assert rows[9]["status"] == "predicted" and rows[10]["status"] == "measured"  # the stream went on


def test_error_paths_are_one_line(sim, tmp_path, capsys):
    cam, lay, frames = str(sim / "camera.json"), str(sim / "layout.json"), str(sim / "frames")
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_line_error(capsys, main(["markers", "track", str(empty), "--camera", cam, "--layout", lay, "--out", str(tmp_path / "o.csv")]),
                    "no images found")
    _one_line_error(capsys, main(["markers", "track", frames, "--camera", cam, "--layout", str(tmp_path / "nope.json"),
                                  "--out", str(tmp_path / "o.csv")]), "layout file not found")
    bad = tmp_path / "bad.json"
    bad.write_text('{"markers": [{"id": 2, "size_mm": 3.0}]')
    _one_line_error(capsys, main(["markers", "track", frames, "--camera", cam, "--layout", str(bad), "--out", "o.csv"]), "invalid JSON")
    bad.write_text('{"markers": [{"id": 2, "size_mm": 3.0}]}')
    _one_line_error(capsys, main(["markers", "track", frames, "--camera", cam, "--layout", str(bad), "--out", "o.csv"]),
                    "marker 2", "center_mm")
    small = tmp_path / "cam.json"
    small.write_text(json.dumps({"K": [[200, 0, 100], [0, 200, 80], [0, 0, 1]], "dist": [], "width": 200, "height": 160}))
    _one_line_error(capsys, main(["markers", "track", frames, "--camera", str(small), "--layout", lay, "--out",
                                  str(tmp_path / "o.csv"), "--no-progress"]), "320x240", "200x160")
    nan = tmp_path / "nan.csv"
    nan.write_text("frame,timestamp_s,x_mm,y_mm,z_mm,markers_used,status\n0,0,nan,1,2,2;3,measured\n1,0.033,1,2,x,2,measured\n")
    _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(nan), "--truth", str(sim / "ground_truth.csv")]),
                    "line 3", "z_mm")
    nan.write_text("frame,timestamp_s,x_mm,y_mm,z_mm,markers_used,status\n0,0,nan,1,2,2;3,measured\n1,0.033,,,,,lost\n")
    assert main(["markers", "evaluate", "--estimate", str(nan), "--truth", str(sim / "ground_truth.csv"), "--out", str(tmp_path / "n.json")]) == 1
    r = json.loads((tmp_path / "n.json").read_text())
    assert r["n_nan"] == 1 and r["n_lost"] == 1 and r["n"] == 0
    assert "every estimate row paired with the reference is lost or has no position" in capsys.readouterr().err
    _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(nan)]), "exactly one of --truth")
    _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(nan), "--em", str(sim / "em_tracker.csv")]), "--transform")
    for w in ("2", "4"):  # an even or too short window would silently mean "no filtering"
        _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(nan), "--truth", str(sim / "ground_truth.csv"),
                                      "--savgol", w]), "--savgol: the window must be 0 (off) or an odd number")
    f3 = tmp_path / "f.csv"
    f3.write_text("id,x_mm,y_mm,z_mm\n0,0,0,0\n1,1,0,0\n")
    _one_line_error(capsys, main(["markers", "register", "--source", str(f3), "--target", str(f3), "--out", str(tmp_path / "T.json")]),
                    "at least 3 fiducial ids")
    _one_line_error(capsys, main(["markers", "board", "--layout", lay, "--out", str(tmp_path / "b.jpg")]), ".pdf, .png or .svg")


def test_ctrl_c_keeps_what_was_done_and_no_stale_side_files(sim, tmp_path, capsys, monkeypatch):
    """Ctrl-C in `simulate` keeps the frames rendered, with side files for just them (an earlier
    run's are removed first); in `markers track` it writes the CSV of the frames processed."""
    import shutil

    from ctrl_c import ctrl_c_on_call, sigterm_on_call
    from trocarpose.markers import simulate as simmod
    from trocarpose.markers import track as trackmod

    d = tmp_path / "again"
    shutil.copytree(sim, d)  # a finished 24-frame run, to be overwritten by a stopped one
    monkeypatch.setattr(simmod.Renderer, "render", ctrl_c_on_call(simmod.Renderer.render, 6))
    rc = main(["markers", "simulate", "--out", str(d), "--seed", "4", "--frames", "24", "--width", "320",
               "--height", "240", "--no-progress"])
    assert rc == 130 and "interrupted after 5 of 24 frames" in capsys.readouterr().err
    assert len(list((d / "frames").glob("*.png"))) == 5
    with open(d / "ground_truth.csv") as f:
        assert len(list(csv.reader(f))) == 6
    with open(d / "em_tracker.csv") as f:
        t = [float(r[0]) for r in list(csv.reader(f))[1:]]
    assert t[-1] - t[0] < 5 / 30 + 0.6  # the EM stream spans the 5 frames (+-0.25 s), not 24
    assert (d / "fiducials_camera.csv").is_file() and (d / "T_tracker_from_camera.json").is_file()
    monkeypatch.undo()

    real_process = trackmod.MarkerTrocarTracker.process
    monkeypatch.setattr(trackmod.MarkerTrocarTracker, "process", ctrl_c_on_call(real_process, 10))
    est = tmp_path / "est.csv"
    rc = main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
               str(sim / "layout.json"), "--out", str(est), "--no-progress"])
    assert rc == 130 and "interrupted after 9 frames" in capsys.readouterr().err
    with open(est) as f:
        assert len(list(csv.reader(f))) == 10
    monkeypatch.setattr(trackmod.MarkerTrocarTracker, "process", sigterm_on_call(real_process, 7))
    rc = main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
               str(sim / "layout.json"), "--out", str(est), "--no-progress"])  # systemd stopping a live run
    err = capsys.readouterr().err
    assert rc == 143 and "terminated after 6 frames" in err and "interrupted" not in err
    with open(est) as f:
        assert len(list(csv.reader(f))) == 7


def test_evaluate_smooths_in_time_order_and_refuses_what_it_cannot_pair(sim, tmp_path, capsys):
    est = tmp_path / "est.csv"
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--out", str(est), "--no-progress"]) == 0
    lines = est.read_text().splitlines()
    shuffled = tmp_path / "shuffled.csv"
    body = lines[1:]
    np.random.default_rng(0).shuffle(body)
    shuffled.write_text("\n".join([lines[0], *body]) + "\n")
    reports = []
    for f in (est, shuffled):
        assert main(["markers", "evaluate", "--estimate", str(f), "--truth", str(sim / "ground_truth.csv"),
                     "--savgol", "5", "--out", str(tmp_path / f"{f.stem}.json"), "--no-plot"]) == 0
        reports.append(json.loads((tmp_path / f"{f.stem}.json").read_text())["euclidean"]["rmse"])
    assert reports[0] == pytest.approx(reports[1])  # shuffled rows were smoothed across unrelated samples
    capsys.readouterr()
    _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(est), "--truth", str(sim / "ground_truth.csv"),
                                  "--savgol", "61"]), "--savgol 61: longer than the 24 rows")
    gt = (sim / "ground_truth.csv").read_text().splitlines()
    dup = tmp_path / "gt_dup.csv"
    dup.write_text("\n".join(gt + [gt[3]]) + "\n")
    _one_line_error(capsys, main(["markers", "evaluate", "--estimate", str(est), "--truth", str(dup)]),
                    "frame 2 appears 2 times")


def test_evaluate_counts_every_row_it_does_not_score(sim, tmp_path, capsys):
    """Rows paired by frame whose truth is NaN are counted (n_truth_nan), an all-NaN truth is named
    as the cause, and a truth without frame numbers sampled under 10 Hz is interpolated, not
    dropped as all gaps."""
    gt = (sim / "ground_truth.csv").read_text().splitlines()
    head, rows = gt[0], gt[1:]
    est = tmp_path / "est.csv"
    est.write_text("\n".join(gt) + "\n")  # the truth as the estimate: every row can be scored
    part = tmp_path / "gt_part.csv"
    part.write_text("\n".join([head] + [",".join(r.split(",")[:2] + ["nan"] * 3) if 5 <= i < 9 else r
                                        for i, r in enumerate(rows)]) + "\n")
    out = tmp_path / "r.json"
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(part), "--out", str(out), "--no-plot"]) == 0
    r = json.loads(out.read_text())
    assert r["n_truth_nan"] == 4 and r["n"] == len(rows) - 4 and "truth nan 4" in capsys.readouterr().out
    every = tmp_path / "gt_nan.csv"
    every.write_text("\n".join([head] + [",".join(r.split(",")[:2] + ["nan"] * 3) for r in rows]) + "\n")
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(every), "--no-plot"]) == 1
    assert f"{every}: no finite x_mm/y_mm/z_mm in any row paired with the estimate" in capsys.readouterr().err
    slow = tmp_path / "gt_slow.csv"  # every 4th frame (7.5 Hz at 30 fps), no frame column
    slow.write_text("\n".join([",".join(head.split(",")[1:])] + [",".join(r.split(",")[1:]) for r in rows[::4]]) + "\n")
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(slow), "--out", str(out), "--no-plot"]) == 0
    r = json.loads(out.read_text())
    assert r["paired_by"] == "timestamp" and r["n"] >= len(rows) - 3 and r["max_gap_s"] == pytest.approx(0.4, rel=0.01)
    blank = tmp_path / "gt_blank.csv"  # timestamps, no positions: strict JSON, and the cause named
    blank.write_text("\n".join(["timestamp_s,x_mm,y_mm,z_mm"] + [f"{r.split(',')[1]},nan,nan,nan" for r in rows]) + "\n")
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(blank), "--out", str(out), "--no-plot"]) == 1
    assert f"{blank}: no finite x_mm/y_mm/z_mm" in capsys.readouterr().err
    r = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
    assert r["n_truth_nan"] == len(rows) and r["n_unmatched"] == 0


def test_csv_files_from_spreadsheets_are_read_or_refused_in_one_line(sim, tmp_path, capsys):
    """Excel's "CSV UTF-8" starts with a byte-order mark; a Latin-1 or binary file is no UTF-8 CSV."""
    for name in ("fiducials_camera.csv", "em_tracker.csv"):
        (tmp_path / name).write_bytes(b"\xef\xbb\xbf" + (sim / name).read_bytes())
    assert main(["markers", "register", "--source", str(tmp_path / "fiducials_camera.csv"), "--target",
                 str(sim / "fiducials_tracker.csv"), "--out", str(tmp_path / "T.json")]) == 0
    from trocarpose.markers.signals import read_timeseries

    assert read_timeseries(tmp_path / "em_tracker.csv").columns[0] == "timestamp_s"
    latin = tmp_path / "latin1.csv"
    latin.write_bytes("id,x_mm,y_mm,z_mm\n0,1,2,3 # caméra\n".encode("latin-1"))
    capsys.readouterr()
    _one_line_error(capsys, main(["markers", "register", "--source", str(latin), "--target",
                                  str(sim / "fiducials_tracker.csv"), "--out", str(tmp_path / "T2.json")]),
                    "latin1.csv: not UTF-8 text")


def test_register_names_unpaired_ids_and_misread_rows(sim, tmp_path, capsys):
    src = (sim / "fiducials_camera.csv").read_text()
    extra = tmp_path / "src_extra.csv"
    extra.write_text(src + "42,1.0,2.0,30.0\n" * 4)
    assert main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target",
                 str(sim / "fiducials_tracker.csv"), "--out", str(tmp_path / "T0.json")]) == 0
    assert main(["markers", "register", "--source", str(extra), "--target", str(sim / "fiducials_tracker.csv"),
                 "--out", str(tmp_path / "T.json")]) == 0
    assert "ids in one file only, not used: source [42]" in capsys.readouterr().err
    d, d0 = (json.loads((tmp_path / f).read_text()) for f in ("T.json", "T0.json"))
    assert d["unpaired_ids"]["source_only"] == [42]
    assert (d["inliers"], d["outliers"]) == (d0["inliers"], d0["outliers"])  # the unused rows are not counted
    for line, needle in (("2.7,1.0,2.0,30.0", "fiducial id '2.7' is not a whole number"),
                         ("2,0,52,1.0,30.0", "5 fields, the header has 4 (decimal commas?")):
        bad = tmp_path / "bad.csv"
        bad.write_text(src + line + "\n")
        _one_line_error(capsys, main(["markers", "register", "--source", str(bad), "--target",
                                      str(sim / "fiducials_tracker.csv"), "--out", str(tmp_path / "T2.json")]), needle)
    _one_line_error(capsys, main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target",
                                  str(sim / "fiducials_tracker.csv"), "--source-mad", "0.01", "--out",
                                  str(tmp_path / "T3.json")]), "rejects all")


def test_register_warns_of_what_it_could_not_check(sim, tmp_path, capsys):
    """Fiducials measured once each get no MAD check (said so), one bad one stands out by its
    leave-one-out error, and files in m and mm are warned about without --scale too."""
    src = (sim / "fiducials_camera.csv").read_text().splitlines()
    tgt = (sim / "fiducials_tracker.csv").read_text().splitlines()
    from trocarpose.markers.horn import read_fiducials, robust_centroids

    cent, _, _ = robust_centroids(read_fiducials(sim / "fiducials_camera.csv"), 2.5)
    ids = sorted(cent)
    once = tmp_path / "once.csv"
    rows = [f"{i},{x:.4f},{y:.4f},{z + (8.0 if i == ids[2] else 0.0):.4f}" for i, (x, y, z) in
            ((i, cent[i]) for i in ids)]  # the third fiducial's only reading is 8 mm off
    once.write_text("\n".join([src[0], *rows]) + "\n")
    out = tmp_path / "T.json"
    assert main(["markers", "register", "--source", str(once), "--target", str(sim / "fiducials_tracker.csv"),
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "source fiducial(s) " + ", ".join(map(str, ids)) + ": fewer than 3 rows each" in err
    assert f"fiducial {ids[2]} (" in err and "lies far from where the others put it" in err
    d = json.loads(out.read_text())
    assert d["fewer_than_3_rows"] == {"source": ids} and len(d["leave_one_out_mm"]) == len(ids)
    metres = tmp_path / "m.csv"
    metres.write_text("\n".join([tgt[0]] + [",".join([r.split(",")[0]] + [str(float(v) / 1000) for v in r.split(",")[1:]])
                                            for r in tgt[1:]]) + "\n")
    assert main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target", str(metres),
                 "--out", str(out)]) == 0
    assert "are the two files in different units (mm vs m)?" in capsys.readouterr().err
    assert main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target",
                 str(sim / "fiducials_tracker.csv"), "--out", str(out)]) == 0
    assert "warning" not in capsys.readouterr().err  # a good registration: nothing to say


def test_an_estimate_in_metres_is_warned(sim, tmp_path, capsys):
    gt = (sim / "ground_truth.csv").read_text().splitlines()
    metres = [gt[0]] + [",".join(r.split(",")[:2] + [str(float(v) / 1000) for v in r.split(",")[2:5]]) for r in gt[1:]]
    est = tmp_path / "est_m.csv"
    est.write_text("\n".join(metres) + "\n")
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(sim / "ground_truth.csv"), "--no-plot"]) == 0
    assert "different units (mm vs m)" in capsys.readouterr().err


def test_simulate_refuses_a_recording_it_cannot_hold_and_times_frames_at_any_rate(tmp_path, capsys):
    """--fps 1e-9 asked for 1e11 EM samples (13 GB before it was killed): refused in one line.  At
    60 fps the frames' times say so, and `track` reads them (it read 30 fps: the EM stream's
    clock offset came out 1 s wrong and the RMSE 1.78 mm, without a word)."""
    rc = main(["markers", "simulate", "--out", str(tmp_path / "x"), "--frames", "3", "--fps", "1e-9", "--no-progress"])
    _one_line_error(capsys, rc, "--fps must be 1-1000 frames/s")
    rc = main(["markers", "simulate", "--out", str(tmp_path / "x"), "--frames", "400000", "--fps", "100", "--no-progress"])
    _one_line_error(capsys, rc, "4000 s of recording; at most 3600 s")
    rc = main(["markers", "simulate", "--out", str(tmp_path / "x"), "--frames", "3", "--em-noise", "nan", "--no-progress"])
    _one_line_error(capsys, rc, "the EM tracker needs")
    d = tmp_path / "s60"
    assert main(["markers", "simulate", "--out", str(d), "--frames", "6", "--fps", "60", "--width", "320",
                 "--height", "240", "--no-progress"]) == 0
    assert main(["markers", "track", str(d / "frames"), "--camera", str(d / "camera.json"), "--layout",
                 str(d / "layout.json"), "--out", str(tmp_path / "est.csv"), "--no-progress"]) == 0
    with open(tmp_path / "est.csv") as f:
        t = [float(r[1]) for r in list(csv.reader(f))[1:]]
    np.testing.assert_allclose(np.diff(t), 1 / 60, atol=1e-6)


def test_register_says_when_a_mirrored_frame_fits_and_evaluate_keeps_its_report(sim, tmp_path, capsys):
    """A source frame with z flipped (left-handed) fits no rotation: FRE 5 mm and fiducials 70 mm
    off, without a word; the mirrored fit is named.  `evaluate --out r.png` keeps its report (the
    plot went over it)."""
    rows = list(csv.reader(open(sim / "fiducials_camera.csv")))
    lh = tmp_path / "lh.csv"
    with open(lh, "w", newline="") as f:
        csv.writer(f).writerows([rows[0]] + [[r[0], r[1], r[2], str(-float(r[3]))] for r in rows[1:]])
    assert main(["markers", "register", "--source", str(lh), "--target", str(sim / "fiducials_tracker.csv"),
                 "--out", str(tmp_path / "T.json")]) == 0
    assert "is one frame left-handed (a z axis flipped)? Register with --flip-source-z" in capsys.readouterr().err
    assert main(["markers", "register", "--source", str(sim / "fiducials_camera.csv"), "--target",
                 str(sim / "fiducials_tracker.csv"), "--out", str(tmp_path / "T2.json")]) == 0
    assert "left-handed" not in capsys.readouterr().err
    est = tmp_path / "est.csv"
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--out", str(est), "--no-progress"]) == 0
    assert main(["markers", "evaluate", "--estimate", str(est), "--truth", str(sim / "ground_truth.csv"),
                 "--out", str(tmp_path / "r.png")]) == 0
    assert json.loads((tmp_path / "r.png").read_text())["euclidean"] and (tmp_path / "r_plot.png").is_file()


def test_a_layout_with_a_typo_or_in_metres_and_the_wrong_dictionary_are_named(sim, tmp_path, capsys):
    """A misspelt key fell back to a default, a layout in metres was taken as 3 µm markers, and a
    wrong dictionary lost every frame with "never seen (detected ids: none)" alone."""
    from trocarpose.errors import TrocarposeError
    from trocarpose.markers.layout import layout_from_dict

    lay = json.loads((sim / "layout.json").read_text())
    with pytest.raises(TrocarposeError, match="unknown key 'dictonary' \\(did you mean 'dictionary'\\?\\)"):
        layout_from_dict({**lay, "dictonary": "DICT_4X4_50"})
    with pytest.raises(TrocarposeError, match="markers\\[0\\]: unknown key 'sise_mm' \\(did you mean 'size_mm'"):
        layout_from_dict({**lay, "markers": [{**lay["markers"][0], "sise_mm": 3.0}] + lay["markers"][1:]})
    named = layout_from_dict({**lay, "name": "rig A", "markers": [{**lay["markers"][0], "label": "left"}]
                              + lay["markers"][1:]})  # the user's own keys: read past, with a note
    assert named.ids == [m["id"] for m in lay["markers"]]
    for meant, key in (("rotation", "rotation_matrix"), ("rotation", "orientation")):  # one's own? no: meant as known
        with pytest.raises(TrocarposeError, match=f"unknown key '{key}' \\(did you mean '{meant}'"):
            layout_from_dict({**lay, "markers": [{**lay["markers"][0], key: np.eye(3).tolist()}] + lay["markers"][1:]})
    with pytest.raises(TrocarposeError, match="unknown key 'dict' \\(did you mean 'dictionary'"):
        layout_from_dict({**lay, "dict": "DICT_6X6_250"})
    metres = {**lay, "markers": [{**m, "size_mm": m["size_mm"] / 1000, "center_mm": [v / 1000 for v in m["center_mm"]]}
                                 for m in lay["markers"]]}
    with pytest.raises(TrocarposeError, match="are the layout's lengths in metres"):
        layout_from_dict(metres)
    assert main(["markers", "track", str(sim / "frames"), "--camera", str(sim / "camera.json"), "--layout",
                 str(sim / "layout.json"), "--dictionary", "DICT_5X5_50", "--out", str(tmp_path / "e.csv"),
                 "--no-progress"]) == 0
    assert "no DICT_5X5_50 marker was found in any frame; is that the markers' dictionary" in capsys.readouterr().err
