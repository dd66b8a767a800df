"""Camera calibration (trocarpose calibrate) on synthetic board captures with a known camera.

The capture (shared with test_board / test_annotate through the session's base temp folder) is a
board warped into each image with its exact homography, a rendered trocar on it and lens
distortion applied with the OpenCV model (trocarpose.annotate.synthetic).
"""

import json

import cv2
import numpy as np
import pytest

from trocarpose.annotate.board import parse_board
from trocarpose.annotate.calibrate import MIN_VIEWS, calibrate_camera
from trocarpose.annotate.synthetic import SyntheticScene, make_capture, view_around
from trocarpose.camera import Camera, load_camera
from trocarpose.cli import main
from trocarpose.errors import TrocarposeError


def shared_capture(tmp_path_factory):
    root = tmp_path_factory.getbasetemp() / "annotate_capture"
    if not (root / "truth.json").exists():
        make_capture(root)
    return root, json.loads((root / "truth.json").read_text())


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return shared_capture(tmp_path_factory)


@pytest.fixture(scope="module")
def observations(capture):
    root, truth = capture
    board = parse_board(truth["board"])
    obs = {}
    for name in sorted(truth["images"]):
        obs[name] = board.detect(cv2.imread(str(root / "images" / name)))
    return obs


def test_cli_calibration_recovers_intrinsics(capture, tmp_path, capsys):
    root, truth = capture
    K = np.array(truth["camera"]["K"])
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    out, report = tmp_path / "cam.yaml", tmp_path / "calib.json"
    rc = main(["calibrate", str(root / "images"), str(blank), "--board", truth["board"], "--out", str(out),
               "--report", str(report), "--no-progress"])
    cap = capsys.readouterr()
    printed = cap.out
    assert rc == 0
    cam = load_camera(out)  # the OpenCV YAML form trocarpose.camera reads
    # these views never reach the corners: k3 comes out loose (about -3 ± 2) and is fitted again as 0
    assert "is not pinned down by the views; fitted again with k3 = 0, as --fix-k3 does" in cap.err
    assert cam.dist[4] == 0
    assert out.read_text().startswith("%YAML")
    assert (cam.width, cam.height) == (640, 480)
    fx_err, fy_err = abs(cam.fx / K[0, 0] - 1), abs(cam.fy / K[1, 1] - 1)
    print(f"fx error {100 * fx_err:.3f} %, fy error {100 * fy_err:.3f} %")
    assert fx_err < 0.01 and fy_err < 0.01
    assert abs(cam.cx - K[0, 2]) < 3 and abs(cam.cy - K[1, 2]) < 3
    # k1..k3 trade off against each other; what matters is the pixel mapping where boards were seen.
    grid = np.stack(np.meshgrid(np.linspace(170, 470, 7), np.linspace(120, 360, 5)), -1).reshape(-1, 1, 2)
    und_true = cv2.undistortPoints(grid, K, np.array(truth["camera"]["dist"]), P=K)
    und_est = cv2.undistortPoints(grid, cam.K, cam.dist, P=cam.K)
    assert np.abs(und_true - und_est).max() < 1.0
    # The printed summary: RMS, standard deviations, per-view errors, skipped images.
    assert "RMS reprojection error" in printed and "±" in printed
    assert printed.count("view_") >= 20
    assert "blank.png: board not found" in printed
    rep = json.loads(report.read_text())
    assert len(rep["per_view_px"]) == 20 and rep["rms_px"] < 1.0
    assert set(rep["std"]) >= {"fx", "fy", "cx", "cy", "k1"}
    assert list(rep["skipped"].values()) == ["board not found"]
    # the plot beside the camera file, and the residuals it shows agree with the reported RMS
    plot = tmp_path / "cam_calibration.png"
    assert f"wrote {plot}" in printed and cv2.imread(str(plot)).shape[1] > 1000


def test_reprojection_residuals_match_opencv_rms(observations):
    from trocarpose.annotate.calibrate import calibrate_camera, reprojection_residuals

    obs = observations
    res = calibrate_camera(obs, (640, 480))
    uv, r = reprojection_residuals(res, obs)
    assert len(uv) == sum(o.n_points for n, o in obs.items() if n in res.per_view_px)
    # OpenCV's RMS is over the points it was given (misfit markers dropped), ours over all of them
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    print(f"residual RMS {rms:.4f} px, OpenCV {res.rms_px:.4f} px, dropped {res.dropped_points}")
    assert res.rms_px <= rms < 1.2 * res.rms_px


