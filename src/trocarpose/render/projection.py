"""OpenCV intrinsics as an OpenGL projection, and the projected-vertices box of a model.

Pixel convention (OpenCV): pixel (u, v) = (column, row) has its centre at integer coordinates,
the image's top-left pixel centre is (0, 0) and its top-left corner is (-0.5, -0.5).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import TrocarposeError


def check_K(K: np.ndarray) -> np.ndarray:
    """K as a float (3,3) array; raises TrocarposeError for a malformed matrix."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise TrocarposeError(f"K: camera matrix must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise TrocarposeError("K: camera matrix contains NaN or inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise TrocarposeError(f"K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise TrocarposeError(f"K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


def gl_projection_from_K(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """4x4 matrix taking OpenCV camera-frame points [mm] to OpenGL clip coordinates.

    A camera point projecting with OpenCV to (u, v) = (fx X/Z + s Y/Z + cx, fy Y/Z + cy) lands at
    GL window coordinates (u + 0.5, v + 0.5): GL pixel centres sit at half-integers, so pixel
    (round(u), round(v)) receives it. The y axis is deliberately not flipped: GL's window row j
    is then image row v = j, and glReadPixels (which returns rows from window row 0 up) yields
    the image top row first, in OpenCV order. Clip w = Z, and Z in [near, far] maps to NDC depth
    [-1, 1] (the standard perspective depth mapping).
    """
    K = check_K(K)
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    W, H = float(width), float(height)
    n, f = float(near), float(far)
    if not 0 < n < f:
        raise TrocarposeError(f"near/far: need 0 < near < far, got {near}, {far}")
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / W
    P[0, 1] = 2.0 * s / W
    P[0, 2] = 2.0 * (cx + 0.5) / W - 1.0
    P[1, 1] = 2.0 * fy / H
    P[1, 2] = 2.0 * (cy + 0.5) / H - 1.0
    P[2, 2] = (f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = 1.0
    return P


def project_points(points_model: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pinhole projection (no distortion) of model points (N,3) [mm] to pixels (N,2)."""
    X = np.asarray(points_model, dtype=float).reshape(-1, 3) @ np.asarray(R, dtype=float).T
    X = X + np.asarray(t, dtype=float).reshape(1, 3)
    if np.any(X[:, 2] <= 0):
        raise TrocarposeError("project_points: some points are behind the camera (z <= 0)")
    uvw = X @ np.asarray(K, dtype=float).T
    return uvw[:, :2] / uvw[:, 2:3]


def project_vertices_bbox(
    mesh_vertices: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    im_size: tuple[int, int] | None = None,
    clip: bool = False,
    integer: bool = True,
) -> tuple[float, float, float, float]:
    """Box (x, y, w, h) [px] of a model's projected vertices, in BOP's ``bbox_obj`` layout.

    mesh_vertices: (N,3) model points [mm]; K: (3,3); R: (3,3) R_m2c; t: (3,) t_m2c [mm].
    As BOP toolkit's ``misc.calc_2d_bbox``: x1 = min u, y1 = min v, x2 = max u, y2 = max v and
    bbox = [x1, y1, x2 - x1, y2 - y1] (top-left corner, width, height; x = column, y = row).
    integer=True rounds outwards to whole pixels, x1 = floor(min u), x2 = ceil(max u) (same for
    y), so the box contains every pixel whose centre the silhouette covers; BOP's own bbox_obj
    (from the rendered mask's pixel indices) then lies inside it, usually 0-1 px in on each edge
    and up to 2-3 px where a rounded edge's extreme falls between two pixel rows or columns (no
    pixel centre there is covered).
    integer=False returns the exact float extent. clip=True clips the corners to the image
    [0, width-1] x [0, height-1] like calc_2d_bbox(..., clip=True) (needs im_size = (width, height));
    BOP's bbox_obj is not clipped (it may extend beyond the image).
    Raises TrocarposeError if a vertex is behind the camera (the box is then unbounded).
    """
    uv = project_points(mesh_vertices, K, R, t)
    x1, y1 = uv.min(axis=0)
    x2, y2 = uv.max(axis=0)
    if integer:
        x1, y1, x2, y2 = math.floor(x1), math.floor(y1), math.ceil(x2), math.ceil(y2)
    if clip:
        if im_size is None:
            raise TrocarposeError("project_vertices_bbox: clip=True needs im_size=(width, height)")
        w_im, h_im = im_size
        x1, x2 = (min(max(v, 0), w_im - 1) for v in (x1, x2))
        y1, y2 = (min(max(v, 0), h_im - 1) for v in (y1, y2))
    if integer:
        return int(x1), int(y1), int(x2 - x1), int(y2 - y1)
    return float(x1), float(y1), float(x2 - x1), float(y2 - y1)
