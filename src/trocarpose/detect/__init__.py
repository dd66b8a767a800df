"""Trocar detection: a tiny CenterNet (heatmap + amodal box + sub-pixel offset at stride 4).

Inference (:class:`Detector`) runs ONNX Runtime only; ``network``, ``train`` and ``export``
need the ``train`` extra (torch) and are imported only by those commands.
"""

from __future__ import annotations

__all__ = ["Detector"]


def __getattr__(name: str):
    # Lazy so that `trocarpose --help` does not load onnxruntime.
    if name == "Detector":
        from .detector import Detector

        return Detector
    raise AttributeError(f"module 'trocarpose.detect' has no attribute {name!r}")
