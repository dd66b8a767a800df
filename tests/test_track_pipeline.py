"""Tracker (detection policy, temporal codebook search, statuses, jumps) and the JSON stream,
with the real tracker code and test doubles for the two models (tests/test_track_doubles.py)."""

import io
import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from test_track_doubles import BlobDetector, DepthPose, draw_frame, small_camera
from trocarpose.errors import TrocarposeError
from trocarpose.track import Tracker
from trocarpose.track.stream import dumps, error_record, run_stream
from trocarpose.types import Detection

TROCAR_KEYS = {"track_id", "status", "score", "bbox", "position_mm", "axis", "axis_uncertainty_deg",
               "position_uncertainty_mm", "visible_fraction"}


def make(**opts):
    det, pose = BlobDetector(), DepthPose()
    return Tracker(small_camera(), (det, pose), **opts), det, pose


def centers(k):
    return [(60 + 2 * k, 80 + k), (220 - 2 * k, 150)]


def test_ids_statuses_and_json_contract():
    tr, det, pose = make()
    for k in range(25):
        tracks = tr.update(draw_frame(centers(k)), k / 30)
        assert [t.track_id for t in tracks] == [1, 2]
        assert {t.status for t in tracks} == ({"new"} if k == 0 else {"tracked"})
        for t in tracks:
            d = t.to_json()
            assert set(d) == TROCAR_KEYS
            assert len(d["bbox"]) == 4 and len(d["position_mm"]) == 3 and len(d["axis"]) == 3
            assert d["position_mm"][2] == pytest.approx(100.0)
    assert set(tr.last_timing) == {"detect", "pose", "track", "total"}
    # trocar 1 is the upper-left one all along
    assert tracks[0].bbox[0] < 120


def test_detection_policy_scan_bands_find_a_newcomer_without_full_frames():
    tr, det, _ = make(detect_interval=4)
    third = (160, 40)  # a third trocar enters at frame 6, at the top
    bands, full, seen = [], [], {}
    for k in range(20):
        c = centers(k) + ([third] if k >= 6 else [])
        tracks = tr.update(draw_frame(c), k / 30)
        full.append(tr.last_full_frame)
        bands.append(tr.last_band)
        seen.setdefault(3, k) if any(t.track_id == 3 for t in tracks) else None
    assert full == [True] + [False] * 19  # the full frame only when nothing was known
    rows = np.zeros(240, bool)
    for b in bands[1:5]:  # 4 consecutive bands cover every row
        assert b[0] == 0 and b[2] == 320 and b[3] % 32 == 0
        rows[b[1]:b[1] + b[3]] = True
    assert rows.all()
    assert 6 < seen[3] <= 6 + 4 + 3  # found by a band within detect_interval, born after min_hits
    assert all(s[1] == 320 or s[0] == s[1] for s in det.calls[1:])  # bands and square regions only


def test_detection_policy_full_frame_at_interval_and_rois_in_between():
    tr, det, _ = make(detect_interval=5, full_frame="interval")
    full = []
    for k in range(12):
        tr.update(draw_frame(centers(k)), k / 30)
        full.append(tr.last_full_frame)
    # tracks born in the first frames are confirmed at once (like reference SORT); then every 5th frame
    assert full == [True, False, False, False, False, True, False, False, False, False, True, False]
    roi_calls = [s for s in det.calls if s != (240, 320)]
    assert roi_calls and all(s[0] == s[1] and s[0] % 32 == 0 and s[0] >= 64 for s in roi_calls)


@pytest.mark.parametrize("policy", ["scan", "interval"])
def test_occlusion_gives_predicted_then_wider_search_and_same_id(policy):
    tr, det, _ = make(detect_interval=10, max_age=5, full_frame=policy)
    seq = []
    for k in range(20):
        c = centers(k)
        if 8 <= k < 11:
            c = c[:1]  # trocar 2 hidden for 3 frames
        n_calls = len(det.calls)
        tracks = tr.update(draw_frame(c), k / 30)
        seq.append(({t.track_id: t.status for t in tracks}, tr.last_full_frame, det.calls[n_calls:]))
    assert seq[8][0] == {1: "tracked", 2: "predicted"}
    if policy == "interval":
        assert seq[9][1] is True  # a lost track triggers the full-frame detector
    else:
        assert seq[9][1] is False and max(s[0] for s in seq[9][2] if s[0] == s[1]) > 64  # a grown region
    assert seq[11][0] == {1: "tracked", 2: "tracked"}
    pred = [t for t in tr.update(draw_frame(centers(20)[:1]), 20 / 30) if t.track_id == 2][0]
    assert pred.status == "predicted" and pred.score < 0.9 and pred.axis_uncertainty_deg > 2.0


def test_temporal_codebook_search_policy():
    tr, _, pose = make(knn=40, full_search_interval=10, min_confidence=0.5)
    pose.override[15] = (0.2, np.zeros(3))  # a low-confidence estimate at call 15
    for k in range(30):
        tr.update(draw_frame(centers(k)), k / 30)
    priors = [c.prior_axes for c in pose.calls]
    full = [p is None or any(a is None for a in p) for p in priors]
    assert priors[0] is None and pose.calls[0].n == 2  # birth: full search only
    assert not full[1] and pose.calls[1].knn == 40 and pose.calls[1].n == 2
    np.testing.assert_allclose(priors[1][0], pose.axis, atol=1e-9)  # the previous axis
    # every 10 frames, and on the frame after the low-confidence estimate (which restarts the count)
    assert [i for i, f in enumerate(full) if f] == [0, 10, 16, 26]
    # a re-check matches each crop twice in one call: full search and around the previous axis
    assert pose.calls[10].n == 4 and priors[10][:2] == [None, None] and all(a is not None for a in priors[10][2:])
    tr2, _, pose2 = make(knn=None)
    for k in range(5):
        tr2.update(draw_frame(centers(k)), k / 30)
    assert all(c.prior_axes is None for c in pose2.calls)


@pytest.mark.parametrize("sim_full, switched", [(0.93, False), (0.99, True)])
def test_full_search_recheck_switches_only_to_a_clearly_better_mode(sim_full, switched):
    tr, _, pose = make(knn=25, full_search_interval=5, switch_margin=0.05)
    for k in range(5):
        tr.update(draw_frame(centers(k)), k / 30)
    pose.axis_full, pose.sim_full = np.array([0.0, 0.7, -0.7]) / np.sqrt(0.98), sim_full  # another mode
    out = tr.update(draw_frame(centers(5)), 5 / 30)  # frame 5: the re-check is due
    assert all(t.extras["full_search"] == ("switched" if switched else "kept") for t in out)
    want = pose.axis_full if switched else pose.axis
    assert all(np.allclose(t.axis, want) for t in out)


def test_jump_is_flagged_and_not_smoothed_away():
    for smoothing in (0.0, 0.8):
        tr, _, pose = make(smoothing=smoothing, jump_mm=2.0)
        pose.override[12] = (0.9, np.array([5.0, 0.0, 0.0]))
        out = []
        for k in range(14):
            out.append(tr.update(draw_frame(centers(0)), k / 30))
        jumped = out[12][0]
        assert jumped.jump and jumped.to_json()["jump"] is True
        raw = small_camera().unproject(np.array([[60.0, 80.0]]), 100.0)[0] + [5, 0, 0]
        np.testing.assert_allclose(jumped.position_mm, raw, atol=0.2)
        assert not out[11][0].jump and "jump" not in out[11][0].to_json()


