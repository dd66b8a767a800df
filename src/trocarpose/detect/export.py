"""``trocarpose export RUNDIR --out model.onnx``: checkpoint -> ONNX + JSON config, parity-checked.

The run's kind (``"detector"`` or ``"pose"``) is read from RUNDIR/config.json (or the
checkpoint); pose runs go to :func:`trocarpose.pose.export.export_pose`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..errors import TrocarposeError, require_torch
from ..models import export_onnx

PARITY_TOL = 1e-4
# What a training run keeps beside its checkpoints (an export's side files must not take these names)
RUN_FILES = ("config.json", "hard_negatives.json")


def run_kind(rundir: str | Path) -> str:
    """``"detector"``, ``"verifier"`` or ``"pose"``, from RUNDIR/config.json (or, failing that, a checkpoint)."""
    rundir = Path(rundir)
    if not rundir.is_dir():
        raise TrocarposeError(f"{rundir}: training run folder not found")
    cfg = rundir / "config.json"
    if cfg.exists():
        try:
            kind = json.loads(cfg.read_text()).get("kind")
        except json.JSONDecodeError as exc:
            raise TrocarposeError(f"{cfg}: invalid JSON ({exc.msg})") from None
        if kind:
            return str(kind)
    for name in ("best.pt", "last.pt"):
        if (rundir / name).exists():
            ck = read_checkpoint(rundir / name)
            if isinstance(ck, dict) and ck.get("kind"):
                return str(ck["kind"])
    raise TrocarposeError(f"{rundir}: cannot tell what kind of model this run trained (no 'kind' in config.json)")


def export(rundir: str | Path, out: str | Path, checkpoint: str | None = None, **detector_options) -> Path:
    """Export any run; returns the ONNX path.  ``detector_options``: see :func:`export_detector`;
    ``tta``, ``recrop`` (pose runs): see :func:`trocarpose.pose.export.export_pose`."""
    require_torch("export")  # checkpoints are torch files: say so before any folder is made
    thr = detector_options.get("threshold")
    if thr is not None and not (np.isfinite(thr) and 0.0 <= thr < 1.0):
        # scores are sigmoid probabilities: a threshold of 1 or more ships a model that finds nothing
        raise TrocarposeError(f"--threshold must be a score in [0, 1), got {thr:g}")
    kind = run_kind(rundir)
    if Path(out).suffix.lower() != ".onnx":  # its .json and codebook are named after it
        raise TrocarposeError(f"{out}: the output must be a .onnx file (e.g. MODELDIR/{kind}.onnx)")
    o = Path(out)
    for side in (o.with_suffix(".json"), o.with_name(o.stem + "_codebook.npz")):
        if side.resolve().parent == Path(rundir).resolve() and side.name in RUN_FILES:
            # e.g. --out RUNDIR/config.onnx: its config.json would replace the run's own (data, hold-out)
            raise TrocarposeError(f"--out {out}: its {side.name} would replace the run's own {side}; export to "
                                  "another name or folder")
    written = _export_kind(kind, rundir, out, checkpoint, detector_options)
    if kind in ("detector", "pose") and Path(out).name != f"{kind}.onnx":  # said once it worked
        print(f"export: note that --models DIR loads a {kind} only as {kind}.onnx (this one is {Path(out).name})",
              file=sys.stderr)
    return written


def _export_kind(kind: str, rundir, out, checkpoint, detector_options: dict) -> Path:
    tta = detector_options.pop("tta", None)
    recrop = bool(detector_options.pop("recrop", False))
    if tta is not None and kind != "pose":
        raise TrocarposeError(f"{rundir}: --tta applies to pose runs only (detectors: --flip-tta)")
    if recrop and kind != "pose":
        raise TrocarposeError(f"{rundir}: --recrop applies to pose runs only")
    if kind == "detector":
        return _staged(out, lambda o: export_detector(rundir, o, checkpoint, **detector_options))
    # (--calibrate-split means nothing without --calibrate, so it is not reported on its own)
    given = sorted(k for k, v in detector_options.items() if v not in (None, False) and k != "calibrate_split"
                   and not (kind == "verifier" and k == "threshold"))
    if kind in ("pose", "verifier") and given:
        flags = {"threshold": "--threshold", "pyramid": "--pyramid", "flip": "--flip-tta", "calibrate": "--calibrate"}
        raise TrocarposeError(f"{rundir}: {', '.join(flags.get(k, k) for k in given)} apply to detector runs only")
    if kind == "pose":
        try:
            from ..pose.export import export_pose
        except ImportError as exc:
            raise TrocarposeError(f"{rundir}: pose export is not available ({exc})") from None
        return _staged(out, lambda o: export_pose(rundir, o, checkpoint, tta=tta, recrop=recrop))
    if kind == "verifier":
        from .verify_train import export_verifier

        if Path(out).name != "verifier.onnx":
            print("export: note that detectors load their verifier only as verifier.onnx beside detector.onnx",
                  file=sys.stderr)
        return _staged(out, lambda o: export_verifier(rundir, o, checkpoint, detector_options.get("threshold")))
    raise TrocarposeError(f"{rundir}: unknown model kind '{kind}' (expected detector, verifier or pose)")


def _staged(out: str | Path, write) -> Path:
    """Run ``write(path)`` on a path in a fresh folder beside ``out`` (same name), then move every
    file it wrote next to ``out``.  An export that fails a check after the ONNX file is written
    (parity, --calibrate, --recrop) thus leaves the models already there untouched, instead of a
    new network beside the old network's config."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.stem}-export-", dir=out.parent))
    try:
        try:
            write(stage / out.name)
        except TrocarposeError as exc:  # name the user's --out, not the hidden stage
            raise TrocarposeError(str(exc).replace(str(stage / out.name), str(out)).replace(str(stage), str(out.parent))) from None
        written = sorted(p for p in stage.iterdir() if p.is_file())
        for p in written:
            os.replace(p, out.parent / p.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print("wrote " + ", ".join(str(out.parent / p.name) for p in written), file=sys.stderr)
    return out


def read_checkpoint(path: str | Path, map_location="cpu"):
    """``torch.load(path, weights_only=True)``; a truncated or foreign file is a one-line error
    naming it, not torch's page-long unpickling traceback."""
    import torch

    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except IsADirectoryError:
        raise TrocarposeError(f"{path}: is a folder, not a checkpoint (.pt) file") from None
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if len(msg) > 120:
            msg = msg[:120].rsplit(" ", 1)[0] + " ..."
        raise TrocarposeError(f"{path}: not a readable PyTorch checkpoint ({msg}); a run folder keeps best.pt and "
                              "last.pt (export --checkpoint picks one)") from None


def load_checkpoint(rundir: str | Path, checkpoint: str | Path | None, kind: str) -> tuple[Path, dict]:
    """(path, state) of ``checkpoint``, default RUNDIR/best.pt else last.pt, checked to be a ``kind`` run
    (loaded on the CPU with ``weights_only=True``)."""
    rundir = Path(rundir)
    if checkpoint:
        ck_path = Path(checkpoint)
    else:
        ck_path = rundir / "best.pt" if (rundir / "best.pt").exists() else rundir / "last.pt"
    if not ck_path.exists():
        raise TrocarposeError(f"{ck_path}: checkpoint not found (has the run finished an epoch?)")
    ck = read_checkpoint(ck_path)
    if not isinstance(ck, dict) or ck.get("kind") != kind:
        found = ck.get("kind") if isinstance(ck, dict) else type(ck).__name__
        raise TrocarposeError(f"{ck_path}: not a {kind} checkpoint (kind={found!r})")
    return ck_path, ck


def _training_focal_px(folders: list, split: str | None = None) -> float | None:
    """Median focal length [px] of the training images' cameras (each image's K as the dataset
    loader reads it: scene_camera.json's cam_K, else the dataset's camera file, whatever its
    format), or None when none of the datasets can be read here."""
    from ..camera import load_camera
    from ..datasets.bop import load_bop

    fs = []
    for d in folders:
        try:
            fs.extend(min(float(s.K[0, 0]), float(s.K[1, 1])) for s in load_bop(d, split))
            continue
        except (TrocarposeError, OSError):
            pass
        try:  # a run whose config names no split, of a dataset with several: its camera file
            cam = load_camera(Path(d) / "camera.json")
        except (TrocarposeError, OSError):
            continue
        fs.append(min(cam.fx, cam.fy))
    return float(np.median(fs)) if fs else None


def export_detector(rundir: str | Path, out: str | Path, checkpoint: str | None = None,
                    threshold: float | None = None, pyramid: list[tuple[float, float]] | None = None,
                    flip: bool = False, calibrate: str | Path | None = None,
                    calibrate_split: str | None = "val", calibrate_min_pairs: int | None = None) -> Path:
    """Write the detector's ONNX graph (sigmoids included) and its JSON config beside it.

    threshold: score threshold (default: the best-F1 one of the checkpoint's validation);
    pyramid: extra (scale, min_size_px) levels searched besides input_scale, for trocars too
    large for the network's receptive field at input_scale (e.g. (0.25, 36): close-up trocars
    >= 36 px wide are also looked for at a quarter of the resolution); flip: average the centre
    heat map with the mirrored image's at inference (config ``flip_tta``; twice the detector's cost);
    calibrate: a BOP dataset the detector was not trained on (split ``calibrate_split``) on which
    the exported detector's constant box offset and size bias are measured and written to the
    config's ``calibration`` (removed at inference; see :mod:`trocarpose.detect.calibrate`).
    """
    import torch

    from .detector import DEFAULT_CONFIG
    from .network import CenterNetTiny, ExportWrapper, count_parameters

    rundir, out = Path(rundir), Path(out)
    if out.suffix.lower() != ".onnx":
        raise TrocarposeError(f"{out}: the output must be a .onnx file")
    ck_path, ck = load_checkpoint(rundir, checkpoint, "detector")
    config = json.loads(ck["config"])
    net_cfg = config["network"]
    net = CenterNetTiny(tuple(net_cfg["widths"]), net_cfg["head"])
    net.load_state_dict(ck["model"])
    net.eval()
    model = ExportWrapper(net).eval()
    x = torch.from_numpy(np.random.default_rng(0).normal(0, 1, (1, 3, 480, 640)).astype(np.float32))
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(torch, model, x, out, input_names=["image"], output_names=["out"], do_constant_folding=True,
                dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                              "out": {0: "batch", 2: "height_4", 3: "width_4"}})
    err = parity_error(model, out, [x, x[:, :, :240, :320] * 0.5])
    if err > PARITY_TOL:
        raise TrocarposeError(f"{out}: ONNX output differs from PyTorch by {err:.2e} (> {PARITY_TOL})")
    hist = ck.get("history", [])
    last = hist[-1] if hist else {}
    det_cfg = {**DEFAULT_CONFIG, **config.get("detector", {})}
    det_cfg.update({
        "kind": "detector",
        "onnx": out.name,
        "onnx_sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "score_threshold": float(threshold if threshold is not None
                                 else ck.get("score_threshold", det_cfg["score_threshold"])),
        "input": "BGR uint8 image resized by input_scale (INTER_AREA) to a multiple of input_multiple "
                 "(x and y apart, when that stretches it by at most 5 %; else padded right/bottom with 0), "
                 "(x/255 - mean)/std; NCHW float32",
        "output": "(1,7,H/stride,W/stride): sigmoid centre heatmap, log(l,t,r,b) [input px], "
                  "sigmoid sub-pixel offset (dx, dy) [cells]",
        "network": {**net_cfg, "parameters": count_parameters(net)},
        "parity_max_abs_err": err,
        # resolved: the same checkpoint gives the same config however its folder was typed
        "checkpoint": {"path": str(ck_path.resolve()), "epoch": int(ck.get("epoch", 0))},
        # strict JSON: an epoch without validation figures (NaN) says null
        "validation": {k: (None if not isinstance(last.get(k), (int, float)) or not np.isfinite(last.get(k))
                           else last.get(k)) for k in ("val_recall", "val_precision", "val_f1", "val_threshold")},
        "training": config.get("train", {}),
    })
    det_cfg["flip_tta"] = bool(flip)
    train = config.get("train", {})
    f_train = _training_focal_px(train.get("data") or [], train.get("split"))
    if f_train is not None:  # what Detector.match_camera scales other cameras' images by
        det_cfg["train_focal_px"] = f_train
    else:
        print("export: warning: the training data's cameras cannot be read here (moved or deleted?), so "
              "detector.json names no train_focal_px: a camera of another focal length will be fed at the "
              f"exported input scale {det_cfg['input_scale']:g} as it is, not rescaled", file=sys.stderr)
    if pyramid:
        det_cfg["pyramid"] = [{"scale": float(det_cfg["input_scale"]), "min_size_px": 0.0}] + [
            {"scale": float(sc), "min_size_px": float(mn)} for sc, mn in pyramid]
    if calibrate is not None:
        from .calibrate import MIN_PAIRS, calibrate_detector
        from .detector import Detector

        cal = calibrate_detector(Detector(out, det_cfg), calibrate, calibrate_split,
                                 min_pairs=calibrate_min_pairs or MIN_PAIRS)
        det_cfg["calibration"] = cal
        e = cal["median_center_error_px"]
        print(f"calibration on {cal['n_pairs']} trocars of {calibrate}: centre offset "
              f"({cal['center_offset'][0]:+.3f}, {cal['center_offset'][1]:+.3f}) input px, box scale "
              f"({cal['box_scale'][0]:.3f}, {cal['box_scale'][1]:.3f}); median centre error "
              f"{e['before']:.2f} -> {e['after']:.2f} px", file=sys.stderr)
    out.with_suffix(".json").write_text(json.dumps(det_cfg, indent=2, allow_nan=False) + "\n")
    print(f"exported {out.name} ({out.stat().st_size / 1e6:.2f} MB, parity {err:.1e}) and {out.with_suffix('.json').name}",
          file=sys.stderr)
    return out


def parity_error(model, onnx_path: Path, inputs) -> float:
    """Max |ONNX Runtime - PyTorch| over the given inputs."""
    import onnxruntime as ort
    import torch

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    err = 0.0
    with torch.no_grad():
        for x in inputs:
            ref = model(x).numpy()
            got = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
            if got.shape != ref.shape:
                raise TrocarposeError(f"{onnx_path}: ONNX output shape {got.shape} != PyTorch {ref.shape}")
            err = max(err, float(np.max(np.abs(got - ref))))
    return err
