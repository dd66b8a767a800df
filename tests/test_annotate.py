"""Real-data annotation (Algorithm 1) end to end on synthetic captures with known trocar poses.

Two capture sessions (board + standing trocar, distorted camera): the first is calibrated with
``trocarpose calibrate``, both are annotated with ``trocarpose annotate`` from 6 keypoints
"clicked" with ±1 px noise in each session's reference image, merged into one BOP dataset.
"""

import json
from pathlib import Path
import os

import cv2
import numpy as np
import pytest

from trocarpose.annotate.algorithm1 import Session, annotate, load_sessions_json
from trocarpose.annotate.board import parse_board
from trocarpose.annotate.pnp import parse_points, pnp_from_points
from trocarpose.annotate.synthetic import make_capture
from trocarpose.camera import load_camera
from trocarpose.cli import main
from trocarpose.datasets import load_bop, load_coco
from trocarpose.errors import TrocarposeError
from trocarpose.geometry import axis_error_deg, rvec_to_R
from trocarpose.render import Renderer, RenderObject
from trocarpose.trocar import make_trocar_mesh, trocar_keypoints


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.getbasetemp() / "annotate_capture"
    if not (root / "truth.json").exists():
        make_capture(root)
    truth_a = json.loads((root / "truth.json").read_text())
    work = tmp_path_factory.mktemp("annotate")
    # Session A: the shared capture plus a photo without the board (must be left out).
    sess_a = work / "session_a"
    sess_a.mkdir()
    for name in truth_a["images"]:
        os.symlink(root / "images" / name, sess_a / name)
    cv2.imwrite(str(sess_a / "zz_no_board.png"), np.full((480, 640, 3), (90, 110, 100), np.uint8))
    # Session B: the trocar placed elsewhere, another reference.
    cap_b = work / "capture_b"
    truth_b = make_capture(cap_b, n_views=6, seed=2, reference_index=2, trocar_xy_mm=(6.0, 11.0),
                           trocar_tilt_deg=25.0, trocar_azimuth_deg=200.0)
    cam = work / "cam.yaml"
    assert main(["calibrate", str(root / "images"), "--board", truth_a["board"], "--out", str(cam), "--no-progress"]) == 0
    out = work / "bop"
    argv = ["annotate", str(sess_a), "--camera", str(cam), "--board", truth_a["board"],
            "--reference", truth_a["reference"], "--correspondences", str(root / "points.json"),
            "--session", f"{cap_b / 'images'}:{truth_b['reference']}:{cap_b / 'points.json'}",
            "--out", str(out), "--no-progress"]
    rc = main(argv)
    return {"rc": rc, "out": out, "cam": cam, "truth": [truth_a, truth_b], "argv": argv, "root": root,
            "sess_a": sess_a, "cap_b": cap_b, "work": work}


def test_every_frame_within_half_a_millimetre_and_a_degree(run):
    assert run["rc"] == 0
    ds = load_bop(run["out"])
    report = json.loads((run["out"] / "annotation_report.json").read_text())
    assert ds.scene_ids == [0, 1] and len(ds) == 20 + 6
    dt, da = [], []
    for sample in ds:
        sess = report["sessions"][sample.scene_id]
        name = next(f["image"] for f in sess["images"] if f["im_id"] == sample.im_id)
        T = np.array(run["truth"][sample.scene_id]["images"][name]["T_cam_trocar"])
        (inst,) = sample.instances
        dt.append(np.linalg.norm(inst.t - T[:3, 3]))
        da.append(float(axis_error_deg(T[:3, :3], inst.R)))
    print(f"annotation: translation error max {max(dt):.3f} mm mean {np.mean(dt):.3f}; "
          f"axis error max {max(da):.3f} deg mean {np.mean(da):.3f}")
    assert max(dt) < 0.5 and max(da) < 1.0


def test_report_lists_images_left_out(run, capsys):
    report = json.loads((run["out"] / "annotation_report.json").read_text())
    assert report["n_images"] == 21 + 6 and report["n_annotated"] == 26
    (left,) = report["left_out"]
    assert left["image"].endswith("zz_no_board.png") and "board not found" in left["reason"]
    a = report["sessions"][0]
    assert a["reference"] == "view_07.png" and len(a["pnp"]["residuals_px"]) == 6 and a["pnp"]["rms_px"] < 1.5
    assert report["undistorted"] is True
    assert (run["out"] / "qa" / "train" / "000000_zz_no_board.jpg").is_file()
    assert len(list((run["out"] / "qa" / "train").glob("*.jpg"))) == 27


