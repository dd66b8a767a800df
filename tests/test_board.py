"""Board SPECs, exact board drawings, detection with missing markers, and board pose accuracy.

Ground truth comes from synthetic captures: the board drawing warped with its exact homography
(trocarpose.annotate.synthetic), so the true T_camera<-board of every image is known.
"""

import json

import cv2
import numpy as np
import pytest

from trocarpose.annotate.board import board_image, parse_board
from trocarpose.annotate.board_pose import estimate_board_pose, pose_from_observation
from trocarpose.annotate.synthetic import SyntheticScene, make_capture, trocar_on_board, view_around
from trocarpose.camera import Camera, load_camera
from trocarpose.cli import main
from trocarpose.errors import TrocarposeError
from trocarpose.geometry import rotation_error_deg
from trocarpose.trocar import make_trocar_mesh

POSES_KEYS_OK = {"image", "ok", "n_markers", "R", "t_mm", "rvec", "reproj_rms_px"}


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.getbasetemp() / "annotate_capture"
    if not (root / "truth.json").exists():
        make_capture(root)
    return root, json.loads((root / "truth.json").read_text())


# -- SPEC parsing ---------------------------------------------------------------------------------
def test_spec_parsing():
    b = parse_board("aruco-grid:8x8:DICT_7X7_1000:9.62:2.03")
    assert (b.kind, b.cols, b.rows, b.marker_mm, b.gap_mm, b.skip) == ("aruco-grid", 8, 8, 9.62, 2.03, ())
    assert b.n_markers_total == 64
    pub = parse_board("colibri5")
    centre = [r * 8 + c for r in range(2, 6) for c in range(2, 6)]
    assert list(pub.skip) == centre and pub.n_markers_total == 48
    assert parse_board("aruco-grid:8x8:7x7_1000:9.62:2.03:skip=18-21,26-29,34-37,42-45").skip == pub.skip
    assert parse_board("ARUCO-GRID:4x3:dict_4x4_50:5:1:first=10").first_id == 10
    c = parse_board("charuco:5x7:10:7:DICT_5X5_100")
    assert (c.kind, c.cols, c.rows, c.square_mm, c.marker_mm) == ("charuco", 5, 7, 10.0, 7.0)
    k = parse_board("checkerboard:9x6:25")
    assert (k.kind, k.cols, k.rows, k.square_mm) == ("checkerboard", 9, 6, 25.0)
    assert len(k.object_points()) == 54 and not k.orientation_unique


@pytest.mark.parametrize("spec", [
    "", "circles:4x4:1", "aruco-grid:8x8", "aruco-grid:8:DICT_4X4_50:1:1", "aruco-grid:8x8:DICT_9X9_1:1:1",
    "aruco-grid:8x8:DICT_4X4_50:1:1", "aruco-grid:4x4:DICT_4X4_50:0:1", "aruco-grid:4x4:DICT_4X4_50:1:x",
    "aruco-grid:4x4:DICT_4X4_50:1:1:skip=16", "aruco-grid:4x4:DICT_4X4_50:1:1:skip=a", "aruco-grid:4x4:DICT_4X4_50:1:1:bad=1",
    "aruco-grid:2x2:DICT_4X4_50:1:1:skip=0-3", "charuco:5x7:10:12:DICT_4X4_50", "charuco:5x7:10:7",
    "checkerboard:1x5:10", "checkerboard:7x5", "checkerboard:7x5:-3",
])
def test_malformed_spec_is_a_one_line_error(spec):
    with pytest.raises(TrocarposeError) as exc:
        parse_board(spec)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("board")


# -- exact drawings -------------------------------------------------------------------------------
@pytest.mark.parametrize("spec", ["aruco-grid:5x4:DICT_4X4_50:10:2", "colibri5", "charuco:6x5:10:7:DICT_4X4_50",
                                  "checkerboard:7x5:10"])
def test_board_image_features_land_where_the_mapping_says(spec):
    b = parse_board(spec)
    img, A = board_image(b, 8.0, margin_mm=10)
    obs = b.detect(cv2.copyMakeBorder(img, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255))
    assert obs is not None and obs.n_markers == b.n_markers_total
    Ai = np.linalg.inv(A)
    expected = obs.obj_points[:, :2] @ Ai[:2, :2].T + Ai[:2, 2] + 20
    err = np.abs(expected - obs.img_points).max()
    if b.kind == "checkerboard":  # a checkerboard's corner order may start from either end
        err = min(err, np.abs(expected[::-1] - obs.img_points).max())
    assert err < 0.35


