"""Contact sheet of a BOP dataset: a grid of images with boxes, ids and axes, plus zoomed insets.

Trocars are 15-30 px in a 1280x960 frame, invisible at thumbnail size, so every cell shows the
image (annotated) and below it a strip of raw crops around each trocar, magnified, with only a
thin axis tick, to judge realism at the scale the detector and pose network see.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import TrocarposeError
from ..io.images import opencv_path

CELL_W = 480
INSET = 120
COLORS = [(0, 220, 0), (255, 140, 0), (0, 160, 255), (255, 0, 200), (255, 255, 0)]


def _axis_points(camera, R, t, length_mm: float):
    """Pixels (2,2) of the trocar origin and of a point ``length_mm`` up its axis, through the
    camera's lens where it has one (a --distort dataset: 60 px off at the border otherwise)."""
    return camera.project(np.array([t, t + R[:, 2] * length_mm], float))


def _cell(sample, max_insets: int) -> np.ndarray:
    img = sample.load_rgb()
    camera = sample.camera
    h, w = img.shape[:2]
    s = CELL_W / w
    cell_h = int(round(h * s))
    thumb = cv2.resize(img, (CELL_W, cell_h), interpolation=cv2.INTER_AREA)
    insets = []
    for i, inst in enumerate(sample.instances):
        col = COLORS[i % len(COLORS)]
        if inst.bbox_visib is not None and inst.bbox_visib[2] >= 0:
            x, y, bw, bh = inst.bbox_visib
            cv2.rectangle(thumb, (int(x * s), int(y * s)), (int((x + bw + 1) * s), int((y + bh + 1) * s)), col, 1)
        if inst.bbox_obj is not None:
            x, y, bw, bh = inst.bbox_obj
        else:
            x, y, bw, bh = 0, 0, 0, 0
        if inst.t[2] > 0:
            a = _axis_points(camera, inst.R, inst.t, 5.0) * s
            cv2.arrowedLine(thumb, tuple(int(v) for v in a[0]), tuple(int(v) for v in a[1]), col, 1, cv2.LINE_AA, tipLength=0.3)
            vf = "" if inst.visib_fract is None else f" {inst.visib_fract:.2f}"
            cv2.putText(thumb, f"{i}{vf}", (int(a[0][0]) + 4, int(a[0][1]) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)
        if len(insets) < max_insets and inst.t[2] > 0:
            uv = _axis_points(camera, inst.R, inst.t, 0.9)[1]
            half = max(bw, bh, 12) * 1.1
            x0, y0 = int(uv[0] - half), int(uv[1] - half)
            side = int(2 * half)
            crop = np.zeros((side, side, 3), np.uint8)
            sx0, sy0 = max(x0, 0), max(y0, 0)
            sx1, sy1 = min(x0 + side, w), min(y0 + side, h)
            if sx1 > sx0 and sy1 > sy0:
                crop[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
            inset = cv2.resize(crop, (INSET, INSET), interpolation=cv2.INTER_NEAREST if side * 3 < INSET else cv2.INTER_CUBIC)
            cv2.rectangle(inset, (0, 0), (INSET - 1, INSET - 1), col, 1)
            cv2.putText(inset, f"{i} z={inst.t[2]:.0f}mm", (3, INSET - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.33, col, 1, cv2.LINE_AA)
            insets.append(inset)
    cv2.putText(thumb, f"{sample.scene_id}/{sample.im_id}  n={len(sample.instances)}", (4, 14),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    strip = np.full((INSET, CELL_W, 3), 40, np.uint8)
    for k, inset in enumerate(insets):
        strip[:, k * INSET:(k + 1) * INSET] = inset
    return np.vstack([thumb, strip])


def make_contact_sheet(dataset_dir: str | os.PathLike, out_png: str | os.PathLike, n: int = 12,
                       split: str | None = None, columns: int = 4) -> Path:
    """Write a PNG grid of the first ``n`` images of a BOP dataset split (boxes = bbox_visib,
    arrows = trocar axes 5 mm long, labels = index and visib_fract) with magnified insets."""
    from ..datasets.bop import load_bop

    ds = load_bop(dataset_dir, split=split)
    if len(ds) == 0:
        raise TrocarposeError(f"{dataset_dir}: the dataset has no images")
    n = max(1, min(int(n), len(ds)))
    idx = np.linspace(0, len(ds) - 1, n).round().astype(int) if len(ds) > n else np.arange(n)
    max_insets = CELL_W // INSET
    cells = [_cell(ds[int(i)], max_insets) for i in idx]
    cols = max(1, min(columns, len(cells)))
    ch, cw = cells[0].shape[:2]
    rows = (len(cells) + cols - 1) // cols
    sheet = np.full((rows * (ch + 4), cols * (cw + 4), 3), 255, np.uint8)
    for k, c in enumerate(cells):
        r, q = divmod(k, cols)
        sheet[r * (ch + 4):r * (ch + 4) + c.shape[0], q * (cw + 4):q * (cw + 4) + c.shape[1]] = c
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(opencv_path(out_png), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise TrocarposeError(f"{out_png}: could not write the contact sheet")
    return out_png
