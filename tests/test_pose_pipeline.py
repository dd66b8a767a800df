"""Pose network end to end: shapes, a few training steps, train -> export (ORT parity) -> inference
without torch, and the SO(3) codebook mode.  Uses a tiny BOP dataset of projected trocar
silhouettes written with the real BOP writer (no renderer needed)."""

import json
import shutil
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from trocarpose.camera import Camera  # noqa: E402
from trocarpose.datasets.bop import BopWriter, calc_2d_bbox  # noqa: E402
from trocarpose.geometry import R_from_axis  # noqa: E402
from trocarpose.pose.refine import revolution_profile, ring_points, silhouette  # noqa: E402
from trocarpose.trocar.model import make_trocar_mesh  # noqa: E402
from trocarpose.trocar.cad import write_bop_models  # noqa: E402
from trocarpose.types import Detection  # noqa: E402
from trocarpose.models import default_model_dir  # noqa: E402

CAM = Camera(K=np.array([[420.0, 0, 159.5], [0, 420.0, 119.5], [0, 0, 1]]), width=320, height=240)


def random_pose(rng):
    z = rng.uniform(40.0, 70.0)
    uv = rng.uniform([60, 50], [260, 190])
    t = CAM.unproject(uv[None], z)[0]
    tilt, az = np.radians(rng.uniform(0, 60)), rng.uniform(0, 2 * np.pi)
    axis = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    return R_from_axis(axis), t


def draw(rng, mesh, ring, n_obj):
    img = rng.integers(150, 230, (CAM.height, CAM.width, 3)).astype(np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 3)
    insts = []
    for _ in range(n_obj):
        R, t = random_pose(rng)
        sil = silhouette(ring, t, R[:, 2], CAM.K, max(CAM.width, CAM.height))[: CAM.height, : CAM.width]
        top = t + R[:, 2] * 1.7672
        uv_top = CAM.project(top[None])[0]
        m = sil > 0.5
        img[m] = (40, 70, 110)  # bronze-ish, BGR
        cv2.circle(img, (int(uv_top[0]), int(uv_top[1])), 2, (10, 10, 10), -1)
        uv = CAM.project(mesh.vertices @ R.T + t)
        insts.append({"R": R, "t": t, "mask": m, "mask_visib": m, "bbox_obj": calc_2d_bbox(uv[:, 0], uv[:, 1])})
    return img, insts