def test_smoothing_reduces_axis_noise():
    def spread(smoothing):
        det, pose = BlobDetector(), DepthPose(noise_deg=2.0, seed=3)
        tr = Tracker(small_camera(), (det, pose), smoothing=smoothing, jump_deg=30)
        ax = [tr.update(draw_frame(centers(0)), k / 30)[0].axis for k in range(40)]
        return np.std(np.array(ax)[10:], axis=0).sum()

    assert spread(0.8) < 0.6 * spread(0.0)


def test_wrong_frames_raise_clear_errors():
    tr, _, _ = make()
    with pytest.raises(TrocarposeError, match="640x480 but the camera was calibrated for 320x240"):
        tr.update(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(TrocarposeError, match="HxWx3"):
        tr.update(np.zeros((240, 320, 2), np.uint8))
    with pytest.raises(TrocarposeError, match="unknown option"):
        Tracker(small_camera(), (BlobDetector(), DepthPose()), knnn=3)
    with pytest.raises(TrocarposeError, match="camera must be a trocarpose Camera.*got str"):
        Tracker("camera.json", (BlobDetector(), DepthPose()))
    with pytest.raises(TrocarposeError, match="not after the previous.*reset"):
        tr.update(draw_frame(centers(0)), 1.0)
        tr.update(draw_frame(centers(0)), 0.5)


def test_frames_are_converted_as_the_readers_convert_them():
    # grey, BGRA, 16-bit and 0-1 float frames of the same picture give the same tracks as 8-bit BGR
    bgr = [draw_frame(centers(k)) for k in range(5)]
    variants = {
        "bgr": bgr,
        "grey": [f[..., 0].copy() for f in bgr],
        "bgra": [np.dstack([f, np.full(f.shape[:2], 255, np.uint8)]) for f in bgr],
        "16-bit": [f.astype(np.uint16) * 257 for f in bgr],
        "float": [f.astype(np.float32) / 255.0 for f in bgr],
    }
    out = {}
    for name, frames in variants.items():
        tr, _, _ = make()
        out[name] = [[(t.track_id, tuple(np.round(t.position_mm, 6))) for t in tr.update(f, k / 30)]
                     for k, f in enumerate(frames)]
    assert out["bgr"][-1] and all(v == out["grey"] if n == "grey" else v == out["bgr"] for n, v in out.items())


def test_options_must_have_their_types():
    # a config file's 25.0 is 25; a fraction of a frame, a string or a bool where a count goes is an error
    tr, _, pose = make(knn=25.0, max_age=10.0)
    assert tr.options.knn == 25 and isinstance(tr.options.knn, int) and isinstance(tr.options.max_age, int)
    for k in range(6):
        tracks = tr.update(draw_frame(centers(k)), k / 30)
    assert len(tracks) == 2 and all(t.status == "tracked" for t in tracks) and pose.calls[-1].knn == 25
    for bad, msg in (({"knn": 25.5}, "knn: must be a whole number"), ({"detect_interval": "5"}, "detect_interval: must be a whole"),
                     ({"max_age": 2.5}, "max_age: must be a whole"), ({"min_hits": True}, "min_hits: must be a whole"),
                     ({"verify": 1}, "verify: must be True or False"), ({"gate": "2"}, "gate: must be a number"),
                     ({"refine": "yes"}, r"refine: must be True or False \(or None\)")):
        with pytest.raises(TrocarposeError, match=msg):
            make(**bad)


def test_a_pose_stage_failure_is_said_in_the_frame_line():
    class Failing(DepthPose):
        def estimate(self, *a, **kw):
            if len(self.calls) >= 3:
                self.calls.append(None)
                raise TrocarposeError("detection 0: pose network returned a non-finite pose")
            return super().estimate(*a, **kw)

    tr = Tracker(small_camera(), (BlobDetector(), Failing()))
    frames = [SimpleNamespace(index=i, timestamp_s=i / 30, image=draw_frame(centers(i)), name=f"f{i}", error=None)
              for i in range(6)]
    buf = io.StringIO()
    stats = run_stream(frames, tr, buf)
    lines = [json.loads(s) for s in buf.getvalue().splitlines()]
    assert all("pose_error" not in d for d in lines[:3])
    assert all(d["pose_error"] == "detection 0: pose network returned a non-finite pose" for d in lines[3:])
    assert {t["status"] for d in lines[3:] for t in d["trocars"]} == {"predicted"}
    assert stats.pose_errors == 3 and "pose estimator failed on 3 frames" in stats.summary()
    tr.update(draw_frame(centers(6)), 6 / 30)
    assert tr.last_pose_error is not None  # still failing; a frame that works clears it (reset per frame)


def test_detections_outside_the_image_given_are_dropped():
    class FullFrameReplay(BlobDetector):
        """Ignores the crop it is given and returns the full frame's blobs (a misuse of the contract)."""

        def __init__(self, frame):
            super().__init__()
            self.frame = frame

        def detect(self, image, threshold=None):
            return super().detect(self.frame)

    frame = draw_frame([(60, 200), (250, 210)])
    tr = Tracker(small_camera(), (FullFrameReplay(frame), DepthPose()), detect_interval=3)
    for k in range(12):
        tracks = tr.update(frame, k / 30)
        for t in tracks:  # never placed at a crop-relative box beyond the frame
            assert 0 <= t.bbox[1] <= 240 and 0 <= t.bbox[0] <= 320, (k, t.bbox)


def test_stream_error_lines_and_contract():
    tr, _, _ = make()
    frames = [SimpleNamespace(index=i, timestamp_s=i / 30, image=draw_frame(centers(i)), name=f"f{i}", error=None)
              for i in range(6)]
    frames[2] = SimpleNamespace(index=2, timestamp_s=2 / 30, image=None, name="f2", error="cannot read f2.png")
    frames[4] = SimpleNamespace(index=4, timestamp_s=4 / 30, image=np.zeros((100, 100, 3), np.uint8), name="f4", error=None)
    buf = io.StringIO()
    stats = run_stream(frames, tr, buf)
    lines = [json.loads(s) for s in buf.getvalue().splitlines()]
    assert [d["frame"] for d in lines] == list(range(6))
    assert stats.frames == 6 and stats.errors == 2
    assert lines[2]["error"] == "cannot read f2.png" and lines[2]["trocars"] == []
    assert "100x100" in lines[4]["error"] and "320x240" in lines[4]["error"]
    for d in (lines[0], lines[5]):
        assert set(d) == {"frame", "timestamp_s", "trocars", "ms", "wall_time_s", "read_wall_time_s", "run_id"}
        assert set(d["ms"]) == {"detect", "pose", "track", "total"}
        assert [t["track_id"] for t in d["trocars"]] == [1, 2]
        assert all(set(t) == TROCAR_KEYS and t["status"] in ("new", "tracked", "predicted") for t in d["trocars"])
    assert lines[5]["trocars"][0]["status"] == "tracked"


@pytest.mark.parametrize("stop", [KeyboardInterrupt, "Terminated"])
def test_a_stop_between_a_line_and_its_overlay_frame_leaves_both_at_the_same_frame(tmp_path, stop):
    from trocarpose.errors import Terminated
    from trocarpose.track.overlay import OverlayWriter

    stop = Terminated if stop == "Terminated" else stop
    tr, _, _ = make()
    frames = [SimpleNamespace(index=i, timestamp_s=i / 30, image=draw_frame(centers(i)), name=f"f{i}", error=None)
              for i in range(5)]

    def on_record(rec, tracks):  # the stop lands after frame 2's line was written, before its picture
        if rec["frame"] == 2:
            raise stop()

    ov = OverlayWriter(small_camera(), tmp_path / "ov", use_renderer=False)
    buf = io.StringIO()
    try:
        with pytest.raises(stop):
            run_stream(frames, tr, buf, overlay=ov, on_record=on_record)
    finally:
        ov.close()
    assert [json.loads(s)["frame"] for s in buf.getvalue().splitlines()] == [0, 1, 2]
    assert ov.frames == 3 and len(list((tmp_path / "ov").iterdir())) == 3


def test_json_of_an_estimator_without_a_visible_fraction():
    from trocarpose.track.tracker import TrocarTrack

    for extras in ({}, {"visible_fraction": None}, {"visible_fraction": float("nan")}):
        t = TrocarTrack(position_mm=[0, 0, 100], axis=[0, 0, -1], score=0.5, track_id=1, status="tracked",
                        extras=extras, bbox=[1, 2, 3, 4])
        assert t.to_json()["visible_fraction"] is None


def test_json_has_no_nan():
    rec = error_record(0, float("nan"), "x")
    assert json.loads(dumps(rec))["timestamp_s"] is None


def test_scan_bands_and_roi_squares_geometry():
    from trocarpose.track.roi import roi_square, scan_band

    for H, n in ((960, 10), (480, 7), (240, 1)):
        bands = [scan_band(k, n, 1280, H) for k in range(n)]
        assert all(b[3] % 32 == 0 or b[3] == H for b in bands)
        for y in range(0, H - 40):  # every 40 px tall object lies wholly inside some band
            assert any(b[1] <= y and y + 40 <= b[1] + b[3] for b in bands), (H, n, y)
        assert scan_band(n, n, 1280, H) == bands[0]  # cyclic
    assert roi_square(np.array([5.0, 5.0]), 20, 3.0, 64, 32, 320, 240) == (0, 0, 64, 64)  # kept inside
    assert roi_square(np.array([160.0, 120.0]), 30, 3.0, 64, 32, 320, 240) == (112, 72, 96, 96)


def test_roi_sides_need_no_padding_at_a_non_dyadic_input_scale():
    from trocarpose.track.roi import roi_square, scan_band

    step = 16 / 0.75  # the tracker's step for a detector run at 0.75 x resolution
    for box in (8.0, 20.0, 25.0, 31.0, 47.0):
        side = roi_square(np.array([640.0, 480.0]), box, 3.0, 64, step, 1280, 960)[2]
        assert side >= max(64, 3 * box)
        assert round(side * 0.75) % 16 == 0, side
    assert round(scan_band(0, 10, 1280, 960, multiple=step)[3] * 0.75) % 16 == 0


def test_a_trocar_cut_by_the_image_border_is_held_not_measured():
    """A disc sliding out of the left edge: while its box touches the border the pose is not a
    measurement (status predicted, the last depth held), and it is measured again once whole."""
    tr, _, pose = make()
    xs = [60 - 5 * k for k in range(12)] + [2 * k for k in range(0, 40, 5)]
    statuses, depths = [], []
    for k, x in enumerate(xs):
        pose.depth = 140.0 if x - 8 < 1.5 else 100.0  # what a partial trocar's depth would look like
        tracks = tr.update(draw_frame([(x, 120), (250, 120)]), k / 30)
        t = [t for t in tracks if t.track_id == 1]
        statuses.append(t[0].status if t else None)
        depths.append(t[0].position_mm[2] if t else None)
    cut = [k for k, x in enumerate(xs) if x - 8 < 1.5]  # the disc's box reaches the border
    assert cut and all(statuses[k] in ("predicted", None) for k in cut)
    assert all(d is None or d == pytest.approx(100.0) for k, d in enumerate(depths) if k in cut)
    whole = [k for k, x in enumerate(xs) if x - 8 > 3 and k > max(cut)]
    assert whole and statuses[whole[-1]] == "tracked"


def test_a_box_cut_by_its_search_region_is_found_again_whole():
    """A trocar that moved about a box since the last frame (a sudden pan) lies across the edge of
    the region searched around its prediction: the region is run again centred on it."""
    from trocarpose.track.roi import detect_in_rois

    det = BlobDetector()
    img = draw_frame([(136, 120)])
    predicted = np.array([100.0, 104.0, 16.0, 16.0])  # region x 76-140: the disc (128-144) sticks out
    got = detect_in_rois(det, img, [predicted], scale=3.0, min_side=64, multiple=32)
    assert len(got) == 1
    np.testing.assert_allclose(got[0].center_px, [136, 120], atol=0.6)
    assert got[0].bbox[2] >= 16 and got[0].bbox[3] >= 16  # the whole disc, not the part in the first region


def test_max_age_counts_missed_frames_and_cut_trocars_are_new_when_first_whole():
    # --max-age 1: one dropped frame (a step of 2 periods) is one missed frame, which a track survives
    tr, _, _ = make(max_age=1)
    ts = [0, 1, 2, 3, 5, 6, 7]
    ids = [[t.track_id for t in tr.update(draw_frame(centers(0)), k / 30)] for k in ts]
    assert all(i == [1, 2] for i in ids)
    # a disc entering from the left edge: not reported while cut, then "new" (its first line)
    tr, _, _ = make(max_age=3)
    rows = []
    for k, x in enumerate([0, 2, 4, 6, 8, 10, 14, 18, 22]):
        rows.append([(t.track_id, t.status) for t in tr.update(draw_frame([(x, 120), (250, 120)]), k / 30)
                     if t.bbox[0] < 150])
    first = next(r for r in rows if r)
    assert first[0][1] == "new" and all(not r for r in rows[:3])
    # one that stays cut is held as predicted for max_age frames at most
    tr, _, _ = make(max_age=3)
    xs = list(range(40, 8, -4)) + [6] * 8  # slides to the edge, then sits cut by it
    seen = [[t.status for t in tr.update(draw_frame([(x, 120), (250, 120)]), k / 30) if t.bbox[0] < 150]
            for k, x in enumerate(xs)]
    cut = seen[xs.index(6):]
    assert cut[:3] == [["predicted"]] * 3 and all(s == [] for s in cut[3:])
    assert all(s == ["tracked"] for s in seen[3:xs.index(6)])


def test_a_crop_too_dark_to_measure_is_not_a_measurement():
    class DarkFrames(DepthPose):
        """The estimator's verdict on crops with nothing in them (a covered camera) for some calls."""

        dark_calls = range(10, 13)

        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            for p in out:
                p.extras["low_contrast"] = len(self.calls) - 1 in self.dark_calls
                if p.extras["low_contrast"]:
                    p.score, p.position_mm = 0.0, p.position_mm + np.array([0.0, 0.0, 40.0])  # a guess
            return out

    tr = Tracker(small_camera(), (BlobDetector(), DarkFrames()), max_age=5)
    seq = [tr.update(draw_frame(centers(k)), k / 30) for k in range(16)]
    for k in range(10, 13):  # the ids stay, the tracks coast on their last measurement
        assert [t.track_id for t in seq[k]] == [1, 2]
        assert all(t.status == "predicted" and abs(t.position_mm[2] - 100.0) < 1e-6 for t in seq[k])
    assert all(t.status == "tracked" for t in seq[13])


def test_jump_thresholds_split_across_and_along_the_viewing_ray():
    from trocarpose.track.pose_filter import is_jump, split_along_ray

    pos = np.array([30.0, -20.0, 120.0])
    ray = pos / np.linalg.norm(pos)
    side = np.cross(ray, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    lat, dep = split_along_ray(2.0 * side - 4.0 * ray, pos)
    assert lat == pytest.approx(2.0) and dep == pytest.approx(-4.0)
    up = np.array([0.0, 0.0, -1.0])
    # 6 mm deeper (depth noise) is no jump at 10 mm along the ray; 4 mm sideways is
    assert not is_jump(pos, up, pos + 6.0 * ray, up, 3.0, 15.0, 10.0)
    assert is_jump(pos, up, pos + 4.0 * side, up, 3.0, 15.0, 10.0)
    assert is_jump(pos, up, pos + 11.0 * ray, up, 3.0, 15.0, 10.0)
    assert is_jump(pos, up, pos, np.array([0.0, 0.3, -1.0]), 3.0, 15.0, 10.0)  # 16.7° turn
    assert not is_jump(None, None, pos, up, 3.0, 15.0, 10.0)
    # the tracker's default: a depth step within jump_depth_mm is not flagged
    tr, _, pose = make()
    pose.override[12] = (0.9, np.array([0.0, 0.0, 4.0]))
    out = [tr.update(draw_frame(centers(0)), k / 30) for k in range(14)]
    assert not any(t.jump for f in out for t in f)
    with pytest.raises(TrocarposeError, match="jump_depth_mm"):
        make(jump_depth_mm=0.0)


@pytest.mark.parametrize("fps, max_age, burst", [(30, 10, 4), (30, 3, 4), (15, 10, 4), (20, 10, 4), (20, 10, 8),
                                                 (30, 5, 8)])
def test_a_burst_of_first_frames_does_not_end_the_tracks(fps, max_age, burst):
    # a live camera hands over its queued first buffers within a few ms, then runs at its rate
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), max_age=max_age)  # min_hits 3: an ended track blanks frames
    stamps = [0.001 * i for i in range(burst)] + [0.001 * (burst - 1) + k / fps for k in range(1, 12)]
    out = [tr.update(draw_frame(centers(0)), t) for t in stamps]
    assert all([t.track_id for t in f] == [1, 2] for f in out)  # no frame blank, no new ids
    assert all(t.status == "tracked" for f in out[1:] for t in f)
    # a real gap is still one: two seconds without frames end the tracks
    assert tr.update(draw_frame([]), stamps[-1] + 2.0) == []