def test_dataset_is_undistorted_and_masks_cover_the_trocar(run):
    ds = load_bop(run["out"])
    cam = load_camera(run["cam"])
    assert np.allclose(ds.camera.K, cam.K) and np.all(ds.camera.dist == 0)
    sample = next(s for s in ds if s.scene_id == 0 and s.im_id == 3)
    original = cv2.imread(str(run["sess_a"] / "view_03.png"))
    assert np.array_equal(sample.load_rgb(bgr=True), cam.undistort_image(original))
    # The mask agrees with the true trocar silhouette (rendered at the true pose).
    T = np.array(run["truth"][0]["images"]["view_03.png"]["T_cam_trocar"])
    r = Renderer(640, 480)
    try:
        r.add_mesh("t", make_trocar_mesh())
        inst, _ = r.render_masks(cam.K, [RenderObject("t", T[:3, :3], T[:3, 3])], 640, 480)
    finally:
        r.release()
    m = sample.load_mask(0, visible=True)
    iou = (m & (inst == 1)).sum() / (m | (inst == 1)).sum()
    assert iou > 0.8
    # and the bronze pixels of the image lie inside it
    rgb = sample.load_rgb().astype(int)
    bronze = (rgb[..., 0] - rgb[..., 2]) > 30
    assert bronze[m].mean() > 0.9
    assert bronze[~cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)].sum() < 20


def test_coco_labels_and_models(run):
    coco = load_coco(run["out"] / "train" / "coco.json")
    assert len(coco) == 26
    info = json.loads((run["out"] / "models" / "models_info.json").read_text())
    assert "symmetries_continuous" in info["1"]
    assert (run["out"] / "models" / "obj_000001.ply").is_file()


def test_board_reprojection_threshold_leaves_frames_out(run, tmp_path):
    truth = run["truth"][0]
    sub = tmp_path / "sub"
    sub.mkdir()
    for name in ("view_00.png", "view_05.png", "view_07.png", "view_09.png", "view_11.png"):
        os.symlink(run["root"] / "images" / name, sub / name)
    report = json.loads((run["out"] / "annotation_report.json").read_text())
    errs = {f["image"]: f["board_reproj_px"] for f in report["sessions"][0]["images"] if f["image"] in os.listdir(sub)}
    thr = float(np.median(list(errs.values())))
    thr = max(thr, errs["view_07.png"] + 1e-3)  # the reference itself must pass
    rep = annotate([Session(sub, "view_07.png", run["root"] / "points.json")], load_camera(run["cam"]),
                   parse_board(truth["board"]), tmp_path / "bop", max_reproj_px=thr, progress=False)
    left = {f.image: f.reason for f in rep.sessions[0].left_out}
    assert left == {n: left[n] for n, e in errs.items() if e > thr} and left
    assert all("reprojection error" in r for r in left.values())
    assert len(load_bop(tmp_path / "bop")) == 5 - len(left)


def test_pnp_recovers_an_exact_pose():
    kp = trocar_keypoints()
    names = ["top_outer_0deg", "top_outer_90deg", "top_outer_180deg", "top_outer_270deg",
             "base_outer_0deg", "base_outer_90deg"]
    xyz = np.array([kp[n] for n in names])
    R = rvec_to_R(np.array([2.6, 0.3, -0.2]))
    t = np.array([1.0, -2.0, 25.0])
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    uvw = (xyz @ R.T + t) @ K.T
    pose = pnp_from_points(xyz, uvw[:, :2] / uvw[:, 2:], K)
    assert np.abs(pose.R - R).max() < 1e-6 and np.abs(pose.t - t).max() < 1e-6 and pose.rms_px < 1e-6


