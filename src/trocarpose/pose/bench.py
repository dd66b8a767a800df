"""Pose-stage benchmark on a BOP dataset with ground-truth boxes (detector errors excluded).

    python -m trocarpose.pose.bench DATASET [--split val] [--models DIR] [--out RESULT.json]

Runs the ONNX pose estimator (no torch) with and without the geometric refinement on every
instance with visib_fract >= --min-visib, using the amodal GT box as the detection, and reports
axis errors, mean absolute translation errors per axis and ms per trocar on this machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _summary(ax: np.ndarray, te: np.ndarray, ms: np.ndarray, unc: np.ndarray) -> dict:
    return {
        "n": int(len(ax)),
        "rot_err_deg": {"mean": float(ax.mean()), "std": float(ax.std()), "median": float(np.median(ax))},
        "acc_lt_5deg": float((ax < 5).mean()), "acc_lt_10deg": float((ax < 10).mean()),
        "acc_lt_15deg": float((ax < 15).mean()),
        "trans_abs_err_mm": {k: {"mean": float(te[:, i].mean()), "std": float(te[:, i].std()),
                                 "median": float(np.median(te[:, i]))} for i, k in enumerate("xyz")},
        "trans_err_mm_euclid": {"mean": float(np.linalg.norm(te, axis=1).mean()),
                                "rmse": float(np.sqrt((np.linalg.norm(te, axis=1) ** 2).mean()))},
        "ms_per_trocar": float(ms.mean()),
        "axis_uncertainty_coverage_1sigma": float((ax <= unc).mean()),
    }


def run_bench(dataset: str, split: str | None, model_dir: str | None, min_visib: float = 0.3,
              limit: int = 0, progress: bool = True) -> dict:
    """{"no_refine": …, "refine_dof3": …, "refine_dof5": …} summaries (see :func:`_summary`)."""
    from tqdm import tqdm

    from ..datasets.bop import load_bop
    from ..geometry import angle_between_deg
    from ..types import Detection
    from .estimator import PoseEstimator

    ds = load_bop(dataset, split)
    est = PoseEstimator.from_dir(model_dir)
    samples = list(ds)[: limit or None]
    res = {}
    default_dof = est.refine_dof
    for name, refine, dof in (("no_refine", False, default_dof), ("refine_dof3", True, 3), ("refine_dof5", True, 5)):
        est.refine_dof = dof
        ax, te, ms, unc = [], [], [], []
        for s in tqdm(samples, desc=f"pose bench {name}", disable=not progress, file=sys.stderr):
            insts = [i for i in s.instances if (i.visib_fract or 0) >= min_visib and i.bbox_obj is not None]
            if not insts:
                continue
            img = s.load_rgb(bgr=True)
            dets = [Detection(i.bbox_obj, 1.0) for i in insts]
            t0 = time.perf_counter()
            poses = est.estimate(img, s.camera, dets, refine=refine)
            dt = (time.perf_counter() - t0) * 1e3 / len(insts)
            for p, i in zip(poses, insts):
                ax.append(float(angle_between_deg(p.axis, i.axis)))
                te.append(np.abs(p.position_mm - i.t))
                ms.append(dt)
                unc.append(p.axis_uncertainty_deg)
        res[name] = _summary(np.asarray(ax), np.asarray(te), np.asarray(ms), np.asarray(unc))
    est.refine_dof = default_dof
    res["refine_default_dof"] = default_dof
    res["dataset"] = str(Path(dataset).resolve())
    res["split"] = ds.split
    res["min_visib"] = min_visib
    res["box"] = "ground-truth amodal box (bbox_obj)"
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trocarpose.pose.bench", description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--split", default=None)
    ap.add_argument("--models", default=None)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--limit", type=int, default=0, help="first N images only")
    ap.add_argument("--out", default=None, help="write the result JSON here")
    a = ap.parse_args(argv)
    from ..errors import TrocarposeError

    try:
        res = run_bench(a.dataset, a.split, a.models, a.min_visib, a.limit)
    except TrocarposeError as exc:
        print(f"pose bench: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(res, indent=2)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