def test_a_coasting_trocar_grows_less_certain_as_fast_as_it_moved():
    class WithSigma(DepthPose):
        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
            return out

    tr = Tracker(small_camera(), (BlobDetector(), WithSigma()), max_age=5)
    seq = []
    for k in range(20):
        c = centers(k)
        seq.append({t.track_id: t for t in tr.update(draw_frame(c[:1] if k >= 15 else c), k / 30)})
    # trocar 2 moves 2 px/frame sideways (0.67 mm at 100 mm and f = 300 px); hidden from frame 15
    measured = seq[14][2].position_uncertainty_mm
    held = [seq[k][2] for k in range(15, 19)]
    assert all(t.status == "predicted" for t in held)
    sx = [t.position_uncertainty_mm[0] for t in held]
    assert measured[0] == pytest.approx(0.1) and all(b > a for a, b in zip([0.1] + sx, sx))
    assert sx[-1] == pytest.approx(np.hypot(0.1, 4 * 2 * 100 / 300), rel=0.05)  # 4 frames x 0.67 mm
    # the other one, measured all along, keeps its own
    assert seq[18][1].status == "tracked" and seq[18][1].position_uncertainty_mm[0] == pytest.approx(0.1)


def test_a_partly_hidden_hub_is_measured_at_its_last_clear_depth():
    class Hidden(DepthPose):
        """Frames 10-14 of trocar 2: half hidden, so the network reads it 30 mm too far."""

        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            call = len(self.calls) - 1
            hidden = 10 <= call < 15
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
                right = p.detection.center_px[0] > 160
                p.extras["visible_fraction"] = 0.55 if hidden and right and call != 12 else 0.97
                if hidden and right:  # frame 12 reads clear but just as deep: one view is no proof
                    p.position_mm = p.position_mm * 130.0 / p.position_mm[2]  # the same ray, deeper
            return out

    tr = Tracker(small_camera(), (BlobDetector(), Hidden()))
    seq = [{t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)} for k in range(18)]
    for k in (10, 11, 13, 14):
        t = seq[k][2]
        assert t.status == "tracked" and t.to_json()["depth_held"] is True
        assert t.position_mm[2] == pytest.approx(100.0)  # its last clear depth, on the measured ray
        assert "depth_held" not in seq[k][1].to_json()
    assert not seq[10][2].jump and not seq[11][2].jump
    assert seq[12][2].position_mm[2] == pytest.approx(130.0) and seq[12][2].jump  # reported as measured
    assert "depth_held" not in seq[15][2].to_json() and seq[15][2].position_mm[2] == pytest.approx(100.0)
    # switched off, the measurement is taken as it is (and flagged as the jump it is)
    tr = Tracker(small_camera(), (BlobDetector(), Hidden()), hold_depth_below=0.0)
    seq = [{t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)} for k in range(12)]
    assert seq[10][2].position_mm[2] == pytest.approx(130.0) and seq[10][2].jump


