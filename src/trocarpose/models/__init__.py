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
    p = d / name
    if not p.exists():
        raise TrocarposeError(
            f"{p}: model file not found (train one with `trocarpose train` and `trocarpose export`, "
            "or pass --models DIR)"
        )
    return p