def test_flags_fix_aspect_and_zero_distortion(observations):
    size = (640, 480)
    res = calibrate_camera(observations, size, fix_aspect=True)
    assert res.camera.fx == pytest.approx(res.camera.fy, rel=1e-12)
    assert res.std["fx"] == pytest.approx(res.std["fy"] * res.camera.fx / res.camera.fy) and res.std["fx"] > 0
    res = calibrate_camera(observations, size, zero_distortion=True)
    assert np.all(res.camera.dist == 0)
    assert res.rms_px > 0


def test_views_too_alike_warns_without_suggesting_fix_aspect(capture):
    """Parallel boards leave the focal length confounded with the distance: square pixels do not
    undo that (a user's test: 18 % uncertain either way), so only more tilted views are advised."""
    root, truth = capture
    cam = Camera(**{k: truth["camera"][k] for k in ("K", "dist", "width", "height")})
    board = parse_board(truth["board"])
    scene = SyntheticScene(cam, board, board_px_per_mm=40)
    obs = {}
    for i, d in enumerate((45.0, 50.0, 55.0, 60.0, 65.0)):  # every board tilted the same way
        img, _ = scene.render(view_around(np.array([8.5, 8.5, 0.0]), d, 4.0, 90.0, 0.0), i)
        obs[f"v{i}"] = board.detect(img)
    res = calibrate_camera(obs, (640, 480))
    text = " ".join(res.warnings)
    assert "too alike" in text and "tilted 20-45°" in text and "--fix-aspect" not in text
    assert res.normal_spread_deg < 15