@pytest.mark.parametrize("data, match", [
    ({"points": [{"name": "nope", "uv": [1, 2]}] * 1}, "unknown keypoint 'nope'"),
    ({"points": [{"name": n, "uv": [1, 2]} for n in ("top_outer_0deg", "top_outer_90deg", "top_center")]}, "at least 4"),
    ({"points": [{"name": "top_outer_0deg", "uv": [1, "x"]}]}, "uv must be 2 finite numbers"),
    ({"points": [{"name": "top_outer_0deg", "uv": [1, 2]}, {"name": "top_outer_0deg", "uv": [1, 2]}]}, "twice"),
    ({"pts": []}, '"points"'),
    ({"points": [{"name": n, "uv": [300, 250]} for n in ("top_outer_0deg", "top_outer_90deg", "top_outer_180deg",
                                                          "base_outer_0deg")]}, "within a pixel of each other"),
    ({"points": [{"name": n, "uv": [300 + 10 * i, 250 + 5 * i]} for i, n in enumerate(
        ("top_outer_0deg", "top_outer_90deg", "top_outer_180deg", "base_outer_0deg"))]}, "on one line"),
])
def test_bad_points_files(data, match):
    with pytest.raises(TrocarposeError, match=match):
        parse_points(data, trocar_keypoints(), "P.json")


