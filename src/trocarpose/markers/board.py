"""Printable marker layouts at true scale (vector PDF, or PNG with DPI metadata)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import TrocarposeError
from .layout import MarkerLayout, aruco_dictionary

MM_PER_INCH = 25.4


def write_board(layout: MarkerLayout, path: str | Path, dpi: int = 600, margin_mm: float = 8.0) -> dict:
    """Draw the layout seen from above (trocar frame x right, y up, origin marked with a cross)
    with a 5 mm scale bar.  Markers are vector rectangles, so the PDF prints exactly; print at
    100 % ("actual size"), and check the scale bar with a ruler.  Returns the page size."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".pdf", ".png", ".svg"):
        raise TrocarposeError(f"{path}: board output must be .pdf, .png or .svg")
    if dpi <= 0:
        raise TrocarposeError(f"--dpi must be positive, got {dpi}")
    dictionary = aruco_dictionary(layout.dictionary)
    bits = dictionary.markerSize + 2
    pts = []
    for m in layout.markers:
        if abs(m.rotation[2, 2] - 1) > 1e-9 or abs(m.center_mm[2]) > 1e-9:
            raise TrocarposeError(f"marker {m.id} is not in the trocar's z = 0 plane: it cannot be printed on one sheet")
        pts.append(m.corners_trocar()[:, :2])
    pts = np.concatenate(pts + [np.zeros((1, 2))])
    lo, hi = pts.min(axis=0) - margin_mm, pts.max(axis=0) + margin_mm
    lo[1] -= 8.0  # room for the scale bar and caption
    w_mm, h_mm = hi - lo
    fig = plt.figure(figsize=(w_mm / MM_PER_INCH, h_mm / MM_PER_INCH))
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.axis("off")
    for m in layout.markers:
        img = cv2.aruco.generateImageMarker(dictionary, m.id, bits)  # one pixel per cell, row 0 = top
        cell = m.size_mm / bits
        c, s = m.rotation[0, 0], m.rotation[1, 0]
        ang = np.degrees(np.arctan2(s, c))
        from matplotlib.transforms import Affine2D

        tr = Affine2D().rotate_deg_around(m.center_mm[0], m.center_mm[1], ang) + ax.transData
        x0, y0 = m.center_mm[0] - m.size_mm / 2, m.center_mm[1] + m.size_mm / 2
        for r in range(bits):
            for q in range(bits):
                if img[r, q] < 128:
                    ax.add_patch(Rectangle((x0 + q * cell, y0 - (r + 1) * cell), cell, cell, facecolor="black",
                                           edgecolor="none", transform=tr, antialiased=False))
        ax.text(m.center_mm[0], m.center_mm[1] - m.size_mm / 2 - 1.2, f"id {m.id}", ha="center", va="top", fontsize=5)
    ax.plot([-0.8, 0.8], [0, 0], color="0.4", lw=0.4)
    ax.plot([0, 0], [-0.8, 0.8], color="0.4", lw=0.4)
    bx, by = lo[0] + 3.0, lo[1] + 3.0
    ax.add_patch(Rectangle((bx, by), 5.0, 0.5, facecolor="black", edgecolor="none"))
    ax.text(bx + 2.5, by + 0.9, "5 mm", ha="center", va="bottom", fontsize=5)
    ax.text(lo[0] + 2.0, hi[1] - 2.0, f"{layout.dictionary}, print at 100 %", ha="left", va="top", fontsize=4)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return {"width_mm": float(w_mm), "height_mm": float(h_mm), "dpi": int(dpi)}