@pytest.mark.parametrize("back_at, max_age", [((150, 120), 5), ((130, 120), 5), ((150, 120), 10)])
def test_a_trocar_that_died_behind_another_holds_the_front_ones_depth(back_at, max_age):
    """Trocar 2 passes behind trocar 1 (drawn no more from frame 36), coasts on, and dies over it.
    While it is hidden, the network reads the front hub 30 mm too near (the rim of the one behind
    makes one larger spool of both): its depth is held at its last clear view until trocar 2 is
    back."""
    frame = [0]
    H, B = 36, 60  # hidden from, back at

    class Merged(DepthPose):
        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
                p.extras["visible_fraction"] = 0.97  # looks clear: only the layout tells
                if H <= frame[0] < B and p.detection.center_px[0] < 110:
                    p.position_mm = p.position_mm * 70.0 / p.position_mm[2]
            return out

    tr = Tracker(small_camera(), (BlobDetector(), Merged()), max_age=max_age)
    seq = []
    for k in range(B + 10):
        frame[0] = k
        c = [(100, 120)] + ([(190 - 2 * k, 120)] if k < H else [back_at] if k >= B else [])
        seq.append({t.track_id: t for t in tr.update(draw_frame(c), k / 30)})
    assert all(2 in seq[k] and seq[k][2].status == "predicted" for k in range(H, H + max_age))
    died = next(k for k in range(H, B) if 2 not in seq[k])
    for k in range(H + 2, B):  # hidden: the front one's depth is its last clear one
        assert seq[k][1].position_mm[2] == pytest.approx(100.0, abs=1e-6) and seq[k][1].to_json()["depth_held"], k
        assert not seq[k][1].jump
    assert died < B
    # back (re-identified): the front one's reading is taken as it is again, from the frame the
    # one behind is found, before it is confirmed
    found = next(k for k in range(B, B + 10) if "depth_held" not in seq[k][1].to_json())
    assert found <= next(k for k in range(B, B + 10) if 2 in seq[k]) and sorted(seq[B + 9]) == [1, 2]
    assert all("depth_held" not in seq[k][1].to_json() for k in range(found, B + 10))