def _err(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_cli_errors_are_one_line(run, tmp_path, capsys):
    argv = run["argv"]
    # An existing annotation is not overwritten silently.
    assert main(argv) == 2 and "--overwrite" in _err(capsys)
    base = ["annotate", str(run["sess_a"]), "--camera", str(run["cam"]), "--out", str(tmp_path / "o"), "--no-progress"]
    pts = str(run["root"] / "points.json")
    assert main(base + ["--board", "checkerboard:7x5:2", "--reference", "view_07.png", "--correspondences", pts]) == 2
    assert "checkerboard" in _err(capsys)
    board = ["--board", run["truth"][0]["board"]]
    assert main(base + board + ["--reference", "missing.png", "--correspondences", pts]) == 2
    assert "reference image not found" in _err(capsys)
    assert main(base + board + ["--reference", "view_07.png"]) == 2
    assert "--correspondences" in _err(capsys)
    assert main(["annotate", "--camera", str(run["cam"]), "--out", str(tmp_path / "o"), *board,
                 "--session", "only:two"]) == 2
    assert "IMAGES_DIR:REFERENCE:POINTS.json" in _err(capsys)
    # The same capture twice would put the same images in two scenes.
    assert main(base + board + ["--reference", "view_07.png", "--correspondences", pts,
                                "--session", f"{run['sess_a']}:view_07.png:{pts}"]) == 2
    assert "given as session 1 and again as session 2" in _err(capsys)
    # Points clicked on another image than the reference are refused, not propagated.
    assert main(base + board + ["--reference", "view_05.png", "--correspondences", pts]) == 2
    assert "clicked on 'view_07.png', but the reference is 'view_05.png'" in _err(capsys)
    # A click outside the reference image (another image's size) is named, not left to PnP.
    d = json.loads((run["root"] / "points.json").read_text())
    far = tmp_path / "far.json"
    far.write_text(json.dumps({**d, "points": [{**q, "uv": [5000.0, 3000.0]} if i == 1 else q
                                              for i, q in enumerate(d["points"])]}))
    assert main(base + board + ["--reference", "view_07.png", "--correspondences", str(far)]) == 2
    assert f"{d['points'][1]['name']!r} at (5000, 3000) lies outside the 640x480" in _err(capsys)
    # A reference whose board is not found cannot anchor the session.
    unnamed = tmp_path / "unnamed.json"
    unnamed.write_text(json.dumps({"points": d["points"]}))
    assert main(base + board + ["--reference", "zz_no_board.png", "--correspondences", str(unnamed)]) == 2
    assert "board not found" in _err(capsys)
    # One mislabelled click (40 px off) would spoil every image: refused, naming the point.
    d["points"][2]["uv"][0] += 40.0
    slipped = tmp_path / "slipped.json"
    slipped.write_text(json.dumps(d))
    assert main(base + board + ["--reference", "view_07.png", "--correspondences", str(slipped)]) == 2
    err = _err(capsys)
    assert "--max-click-rms-px 6" in err and repr(d["points"][2]["name"]) in err, err
    # Two points clicked in each other's place: the swap is named, whichever residual is largest.
    d = json.loads((run["root"] / "points.json").read_text())
    names = [q["name"] for q in d["points"]]
    a, b = names.index("top_outer_0deg"), names.index("top_outer_180deg")
    d["points"][a]["name"], d["points"][b]["name"] = names[b], names[a]
    swapped = tmp_path / "swapped.json"
    swapped.write_text(json.dumps(d))
    assert main(base + board + ["--reference", "view_07.png", "--correspondences", str(swapped)]) == 2
    err = _err(capsys)
    assert "likeliest: 'top_outer_180deg' and 'top_outer_0deg' swapped" in err, err
    # Points on one rim only fit the hub tilted either way (1 in 20 noisy clicks took the mirror):
    # refused, not annotated 100° off.
    rim = tmp_path / "rim.json"
    rim.write_text(json.dumps({**d, "points": [q for q in json.loads((run["root"] / "points.json").read_text())["points"]
                                               if q["name"].startswith("top_outer")]}))
    assert main(base + board + ["--reference", "view_07.png", "--correspondences", str(rim)]) == 2
    assert "all lie in one plane of the model" in _err(capsys)
    assert not (tmp_path / "o" / "train").exists()


def test_overwrite_never_deletes_an_input(run, tmp_path, capsys):
    """Photos kept in OUT/train, a camera file kept as OUT/camera.json, or a folder there that is
    not an earlier annotation: refused, with or without --overwrite, before anything is deleted."""
    import shutil

    board, pts = ["--board", run["truth"][0]["board"]], str(run["root"] / "points.json")
    data = tmp_path / "data"
    shutil.copytree(run["root"] / "images", data / "train")
    photos = sorted(p.name for p in (data / "train").iterdir())
    for extra in ([], ["--overwrite"]):
        argv = ["annotate", str(data / "train"), "--camera", str(run["cam"]), *board, "--reference", "view_07.png",
                "--correspondences", pts, "--out", str(data), "--no-progress", *extra]
        assert main(argv) == 2
        assert f"{data / 'train'}: is an input of this run" in _err(capsys)
        assert sorted(p.name for p in (data / "train").iterdir()) == photos
    kept = tmp_path / "kept"
    kept.mkdir()
    shutil.copy(run["cam"], kept / "camera.json")  # the user's calibration (OpenCV YAML) under that name
    before = (kept / "camera.json").read_bytes()
    argv = ["annotate", str(run["sess_a"]), "--camera", str(kept / "camera.json"), *board, "--reference", "view_07.png",
            "--correspondences", pts, "--out", str(kept), "--no-progress", "--overwrite"]
    assert main(argv) == 2 and "is an input of this run" in _err(capsys)
    assert (kept / "camera.json").read_bytes() == before
    other = tmp_path / "other"
    (other / "train").mkdir(parents=True)
    (other / "train" / "notes.txt").write_text("mine")
    argv = ["annotate", str(run["sess_a"]), "--camera", str(run["cam"]), *board, "--reference", "view_07.png",
            "--correspondences", pts, "--out", str(other), "--no-progress", "--overwrite"]
    assert main(argv) == 2 and "not an earlier annotation (it holds 1 item that is not a BOP scene" in _err(capsys)
    assert (other / "train" / "notes.txt").read_text() == "mine"
    # what a killed run leaves (images, no scene files yet), with a file browser's litter: redone
    killed = tmp_path / "killed"
    (killed / "train" / "000000" / "rgb").mkdir(parents=True)
    shutil.copy(run["root"] / "images" / "view_07.png", killed / "train" / "000000" / "rgb" / "000000.png")
    (killed / "train" / ".DS_Store").write_bytes(b"\0")
    argv[argv.index(str(other))] = str(killed)
    assert main(argv) == 0 and len(load_bop(killed)) > 0


def test_clicks_on_an_exif_turned_phone_photo(run, tmp_path, capsys):
    """A reference stored landscape with EXIF orientation 6 (a phone held upright): clicks taken in
    a viewer, which shows it turned, are refused until POINTS.json says so, then mapped back."""
    import shutil

    from PIL import Image

    root, truth = run["root"], run["truth"][0]
    sess = tmp_path / "phone"
    shutil.copytree(root / "images", sess)
    ref = sess / truth["reference"]
    im = Image.open(ref).convert("RGB")
    exif = im.getexif()
    exif[0x0112] = 6
    jpg = ref.with_suffix(".jpg")
    im.save(jpg, quality=97, exif=exif.tobytes())
    ref.unlink()
    W, H = im.size
    d = json.loads((root / "points.json").read_text())
    # as a viewer shows it: turned 90° clockwise, so stored (u, v) is seen at (H - 1 - v, u)
    shown = [{**q, "uv": [H - 1 - q["uv"][1], q["uv"][0]]} for q in d["points"]]
    base = ["annotate", str(sess), "--camera", str(run["cam"]), "--board", truth["board"], "--reference", jpg.name,
            "--no-progress"]
    pts = tmp_path / "shown.json"
    pts.write_text(json.dumps({"points": shown, "image": jpg.name}))
    assert main(base + ["--correspondences", str(pts), "--out", str(tmp_path / "a")]) == 2
    err = _err(capsys)
    assert f"{jpg.name} has EXIF orientation 6, so viewers show it turned ({H}x{W})" in err and "exif_oriented" in err
    pts.write_text(json.dumps({"points": shown, "image": jpg.name, "exif_oriented": True}))
    out = tmp_path / "b"
    assert main(base + ["--correspondences", str(pts), "--out", str(out)]) == 0
    capsys.readouterr()
    report = json.loads((out / "annotation_report.json").read_text())
    ds = load_bop(out)
    worst = 0.0
    for sample in ds:
        name = next(f["image"] for f in report["sessions"][0]["images"] if f["im_id"] == sample.im_id)
        T = np.array(truth["images"][Path(name).with_suffix(".png").name]["T_cam_trocar"])
        worst = max(worst, float(np.linalg.norm(sample.instances[0].t - T[:3, 3])))
    assert len(ds) == len(truth["images"]) and worst < 0.5


def test_gui_without_highgui_explains_what_to_install(run, tmp_path, capsys):
    try:
        cv2.namedWindow("probe")
        cv2.destroyWindow("probe")
        pytest.skip("this OpenCV has window support")
    except cv2.error:
        pass
    argv = ["annotate", str(run["sess_a"]), "--camera", str(run["cam"]), "--board", run["truth"][0]["board"],
            "--reference", "view_07.png", "--correspondences", str(tmp_path / "new.json"), "--gui",
            "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = _err(capsys)
    assert "opencv-python" in err and "headless" in err
    from importlib.metadata import version

    assert f"opencv-python=={version('opencv-python-headless')}'" in err  # a release pip can install
    # --gui alone (no --correspondences) is the same refusal, not a demand for a points file
    assert main(argv[:argv.index("--correspondences")] + argv[argv.index("--gui"):]) == 2
    assert "headless" in _err(capsys)


def test_sessions_json(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"sessions": [
        {"images": "a", "reference": "r.png", "points": "p.json"},
        {"images": "/abs/b", "reference": "x.png", "points": "q.json", "camera": "cam.yaml"}]}))
    a, b = load_sessions_json(tmp_path / "s.json")
    assert a.images_dir == tmp_path / "a" and a.points == tmp_path / "p.json" and a.camera is None
    assert str(b.images_dir) == "/abs/b" and b.camera == tmp_path / "cam.yaml"
    (tmp_path / "bad.json").write_text("[{}]")
    with pytest.raises(TrocarposeError, match="session 0 needs"):
        load_sessions_json(tmp_path / "bad.json")


