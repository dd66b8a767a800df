"""Geometric refinement: align the trocar's projected silhouette with the network's predicted mask.

The network's δx, δy regression is the published method's weak point (3–5 mm X/Y errors, although
one pixel spans ~0.1 mm at 100 mm).  The silhouette of a solid of revolution is fully determined
by its 5-DoF pose, so we refine (u, v, log z, two axis tilts) so that the projected silhouette's
contour lies on the boundary of the network's predicted (amodal) mask.  No GL is needed: the
silhouette of the model's convex hull is the convex hull of its projected rim points; its fuzzy
IoU with the predicted mask (rasterised anti-aliased with cv2.fillConvexPoly at 1/16 px) is the
quality figure reported per trocar.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_SHIFT = 4  # fixed-point bits for cv2.fillConvexPoly: 1/16 px vertex precision


def revolution_profile(vertices: np.ndarray, n_levels: int = 64) -> np.ndarray:
    """Silhouette-relevant rings (k,2) = (z, r) [mm] of a model symmetric about z.

    Keeps the vertices of the upper convex hull of the (z, r) profile: the silhouette of the
    model's convex hull is spanned by those rings only.
    """
    v = np.asarray(vertices, dtype=float)
    z, r = v[:, 2], np.hypot(v[:, 0], v[:, 1])
    zl = np.round(z, 4)
    levels = np.unique(zl)
    rmax = np.array([r[zl == q].max() for q in levels])
    pts = sorted(zip(levels.tolist(), rmax.tolist()))
    hull: list[tuple[float, float]] = []  # monotone chain, upper hull of (z, r)
    for p in pts:
        while len(hull) >= 2:
            (z1, r1), (z2, r2) = hull[-2], hull[-1]
            if (z2 - z1) * (p[1] - r1) - (r2 - r1) * (p[0] - z1) >= 0:
                hull.pop()
            else:
                break
        hull.append(p)
    prof = np.array(hull)
    if len(prof) > n_levels:
        prof = prof[np.linspace(0, len(prof) - 1, n_levels).round().astype(int)]
    return prof


def ring_points(profile: np.ndarray, n_angles: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Unit-circle samples for the rings: (z (m,), r·cos φ (m,), r·sin φ (m,)) packed as (m,3)."""
    phi = np.linspace(0.0, 2.0 * np.pi, n_angles, endpoint=False)
    z = np.repeat(profile[:, 0], n_angles)
    r = np.repeat(profile[:, 1], n_angles)
    return np.column_stack([z, r * np.tile(np.cos(phi), len(profile)), r * np.tile(np.sin(phi), len(profile))])


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit axis a (3,) to a right-handed frame (written out:
    np.cross costs more than the rest of a projection)."""
    x, y, z = float(a[0]), float(a[1]), float(a[2])
    if abs(x) < 0.9:  # a × e_x
        e1 = np.array([0.0, z, -y])
    else:  # a × e_y
        e1 = np.array([-z, 0.0, x])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([y * e1[2] - z * e1[1], z * e1[0] - x * e1[2], x * e1[1] - y * e1[0]])
    return e1, e2


def project_rings(points_zrr: np.ndarray, t: np.ndarray, axis: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (m,2) of the ring points of a solid of revolution at (t [mm], unit axis) under K."""
    h = ring_points_3d(points_zrr, t, axis) @ np.asarray(K).T
    return h[:, :2] / np.maximum(h[:, 2:3], 1e-9)