def test_a_short_lived_track_dying_beside_a_trocar_does_not_hold_its_depth():
    """A false detection tracked for 10 frames beside a trocar, then gone: nothing was hidden."""
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), max_age=5)
    seq = []
    for k in range(40):
        c = [(100, 120)] + ([(133 - k, 120)] if 5 <= k < 15 else [])  # 128 -> 119: two blobs
        seq.append({t.track_id: t for t in tr.update(draw_frame(c), k / 30)})
    assert all("depth_held" not in seq[k][1].to_json() for k in range(22, 40))


def test_a_held_depth_follows_the_camera_moving_in_depth_as_the_other_trocars_see_it():
    """The camera dollies back 0.3 mm a frame from frame 20, when trocar 2 becomes half hidden
    (read 30 mm too deep).  Its own clear views had no drift, so only the other trocars tell the
    hold where it went."""
    frame = [0]

    class Dolly(DepthPose):
        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            z = 100.0 + 0.3 * max(frame[0] - 20, 0)
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
                hidden = p.detection.center_px[0] > 160 and frame[0] >= 20
                p.extras["visible_fraction"] = 0.55 if hidden else 0.97
                p.position_mm = p.position_mm * (z + (30.0 if hidden else 0.0)) / p.position_mm[2]
            return out

    tr = Tracker(small_camera(), (BlobDetector(), Dolly()))
    seq = []
    for k in range(60):  # three trocars: two others that agree tell a move in depth from a turn
        frame[0] = k
        seq.append({t.track_id: t for t in tr.update(draw_frame(centers(0) + [(60, 200)]), k / 30)})
    for k in (30, 45, 59):
        t = seq[k][2]
        true_z = 100.0 + 0.3 * (k - 20)
        assert t.to_json()["depth_held"] and t.position_mm[2] == pytest.approx(true_z, abs=0.5), k
        assert t.position_uncertainty_mm[2] >= 0.1 * (k - 19)  # the floor, for motion nothing saw


@pytest.mark.parametrize("drift", [0.0, 0.5])
def test_a_held_depth_grows_less_certain_by_the_drift_not_the_noise(drift):
    """Trocar 2's depth reads 100 mm +- 1.5 (noise) + drift mm/frame; from frame 20 it is half
    hidden for 60 frames.  The per-frame |step| between noisy readings is ~3 mm: grown by that,
    a still trocar's sigma passed 100 mm.  Grown by the drift of its clear views, it stays a few
    mm when still, and covers the motion when it moves."""
    seq = run_scripted_hub(lambda k: 0.55 if k >= 20 else 0.97,
                           lambda k: 100.0 + (1.5 if k % 2 else -1.5) + drift * min(k, 20), 80)
    held = seq[79][2]
    assert held.to_json()["depth_held"]
    sz = held.position_uncertainty_mm[2]
    if drift == 0.0:
        assert sz < 15.0  # 60 frames x (|slope| + 2 se) of the 20 noisy clear views
    else:
        assert sz >= 60 * drift  # at least what it was moving by


def test_a_gap_of_more_than_max_age_frames_ends_the_tracks_under_a_second_too():
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), max_age=10)
    for k in range(20):
        tr.update(draw_frame(centers(0)), k / 30)
    assert tr.update(draw_frame([]), 19 / 30 + 0.6) == []  # 18 frames missing at 30 fps
    tr = Tracker(small_camera(), (BlobDetector(), DepthPose()), max_age=10)
    for k in range(20):
        tr.update(draw_frame(centers(0)), k / 30)
    assert {t.status for t in tr.update(draw_frame([]), 19 / 30 + 0.3)} == {"predicted"}  # 8 missing: coasting


def test_a_re_identified_id_holds_the_depth_of_its_last_clear_view():
    frame = [0]

    class HiddenLater(DepthPose):
        """Trocar 2 half hidden from frame 13 on (visible 0.55, read 30 mm too deep)."""

        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
                hidden = p.detection.center_px[0] > 160 and frame[0] >= 13
                p.extras["visible_fraction"] = 0.55 if hidden else 0.97
                if hidden:
                    p.position_mm = p.position_mm * 130.0 / p.position_mm[2]
            return out

    tr = Tracker(small_camera(), (BlobDetector(), HiddenLater()), max_age=2)
    held = []
    for k in range(22):
        frame[0] = k
        c = centers(k)
        out = {t.track_id: t for t in tr.update(draw_frame(c[:1] if k in (10, 11, 12) else c), k / 30)}
        if 2 in out and k >= 13:  # id 2 died in the dropout and was re-identified; half hidden since
            held.append((out[2].position_mm[2], out[2].to_json().get("depth_held")))
    assert len(held) >= 3 and all(z == pytest.approx(100.0) and h for z, h in held)


def run_scripted_hub(visible, depth, frames: int, **opts) -> list[dict]:
    """Track two hubs for ``frames`` frames where the pose network reads trocar 2 (the right one)
    ``visible(k)`` visible and ``depth(k)`` mm deep at frame k (on its own viewing ray); returns
    each frame's {track_id: TrocarTrack}."""
    frame = [0]

    class Scripted(DepthPose):
        def estimate(self, image, camera, detections, **kw):
            out = super().estimate(image, camera, detections, **kw)
            for p in out:
                p.position_uncertainty_mm = np.array([0.1, 0.1, 1.0])
                if p.detection.center_px[0] > 160:
                    p.extras["visible_fraction"] = visible(frame[0])
                    p.position_mm = p.position_mm * depth(frame[0]) / p.position_mm[2]
            return out

    tr = Tracker(small_camera(), (BlobDetector(), Scripted()), **opts)
    seq = []
    for k in range(frames):
        frame[0] = k
        seq.append({t.track_id: t for t in tr.update(draw_frame(centers(0)), k / 30)})
    return seq


@pytest.mark.parametrize("lumen", [False, True])
def test_a_view_just_above_the_hold_threshold_must_agree_with_the_held_depth(lumen):
    """Frames 10-39: an instrument hovers over one side of trocar 2, whose visible fraction then
    hovers about hold_depth_below (0.87 / 0.92 / 0.93 in turn) while it reads 4-12 mm too deep,
    each view within the jump threshold of the one before.  Views just above the threshold used
    to replace the held depth one by one (creeping 12 mm away).  With ``lumen`` the instrument is
    inside the lumen instead: the views read 0.92 at the right depth (which drifts 0.1 mm a
    frame) and are taken as measured."""
    covered = lambda k: 10 <= k < 40  # noqa: E731
    visible = lambda k: (0.92 if lumen else (0.87, 0.92, 0.93)[k % 3]) if covered(k) else 0.97  # noqa: E731
    if lumen:
        depth = lambda k: 100.0 + 0.1 * k  # noqa: E731
    else:
        depth = lambda k: 100.0 + (4.0 + 0.3 * (k - 10) if covered(k) else 0.0)  # noqa: E731
    seq = run_scripted_hub(visible, depth, 45)
    if lumen:
        for k in range(10, 40):
            t = seq[k][2]
            assert "depth_held" not in t.to_json() and t.position_mm[2] == pytest.approx(100.0 + 0.1 * k), k
        return
    for k in range(10, 40):
        t = seq[k][2]
        assert t.to_json()["depth_held"] and t.position_mm[2] == pytest.approx(100.0, abs=0.01), k
    assert "depth_held" not in seq[42][2].to_json() and seq[42][2].position_mm[2] == pytest.approx(100.0)
    # without the check (the old rule), the 0.92-0.93 views walked the depth away
    old = run_scripted_hub(visible, depth, 45, hold_check_below=0.0)
    assert max(old[k][2].position_mm[2] for k in range(10, 40)) > 110.0