def test_custom_cad_model_with_keypoints_file(run, tmp_path, capsys):
    sub = tmp_path / "sub"
    sub.mkdir()
    for name in ("view_06.png", "view_07.png", "view_08.png"):
        os.symlink(run["root"] / "images" / name, sub / name)
    cad = tmp_path / "my_trocar.stl"
    make_trocar_mesh().export(cad)
    kp = tmp_path / "kp.json"
    kp.write_text(json.dumps({k: v.tolist() for k, v in trocar_keypoints().items()}))
    argv = ["annotate", str(sub), "--camera", str(run["cam"]), "--board", run["truth"][0]["board"],
            "--reference", "view_07.png", "--correspondences", str(run["root"] / "points.json"),
            "--model", str(cad), "--out", str(tmp_path / "bop"), "--no-progress"]
    # Without --keypoints a custom model has no named keypoints: the names are refused, clearly.
    assert main(argv) == 2 and "unknown keypoint" in _err(capsys)
    assert main(argv + ["--keypoints", str(kp)]) == 0
    ds = load_bop(tmp_path / "bop")
    assert len(ds) == 3
    info = json.loads((tmp_path / "bop" / "models" / "models_info.json").read_text())["1"]
    assert info["symmetries_continuous"][0]["axis"] == [0, 0, 1]  # the exported trocar is round
    for s, name in zip(ds, ("view_06.png", "view_07.png", "view_08.png")):
        T = np.array(run["truth"][0]["images"][name]["T_cam_trocar"])
        assert np.linalg.norm(s.instances[0].t - T[:3, 3]) < 0.5
        assert axis_error_deg(T[:3, :3], s.instances[0].R) < 1.0