# -- board pose -----------------------------------------------------------------------------------
def test_board_pose_accuracy_over_20_views(capture):
    root, truth = capture
    cam = load_camera(root / "camera_true.yaml")
    board = parse_board(truth["board"])
    dt, dr = [], []
    for name, t in sorted(truth["images"].items()):
        T = np.array(t["T_cam_board"])
        p = estimate_board_pose(cv2.imread(str(root / "images" / name)), cam, board, name)
        assert p.ok and p.n_markers >= 8, (name, p.reason)
        dt.append(np.linalg.norm(p.t_mm - T[:3, 3]))
        dr.append(float(rotation_error_deg(T[:3, :3], p.R)))
    print(f"board pose: translation error max {max(dt):.3f} mm mean {np.mean(dt):.3f}; "
          f"rotation error max {max(dr):.3f} deg mean {np.mean(dr):.3f}")
    assert max(dt) < 0.5 and max(dr) < 0.3


def test_board_pose_cli_json(capture, tmp_path, capsys):
    root, truth = capture
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 200, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((240, 320, 3), 200, np.uint8))
    out = tmp_path / "poses.json"
    images = [str(root / "images" / n) for n in sorted(truth["images"])[:3]]
    rc = main(["board-pose", *images, str(blank), str(small), "--camera", str(root / "camera_true.yaml"),
               "--board", truth["board"], "--out", str(out), "--no-progress"])
    assert rc == 0
    poses = json.loads(out.read_text())
    assert [p["image"] for p in poses] == [n for n in sorted(truth["images"])[:3]] + ["blank.png", "small.png"]
    for p, name in zip(poses[:3], sorted(truth["images"])):
        assert set(p) - {"note"} == POSES_KEYS_OK and p["ok"] is True  # note: e.g. an outlying marker dropped
        T = np.array(truth["images"][name]["T_cam_board"])
        R = np.array(p["R"])
        assert np.allclose(cv2.Rodrigues(np.array(p["rvec"]))[0], R, atol=1e-9)
        assert np.linalg.norm(np.array(p["t_mm"]) - T[:3, 3]) < 0.5
        assert p["reproj_rms_px"] < 1.0
    for p in poses[3:]:
        assert set(p) == POSES_KEYS_OK | {"reason"} and p["ok"] is False and p["R"] is None
    assert poses[3]["reason"] == "board not found"
    assert "320x240" in poses[4]["reason"]
    assert "usable board pose in 3 of 5 images" in capsys.readouterr().out
    # No usable image at all (here: the wrong camera size): an error, not an empty result.
    rc = main(["board-pose", str(small), str(blank), "--camera", str(root / "camera_true.yaml"),
               "--board", truth["board"], "--out", str(tmp_path / "none.json"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no usable board pose in any of the 2 images" in err[0] and "320x240" in err[0]
    # A SPEC of another grid (the printed board is 7x7): the ids sit elsewhere, tens of px off or
    # behind the camera; the reason says to check the SPEC, not just "pose ambiguous"
    kind, grid, rest = truth["board"].split(":", 2)
    rc = main(["board-pose", *images, "--camera", str(root / "camera_true.yaml"), "--board", f"{kind}:8x6:{rest}",
               "--out", str(tmp_path / "spec.json"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "check the board SPEC (COLSxROWS, marker and gap sizes in mm, as printed)" in err


def test_board_pose_leaves_out_marker_ids_seen_twice(capture, tmp_path, capsys):
    """A second print of the board beside the first: its ids cannot be told apart, so they are
    left out (one PnP over both put the pose 100 mm off), and a pose whose corners do not fit is
    not ok."""
    root, truth = capture
    name = sorted(truth["images"])[0]
    img = cv2.imread(str(root / "images" / name))
    H, W = img.shape[:2]
    two, strip = img.copy(), img.copy()
    two[:, : W // 2] = img[:, W // 2 : 2 * (W // 2)]  # the right half again on the left: all seen twice
    strip[:, : W // 8] = img[:, W // 2 : W // 2 + W // 8]  # a strip of it: some seen twice
    for n, im in (("two.png", two), ("strip.png", strip)):
        cv2.imwrite(str(tmp_path / n), im)
    out = tmp_path / "p.json"
    rc = main(["board-pose", str(tmp_path / "two.png"), str(tmp_path / "strip.png"), str(root / "images" / name),
               "--camera", str(root / "camera_true.yaml"), "--board", truth["board"], "--out", str(out), "--no-progress"])
    assert rc == 0
    p2, ps, good = json.loads(out.read_text())
    assert p2["ok"] is False and "every board marker found is seen more than once" in p2["reason"]
    assert ps["ok"] is True and "seen more than once, left out" in ps["note"]
    T = np.array(truth["images"][name]["T_cam_board"])
    assert np.linalg.norm(np.array(ps["t_mm"]) - T[:3, 3]) < 0.5 and good["ok"] is True
    capsys.readouterr()
    rc = main(["board-pose", str(root / "images" / name), "--camera", str(root / "camera_true.yaml"), "--board",
               truth["board"], "--out", str(out), "--no-progress", "--max-reproj-px", "0.0001"])
    (q,) = json.loads(out.read_text())
    assert rc == 2 and q["ok"] is False and "exceeds --max-reproj-px 0.0001" in q["reason"]


def test_public_board_with_missing_centre_markers():
    """The public dataset's 8x8 DICT_7X7_1000 board, centre 4x4 not printed, 1280x960 camera."""
    cam = Camera.default(1280, 960)
    printed = parse_board("colibri5")
    full = parse_board("aruco-grid:8x8:DICT_7X7_1000:9.62:2.03")  # the same board, not told what is missing
    centre = np.array([45.5, 45.5, 0.0])
    scene = SyntheticScene(cam, printed, trocar_on_board((45.5, 45.5), 20.0, 0.0), make_trocar_mesh(),
                           board_px_per_mm=16, seed=3)
    rng = np.random.default_rng(3)
    try:
        for i in range(4):
            T = view_around(centre + np.r_[rng.uniform(-5, 5, 2), 0], rng.uniform(140, 220), rng.uniform(10, 40),
                            rng.uniform(0, 360), rng.uniform(-20, 20))
            img, _ = scene.render(T, i)
            for board in (printed, full):
                p = estimate_board_pose(img, cam, board)
                assert p.ok and p.n_markers == 48
                assert np.linalg.norm(p.t_mm - T[:3, 3]) < 0.5
                assert rotation_error_deg(T[:3, :3], p.R) < 0.3
    finally:
        scene.close()


def test_any_subset_of_markers_and_outlier_rejection(capture):
    root, truth = capture
    cam = load_camera(root / "camera_true.yaml")
    board = parse_board(truth["board"])
    name = "view_03.png"
    T = np.array(truth["images"][name]["T_cam_board"])
    img = cv2.imread(str(root / "images" / name))
    full = board.detect(img, cam.K, cam.dist)
    # Hide the left half of the board (cutting through markers, as an occluder would).
    x_cut = np.percentile(full.img_points[:, 0], 50)
    hidden = img.copy()
    hidden[:, : int(x_cut)] = 128
    part = board.detect(hidden, cam.K, cam.dist)
    assert 4 <= part.n_markers < 0.6 * full.n_markers
    p = pose_from_observation(part, cam)
    assert p.ok and np.linalg.norm(p.t_mm - T[:3, 3]) < 0.5 and rotation_error_deg(T[:3, :3], p.R) < 0.3
    # One marker's corners misdetected by 6 px: rejected, the pose stays right.
    bad = full.img_points.copy()
    g = full.groups == full.groups[0]
    bad[g] += 6.0
    full.img_points = bad
    p = pose_from_observation(full, cam)
    assert p.ok and "outlying" in (p.reason or "")
    assert np.linalg.norm(p.t_mm - T[:3, 3]) < 0.5 and rotation_error_deg(T[:3, :3], p.R) < 0.3
    assert p.reproj_rms_px < 1.0
    # Too few markers for the asked minimum: not ok, with the reason.
    p = pose_from_observation(part, cam, min_markers=part.n_markers + 1)
    assert not p.ok and "markers found" in p.reason


def test_charuco_board_pose_accuracy():
    cam = Camera(K=np.array([[1000.0, 0, 322.0], [0, 1002.0, 237.5], [0, 0, 1]]), width=640, height=480,
                 dist=np.array([-0.08, 0.05, 0, 0, 0]))
    board = parse_board("charuco:6x5:3:2.2:DICT_4X4_50")
    scene = SyntheticScene(cam, board, board_px_per_mm=40, seed=8)
    for i, (tilt, az) in enumerate(((20.0, 30.0), (40.0, 200.0), (30.0, 290.0))):
        T = view_around(np.array([9.0, 7.5, 0.0]), 50.0, tilt, az, 10.0 * i)
        img, _ = scene.render(T, i)
        p = estimate_board_pose(img, cam, board)
        assert p.ok and p.n_markers == 15
        assert np.linalg.norm(p.t_mm - T[:3, 3]) < 0.5 and rotation_error_deg(T[:3, :3], p.R) < 0.3


def test_board_pose_names_entries_by_path_when_folders_share_names(capture, tmp_path):
    root, truth = capture
    names = sorted(truth["images"])[:2]
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        for n in names:
            (tmp_path / d / n).write_bytes((root / "images" / n).read_bytes())
    out = tmp_path / "poses.json"
    assert main(["board-pose", str(tmp_path / "a"), str(tmp_path / "b"), "--camera", str(root / "camera_true.yaml"),
                 "--board", truth["board"], "--out", str(out), "--no-progress"]) == 0
    got = [p["image"] for p in json.loads(out.read_text())]
    assert got == [str(tmp_path / d / n) for d in ("a", "b") for n in names]


def test_board_sizes_in_metres_are_refused():
    from trocarpose.errors import TrocarposeError

    with pytest.raises(TrocarposeError, match="millimetres, not metres"):
        parse_board("aruco-grid:8x8:DICT_7X7_1000:0.00962:0.00203")