@pytest.mark.parametrize("bias", [5.0, 8.0])
def test_a_noisy_biased_view_let_into_the_gate_by_chance_does_not_reset_the_held_depth(bias):
    """Trocar 2 read 0.92 visible and ``bias`` mm too deep from frame 20, with the real network's
    1.5 mm depth noise: now and then a view falls within the 2 mm gate, and one such view used to
    become the clear depth, after which every biased view was taken as measured."""
    rng = np.random.default_rng(0)
    seq = run_scripted_hub(lambda k: 0.92 if k >= 20 else 0.97,
                           lambda k: 100.0 + (bias if k >= 20 else 0.0) + 1.5 * rng.standard_normal(), 110)
    off = [abs(seq[k][2].position_mm[2] - 100.0) for k in range(20, 110)]
    assert sum(e > 4.0 for e in off) <= 3


@pytest.mark.parametrize("rate", [0.2, 0.5])
def test_a_hub_held_behind_its_own_motion_says_so_in_its_sigma(rate):
    """An instrument in trocar 2's lumen from frame 10 (0.92 visible) while the hub moves away in
    depth at ``rate`` mm a frame from frame 20, read with the depth noise of the real network
    (1.5 mm) and no two other trocars to show the motion.  The check cannot tell this from an
    instrument's bias and holds the hub behind its motion (the price of the check, README); the
    held depth's sigma then covers the disagreement with the views it held, and every such pose
    is flagged depth_held, instead of claiming a few mm."""
    rng = np.random.default_rng(1)
    truth = lambda k: 100.0 + float(np.clip(k - 20, 0, 60)) * rate  # noqa: E731
    seq = run_scripted_hub(lambda k: 0.92 if k >= 10 else 0.97, lambda k: truth(k) + 1.5 * rng.standard_normal(), 100)
    err, cover = [], []
    for k in range(20, 100):
        t = seq[k][2]
        err.append(abs(t.position_mm[2] - truth(k)))
        cover.append(err[-1] <= 2 * t.position_uncertainty_mm[2] + 1.0)
        assert err[-1] < 4.0 or t.to_json().get("depth_held"), k
    assert max(err) > 10.0  # held behind the motion (see above)
    assert np.mean(cover) > 0.9


def test_scikit_surgery_style_source(tmp_path):
    import cv2

    from trocarpose.track import TrocarTrackerSource

    for k in range(8):
        cv2.imwrite(str(tmp_path / f"{k:03d}.png"), draw_frame(centers(k)))
    (tmp_path / "005.png").write_bytes(b"not a png")
    src = TrocarTrackerSource(str(tmp_path), small_camera(), (BlobDetector(), DepthPose()), fps=10)
    with pytest.raises(TrocarposeError, match="start_tracking"):
        src.get_frame()
    with src:
        frames, errors = [], []
        for _ in range(8):
            frames.append(src.get_frame())
            errors.append(src.last_error)
        with pytest.raises(TrocarposeError, match="no more frames"):
            src.get_frame()
    ports, stamps, numbers, tracking, quality = frames[4]
    assert ports == [1, 2] and stamps == [0.4, 0.4] and numbers == [4, 4] and quality == [0.9, 0.9]
    assert errors[4] is None and "005.png" in errors[5]
    T = tracking[0]
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1]) and T[2, 3] == pytest.approx(100.0)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert frames[5] == ([], [], [], [], []) and frames[6][0] == [1, 2]  # the unreadable frame, then on
    assert src.last_frame == (7, pytest.approx(0.7))  # which frame the last call read, whatever it gave
    # after the source is stopped, start_tracking begins it again as a new video, with new ids (a
    # controller keyed on port handles must not take them for the trocars it knew)
    src.start_tracking()
    assert src.get_frame()[0] == [3, 4] and src.get_tool_descriptions() == ["trocar 3", "trocar 4"]
    src.close()
    # a video of another size than the camera file's: refused at start (as `track` does), not five
    # empty lists on every frame
    from trocarpose.camera import Camera
    from trocarpose.io import VideoWriter

    with VideoWriter(tmp_path / "v.avi", 10) as vw:
        for k in range(3):
            vw.write(draw_frame(centers(k)))
    wrong = TrocarTrackerSource(str(tmp_path / "v.avi"), Camera.default(64, 48), (BlobDetector(), DepthPose()))
    with pytest.raises(TrocarposeError, match="but the camera file was calibrated for 64x48"):
        wrong.start_tracking()
    # an opened source object is read once: a restart says so
    from trocarpose.io import open_source

    once = TrocarTrackerSource(open_source(str(tmp_path), fps=10), small_camera(), (BlobDetector(), DepthPose()))
    once.start_tracking()
    assert once.get_frame()[0] == [1, 2]
    once.stop_tracking()
    with pytest.raises(TrocarposeError, match="can be read once"):
        once.start_tracking()
    # host time stamps, as scikit-surgery's trackers give (time.time()), for a loop that reads
    # trocars beside another tracker's tools
    import time

    host = TrocarTrackerSource(str(tmp_path), small_camera(), (BlobDetector(), DepthPose()), fps=10,
                               time_stamps="host")
    t0 = time.time()
    with host:
        stamps = host.get_frame()[1]
    assert len(stamps) == 2 and t0 <= stamps[0] <= time.time() and stamps[0] == host.last_wall_time_s
    with pytest.raises(TrocarposeError, match="time_stamps"):
        TrocarTrackerSource(str(tmp_path), small_camera(), (BlobDetector(), DepthPose()), time_stamps="gps")
    with pytest.raises(TrocarposeError, match="reads its frames itself"):
        TrocarTrackerSource(str(tmp_path), small_camera(), (BlobDetector(), DepthPose()), channel_order="rgb")


def test_so3_rotations_are_not_shared_with_the_tracker_state():
    from scipy.spatial.transform import Rotation

    class WithRotation(DepthPose):  # an estimator giving whole rotations, as an so3 model does
        mode = "so3"
        roll_deg = 0.0

        def estimate(self, *a, **kw):
            out = super().estimate(*a, **kw)
            for p in out:
                from trocarpose.geometry import R_from_axis

                p.rotation = R_from_axis(p.axis) @ Rotation.from_euler("z", self.roll_deg, degrees=True).as_matrix()
                p.roll_uncertainty_deg = 2.0
            return out

    pose = WithRotation()
    tr = Tracker(small_camera(), (BlobDetector(), pose), smoothing=0.5)
    for k in range(5):
        tracks = tr.update(draw_frame(centers(k)), k / 30)
    before = [np.array(t.rotation) for t in tracks]
    for t in tracks:
        t.rotation[:] = 0.0  # a caller's edit
    tracks = tr.update(draw_frame(centers(5)), 5 / 30)
    prior = pose.calls[-1].prior_axes
    assert all(np.shape(x) == (3, 3) and np.allclose(x.T @ x, np.eye(3)) for x in prior)
    for t, b in zip(tracks, before):
        np.testing.assert_allclose(t.rotation[:, 2], t.axis, atol=1e-12)
        assert np.allclose(t.rotation, b, atol=0.05) and t.to_json()["roll_uncertainty_deg"] == 2.0
    # a turn of 120° about the axis (a near-symmetric object's other mode) is flagged, not averaged
    pose.roll_deg = 120.0
    tracks = tr.update(draw_frame(centers(6)), 6 / 30)
    assert all(t.to_json().get("jump") for t in tracks)
    from trocarpose.geometry import roll_error_deg

    assert all(roll_error_deg(b, t.rotation) == pytest.approx(120.0, abs=0.5) for t, b in zip(tracks, before))