def test_ctrl_c_leaves_a_usable_dataset_of_the_images_done(run, tmp_path, monkeypatch, capsys):
    from ctrl_c import ctrl_c_on_call
    from trocarpose.annotate import algorithm1

    monkeypatch.setattr(algorithm1, "estimate_board_pose", ctrl_c_on_call(algorithm1.estimate_board_pose, 5))
    argv = list(run["argv"])
    argv[argv.index("--out") + 1] = str(tmp_path / "bop")
    assert main(argv) == 130
    captured = capsys.readouterr()
    assert "interrupted" in captured.err
    assert "interrupted: 2 of the sessions' 27 images were gone through" in captured.out + captured.err
    ds = load_bop(tmp_path / "bop")
    report = json.loads((tmp_path / "bop" / "annotation_report.json").read_text())
    # calls 1-2 are the two sessions' reference boards, 3-4 the first two images; the fifth is stopped
    assert len(ds) == 2 and report["interrupted"] is True and report["n_images"] == 2 and report["n_annotated"] == 2


def test_a_validation_set_annotated_from_the_same_photos_is_named(run, tmp_path):
    """`cp -r real_bop real_val` (or a re-annotation of the same capture) holds the training
    photos in other files: the trainers' check names it from annotation_report.json."""
    import shutil

    from trocarpose.datasets.bop import same_origin

    copy = tmp_path / "real_val"
    shutil.copytree(run["out"], copy)
    why = same_origin([run["out"]], None, [copy], None)
    assert why and "was annotated from the photos" in why and "view_" in why
    report = json.loads((run["out"] / "annotation_report.json").read_text())
    assert all(Path(s["images_dir_resolved"]).is_absolute() for s in report["sessions"])
    # a set annotated from other photos (session B's alone) is not the same
    other = tmp_path / "other"
    shutil.copytree(run["out"], other)
    r = json.loads((other / "annotation_report.json").read_text())
    r["sessions"] = r["sessions"][1:]
    (other / "annotation_report.json").write_text(json.dumps(r))
    keep_a = tmp_path / "only_a"
    shutil.copytree(run["out"], keep_a)
    r = json.loads((keep_a / "annotation_report.json").read_text())
    r["sessions"] = r["sessions"][:1]
    (keep_a / "annotation_report.json").write_text(json.dumps(r))
    assert same_origin([keep_a], None, [other], None) is None


def test_same_origin_reads_only_the_split_and_the_folders_a_report_names(run, tmp_path):
    """A report names its split: a root whose val split another run wrote is not "the same photos"
    as its train split; a report's folder as typed (relative, from before the resolved one was kept)
    says nothing about which photos those were."""
    import shutil

    from trocarpose.datasets.bop import same_origin

    root = tmp_path / "root"
    shutil.copytree(run["out"], root)
    report = json.loads((root / "annotation_report.json").read_text())
    assert report["split"] == "train"
    shutil.copytree(root / "train", root / "val")  # as if a second capture were annotated into val
    assert same_origin([root], "train", [root], "val") is None
    old = tmp_path / "old"
    shutil.copytree(run["out"], old)
    r = json.loads((old / "annotation_report.json").read_text())
    for s in r["sessions"]:
        s.pop("images_dir_resolved")
        s["images_dir"] = "photos"
    (old / "annotation_report.json").write_text(json.dumps(r))
    old2 = tmp_path / "elsewhere" / "old2"
    shutil.copytree(old, old2)
    assert same_origin([old], None, [old2], None) is None