def ring_points_3d(points_zrr: np.ndarray, t: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The ring points (m,3) of a solid of revolution at (t [mm], unit axis), in the camera frame [mm]."""
    e1, e2 = _perp_basis(axis)
    return points_zrr @ np.array([axis, e1, e2]) + t


def silhouette_box(points_zrr: np.ndarray, t: np.ndarray, axis: np.ndarray, camera, log_scale: float = 0.0) -> np.ndarray:
    """The amodal box (x, y, w, h) [px] a detector would give the model at (t [mm], unit axis).

    The extent of the projected ring points (``camera.project``, lens distortion included) less
    one pixel (BOP boxes span pixel indices: a 20-px-wide mask has w = 19), times exp(log_scale),
    the median ratio of the dataset's boxes to this extent measured at export; same centre.
    """
    uv = camera.project(ring_points_3d(points_zrr, t, axis))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    c = (lo + hi) / 2.0
    wh = np.maximum(hi - lo - 1.0, 1.0) * np.exp(log_scale)
    return np.array([c[0] - wh[0] / 2.0, c[1] - wh[1] / 2.0, wh[0], wh[1]])


def silhouette(points_zrr: np.ndarray, t: np.ndarray, axis: np.ndarray, K: np.ndarray, size: int,
               supersample: int = 4) -> np.ndarray:
    """Silhouette coverage (size,size) float32 in [0,1] of a solid of revolution at (t, axis).

    points_zrr: (m,3) from :func:`ring_points`; t: (3,) [mm]; axis: (3,) unit; K: (3,3) camera.
    The convex hull is filled at ``supersample`` x resolution (pixel centres inside the polygon)
    and area-averaged, so each pixel holds the fraction of it the silhouette covers (LINE_AA would
    bias the edge outwards by about half a pixel).
    """
    uv = project_rings(points_zrr, t, axis, K)
    s = int(supersample)
    canvas = np.zeros((size * s, size * s), np.uint8)
    if not np.all(np.isfinite(uv)) or np.abs(uv).max() > 1e5:
        return np.zeros((size, size), np.float32)
    hull = cv2.convexHull(np.round(((uv + 0.5) * s - 0.5) * (1 << _SHIFT)).astype(np.int32))
    cv2.fillConvexPoly(canvas, hull, 255, cv2.LINE_8, _SHIFT)
    return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) * (1.0 / 255.0)


def soft_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Fuzzy Jaccard index Σ min(a, b) / Σ max(a, b) of maps in [0,1] (1 for identical maps)."""
    den = float(np.maximum(a, b).sum())
    return float(np.minimum(a, b).sum()) / den if den > 0 else 0.0


def signed_distance(mask_prob: np.ndarray, upsample: int = 4) -> tuple[np.ndarray, float]:
    """Smoothed signed distance [crop px] to the 0.5 iso-line of a mask probability (N,N):
    positive outside, negative inside; computed at ``upsample`` x resolution for sub-pixel steps.
    Returns (sdf (uN,uN) float32, upsample factor)."""
    n = mask_prob.shape[0]
    up = cv2.resize(mask_prob.astype(np.float32), (n * upsample, n * upsample), interpolation=cv2.INTER_LINEAR)
    inside = (up > 0.5).astype(np.uint8)
    # The amodal mask has the lumen as a hole; the silhouette of the hull has none: fill holes.
    contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if contours:
        cv2.drawContours(inside, contours, -1, 1, -1)
    d_out = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
    d_in = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
    sdf = (d_out - d_in) * (1.0 / upsample)
    return cv2.GaussianBlur(sdf, (0, 0), 0.5 * upsample), float(upsample)


def _sample(img: np.ndarray, uv: np.ndarray, scale: float) -> np.ndarray:
    """Bilinear samples of img at crop pixels uv (m,2) (img at ``scale`` x the crop resolution)."""
    h, w = img.shape
    x = np.clip((uv[:, 0] + 0.5) * scale - 0.5, 0.0, w - 1.001)
    y = np.clip((uv[:, 1] + 0.5) * scale - 0.5, 0.0, h - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = x - x0, y - y0
    a = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    b = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return a * (1 - fy) + b * fy


@dataclass
class RefineResult:
    t: np.ndarray
    axis: np.ndarray
    iou_before: float
    iou: float
    n_iter: int


def refine_silhouette(mask_prob: np.ndarray, K: np.ndarray, points_zrr: np.ndarray, t0: np.ndarray,
                      axis0: np.ndarray, dof: int = 5, max_iter: int = 8, max_shift_px: float = 4.0,
                      huber_px: float = 1.0) -> RefineResult:
    """Refine (t, axis) so the projected silhouette lies on the 0.5 contour of ``mask_prob`` (N,N).

    Gauss–Newton / Levenberg–Marquardt (Marquardt, SIAM J. Appl. Math. 11, 1963) on the signed
    distance, at the silhouette's contour points (the hull vertices of the projected rims), to
    the predicted mask's boundary — a chamfer alignment (Barrow et al., IJCAI 1977) with Huber
    weights so a bad mask patch cannot dominate.  Parameters: (Δu, Δv) [crop px] of the projected
    origin, Δ log z and, for ``dof=5``, two axis tilts [rad]; ``dof=3`` keeps the axis.  The
    result is clamped to ``max_shift_px``; if the fuzzy IoU gets worse the initial pose is kept.
    """
    M = np.asarray(mask_prob, dtype=np.float32)
    size = M.shape[0]
    K = np.asarray(K, dtype=float)
    t0 = np.asarray(t0, dtype=float)
    a0 = np.asarray(axis0, dtype=float) / np.linalg.norm(axis0)
    iou0 = soft_iou(silhouette(points_zrr, t0, a0, K, size), M)
    if M.max() < 0.5:
        return RefineResult(t0.copy(), a0.copy(), iou0, iou0, 0)
    sdf, up = signed_distance(M, 2)
    uv0 = np.array([K[0, 0] * t0[0] / t0[2] + K[0, 1] * t0[1] / t0[2] + K[0, 2], K[1, 1] * t0[1] / t0[2] + K[1, 2]])
    Kinv = np.linalg.inv(K)
    e1, e2 = _perp_basis(a0)

    def pose(p):
        z = t0[2] * np.exp(p[2])
        t = z * (Kinv @ np.array([uv0[0] + p[0], uv0[1] + p[1], 1.0]))
        a = a0 + p[3] * e1 + p[4] * e2 if len(p) == 5 else a0
        return t, a / np.linalg.norm(a)

    def project(p, idx=None):
        t, a = pose(p)
        return project_rings(points_zrr if idx is None else points_zrr[idx], t, a, K)

    def weights(r):
        ar = np.abs(r)
        return np.where(ar <= huber_px, 1.0, huber_px / np.maximum(ar, 1e-9))

    # The in-plane basis of the axis rotates with the tilt; keep the points' identity fixed by
    # using the silhouette vertices of the current pose for each Jacobian.
    steps = np.array([0.25, 0.25, 0.004, 0.01, 0.01])[:dof]
    p = np.zeros(dof)
    lam = 1e-3
    it = 0
    for it in range(1, max_iter + 1):
        uv = project(p)
        idx = cv2.convexHull(uv.astype(np.float32), returnPoints=False).ravel()
        r = _sample(sdf, uv[idx], up)
        w = weights(r)
        cost = float(np.sum(w * r * r))
        J = np.empty((len(idx), dof))
        for k in range(dof):
            dp = p.copy()
            dp[k] += steps[k]
            J[:, k] = (_sample(sdf, project(dp, idx), up) - r) / steps[k]
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        improved = False
        for _ in range(4):
            delta = -np.linalg.solve(H + lam * (np.diag(np.diag(H)) + 1e-9 * np.eye(dof)), g)
            pn = p + delta
            uvn = project(pn)
            idn = cv2.convexHull(uvn.astype(np.float32), returnPoints=False).ravel()
            rn = _sample(sdf, uvn[idn], up)
            # Compare mean costs: the number of contour vertices can change between poses.
            if np.mean(weights(rn) * rn * rn) < cost / len(idx):
                p, lam, improved = pn, max(lam * 0.3, 1e-6), True
                break
            lam *= 10.0
        if not improved or np.abs(delta / steps).max() < 0.05:
            break
    p[:2] = np.clip(p[:2], -max_shift_px, max_shift_px)
    if dof == 5:
        p[3:] = np.clip(p[3:], -0.2, 0.2)
    t, a = pose(p)
    iou1 = soft_iou(silhouette(points_zrr, t, a, K, size), M)
    if not (np.all(np.isfinite(t)) and np.isfinite(iou1)) or iou1 < iou0:
        return RefineResult(t0.copy(), a0.copy(), iou0, iou0, it)
    return RefineResult(t, a, iou0, iou1, it)