def test_whole_rotations_are_smoothed_and_a_roll_flip_is_a_jump():
    from scipy.spatial.transform import Rotation

    from trocarpose.geometry import roll_error_deg
    from trocarpose.track.pose_filter import PoseSmoother, is_jump

    R0 = Rotation.from_euler("xz", [30, 10], degrees=True).as_matrix()
    Rz = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    p, a = np.array([0.0, 0.0, 100.0]), R0[:, 2]
    # a turn about the axis alone: no jump for an axis, a jump for a whole rotation
    assert not is_jump(p, a, p, (R0 @ Rz)[:, 2], 3.0, 15.0, 5.0)
    assert is_jump(p, a, p, (R0 @ Rz)[:, 2], 3.0, 15.0, 5.0, R0, R0 @ Rz)
    assert not is_jump(p, a, p, a, 3.0, 15.0, 5.0, R0, R0 @ Rotation.from_euler("z", 5, degrees=True).as_matrix())
    tilted = Rotation.from_euler("x", 20, degrees=True).as_matrix() @ a  # an estimator's refined axis
    assert is_jump(p, a, p, tilted, 3.0, 15.0, 5.0, R0, R0)  # the larger of the two turns counts
    # the chordal average of two rolls lies between them, its z on the smoothed axis
    sm = PoseSmoother(0.5)
    sm.update(p, a)
    sm.update_rotation(R0, a)
    R1 = R0 @ Rotation.from_euler("z", 20, degrees=True).as_matrix()
    _, ax = sm.update(p, R1[:, 2])
    Rs = sm.update_rotation(R1, ax)
    assert roll_error_deg(R0, Rs) == pytest.approx(10.0, abs=1e-6)
    np.testing.assert_allclose(Rs[:, 2], ax, atol=1e-12)
    np.testing.assert_allclose(Rs.T @ Rs, np.eye(3), atol=1e-12)


def test_a_symmetric_object_keeps_one_reading_from_frame_to_frame():
    """An estimator whose object looks the same turned over (its ``symmetry``) may answer either
    way: the track keeps the reading nearest its last one (axis and the origin that goes with it),
    where without the symmetry every other frame would be a jump."""
    import dataclasses

    from trocarpose.geometry.symmetry import make_symmetry

    class Flipping(DepthPose):
        def estimate(self, *a, **k):
            out = super().estimate(*a, **k)
            if len(self.calls) % 2 == 0:  # the turned-over reading: axis -a, origin 3 mm along a
                out = [dataclasses.replace(p, axis=-p.axis, position_mm=p.position_mm + 3.0 * p.axis) for p in out]
            return out

    a = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    for stated in (True, False):
        pose = Flipping()
        if stated:
            pose.symmetry = make_symmetry([np.diag([1.0, -1.0, -1.0])], [(0.0, 0.0, 3.0)], continuous_z=True)
        tr = Tracker(small_camera(), (BlobDetector(), pose), smoothing=0.0)
        out = [tr.update(draw_frame([(60.0, 80.0)]), k / 30)[0] for k in range(12)]
        if stated:
            assert not any(t.jump for t in out) and {t.track_id for t in out} == {1}
            for t in out:
                np.testing.assert_allclose(t.axis, a, atol=1e-9)
                assert t.position_mm[2] == pytest.approx(100.0, abs=1e-6)
        else:
            assert sum(t.jump for t in out) >= 5


def test_a_long_run_keeps_a_bounded_sample_of_its_times_and_counts_its_ids(monkeypatch):
    """A day-long stream: the summary's median comes from a uniform sample of every frame's time
    (bounded), and hundreds of short-lived ids are counted, not listed."""
    from trocarpose.track import stream
    from trocarpose.track.stream import StreamStats

    monkeypatch.setattr(stream, "TIMES_KEPT", 1000)
    st = StreamStats()
    for k in range(30_000):
        st.add_time(10.0 if k < 15_000 else 30.0)  # the run slowed down half-way
    assert len(st.total_ms) == 1000 and st.timed == 30_000
    assert 0.4 < np.mean(np.array(st.total_ms) == 30.0) < 0.6  # both halves, not the last 1000 frames
    st.ids.update(range(1, 51))
    st.frames = 30_000
    assert "track ids: 50 ids (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, ..., 50)" in st.summary()
    st.ids = {1, 2}
    assert "track ids: 1, 2;" in st.summary()


def _ids_follow_their_discs(tr, frames) -> dict:
    """Track ``frames`` (lists of disc centres, disc i always listed i-th); returns id -> the set of
    disc indices it was measured on (one each: no id moved onto another disc)."""
    owner: dict = {}
    for k, cs in enumerate(frames):
        for t in tr.update(draw_frame(cs), k / 30):
            if t.status != "predicted":
                c = t.bbox[:2] + t.bbox[2:] / 2
                owner.setdefault(t.track_id, set()).add(int(np.argmin([np.hypot(*(c - np.array(x))) for x in cs])))
    return owner


def test_a_jerk_past_the_search_regions_keeps_each_id_on_its_trocar():
    # 60 px in one frame (3.5 boxes) puts the left disc into the right one's region and the right
    # one outside every region: the one found went to the nearest track, the neighbour's.  Fewer
    # found than were measured a frame ago: the whole frame is searched again, and the jump followed.
    # (A jump of about one spacing, 50 px here, stays ambiguous: Sort._follow_view_jump.)
    tr, _, _ = make(detect_interval=10)
    still = [[(100, 120), (150, 120)]] * 8
    moved = [[(160, 120), (210, 120)]] * 8
    owner = _ids_follow_their_discs(tr, still + moved)
    assert owner == {1: {0}, 2: {1}}, owner


def test_a_fast_back_and_forth_shake_keeps_each_id_on_its_trocar():
    # 30 px a frame (1.8 boxes), four frames each way: a followed pan's predictions run two steps
    # ahead when it reverses, so the tracks are also searched where they were last seen
    tr, _, _ = make(detect_interval=10)
    xs, x = [], 0.0
    for _ in range(4):
        for step in [30.0] * 4 + [-30.0] * 4:
            x += step
            xs.append(x)
    frames = [[(100, 120), (150, 120)]] * 5 + [[(100 + x, 120), (150 + x, 120)] for x in xs]
    owner = _ids_follow_their_discs(tr, frames)
    assert owner == {1: {0}, 2: {1}}, owner


class RedBlobDetector(BlobDetector):
    """Reddish blobs only (R high, B low in OpenCV's order): tells BGR from RGB as the networks do."""

    def detect(self, image, threshold=None):
        b, r = image[..., 0].astype(int), image[..., 2].astype(int)
        n, _, stats, cents = cv2.connectedComponentsWithStats(((r - b) > 100).astype(np.uint8))
        return [Detection(bbox=list(stats[i][:4]), score=0.9, center_px=cents[i]) for i in range(1, n) if stats[i][4] >= 20]