def test_a_second_split_beside_the_first_loses_nothing(run, tmp_path, capsys):
    """Session B's photos into val beside the train split: nothing of train goes (its scenes,
    QA overlays and report stay), a same-photos val set is still named, and repeating the val run
    needs --overwrite, which replaces val alone."""
    import shutil

    from trocarpose.datasets.bop import same_origin

    root = tmp_path / "root"
    shutil.copytree(run["out"], root)
    argv = list(run["argv"])
    argv[argv.index("--out") + 1] = str(root)
    i = argv.index("--session")
    b_dir, b_ref, b_points = argv[i + 1].split(":")
    val = ["annotate", b_dir, "--camera", argv[argv.index("--camera") + 1], "--board", argv[argv.index("--board") + 1],
           "--reference", b_ref, "--correspondences", b_points, "--out", str(root), "--split", "val", "--no-progress"]
    train_before = sorted(p.relative_to(root) for p in (root / "train").rglob("*"))
    assert main(val) == 0  # a new split needs no --overwrite
    assert sorted(p.relative_to(root) for p in (root / "train").rglob("*")) == train_before
    assert len(list((root / "qa" / "train").glob("*.jpg"))) == 27 and len(list((root / "qa" / "val").glob("*.jpg"))) == 6
    report = json.loads((root / "annotation_report.json").read_text())
    assert report["split"] == "val" and report["n_annotated"] == 6
    assert report["other_splits"]["train"]["n_annotated"] == 26  # the train run's report, as it was
    assert len(load_bop(root, "train")) == 26 and len(load_bop(root, "val")) == 6
    # session B is in both splits: the trainers' check still finds it, from the kept train report
    why = same_origin([root], "train", [root], "val")
    assert why and "was annotated from the photos" in why
    capsys.readouterr()
    assert main(val) == 2  # again, without --overwrite: refused, naming what stays
    err = capsys.readouterr().err
    assert "already holds the split 'val'; pass --overwrite" in err and "the split train stays" in err
    assert main(val + ["--overwrite"]) == 0
    assert sorted(p.relative_to(root) for p in (root / "train").rglob("*")) == train_before
    report = json.loads((root / "annotation_report.json").read_text())
    assert set(report["other_splits"]) == {"train"} and len(list((root / "qa" / "val").glob("*.jpg"))) == 6
    # another CAD model for the same obj_id would change what train's poses are poses of: refused
    import trimesh

    from trocarpose.trocar import TROCAR_23G

    trimesh.creation.cylinder(radius=1.5, height=2.0).export(tmp_path / "other.ply")
    kp = {k: np.asarray(v).tolist() for k, v in trocar_keypoints(TROCAR_23G).items()}
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    capsys.readouterr()
    assert main(val + ["--overwrite", "--model", str(tmp_path / "other.ply"), "--keypoints", str(tmp_path / "kp.json")]) == 2
    assert "annotated with another model for obj_id 1" in capsys.readouterr().err
    assert len(load_bop(root, "val")) == 6  # refused before anything was removed
    # the dataset's own model file is the same model, though its bytes need not be the CAD's
    assert main(val + ["--overwrite", "--model", str(root / "models" / "obj_000001.ply"), "--keypoints",
                       str(tmp_path / "kp.json")]) == 0
    # copies of the training photos in another folder: the same pictures, named as such
    copy = tmp_path / "copy_of_b"
    copy.mkdir()
    for f in Path(b_dir).iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    capsys.readouterr()
    assert main([str(copy) if x == b_dir else x for x in val] + ["--overwrite"]) == 0
    why = same_origin([root], "train", [root], "val")
    assert why and "split val of" in why and "copies of the photos split train of" in why and "byte for byte" in why
    # a split named like one of the root's own files would be written over it
    for name in ("camera.json", "annotation_report.json", "qa", "models"):
        assert main(val[:-3] + ["--split", name, "--overwrite", "--no-progress"]) == 2
        assert "not a valid split name" in capsys.readouterr().err
    assert (root / "annotation_report.json").is_file() and (root / "camera.json").is_file()