def test_too_few_views_is_a_clear_error(observations, tmp_path, capsys, capture):
    two = dict(list(observations.items())[:2])
    two["blank"] = None
    with pytest.raises(TrocarposeError, match=f"at least {MIN_VIEWS} views"):
        calibrate_camera(two, (640, 480))
    root, truth = capture
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((480, 640), np.uint8))
    rc = main(["calibrate", str(blank), str(root / "images" / "view_00.png"), "--board", truth["board"],
               "--out", str(tmp_path / "c.yaml"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "at least" in err and "board not found" in err
    assert not (tmp_path / "c.yaml").exists()


def test_malformed_board_spec_is_one_line(tmp_path, capsys, capture):
    root, _ = capture
    rc = main(["calibrate", str(root / "images"), "--board", "aruco-grid:8x8", "--out", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "aruco-grid:8x8" in err


@pytest.mark.parametrize("spec", ["charuco:6x5:3:2.2:DICT_4X4_50", "checkerboard:7x5:2.5"])
def test_charuco_and_checkerboard_calibrate(spec):
    cam = Camera(K=np.array([[1000.0, 0, 322.0], [0, 1002.0, 237.5], [0, 0, 1]]), width=640, height=480,
                 dist=np.array([-0.08, 0.05, 0, 0, 0]))
    board = parse_board(spec)
    x0, y0, x1, y1 = board.extent_mm()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    scene = SyntheticScene(cam, board, board_px_per_mm=40, seed=5)
    rng = np.random.default_rng(5)
    obs = {}
    for i in range(10):
        T = view_around(centre + np.r_[rng.uniform(-2, 2, 2), 0], rng.uniform(40, 55), rng.uniform(15, 45),
                        rng.uniform(0, 360), rng.uniform(-20, 20))
        img, _ = scene.render(T, i)
        obs[f"v{i}"] = board.detect(img)
    assert sum(o is not None for o in obs.values()) >= 8
    res = calibrate_camera(obs, (640, 480))
    print(spec, f"fx error {100 * (res.camera.fx / 1000 - 1):.3f} %, fy error {100 * (res.camera.fy / 1002 - 1):.3f} %")
    assert abs(res.camera.fx / 1000 - 1) < 0.01 and abs(res.camera.fy / 1002 - 1) < 0.01


def test_loose_k3_is_flagged_and_fix_k3_mends_the_corners(observations, capture):
    """On the shared capture (boards never reach the corners) k2 and k3 over-fit: the calibration
    says so, and --fix-k3 maps the image corners closer to the true camera than the free fit."""
    _, truth = capture
    K, D = np.array(truth["camera"]["K"]), np.array(truth["camera"]["dist"])
    corners = np.array([[5, 5], [635, 5], [5, 475], [635, 475]], float).reshape(-1, 1, 2)

    def corner_error(cam):
        d = cv2.undistortPoints(corners, K, D, P=K) - cv2.undistortPoints(corners, cam.K, cam.dist, P=cam.K)
        return float(np.linalg.norm(d.reshape(-1, 2), axis=1).max())

    free = calibrate_camera(observations, (640, 480))
    assert any("distortion poorly determined" in w and "k3" in w and "--fix-k3" in w for w in free.warnings)
    fixed = calibrate_camera(observations, (640, 480), fix_k3=True)
    assert fixed.camera.dist[4] == 0 and "fix_k3" in fixed.flags
    assert not any("poorly determined" in w for w in fixed.warnings)
    assert corner_error(fixed.camera) < 0.5 * corner_error(free.camera)


def test_a_runaway_k3_is_fitted_again_and_the_file_loads(observations, capture, tmp_path, capsys):
    """A few views of the shared capture that never reach the corners let k3 run to about -20, a
    model that cannot undistort the image border (every --camera option would refuse the file):
    calibrate says so and fits again with k3 = 0."""
    import itertools

    root, truth = capture
    runaway = next(sub for sub in itertools.combinations(sorted(observations)[:10], 4)
                   if calibrate_camera({n: observations[n] for n in sub}, (640, 480)).camera.distortion_problem())
    views = tmp_path / "views"
    views.mkdir()
    for n in runaway:
        (views / n).write_bytes((root / "images" / n).read_bytes())
    # a stray image of another size that sorts first is left out, not all the others
    cv2.imwrite(str(views / "a_small.png"), cv2.resize(cv2.imread(str(root / "images" / "view_01.png")), (320, 240)))
    out = tmp_path / "cam.yaml"
    assert main(["calibrate", str(views), "--board", truth["board"], "--out", str(out), "--no-progress",
                 "--plot", "none"]) == 0
    cap = capsys.readouterr()
    assert "the fitted distortion is not a lens of this camera (undistorting the image border does not converge" in cap.err
    assert "fitted again with k3 = 0, as --fix-k3 does" in cap.err
    assert "a_small.png: image is 320x240, the board views are 640x480" in cap.out
    cam = load_camera(out)
    assert cam.dist[4] == 0 and cam.distortion_problem() is None


def test_board_points_only_in_the_middle_are_said_to_leave_the_corners_extrapolated(observations):
    """The same views with their board points cut to the image's middle: the fit's RMS stays low,
    but the lens model is guessed beyond them (corner rays 25 px off in a user's test), so a
    warning names the coverage; the whole views reach the corners and give none."""
    import dataclasses

    from trocarpose.annotate.calibrate import image_coverage

    assert image_coverage(np.array([[1, 1], [639, 1], [1, 479], [639, 479]]), 640, 480) == (4 / 48, 4)
    full = calibrate_camera(observations, (640, 480))
    assert full.corners_covered >= 2 and not any("extrapolated" in w for w in full.warnings)
    mid = {}
    for name, obs in observations.items():
        if obs is None:
            continue
        keep = np.all((obs.img_points > [200, 150]) & (obs.img_points < [440, 330]), axis=1)
        if keep.sum() >= 8:
            mid[name] = dataclasses.replace(obs, obj_points=obs.obj_points[keep], img_points=obs.img_points[keep],
                                            groups=np.asarray(obs.groups)[keep])
    res = calibrate_camera(mid, (640, 480))
    assert res.corners_covered == 0 and any("reach 0 of its 4 corners: the distortion is extrapolated" in w for w in res.warnings)


def _views(capture, tmp_path, n=6, name="views"):
    root, truth = capture
    views = tmp_path / name
    views.mkdir()
    for p in sorted((root / "images").glob("view_*.png"))[:n]:
        (views / p.name).write_bytes(p.read_bytes())
    return views, truth


@pytest.mark.parametrize("wrong", ["aruco-grid:6x7:DICT_4X4_50:2:0.5", "aruco-grid:6x8:DICT_4X4_50:2:0.5"])
def test_a_wrong_board_layout_is_an_error_and_writes_no_file(capture, tmp_path, capsys, wrong):
    """COLSxROWS that put the markers elsewhere than printed: no camera fits the points (RMS of
    hundreds of px; a user got fx 108, fy 509 written with exit 0).  Now an error naming the SPEC."""
    views, _ = _views(capture, tmp_path)
    out = tmp_path / "cam.yaml"
    rc = main(["calibrate", str(views), "--board", wrong, "--out", str(out), "--no-progress", "--plot", "none"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "fit no camera" in err and f"check the board SPEC '{wrong}'" in err and "no camera file written" in err
    assert not out.exists()


def test_a_wrong_dictionary_is_named(capture, tmp_path, capsys):
    views, _ = _views(capture, tmp_path, n=3)
    rc = main(["calibrate", str(views), "--board", "aruco-grid:7x7:DICT_6X6_50:2:0.5", "--out",
               str(tmp_path / "c.yaml"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no DICT_6X6_50 marker decoded" in err and "another dictionary than the SPEC's?" in err


def test_camera_out_is_checked_before_the_work(capture, tmp_path, capsys):
    views, truth = _views(capture, tmp_path, n=3)
    (tmp_path / "adir").mkdir()
    for out, says in ((tmp_path / "adir", "is a folder"), (tmp_path / "cam.yml.gz", "drop the .gz")):
        rc = main(["calibrate", str(views), "--board", truth["board"], "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and says in err and len(err.splitlines()) == 1


def test_board_views_vote_for_the_image_size_and_a_tie_is_an_error(capture, tmp_path, capsys):
    views, truth = _views(capture, tmp_path, n=4)
    # blank frames of another size do not outvote the views that saw the board
    for i in range(6):
        cv2.imwrite(str(views / f"z_blank{i}.png"), np.full((240, 320, 3), 128, np.uint8))
    out = tmp_path / "cam.yaml"
    assert main(["calibrate", str(views), "--board", truth["board"], "--out", str(out), "--no-progress",
                 "--plot", "none"]) == 0
    printed = capsys.readouterr().out
    assert load_camera(out).width == 640 and "calibrated 4 views" in printed
    # as many board views at two sizes: which camera is meant cannot be guessed
    tie = tmp_path / "tie"
    tie.mkdir()
    for i, p in enumerate(sorted(views.glob("view_*.png"))):
        img = cv2.imread(str(p))
        cv2.imwrite(str(tie / p.name), img if i % 2 else cv2.resize(img, (960, 720)))
    rc = main(["calibrate", str(tie), "--board", truth["board"], "--out", str(tmp_path / "t.yaml"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "two image sizes, 2 each" in err


def test_an_image_given_twice_is_one_view_and_names_are_valid_text(capture, tmp_path, capsys):
    import os

    views, truth = _views(capture, tmp_path, n=4)
    latin1 = views / os.fsdecode(b"caf\xe9.png")  # a name from an old share: not valid UTF-8
    (views / "view_00.png").rename(latin1)
    report = tmp_path / "r.json"
    again = views.parent / views.name / ".." / views.name / "view_01.png"
    assert main(["calibrate", str(views), str(again), "--board", truth["board"], "--out", str(tmp_path / "c.yaml"),
                 "--report", str(report), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "calibrated 4 views" in cap.out and "given twice, read once" in cap.err
    text = report.read_text(encoding="utf-8")
    json.loads(text)
    assert "caf\\\\xe9.png" in text and "\\udce9" not in text  # written as caf\xe9.png


def test_zero_distortion_on_a_wide_lens_names_the_flag_not_the_spec(tmp_path, capsys):
    """A wide lens fitted as a pinhole misses by more than 10 px, as a wrong SPEC does: the error
    must say which (a user's correct SPEC was blamed)."""
    from trocarpose.annotate.synthetic import make_capture

    cam = Camera(K=np.array([[600.0, 0, 640], [0, 600, 480], [0, 0, 1]]), dist=np.array([-0.30, 0.09, 0, 0, -0.01]),
                 width=1280, height=960)
    spec = "aruco-grid:7x7:DICT_4X4_50:4:1"
    make_capture(tmp_path / "cap", camera=cam, n_views=8, reference_index=2, board_spec=spec, distance_mm=(22.0, 30.0), board_px_per_mm=50.0)
    rc = main(["calibrate", str(tmp_path / "cap" / "images"), "--board", spec, "--zero-distortion", "--out",
               str(tmp_path / "z.yaml"), "--no-progress", "--plot", "none"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "with --zero-distortion the board points fit no camera" in err and "drop --zero-distortion" in err
    assert not (tmp_path / "z.yaml").exists()


def test_no_board_view_at_all_is_said_so_whatever_the_sizes(tmp_path, capsys):
    for name, shape in (("a.png", (480, 640, 3)), ("b.png", (240, 320, 3))):
        cv2.imwrite(str(tmp_path / name), np.full(shape, 128, np.uint8))
    rc = main(["calibrate", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--board", "aruco-grid:7x7:DICT_4X4_50:2:0.5",
               "--out", str(tmp_path / "c.yaml"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "got 0" in err and "board not found" in err and "two image sizes" not in err
    assert "board views are" not in err


def test_the_default_plot_in_the_image_folder_is_not_read_back_as_a_view(capture, tmp_path, capsys):
    views, truth = _views(capture, tmp_path, n=4)
    args = ["calibrate", str(views), "--board", truth["board"], "--out", str(views / "camera.yaml"), "--no-progress"]
    assert main(args) == 0 and (views / "camera_calibration.png").exists()
    capsys.readouterr()
    assert main(args) == 0
    assert "calibrated 4 views (0 skipped)" in capsys.readouterr().out


def test_an_explicit_plot_in_the_image_folder_reruns(capture, tmp_path, capsys):
    views, truth = _views(capture, tmp_path, n=4)
    args = ["calibrate", str(views), "--board", truth["board"], "--out", str(tmp_path / "c.yaml"), "--plot",
            str(views / "calib.png"), "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 0
    assert "calibrated 4 views (0 skipped)" in capsys.readouterr().out