def test_rgb_frames_with_channel_order_rgb_track_as_their_bgr_twins():
    bgr = np.full((240, 320, 3), 128, np.uint8)
    for c in ((60, 80), (220, 150)):
        cv2.circle(bgr, c, 8, (30, 30, 200), -1)  # BGR: a red hub
    rgb = np.ascontiguousarray(bgr[..., ::-1])

    def run(frame, **opt):
        tr = Tracker(small_camera(), (RedBlobDetector(), DepthPose()), min_hits=1, **opt)
        return [[(t.track_id, tuple(np.round(t.position_mm, 6))) for t in tr.update(frame, k / 30)] for k in range(3)]

    want = run(bgr)
    assert len(want[-1]) == 2
    assert run(rgb, channel_order="rgb") == want
    assert run(rgb) == [[], [], []]  # the mix-up the option is for: silently nothing (or worse)
    with pytest.raises(TrocarposeError, match="channel_order"):
        Tracker(small_camera(), (RedBlobDetector(), DepthPose()), channel_order="RGBA")


class FaintBlobDetector(BlobDetector):
    """Dark discs score 0.9, grey ones 0.35: below ``score_threshold``, found only at the regions'
    lower threshold next to a tracked trocar (a blob on its rim)."""

    score_threshold = 0.5

    def detect(self, image, threshold=None):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        out = []
        for d in super().detect(image):
            x, y, w, h = (int(v) for v in d.bbox)
            d.score = 0.9 if gray[y:y + h, x:x + w].min() < 80 else 0.35
            if d.score >= (self.score_threshold if threshold is None else threshold):
                out.append(d)
        return out


def test_a_faint_blob_beside_a_trocar_does_not_hide_a_snap_back_from_the_full_frame_rescue():
    # A 60-px jerk for one frame, then back: the regions around the jumped predictions find the
    # right disc (in the left one's region) and a faint blob on its rim, not the left disc.  The
    # blob is not a second trocar found: the whole frame is searched, the snap-back followed.
    det, pose = FaintBlobDetector(), DepthPose()
    tr = Tracker(small_camera(), (det, pose), detect_interval=10)
    ghost = (150, 137)

    def frame(dx):
        img = draw_frame([(100 + dx, 120), (150 + dx, 120)])
        cv2.circle(img, (ghost[0] + dx, ghost[1]), 5, (105, 105, 105), -1)
        return img
    owner: dict = {}
    for k, dx in enumerate([0] * 8 + [60] + [0] * 8):
        for t in tr.update(frame(dx), k / 30):
            if t.status != "predicted":
                c = t.bbox[:2] + t.bbox[2:] / 2
                owner.setdefault(t.track_id, set()).add(int(np.argmin([abs(c[0] - (100 + dx)), abs(c[0] - (150 + dx))])))
    assert owner == {1: {0}, 2: {1}}, owner


class CoveredAxis(DepthPose):
    """Frames 10-14 of trocar 2: 60 % covered by an instrument, read 30 mm too far and with an axis
    40 deg off at a low codebook similarity (0.5); ``sim_clear``: the similarity of its other views."""

    WRONG = np.array([0.6, -0.3, -0.74])

    def __init__(self, sim_clear=0.95):
        super().__init__()
        self.sim_clear = sim_clear

    def estimate(self, image, camera, detections, **kw):
        out = super().estimate(image, camera, detections, **kw)
        call = len(self.calls) - 1
        for p in out:
            right = p.detection.center_px[0] > 160
            covered = 10 <= call < 15 and right
            p.extras["visible_fraction"] = 0.55 if covered else 0.97
            p.extras["similarity"] = 0.5 if covered else (self.sim_clear if right else 0.95)
            if covered:
                p.position_mm = p.position_mm * 130.0 / p.position_mm[2]
                p.axis = self.WRONG / np.linalg.norm(self.WRONG)
        return out


def test_a_partly_hidden_hub_read_at_a_low_similarity_holds_its_last_clear_axis():
    from trocarpose.geometry import rotation_between
    from trocarpose.track.stream import dumps

    tr = Tracker(small_camera(), (BlobDetector(), CoveredAxis()))
    seq = [{t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)} for k in range(18)]
    clear = seq[9][2]
    for k in range(10, 15):
        t = seq[k][2]
        d = json.loads(dumps({"frame": k, "trocars": [t.to_json()]}))["trocars"][0]
        assert t.status == "tracked" and d["depth_held"] is True and d["axis_held"] is True, k
        # the last clear axis, turned with the viewing ray as the trocar moved across the image
        want = rotation_between(clear.position_mm, t.position_mm) @ clear.axis
        assert np.degrees(np.arccos(np.clip(t.axis @ want, -1, 1))) < 1e-6, k
        assert np.degrees(np.arccos(np.clip(t.axis @ clear.axis, -1, 1))) < 3.0, k
        assert t.axis_uncertainty_deg == pytest.approx(2.0 + 1.0 * (k - 9)), k  # grows as a coasting track's
        assert not t.jump
        assert "axis_held" not in seq[k][1].to_json()
    assert "axis_held" not in seq[15][2].to_json() and seq[15][2].axis_uncertainty_deg == pytest.approx(2.0)
    # switched off, the covered view's axis is reported as measured
    tr = Tracker(small_camera(), (BlobDetector(), CoveredAxis()), hold_axis_below=0.0)
    seq = [{t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)} for k in range(12)]
    assert "axis_held" not in seq[10][2].to_json() and seq[10][2].to_json()["depth_held"]
    assert seq[10][2].axis == pytest.approx(CoveredAxis.WRONG / np.linalg.norm(CoveredAxis.WRONG))


def test_a_low_similarity_hidden_hub_without_a_clear_axis_keeps_its_reading_less_certain():
    # its clear views matched the codebook poorly too: no axis to hold, so the reading stays, flagged
    # by an uncertainty of a whole hold's growth
    tr = Tracker(small_camera(), (BlobDetector(), CoveredAxis(sim_clear=0.7)))
    seq = [{t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)} for k in range(12)]
    t = seq[10][2]
    assert t.to_json()["depth_held"] and "axis_held" not in t.to_json()
    assert t.axis == pytest.approx(CoveredAxis.WRONG / np.linalg.norm(CoveredAxis.WRONG))
    assert t.axis_uncertainty_deg == pytest.approx(2.0 + 90 * 1.0)
    assert seq[9][2].axis_uncertainty_deg == pytest.approx(2.0)


def test_hold_axis_below_is_checked():
    with pytest.raises(TrocarposeError, match="hold_axis_below: must be a codebook similarity"):
        make(hold_axis_below=1.5)


def test_a_held_axis_is_not_read_again_without_the_prior_when_no_codebook_view_matches_well():
    class Contradicted(CoveredAxis):
        """The covered views' whole-codebook best (0.6) beats the prior's reading by more than the
        switch margin, yet stays under hold_axis_below: a reading without the prior is held too."""

        def estimate(self, image, camera, detections, prior_axes=None, **kw):
            out = super().estimate(image, camera, detections, prior_axes=prior_axes, **kw)
            for p in out:
                if p.extras["similarity"] == 0.5 and prior_axes is not None:
                    p.extras["full_similarity"] = 0.6
            return out

    pose = Contradicted()
    tr = Tracker(small_camera(), (BlobDetector(), pose))
    seq, calls = [], []
    for k in range(15):
        n = len(pose.calls)
        seq.append({t.track_id: t for t in tr.update(draw_frame(centers(k)), k / 30)})
        calls.append(len(pose.calls) - n)
    # (the double counts its covered views by call: the second pass of frame 10 ends them a frame early)
    assert all(seq[k][2].to_json()["axis_held"] for k in range(10, 14))
    # frame 10 (not yet held) is read again; from then on one pose pass a frame
    assert calls[10] == 2 and calls[11:14] == [1, 1, 1], calls