def test_a_second_split_of_another_image_size_is_refused(run, tmp_path, capsys):
    """One dataset, one image size (its camera.json): an 800x600 capture beside the 640x480
    train split would make train unreadable; refused before anything is written."""
    import shutil

    from trocarpose.annotate.synthetic import make_capture
    from trocarpose.camera import Camera, save_camera

    root = tmp_path / "root"
    shutil.copytree(run["out"], root)
    cam = Camera(K=np.array([[1250.0, 0, 399.5], [0, 1250.0, 299.5], [0, 0, 1]]), width=800, height=600, dist=np.zeros(5))
    truth = make_capture(tmp_path / "capC", camera=cam, n_views=3, seed=3, reference_index=1)
    save_camera(cam, tmp_path / "capC.yaml")
    argv = list(run["argv"])
    before = (root / "camera.json").read_text()
    capsys.readouterr()
    rc = main(["annotate", str(tmp_path / "capC" / "images"), "--camera", str(tmp_path / "capC.yaml"),
               "--board", argv[argv.index("--board") + 1], "--reference", truth["reference"],
               "--correspondences", str(tmp_path / "capC" / "points.json"), "--out", str(root), "--split", "val",
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "is 640x480 images, these 800x600" in err, err
    assert (root / "camera.json").read_text() == before and not (root / "val").exists()
    assert len(load_bop(root, "train")) == 26


def test_a_damaged_or_older_report_beside_a_second_split(run, tmp_path, capsys):
    """A report's "qa" entries name files straight in qa/ or nothing ("qa/.." once made
    --overwrite remove the whole root); a report from before reports named their split is the
    root's only split's, kept when another split is added (the same-photos check reads it)."""
    import shutil

    from trocarpose.datasets.bop import same_origin

    argv = list(run["argv"])
    i = argv.index("--session")
    b_dir, b_ref, b_points = argv[i + 1].split(":")
    val = ["annotate", b_dir, "--camera", argv[argv.index("--camera") + 1], "--board", argv[argv.index("--board") + 1],
           "--reference", b_ref, "--correspondences", b_points, "--split", "val", "--no-progress"]
    # older report: no "split" key
    old = tmp_path / "old"
    shutil.copytree(run["out"], old)
    r = json.loads((old / "annotation_report.json").read_text())
    r.pop("split")
    (old / "annotation_report.json").write_text(json.dumps(r))
    assert main(val + ["--out", str(old)]) == 0
    report = json.loads((old / "annotation_report.json").read_text())
    assert report["other_splits"]["train"]["n_annotated"] == 26
    assert "was annotated from the photos" in (same_origin([old], "train", [old], "val") or "")
    # damaged: a val image's qa entry pointing out of qa/
    r = json.loads((old / "annotation_report.json").read_text())
    r["sessions"][0]["images"][0]["qa"] = "qa/.."
    (old / "annotation_report.json").write_text(json.dumps(r))
    assert main(val + ["--out", str(old), "--overwrite"]) == 0
    assert len(load_bop(old, "train")) == 26 and len(load_bop(old, "val")) == 6


def test_another_object_goes_beside_with_its_own_obj_id(run, tmp_path, capsys):
    import shutil

    import trimesh

    from trocarpose.trocar import TROCAR_23G

    root = tmp_path / "root"
    shutil.copytree(run["out"], root)
    argv = list(run["argv"])
    i = argv.index("--session")
    b_dir, b_ref, b_points = argv[i + 1].split(":")
    trimesh.creation.cylinder(radius=1.5, height=2.0).export(tmp_path / "other.ply")
    kp = {k: np.asarray(v).tolist() for k, v in trocar_keypoints(TROCAR_23G).items()}
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    assert main(["annotate", b_dir, "--camera", argv[argv.index("--camera") + 1], "--board",
                 argv[argv.index("--board") + 1], "--reference", b_ref, "--correspondences", b_points, "--out", str(root),
                 "--split", "val", "--model", str(tmp_path / "other.ply"), "--keypoints", str(tmp_path / "kp.json"),
                 "--obj-id", "2", "--no-progress"]) == 0
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert set(info) == {"1", "2"}  # the train split's model stays beside the new one
    gt = json.loads((root / "val" / "000000" / "scene_gt.json").read_text())
    assert {g["obj_id"] for v in gt.values() for g in v} == {2}


def test_the_same_photos_check_reads_no_photo_without_one_to_compare(run, tmp_path, monkeypatch):
    """A synthetic (or any unannotated) validation set: nothing to compare the training photos
    with, so none is read (a real training set's photos are gigabytes, at every trainer start)."""
    import shutil

    from trocarpose.datasets import bop

    plain = tmp_path / "plain"
    shutil.copytree(run["out"], plain)
    (plain / "annotation_report.json").unlink()
    calls = []
    real = bop._file_digest
    monkeypatch.setattr(bop, "_file_digest", lambda p: calls.append(p) or real(p))
    assert bop.same_origin([run["out"]], None, [plain], None) is None and calls == []
