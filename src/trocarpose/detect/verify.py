"""Second-stage verification of detector candidates at full resolution (ONNX Runtime, no torch).

Why: the detector sees the image at half resolution, where a 15-30 px trocar is 7-15 px and looks
much like the corner of an ArUco square or a dark speck; lowering its threshold finds almost every
trocar but floods the output with such look-alikes.  The verifier is a small CNN that looks at each
candidate again, at full resolution with twice the box as context (the classic two-stage cascade:
Viola & Jones, CVPR 2001; R-CNN's region classifier, Girshick et al., CVPR 2014), together with the
detector's own score and the box size, and returns the probability that the candidate is a trocar.
It is trained on the candidates a given detector proposes on synthetic images it was not trained on
(``trocarpose train verifier``), so it learns exactly that detector's mistakes.

Files: ``verifier.onnx`` + ``verifier.json`` beside ``detector.onnx``; the detector loads them when
present (see :meth:`trocarpose.detect.Detector.from_dir`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import TrocarposeError
from ..types import Detection

DEFAULTS = {"crop_size": 32, "context": 2.0, "min_side": 16.0, "mean": 0.5, "std": 0.25,
            "candidate_threshold": 0.08, "threshold": 0.5, "size_ref_px": 24.0}


def aux_features(dets: Sequence[Detection], size_ref_px: float) -> np.ndarray:
    """(B,2) float32: the detector's score as a logit, and log(long box side / size_ref_px)."""
    s = np.clip(np.array([d.score for d in dets], float), 1e-4, 1 - 1e-4)
    side = np.array([max(float(d.bbox[2]), float(d.bbox[3]), 1.0) for d in dets])
    return np.stack([np.log(s / (1 - s)), np.log(side / size_ref_px)], axis=1).astype(np.float32)


def verifier_crops(image_bgr: np.ndarray, dets: Sequence[Detection], crop_size: int, context: float,
                   min_side: float, mean: float, std: float) -> np.ndarray:
    """(B,3,N,N) float32 network input: each candidate's box centre, side context x long side."""
    from ..pose.crop import crop_box_from_bbox, warp_crop

    x = np.empty((len(dets), 3, crop_size, crop_size), np.float32)
    for i, d in enumerate(dets):
        c = warp_crop(image_bgr, crop_box_from_bbox(np.asarray(d.bbox, float), crop_size, context, min_side))
        x[i] = ((c.astype(np.float32) * (1.0 / 255.0) - mean) / std).transpose(2, 0, 1)
    return x


class Verifier:
    """p(trocar) for detector candidates.  ``threshold``: the operating point chosen on validation
    data at export; ``candidate_threshold``: the detector score the candidates are taken from."""

    def __init__(self, onnx_path: str | os.PathLike, config: dict, threads: int | None = None):
        self.onnx_path = Path(onnx_path)
        if config.get("kind") != "verifier":
            raise TrocarposeError(f"{self.onnx_path}: not a verifier model (kind={config.get('kind')!r})")
        self.config = {**DEFAULTS, **config}
        c = self.config
        self.crop_size, self.context, self.min_side = int(c["crop_size"]), float(c["context"]), float(c["min_side"])
        self.mean, self.std = float(c["mean"]), float(c["std"])
        self.threshold = float(c["threshold"])
        self.candidate_threshold = float(c["candidate_threshold"])
        self.size_ref_px = float(c["size_ref_px"])
        from ..models import open_session

        self.session = open_session(self.onnx_path, threads)

    @classmethod
    def from_file(cls, onnx_path: str | os.PathLike, threads: int | None = None) -> "Verifier":
        """Load ``verifier.onnx`` and the ``verifier.json`` beside it."""
        onnx_path = Path(onnx_path)
        from ..datasets.jsonio import load_json
        from ..models import check_channel_order, check_onnx_hash

        config = load_json(onnx_path.with_suffix(".json"), "verifier config (written by `trocarpose export`)")
        check_onnx_hash(onnx_path, config, onnx_path.with_suffix(".json"))
        check_channel_order(config, str(onnx_path.with_suffix(".json")))
        return cls(onnx_path, config, threads)

    def inputs(self, image_bgr: np.ndarray, dets: Sequence[Detection]) -> dict[str, np.ndarray]:
        """The ONNX inputs {"crops": (B,3,N,N), "aux": (B,2)} for candidates in a BGR image."""
        return {"crops": verifier_crops(image_bgr, dets, self.crop_size, self.context, self.min_side, self.mean,
                                        self.std),
                "aux": aux_features(dets, self.size_ref_px)}

    def probabilities(self, image_bgr: np.ndarray, dets: Sequence[Detection]) -> np.ndarray:
        """(B,) p(trocar) for the candidates (an empty list gives an empty array)."""
        if not dets:
            return np.zeros(0)
        logit = self.session.run(None, self.inputs(image_bgr, dets))[0].reshape(-1).astype(float)
        return 1.0 / (1.0 + np.exp(-np.clip(logit, -30, 30)))
