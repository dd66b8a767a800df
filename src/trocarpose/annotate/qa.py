"""QA overlays: the rendered model's contour and axis over the image, with a zoomed inset.

A 23G trocar spans only 15-30 px in a 1280x960 image, so the overlay repeats the trocar's
neighbourhood magnified in a corner: a misplaced contour is then visible at a glance.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..track.overlay import hershey_text

GREEN = (60, 220, 60)
RED = (40, 40, 240)
YELLOW = (0, 220, 255)
CYAN = (230, 200, 40)


def _project(K: np.ndarray, T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    X = np.asarray(pts, float) @ T[:3, :3].T + T[:3, 3]
    X = X[:, :2] / np.maximum(X[:, 2:3], 1e-6)
    return X @ K[:2, :2].T + K[:2, 2]


def _contours(mask: np.ndarray):
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return contours


def draw_overlay(
    image: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
    T_cam_obj: np.ndarray | None = None,
    T_cam_board: np.ndarray | None = None,
    axis_len_mm: float = 4.0,
    board_axis_mm: float = 10.0,
    lines: list[str] | None = None,
    clicked_uv: np.ndarray | None = None,
    reprojected_uv: np.ndarray | None = None,
    ok: bool = True,
    inset_px: int = 240,
) -> np.ndarray:
    """A BGR copy of ``image`` with the model contour (green), its axis (red: base -> +z), the
    board frame (OpenCV axes), clicked (yellow) vs reprojected (cyan) keypoints, text ``lines``
    and, when the object is small, a magnified inset around it."""
    out = image.copy() if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    H, W = out.shape[:2]
    if T_cam_board is not None:
        # The board frame as drawFrameAxes would (x red, y green, z blue), clipped to the image.
        ends = np.array([[0, 0, 0], [board_axis_mm, 0, 0], [0, board_axis_mm, 0], [0, 0, board_axis_mm]], float)
        Xc = ends @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
        if np.all(Xc[:, 2] > 0):
            uv = _project(K, T_cam_board, ends)
            for k, colour in ((1, (0, 0, 255)), (2, (0, 255, 0)), (3, (255, 0, 0))):
                if np.all(np.abs(uv[[0, k]]) < 1e5):
                    ok_, a, b = cv2.clipLine((0, 0, W, H), tuple(np.round(uv[0]).astype(int)),
                                             tuple(np.round(uv[k]).astype(int)))
                    if ok_:
                        cv2.line(out, a, b, colour, 2, cv2.LINE_AA)
    base = out.copy()
    contours = _contours(mask) if mask is not None and mask.any() else []
    axis_uv = None
    if T_cam_obj is not None and T_cam_obj[2, 3] > 0:
        axis_uv = _project(K, T_cam_obj, np.array([[0, 0, 0], [0, 0, axis_len_mm]], float))

    def draw_obj(img, scale=1.0, offset=(0.0, 0.0), thick=1):
        ox, oy = offset
        for c in contours:
            pts = ((c.reshape(-1, 2).astype(float) + 0.5) * scale - 0.5 - [ox * scale, oy * scale])
            cv2.polylines(img, [np.round(pts * 16).astype(np.int32)], True, GREEN, thick, cv2.LINE_AA, shift=4)
        if axis_uv is not None and np.all(np.isfinite(axis_uv)) and np.all(np.abs(axis_uv) < 1e5):
            a = (axis_uv + 0.5) * scale - 0.5 - [ox * scale, oy * scale]
            cv2.arrowedLine(img, tuple(np.round(a[0] * 16).astype(int)), tuple(np.round(a[1] * 16).astype(int)),
                            RED, thick, cv2.LINE_AA, shift=4, tipLength=0.2)
        for uvs, colour in ((clicked_uv, YELLOW), (reprojected_uv, CYAN)):
            if uvs is None:
                continue
            for u, v in np.asarray(uvs, float).reshape(-1, 2):
                p = (np.array([u, v]) + 0.5) * scale - 0.5 - [ox * scale, oy * scale]
                cv2.drawMarker(img, tuple(np.round(p).astype(int)), colour,
                               cv2.MARKER_CROSS if colour == YELLOW else cv2.MARKER_TILTED_CROSS, 8, 1, cv2.LINE_AA)

    draw_obj(out)
    # Magnified inset around the object (or the clicked points).
    pts = [c.reshape(-1, 2) for c in contours]
    if clicked_uv is not None:
        pts.append(np.asarray(clicked_uv, float).reshape(-1, 2))
    if axis_uv is not None:
        pts.append(axis_uv)
    if pts:
        allp = np.concatenate(pts).astype(float)
        allp = allp[np.all(np.isfinite(allp), axis=1)]
        allp = allp[(allp[:, 0] > -W) & (allp[:, 0] < 2 * W) & (allp[:, 1] > -H) & (allp[:, 1] < 2 * H)]
    if pts and len(allp):
        lo, hi = allp.min(0), allp.max(0)
        size = float(max(hi - lo)) * 1.6 + 10
        inset = min(inset_px, W // 2, H // 2)
        if size * 2 < inset:  # only worth it when magnifying at least 2x
            c = (lo + hi) / 2
            x0, y0 = c - size / 2
            scale = inset / size
            M = np.array([[scale, 0, -x0 * scale + 0.5 * scale - 0.5], [0, scale, -y0 * scale + 0.5 * scale - 0.5]])
            crop = cv2.warpAffine(base, M, (inset, inset), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
            draw_obj(crop, scale, (x0, y0), 1)
            ox, oy = W - inset - 6, 6
            cv2.rectangle(out, (ox - 2, oy - 2), (ox + inset + 1, oy + inset + 1), (255, 255, 255), 2)
            out[oy : oy + inset, ox : ox + inset] = crop
            cv2.putText(out, f"x{scale:.1f}", (ox + 4, oy + inset - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
    y = 18
    for text in lines or []:
        text = hershey_text(text)
        colour = (255, 255, 255) if ok else (80, 80, 255)
        (tw, th), base_line = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(out, (4, y - th - 4), (12 + tw, y + base_line), (0, 0, 0), -1)
        cv2.putText(out, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        y += th + 10
    return out