def make_dataset(root: Path, n_images: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    mesh = make_trocar_mesh(sections=32)
    ring = ring_points(revolution_profile(mesh.vertices))
    write_bop_models(root / "models", mesh)
    with BopWriter(root, "train", CAM, rgb_ext=".png") as w:
        for _ in range(n_images):
            img, insts = draw(rng, mesh, ring, 2)
            w.add_image(img, CAM.K, insts, bgr=True)
    return root


@pytest.fixture(scope="module")
def tiny_bop(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("bop"), 16, seed=5)


@pytest.fixture(scope="module")
def tiny_val(tmp_path_factory):  # other images: validating on the training ones is refused
    return make_dataset(tmp_path_factory.mktemp("bop_val"), 8, seed=6)


def test_network_shapes_and_unit_embeddings():
    from trocarpose.pose.network import CodebookMLP, PoseNet

    net = PoseNet(emb_dim=32).eval()
    mask, emb, delta, axis = net(torch.randn(3, 5, 64, 64))
    assert mask.shape == (3, 2, 64, 64) and emb.shape == (3, 32) and delta.shape == (3, 3) and axis.shape == (3, 3)
    torch.testing.assert_close(emb.norm(dim=1), torch.ones(3))
    code = CodebookMLP(3, 32)(torch.nn.functional.normalize(torch.randn(10, 3), dim=1))
    assert code.shape == (10, 32)
    torch.testing.assert_close(code.norm(dim=1), torch.ones(10))
    assert CodebookMLP(6, 32)(torch.randn(4, 6)).shape == (4, 32)


def test_few_training_steps_decrease_the_loss(tiny_bop):
    from trocarpose.pose.codebook import build_codebook
    from trocarpose.pose.data import CropCache, PoseCropDataset, build_cache
    from trocarpose.pose.losses import mask_loss, multi_positive_infonce, positives_mask, translation_loss
    from trocarpose.pose.network import CodebookMLP, PoseNet

    torch.manual_seed(0)
    cache = CropCache([build_cache(tiny_bop, "train", tiny_bop / "cache", progress=False)])
    ds = PoseCropDataset(cache, train=True, seed=1)
    batch = torch.utils.data.default_collate([ds[i] for i in range(16)])
    entries = torch.as_tensor(build_codebook("s2", 500, 120.0), dtype=torch.float32)
    net, mlp = PoseNet(emb_dim=32), CodebookMLP(3, 32)
    opt = torch.optim.Adam(list(net.parameters()) + list(mlp.parameters()), 2e-3)
    pos = positives_mask(batch["axis"], entries, 9.0)

    def loss_fn():
        mask, emb, delta, _ = net(batch["x"])
        return (multi_positive_infonce(emb, mlp(entries), pos, 0.1) + mask_loss(mask, batch["mask"])
                + 0.5 * translation_loss(delta, batch["delta"]))

    first = float(loss_fn().detach())
    for _ in range(12):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    net.eval()  # BN running stats after only 12 steps are poor: compare in train mode
    net.train()
    assert float(loss_fn().detach()) < 0.8 * first


def _train(tiny_bop, out, codebook="s2", epochs=1, val=None, codebook_size=0, **extra):
    from trocarpose.pose.train import train_pose

    args = Namespace(data=[str(tiny_bop)], out=str(out), epochs=epochs, batch=8, device="cpu", resume=False,
                     seed=0, workers=0, val=val, val_split=None, val_fraction=0.2, split="train", lr=2e-3,
                     crop_size=64, context=2.0, codebook=codebook, codebook_spacing=6.0, codebook_size=codebook_size,
                     codebook_cap="auto", emb_dim=32, temperature=0.07, pos_radius=1.5, min_visib=0.3,
                     cache_dir=str(tiny_bop / "cache"), threads=2, steps_per_epoch=3, max_minutes=0.0, **extra)
    assert train_pose(args) == 0
    return args


def test_train_export_and_infer_without_torch(tiny_bop, tiny_val, tmp_path):
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.export import export_pose

    run = tmp_path / "run"
    args = _train(tiny_bop, run, val=[str(tiny_val)])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["kind"] == "pose"
    assert (run / "metrics.csv").exists() and (run / "metrics.png").exists()
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["kind"] == "pose" and ck["epoch"] == 0
    # resumable: one more epoch continues from the checkpoint
    args.resume, args.epochs = True, 2
    from trocarpose.pose.train import train_pose

    assert train_pose(args) == 0
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 1

    models = tmp_path / "models"
    export_pose(run, models / "pose.onnx")
    pj = json.loads((models / "pose.json").read_text())
    assert pj["parity_max_abs_diff"] <= 1e-4 and pj["refine"]["dof"] in (3, 5)
    assert set(pj["calibration"]["refine"]["val_trans_err_mm"]) == {"none", "3", "5"}
    assert pj["axis_mode"] in ("codebook", "restricted", "regression") and pj["calibration"]["n_val"] > 0
    assert pj["tta"] in ("none", "flip4", "d4", "rot4") and len(pj["delta_bias"]) == 3
    assert any("tta=d4" in k for k in pj["calibration"]["val_axis_mean_deg"])
    assert (models / "pose_codebook.npz").exists()
    # the shipped augmentation can be forced at export (CLI: export RUNDIR --tta d4); the read-out is
    # still chosen on validation under it
    from trocarpose.cli import main

    assert main(["export", str(run), "--out", str(tmp_path / "m_d4" / "pose.onnx"), "--tta", "d4", "--recrop"]) == 0
    pj_d4 = json.loads((tmp_path / "m_d4" / "pose.json").read_text())
    assert pj_d4["tta"] == "d4"
    # position-uncertainty factors are calibrated for each multi-view augmentation, none for "none"
    assert set(pj_d4["position_uncertainty"]) == {"flip4", "d4", "rot4"}
    assert all(v["k_dxy"] > 0 and v["k_dz"] > 0 and v["visibility_power"] >= 0
               for v in pj_d4["position_uncertainty"].values())
    assert pj_d4["recrop"]["enabled"] and abs(pj_d4["recrop"]["box_log_scale"]) < 0.5
    assert not json.loads((models / "pose.json").read_text())["recrop"]["enabled"]  # off unless asked for
    with pytest.raises(TrocarposeError, match="--recrop needs"):  # no position uncertainty without TTA
        export_pose(run, tmp_path / "m_none" / "pose.onnx", tta="none", recrop=True)
    with pytest.raises(TrocarposeError, match="choose from"):
        export_pose(run, tmp_path / "m_bad" / "pose.onnx", tta="d8")

    code = f"""
import sys, json, numpy as np, cv2
from trocarpose.pose import PoseEstimator
from trocarpose.camera import Camera
from trocarpose.types import Detection
from trocarpose.datasets.bop import load_bop
est = PoseEstimator.from_dir({str(models)!r})
s = load_bop({str(tiny_bop)!r}, 'train')[0]
img = s.load_rgb(bgr=True)
dets = [Detection(i.bbox_obj, 0.9) for i in s.instances]
out = est.estimate(img, s.camera, dets)
out2 = est.estimate(img, s.camera, dets, prior_axes=[s.instances[0].axis, None], knn=20, refine=False)
out3 = PoseEstimator.from_dir({str(models)!r}, tta='d4').estimate(img, s.camera, dets)
assert len(out) == 2 and len(out2) == 2 and len(out3) == 2
for p in out3:  # d4: a finite, positive 1-sigma position uncertainty; without TTA none
    assert p.position_uncertainty_mm.shape == (3,) and np.all(p.position_uncertainty_mm > 0)
out4 = PoseEstimator.from_dir({str(models)!r}, tta='none').estimate(img, s.camera, dets)
assert all(p.position_uncertainty_mm is None for p in out4)
# the second, re-centred pass (exported on in m_d4): the axis and score stay the first pass's, the
# position is one of the two passes'
rc = PoseEstimator.from_dir({str(tmp_path / "m_d4")!r})
assert rc.will_recrop() and not rc.will_recrop(False)
r1, r0 = rc.estimate(img, s.camera, dets), rc.estimate(img, s.camera, dets, recrop=False)
for p, q in zip(r1, r0):
    assert np.array_equal(p.axis, q.axis) and p.score == q.score
    assert p.extras["recrop"]["position_from"] in ("recrop", "detector box") and len(p.extras["recrop"]["box"]) == 4
    assert (p.extras["recrop"]["position_from"] == "detector box") == np.array_equal(p.position_mm, q.position_mm)
assert "recrop" not in r0[0].extras
# an implausible first pose (the model reaching behind the camera) keeps its first pass
from trocarpose.types import TrocarPose
bad = TrocarPose(position_mm=np.array([0.0, 0.0, 0.5]), axis=np.array([0.0, 0.0, -1.0]), score=0.5, detection=dets[0])
assert rc._recrop_box(bad, s.camera) is None
from trocarpose.errors import TrocarposeError
import json as _json, pathlib
cfg = _json.loads(pathlib.Path({str(tmp_path / "m_d4" / "pose.json")!r}).read_text())
for junk in ({{"enabled": "false", "box_log_scale": 0.1}}, {{"enabled": True, "box_log_scale": None}}, {{"enabled": True, "box_log_scale": "x"}}):
    try:
        PoseEstimator({str(tmp_path / "m_d4" / "pose.onnx")!r}, {{**cfg, "recrop": junk}},
                      dict(np.load({str(tmp_path / "m_d4" / "pose_codebook.npz")!r})))
    except TrocarposeError as exc:
        assert '"recrop" must be' in str(exc)
    else:
        raise AssertionError(junk)
pu = cfg["position_uncertainty"]
try:  # a visibility power that is not a number in [0, 10]
    PoseEstimator({str(tmp_path / "m_d4" / "pose.onnx")!r}, {{**cfg, "position_uncertainty": {{**pu, "d4": {{**pu["d4"], "visibility_power": -1}}}}}},
                  dict(np.load({str(tmp_path / "m_d4" / "pose_codebook.npz")!r})))
except TrocarposeError as exc:
    assert "visibility_power" in str(exc)
else:
    raise AssertionError("visibility_power -1 accepted")
for p in out + out2 + out3:
    assert np.all(np.isfinite(p.position_mm)) and abs(np.linalg.norm(p.axis) - 1) < 1e-9
    assert 0 <= p.score <= 1 and np.isfinite(p.axis_uncertainty_deg)
    json.dumps(p.extras)
assert est.estimate(img, s.camera, []) == []
assert 'torch' not in sys.modules, 'inference imported torch'
print('OK')
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "OK" in r.stdout


def test_import_pose_estimator_does_not_import_torch():
    code = "import sys\nfrom trocarpose.pose import PoseEstimator\nassert 'torch' not in sys.modules\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_so3_codebook_mode_runs(tiny_bop, tiny_val, tmp_path):
    from trocarpose.pose.export import export_pose
    from trocarpose.pose.estimator import PoseEstimator
    from trocarpose.datasets.bop import load_bop

    run = tmp_path / "run_so3"
    _train(tiny_bop, run, codebook="so3", codebook_size=1500, val=[str(tiny_val)])
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["codebook"] == "so3"
    assert "val_rotation_mean" in (run / "metrics.csv").read_text().splitlines()[0].split(",")  # what it reads out
    export_pose(run, tmp_path / "m" / "pose.onnx")
    est = PoseEstimator.from_dir(tmp_path / "m")
    s = load_bop(tiny_bop, "train")[1]
    out = est.estimate(s.load_rgb(bgr=True), s.camera, [Detection(i.bbox_obj, 1.0) for i in s.instances])
    R = out[0].rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(R[:, 2], out[0].axis, atol=1e-9)
    # A mirrored crop shows a chiral object as one that does not exist: mirrored views are refused
    # for so3, at export and at inference; the crop's rotations are fine, and the stream's default
    # flip4 becomes rot4.
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.estimator import MirroredViewsError
    from trocarpose.track.tracker import load_models

    # calibrated without mirrored views, and chosen on the whole rotation's error
    pj = json.loads((tmp_path / "m" / "pose.json").read_text())
    assert pj["tta"] in ("none", "rot4") and set(pj["position_uncertainty"]) == {"rot4"}
    assert pj["calibration"]["val_rotation_mean_deg"] and pj["calibration"]["val_axis_mean_deg"]
    assert all("tta=flip4" not in k and "tta=d4" not in k for k in pj["calibration"]["val_rotation_mean_deg"])
    with pytest.raises(TrocarposeError, match="mirrors the crop"):
        export_pose(run, tmp_path / "m2" / "pose.onnx", tta="d4")
    for tta in ("flip4", "d4"):
        with pytest.raises(MirroredViewsError, match="so3 codebook takes none or rot4"):
            PoseEstimator.from_dir(tmp_path / "m", tta=tta)
    est4 = PoseEstimator.from_dir(tmp_path / "m", tta="rot4")
    out4 = est4.estimate(s.load_rgb(bgr=True), s.camera, [Detection(i.bbox_obj, 1.0) for i in s.instances])
    assert np.all(np.isfinite(out4[0].position_mm))
    (tmp_path / "m" / "detector.onnx").write_bytes((default_model_dir() / "detector.onnx").read_bytes())
    # kept at its trained scale: these flat 40-70 mm trocars are not the 100-200 mm ones the focal
    # length rescaling of the shipped detector assumes (a config that states no hash is not known
    # as the shipped one)
    det_cfg = json.loads((default_model_dir() / "detector.json").read_text())
    det_cfg.pop("onnx_sha256", None)
    (tmp_path / "m" / "detector.json").write_text(json.dumps(det_cfg))
    _, est_track = load_models(tmp_path / "m", tta="flip4")
    assert est_track.tta == "rot4"
    # a full-rotation prior restricts the search around the rotation, not only its axis: with the
    # same axis at a roll 120° from the unrestricted answer, the answer stays near the prior's roll
    Rz = np.array([[-0.5, -np.sqrt(0.75), 0.0], [np.sqrt(0.75), -0.5, 0.0], [0.0, 0.0, 1.0]])
    prior_R = R @ Rz
    reach = est.matcher.reach_deg(25)

    def geodesic(A, B):
        return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))

    assert geodesic(R, prior_R) > 100
    near = est.estimate(s.load_rgb(bgr=True), s.camera, [Detection(s.instances[0].bbox_obj, 1.0)],
                        prior_axes=[prior_R], knn=25)
    assert geodesic(near[0].rotation, prior_R) < reach + 2 * est.matcher.spacing
    # and the temporal prior's Gaussian is on the whole rotation's geodesic, roll included: a
    # narrow one puts the answer on the codebook entry nearest the prior rotation
    tight = est.estimate(s.load_rgb(bgr=True), s.camera, [Detection(s.instances[0].bbox_obj, 1.0)],
                         prior_axes=[prior_R], knn=25, prior_sigma_deg=0.5)
    assert geodesic(tight[0].rotation, prior_R) < est.matcher.spacing

    # intrinsics edited to NaN after the camera was made: a clear error, not NaN rays
    import copy

    bad_cam = copy.deepcopy(s.camera)
    bad_cam.K[0, 0] = np.nan
    with pytest.raises(TrocarposeError, match="intrinsics contain NaN"):
        est.estimate(s.load_rgb(bgr=True), bad_cam, [Detection(s.instances[0].bbox_obj, 1.0)])

    # The whole rotation reaches every output: the pose, its 4x4, predict's record, track's lines
    # and eval's figures (an axis alone would lose the roll of an object without the symmetry).
    from trocarpose.detect.predict import trocar_record
    from trocarpose.track.tracker import Tracker

    q = out[0]
    np.testing.assert_allclose(q.rotation, R, atol=1e-12)
    np.testing.assert_allclose(q.to_T()[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(q.to_T()[:3, 3], q.position_mm, atol=1e-12)
    assert np.isfinite(q.roll_uncertainty_deg) and q.roll_uncertainty_deg >= 0.25 * est.spacing
    assert pj["roll_uncertainty_scale"] > 0 and est.roll_uncertainty_scale == pj["roll_uncertainty_scale"]
    rec = trocar_record(q)
    np.testing.assert_allclose(rec["R_m2c"], R, atol=1e-9)
    assert rec["roll_uncertainty_deg"] == pytest.approx(q.roll_uncertainty_deg, abs=1e-3)
    # and through the command (the shipped detector finds both trocars of this image)
    from trocarpose.camera import save_camera
    from trocarpose.cli import main as cli_main

    save_camera(s.camera, tmp_path / "cam.json")
    assert cli_main(["predict", str(s.rgb_path), "--camera", str(tmp_path / "cam.json"), "--models", str(tmp_path / "m"),
                     "--tta", "rot4", "--out", str(tmp_path / "pred.json")]) == 0
    found = json.loads((tmp_path / "pred.json").read_text())[0]["trocars"]
    assert found
    for t in found:
        Rp = np.asarray(t["R_m2c"])
        np.testing.assert_allclose(Rp[:, 2], t["axis"], atol=1e-9)
        assert t["roll_uncertainty_deg"] > 0

    class GtBoxes:  # the detector's part, so that the tiny images' trocars are found every frame
        def detect(self, image):
            return [Detection(i.bbox_obj, 0.9) for i in s.instances]

    class Spy:  # the real estimator; records the priors the tracker gives it
        def __init__(self, inner):
            self.inner, self.priors, self.mode = inner, [], inner.mode

        def estimate(self, *a, **kw):
            self.priors.append(kw.get("prior_axes"))
            return self.inner.estimate(*a, **kw)

    spy = Spy(est4)
    tr = Tracker(CAM, models=(GtBoxes(), spy))
    for _ in range(4):
        tracks = tr.update(s.load_rgb(bgr=True))
    assert tracks and all(t.rotation is not None for t in tracks)
    for t in tracks:
        d = t.to_json()
        Rj = np.asarray(d["R_m2c"])
        np.testing.assert_allclose(Rj[:, 2], d["axis"], atol=2e-5)  # moved onto the smoothed axis
        np.testing.assert_allclose(Rj.T @ Rj, np.eye(3), atol=1e-5)
        assert d["roll_uncertainty_deg"] > 0
    # after the first frame, the temporal search is around each track's whole rotation
    assert any(pr is not None and any(np.shape(x) == (3, 3) for x in pr if x is not None) for pr in spy.priors[1:])

    from trocarpose.evaluate.run import evaluate_dataset

    m = evaluate_dataset(tiny_bop, "train", out=tmp_path / "e", model_dir=tmp_path / "m", gt_boxes=True,
                         progress=False, tta="rot4")
    assert m["n_full_rotation"] > 0 and m["full_rotation_err_deg"]["mean"] >= m["rot_err_deg"]["mean"] - 1e-9
    assert 0 <= m["roll_err_deg"]["median"] <= 180
    import csv

    rows = [r for r in csv.DictReader(open(tmp_path / "e" / "per_sample.csv")) if r["axis_err_deg"]]
    assert rows and all(float(r["rotation_err_deg"]) >= float(r["axis_err_deg"]) - 1e-6 for r in rows)

    # a "codebook" flag that does not fit the codebook file is a clear error, not an IndexError
    cfg_m = json.loads((tmp_path / "m" / "pose.json").read_text())
    cfg_m["codebook"] = "s2"
    (tmp_path / "m" / "pose.json").write_text(json.dumps(cfg_m))
    with pytest.raises(TrocarposeError, match="'codebook': 's2'.*entries of shape"):
        PoseEstimator.from_dir(tmp_path / "m")
    cfg_m["codebook"] = "SO3"
    (tmp_path / "m" / "pose.json").write_text(json.dumps(cfg_m))
    with pytest.raises(TrocarposeError, match="unknown codebook mode 'SO3'"):
        PoseEstimator.from_dir(tmp_path / "m")


def test_bad_input_is_a_clear_error(tiny_bop, tmp_path):
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.estimator import PoseEstimator

    with pytest.raises(TrocarposeError, match="pose.onnx"):
        PoseEstimator.from_dir(tmp_path / "nothing_here")


def test_partial_sampling_weights():
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.train import partial_sampling_weights

    w = partial_sampling_weights(np.array([0.3, 0.69, 0.7, 1.0]), 3.0, 0.7)
    np.testing.assert_array_equal(w, [3.0, 3.0, 1.0, 1.0])
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(TrocarposeError, match="--partial-weight"):
            partial_sampling_weights(w, bad, 0.7)
    with pytest.raises(TrocarposeError, match="--partial-below"):
        partial_sampling_weights(w, 2.0, 1.5)


def test_training_with_partial_oversampling_and_narrow_jitter_runs(tiny_bop, tmp_path):
    run = tmp_path / "run_partial"
    _train(tiny_bop, run, partial_weight=3.0, partial_below=0.99, shift_jitter=0.05, scale_jitter=0.1)
    assert (run / "last.pt").exists()
    assert len((run / "metrics.csv").read_text().splitlines()) == 2  # header + the one epoch
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["shift_jitter"] == 0.05 and cfg["scale_jitter"] == 0.1


def test_crop_jitter_options_bound_the_training_crops(tiny_bop):
    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.data import CropCache, PoseCropDataset, build_cache
    from trocarpose.pose.train import train_pose

    cache = CropCache([build_cache(tiny_bop, "train", tiny_bop / "cache", 0.3, progress=False)])
    ds = PoseCropDataset(cache, 64, 2.0, 24.0, True, 0, shift_jitter=0.05, scale_jitter=0.1)
    rng = np.random.default_rng(0)
    for i in range(len(cache)):
        bx, by, bw, bh = cache.arrays["bbox"][i]
        L = max(bw, bh, 4.0)
        b = ds.crop_box(i, rng)
        assert abs(b.cu - (bx + bw / 2)) <= 0.05 * L + 1e-9 and abs(b.cv - (by + bh / 2)) <= 0.05 * L + 1e-9
        if 2.0 * L * np.exp(-0.1) > 24.0:
            assert np.exp(-0.1) - 1e-9 <= b.side / (2.0 * L) <= np.exp(0.1) + 1e-9
    # --wide-jitter: that fraction of the crops from the wide range, the others untouched.
    from trocarpose.pose.data import WIDE_SCALE_JITTER, WIDE_SHIFT_JITTER

    wide = PoseCropDataset(cache, 64, 2.0, 24.0, True, 0, shift_jitter=0.05, scale_jitter=0.1, wide_jitter=0.5)
    rng = np.random.default_rng(1)
    far = 0
    for _ in range(20):
        for i in range(len(cache)):
            bx, by, bw, bh = cache.arrays["bbox"][i]
            L = max(bw, bh, 4.0)
            b = wide.crop_box(i, rng)
            d = max(abs(b.cu - (bx + bw / 2)), abs(b.cv - (by + bh / 2))) / L
            assert d <= WIDE_SHIFT_JITTER + 1e-9
            if 2.0 * L * np.exp(-WIDE_SCALE_JITTER) > 24.0:
                assert abs(np.log(b.side / (2.0 * L))) <= WIDE_SCALE_JITTER + 1e-9
            far += d > 0.05 + 1e-9
    assert 0.2 < far / (20 * len(cache)) < 0.5  # about half the crops are wide, most of those beyond 0.05
    for bad in ({"shift_jitter": 0.6}, {"scale_jitter": -0.1}, {"wide_jitter": 1.5}):
        args = Namespace(data=[str(tiny_bop)], out=str(tiny_bop.parent / "never"), resume=False, device="cpu", **bad)
        with pytest.raises(TrocarposeError, match="jitter"):
            train_pose(args)


def test_a_stated_symmetry_is_learnt_kept_and_shipped(tiny_bop, tiny_val, tmp_path, capsys):
    """The data's models_info.json symmetries_discrete reach the run's config, its checkpoint,
    pose.json and the estimator; data or a resumed run stating another symmetry is refused."""
    import shutil
    from argparse import Namespace

    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.estimator import PoseEstimator
    from trocarpose.pose.export import export_pose
    from trocarpose.pose.train import train_pose

    flip = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 1.8, 0, 0, 0, 1]  # turned over about z = 0.9 mm
    spools = []
    for src in (tiny_bop, tiny_val):
        d = tmp_path / f"spool_{src.name}"
        shutil.copytree(src, d, ignore=shutil.ignore_patterns("cache"))
        info = json.loads((d / "models" / "models_info.json").read_text())
        info["1"]["symmetries_discrete"] = [flip]
        (d / "models" / "models_info.json").write_text(json.dumps(info))
        spools.append(d)
    run = tmp_path / "run"
    args = _train(spools[0], run, val=[str(spools[1])])
    assert "looks the same in 2 poses" in capsys.readouterr().err
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["symmetry"]["symmetries_discrete"] == [[float(v) for v in flip]]
    assert cfg["position_anchor_mm"] == [0.0, 0.0, 0.9]  # positions are learnt at its middle
    export_pose(run, tmp_path / "m" / "pose.onnx")
    pj = json.loads((tmp_path / "m" / "pose.json").read_text())
    assert pj["symmetry"] == cfg["symmetry"] and pj["position_anchor_mm"] == [0.0, 0.0, 0.9]
    assert pj["refine"]["enabled"] is False  # a silhouette fit at one reading's origin is not validated
    est = PoseEstimator.from_dir(tmp_path / "m")
    assert est.symmetry.discrete and est.symmetry.continuous_z
    # the position given is the origin of the reading read out: 0.9 mm from the middle it found
    s = __import__("trocarpose.datasets.bop", fromlist=["load_bop"]).load_bop(spools[1], "train")[0]
    p = est.estimate(s.load_rgb(bgr=True), s.camera, [Detection(i.bbox_obj, 1.0) for i in s.instances])[0]
    est.anchor = None
    q = est.estimate(s.load_rgb(bgr=True), s.camera, [Detection(i.bbox_obj, 1.0) for i in s.instances])[0]
    np.testing.assert_allclose(p.position_mm, q.position_mm - 0.9 * q.axis, atol=1e-9)
    # validation data stating another symmetry is refused too
    with pytest.raises(TrocarposeError, match="states another symmetry"):
        train_pose(Namespace(**dict(vars(args), val=[str(tiny_val)], out=str(tmp_path / "valmix"))))
    mixed = Namespace(**dict(vars(args), data=[str(spools[0]), str(tiny_bop)], out=str(tmp_path / "mixed")))
    with pytest.raises(TrocarposeError, match=r"states another symmetry \(round about z, 1 equivalent pose"):
        train_pose(mixed)
    assert not (tmp_path / "mixed").exists()
    other = Namespace(**dict(vars(args), data=[str(tiny_bop)], val=[str(tiny_val)], resume=True, epochs=2))
    with pytest.raises(TrocarposeError, match=r"\) than the run in .* was trained with \(round about z, 2"):
        train_pose(other)


def test_a_resumed_pose_run_says_what_changed(tiny_bop, tiny_val, tmp_path, capsys):
    """Every setting a resumed session changes is said; network options it cannot change are said
    to be ignored; the seed it used is the one config.json records; other validation data restart
    the choice of best.pt; --max-minutes says it paces the schedule by the clock."""
    from argparse import Namespace

    from trocarpose.pose.train import train_pose

    run = tmp_path / "run"
    args = _train(tiny_bop, run, val=[str(tiny_val)])
    capsys.readouterr()
    ck = torch.load(run / "last.pt", weights_only=True)
    torch.save({**ck, "best": -1e9}, run / "last.pt")  # a bar no epoch beats: only a reset lets best.pt move
    other_val = shutil.copytree(tiny_val, tmp_path / "val2")  # (left out, --val would keep the run's)
    again = Namespace(**dict(vars(args), resume=True, epochs=2, seed=7, crop_size=32, threads=1,
                             val=[str(other_val)], max_minutes=5.0))
    assert train_pose(again) == 0
    err = capsys.readouterr().err
    assert "--crop-size 32 ignored: the network keeps 64" in err
    assert "--seed 7 (the run so far: 0): the sampling and augmentation draw other numbers" in err
    assert "--threads 1 (the run so far: 2): floating-point sums run in another order" in err
    assert "--epochs 2 (the run so far: 1): the rest of the cosine schedule is stretched" in err
    assert "the validation data changed: best.pt is chosen afresh" in err
    assert "--max-minutes also paces the learning rate" in err
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["seed"] == 7 and cfg["crop_size"] == 64 and cfg["threads"] == 1
    assert torch.load(run / "best.pt", weights_only=True)["epoch"] == 1  # chosen on the new --val


def test_a_hold_out_run_resumed_as_it_was_keeps_its_best(tiny_bop, tmp_path, capsys):
    """Resumed with the same command (and a --val-split it does not read), a run validated on a
    hold-out changes nothing unsaid: no warning, best.pt kept; a checkpoint from before the session
    record (no "session") neither."""
    from argparse import Namespace

    from trocarpose.pose.train import train_pose

    run = tmp_path / "run"
    args = _train(tiny_bop, run)
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["session"]["validated"] and set(ck["session"]["validated"]) <= set(
        json.loads((run / "config.json").read_text())["holdout"])
    torch.save({**ck, "best": -1e9}, run / "last.pt")  # nothing beats it: best.pt moves only on a reset
    capsys.readouterr()
    assert args.val_split != "val"  # typed now, it changes nothing in a run that reads no --val
    assert train_pose(Namespace(**dict(vars(args), resume=True, epochs=2, val_split="val"))) == 0
    err = capsys.readouterr().err
    assert "chosen afresh" not in err and [ln for ln in err.splitlines() if "warning: resuming" in ln] == [
        "warning: resuming with --epochs 2 (the run so far: 1): the rest of the cosine schedule is stretched over "
        "the new total: a warm restart, not one run of that length"]
    assert torch.load(run / "best.pt", weights_only=True)["epoch"] == 0
    ck = torch.load(run / "last.pt", weights_only=True)
    ck.pop("session")  # as a checkpoint written before it was kept
    torch.save(ck, run / "last.pt")
    assert train_pose(Namespace(**dict(vars(args), resume=True, epochs=3))) == 0
    assert "chosen afresh" not in capsys.readouterr().err


def test_a_pose_run_resumed_with_resume_alone_keeps_its_settings(tiny_bop, tmp_path, capsys, monkeypatch):
    """`--resume` with the options left out continues the run as it was (its --lr, --batch, jitter,
    --epochs), says which it kept, and warns of none; a typed option is still followed and said."""
    from trocarpose.cli import main

    run = tmp_path / "run"
    base = ["train", "pose", "--data", str(tiny_bop), "--out", str(run), "--cache-dir", str(tiny_bop / "cache"),
            "--no-progress"]
    first = base + ["--epochs", "1", "--batch", "8", "--lr", "1e-3", "--steps-per-epoch", "2", "--emb-dim", "32",
                    "--codebook-spacing", "6", "--shift-jitter", "0.05", "--val-fraction", "0.2"]
    monkeypatch.setattr(sys, "argv", ["trocarpose", *first])  # `train pose` adds its options for that command line
    assert main(first) == 0
    capsys.readouterr()
    again = base + ["--resume"]
    monkeypatch.setattr(sys, "argv", ["trocarpose", *again])
    assert main(again) == 0
    assert "already trained for 1 epochs" in capsys.readouterr().err  # the run's own --epochs 1, not 30
    again = base + ["--resume", "--epochs", "2"]
    monkeypatch.setattr(sys, "argv", ["trocarpose", *again])
    assert main(again) == 0
    err = capsys.readouterr().err
    kept = next(ln for ln in err.splitlines() if "resuming with the run's own" in ln)
    assert "--lr 0.001" in kept and "--batch 8" in kept and "--shift-jitter 0.05" in kept
    assert [ln.split(" (")[0] for ln in err.splitlines() if "warning: resuming" in ln] == [
        "warning: resuming with --epochs 2"]
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["lr"], cfg["batch"], cfg["shift_jitter"], cfg["steps_per_epoch"], cfg["epochs"]) == (1e-3, 8, 0.05, 2, 2)


def test_a_resumed_run_keeps_its_val_until_told_and_names_a_moved_one(tiny_bop, tiny_val, tmp_path, capsys):
    """Left out, --val is the run's own (a typed --val-fraction is then said to be ignored);
    --no-val switches to a hold-out (best.pt chosen afresh); a kept --val that has since moved is
    an error that says it was the run's own and how to go on."""
    from argparse import Namespace

    from trocarpose.errors import TrocarposeError
    from trocarpose.pose.train import train_pose

    val = shutil.copytree(tiny_val, tmp_path / "val")
    run = tmp_path / "run"
    args = _train(tiny_bop, run, val=[str(val)])
    capsys.readouterr()
    again = dict(vars(args), resume=True, val=None, val_split=None)
    assert train_pose(Namespace(**dict(again, epochs=2, val_fraction=0.3))) == 0
    err = capsys.readouterr().err
    assert "--val-fraction ignored: the run validates on its own --val" in err
    assert json.loads((run / "config.json").read_text())["val"] == [str(val.resolve())]
    assert train_pose(Namespace(**dict(again, epochs=3, val=[]))) == 0  # --no-val
    err = capsys.readouterr().err
    assert "the validation data changed: best.pt is chosen afresh" in err
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["val"] == [] and cfg["holdout"]
    # back on --val, then the folder moves: the next resume names it as the run's own
    assert train_pose(Namespace(**dict(again, epochs=4, val=[str(val)]))) == 0
    shutil.rmtree(val)
    capsys.readouterr()
    with pytest.raises(TrocarposeError, match=r"--val .*: folder not found \(the run's own, kept by --resume\); "
                                              r"give --val DIR, or --no-val"):
        train_pose(Namespace(**dict(again, epochs=5)))
