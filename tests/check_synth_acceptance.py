#!/usr/bin/env python
"""Independent acceptance check of a ``trocarpose synth`` dataset (issue 2).

    .venv/bin/python tests/check_synth_acceptance.py /tmp/s [--split train] [--tol 2]

Uses only json, trimesh, numpy and OpenCV (not trocarpose) to verify that the folder is a
valid BOP dataset (camera.json, models/, scene_camera/gt/gt_info.json, an rgb image and both
masks for every instance, coco.json) and that, for every instance with visib_fract >= 0.9, the
box of the model's projected vertices (cv2.projectPoints of models/obj_000001.ply with the
image's cam_K and the instance's pose) agrees with bbox_obj to within ``tol`` px on every edge,
and its masks are non-empty.  Prints a summary; exit status 0 = pass, 1 = fail.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import trimesh


def check(root: Path, split: str = "train", tol: float = 2.0, verbose: bool = True) -> list[str]:
    """All problems found (empty = pass)."""
    problems: list[str] = []
    say = print if verbose else (lambda *a, **k: None)
    for f in ("camera.json", "models/models_info.json", "models/obj_000001.ply", f"{split}/coco.json"):
        if not (root / f).is_file():
            problems.append(f"{root / f}: missing")
    if problems:
        return problems
    cam = json.loads((root / "camera.json").read_text())
    W, H = int(cam["width"]), int(cam["height"])
    info = json.loads((root / "models/models_info.json").read_text())
    if info["1"].get("symmetries_continuous") != [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]:
        problems.append("models_info.json: object 1 lacks the continuous z symmetry")
    mesh = trimesh.load(str(root / "models/obj_000001.ply"), process=False)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    scenes = sorted(p for p in (root / split).iterdir() if p.is_dir() and p.name.isdigit())
    if not scenes:
        problems.append(f"{root / split}: no scene folders")
    n_img = n_inst = n_checked = 0
    worst = 0.0
    for scene in scenes:
        scam = json.loads((scene / "scene_camera.json").read_text())
        sgt = json.loads((scene / "scene_gt.json").read_text())
        sinfo = json.loads((scene / "scene_gt_info.json").read_text())
        if set(scam) != set(sgt) or set(sgt) != set(sinfo):
            problems.append(f"{scene}: scene_camera/gt/gt_info list different images")
        for key in sorted(sgt, key=int):
            im_id = int(key)
            n_img += 1
            rgb = [p for p in (scene / "rgb").glob(f"{im_id:06d}.*")]
            if len(rgb) != 1:
                problems.append(f"{scene}/rgb/{im_id:06d}.*: expected one image, found {len(rgb)}")
                continue
            img = cv2.imread(str(rgb[0]))
            if img is None or img.shape[:2] != (H, W):
                problems.append(f"{rgb[0]}: unreadable or not {W}x{H}")
            K = np.asarray(scam[key]["cam_K"], dtype=np.float64).reshape(3, 3)
            if len(sinfo[key]) != len(sgt[key]):
                problems.append(f"{scene}: image {im_id}: {len(sgt[key])} poses but {len(sinfo[key])} gt_info entries")
                continue
            for gt_id, (g, gi) in enumerate(zip(sgt[key], sinfo[key])):
                n_inst += 1
                R = np.asarray(g["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                t = np.asarray(g["cam_t_m2c"], dtype=np.float64).reshape(3)
                if abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
                    problems.append(f"{scene}: image {im_id} gt {gt_id}: cam_R_m2c is not a rotation")
                masks = {}
                for kind in ("mask", "mask_visib"):
                    p = scene / kind / f"{im_id:06d}_{gt_id:06d}.png"
                    m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                    if m is None or m.shape != (H, W):
                        problems.append(f"{p}: missing, unreadable or not {W}x{H}")
                        m = np.zeros((H, W), np.uint8)
                    masks[kind] = m > 0
                n_vis, n_all = int(masks["mask_visib"].sum()), int(masks["mask"].sum())
                bx, by, bw, bh = gi["bbox_obj"]
                inside = bx >= 0 and by >= 0 and bx + bw <= W and by + bh <= H
                # px_count_all also counts the silhouette beyond the image border (BOP), the masks do not
                if (n_vis != gi["px_count_visib"] or n_all != gi["px_count_valid"]
                        or (n_all != gi["px_count_all"] if inside else n_all > gi["px_count_all"])):
                    problems.append(f"{scene}: image {im_id} gt {gt_id}: pixel counts differ from the masks")
                if np.any(masks["mask_visib"] & ~masks["mask"]):
                    problems.append(f"{scene}: image {im_id} gt {gt_id}: visible mask outside the full mask")
                if gi["visib_fract"] < 0.9:
                    continue
                n_checked += 1
                uv, _ = cv2.projectPoints(verts, cv2.Rodrigues(R)[0], t, K, None)
                uv = uv.reshape(-1, 2)
                x0, y0 = uv.min(axis=0)
                x1, y1 = uv.max(axis=0)
                bx, by, bw, bh = gi["bbox_obj"]
                err = max(abs(bx - x0), abs(by - y0), abs(bx + bw - x1), abs(by + bh - y1))
                worst = max(worst, err)
                if err > tol:
                    problems.append(f"{scene}: image {im_id} gt {gt_id}: bbox_obj {gi['bbox_obj']} vs projected "
                                    f"[{x0:.1f}, {y0:.1f}, {x1 - x0:.1f}, {y1 - y0:.1f}]: {err:.2f} px off")
                if n_vis == 0 or n_all == 0:
                    problems.append(f"{scene}: image {im_id} gt {gt_id}: empty mask with visib_fract {gi['visib_fract']}")
    coco = json.loads((root / split / "coco.json").read_text())
    if len(coco["images"]) != n_img:
        problems.append(f"coco.json: {len(coco['images'])} images, the BOP files {n_img}")
    say(f"{root}: {n_img} images, {n_inst} instances, {n_checked} with visib_fract >= 0.9 checked; "
        f"worst bbox_obj edge error {worst:.2f} px (tolerance {tol} px)")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--split", default="train")
    ap.add_argument("--tol", type=float, default=2.0)
    args = ap.parse_args(argv)
    problems = check(args.root, args.split, args.tol)
    for p in problems[:50]:
        print("FAIL", p)
    print("PASS" if not problems else f"FAIL: {len(problems)} problem(s)")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
