"""5-DoF trocar pose from a detection: an SC6D-style, symmetry-native pose network.

Inference (:class:`PoseEstimator`) needs ONNX Runtime and numpy only; ``network``, ``losses``,
``train`` and ``export`` need the ``train`` extra (torch) and are imported only by those commands.
"""

from __future__ import annotations

__all__ = ["PoseEstimator"]


def __getattr__(name: str):
    # Lazy: importing trocarpose.pose must not load onnxruntime (nor ever torch).
    if name == "PoseEstimator":
        from .estimator import PoseEstimator

        return PoseEstimator
    raise AttributeError(f"module 'trocarpose.pose' has no attribute {name!r}")
