"""Shipped ONNX models (detector.onnx, pose.onnx with their .json configs and model cards).

They are produced by ``trocarpose train`` + ``trocarpose export``, never by hand; each card
(``*_card.md``) records the exact commands, seeds, hardware, training time and eval figures.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import TrocarposeError


def default_model_dir() -> Path:
    """The folder of the models that ship with the package."""
    return Path(__file__).resolve().parent


def model_path(name: str, model_dir: str | Path | None = None) -> Path:
    """Path of ``name`` (e.g. 'detector.onnx') in ``model_dir`` (default: shipped models); clear error if absent."""
    d = Path(model_dir) if model_dir is not None else default_model_dir()
    if d.is_file():
        raise TrocarposeError(f"{d}: is a file; --models takes the folder that holds {name}")
    p = d / name
    if not p.exists():
        shipped = default_model_dir() / name
        stem = Path(name).stem
        if (model_dir is not None and name.endswith(".onnx") and d.is_dir() and shipped.exists()
                and any(d.glob("*.onnx")) and not any(d.glob(f"{stem}*"))):
            # a folder with only the network a user trained (a fine-tuned pose.onnx): the other is
            # the shipped one.  Never for a file of a network that is there (its .json, its codebook
            # belong to that export alone)
            files = sorted(f.name for f in default_model_dir().glob(f"{stem}*") if f.suffix in (".onnx", ".json", ".npz"))
            raise TrocarposeError(f"{p}: model file not found; a model folder holds every network the command "
                                  f"runs: to use the shipped {stem} with yours, copy {', '.join(files)} from "
                                  f"{default_model_dir()} into {d}")
        network = stem.split("_")[0]  # pose_codebook.npz belongs to pose
        if model_dir is not None and d.is_dir() and any(d.glob(f"{network}.*")):
            raise TrocarposeError(f"{p}: model file not found beside {network}'s other files: a network's .onnx, "
                                  ".json (and codebook) come from one `trocarpose export` run; copy them together")
        raise TrocarposeError(
            f"{p}: model file not found (train one with `trocarpose train` and `trocarpose export`, "
            "or pass --models DIR)"
        )
    return p


def check_onnx_hash(onnx_path: str | Path, config: dict, config_path: str | Path) -> None:
    """Refuse an ONNX file that is not the one its config was exported with (config key
    ``onnx_sha256``, written by `trocarpose export`): a network copied over another's, beside the
    old config, would otherwise run with the old threshold and calibration and find nothing, silently."""
    import hashlib

    want = config.get("onnx_sha256") if isinstance(config, dict) else None
    if not isinstance(want, str):
        return
    got = hashlib.sha256(Path(onnx_path).read_bytes()).hexdigest()
    if got != want:
        raise TrocarposeError(f"{onnx_path}: not the network {Path(config_path).name} was exported with (its "
                              "onnx_sha256 differs); copy the .onnx and .json of one `trocarpose export` together")


def check_channel_order(config: dict, where: str) -> None:
    """Refuse a model config whose ``channel_order`` is not BGR: every reader here hands the
    networks OpenCV's BGR pixels, so a model trained on RGB ones would see red for blue, silently."""
    order = config.get("channel_order", "BGR") if isinstance(config, dict) else "BGR"
    if not (isinstance(order, str) and order.strip().upper() == "BGR"):
        raise TrocarposeError(f"{where}: channel_order {order!r} is not supported: the models take BGR pixels "
                              "(as OpenCV decodes them)")


def open_session(onnx_path: str | Path, threads: int | None = None):
    """An ONNX Runtime CPU session for a shipped or trained model (``threads``: intra-op threads,
    default min(2, cores)); a missing or corrupt file is a one-line TrocarposeError."""
    import os

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = n = int(threads or min(2, os.cpu_count() or 1))
    so.inter_op_num_threads = 1
    if n > 1:
        # Idle pool threads sleep instead of spin-waiting for the next run(): our runs are a few ms
        # each with Python work between them, and on shared cores a spinning pool steals the CPU
        # that work (and the other model's run) needs.  `trocarpose track` on 2 busy cores: 18 ms
        # per frame with 2 threads, 27 ms with 1, 31-34 ms with 2 spinning threads; outputs identical.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise TrocarposeError(f"{onnx_path}: cannot load ONNX model ({str(exc).splitlines()[0]})") from None


def export_onnx(torch, model, inputs, path: str | Path, **kwargs) -> None:
    """``torch.onnx.export`` with the legacy TorchScript exporter (``dynamo=False``, opset 17), as
    every network here is exported.  ``torch`` is passed in so this module never imports it.  The
    exporter's notes (its deprecation notice, constant-folding remarks) are held back: they are
    about PyTorch's export machinery, not the model, and would read as a problem in a user's run;
    parity with PyTorch is checked by each caller instead."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, inputs, str(path), dynamo=False, opset_version=17, **kwargs)


def check_finite_weights(torch, state: dict, where) -> None:
    """Refuse a checkpoint whose weights are not all finite (a diverged run): exported, it would
    fail the parity check with a difference of 1e18 that names nothing of the cause."""
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise TrocarposeError(f"{where}: {len(bad)} weight tensor(s) are not finite (e.g. {bad[0]}): the run diverged; "
                              "train again with a lower --lr (or export an earlier checkpoint)")
