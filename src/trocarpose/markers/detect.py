"""ArUco marker detection with sub-pixel corner refinement (OpenCV's ArucoDetector)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .layout import aruco_dictionary


@dataclass
class MarkerDetection:
    """One detected marker: id and its 4 image corners (4,2) [px] in detector order (TL, TR, BR, BL)."""

    id: int
    corners: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return self.corners.mean(axis=0)


def _line_fit(pts: np.ndarray):
    """Total-least-squares line through (N,2) points, with one pass of MAD outlier rejection:
    returns (point on line (2,), unit direction (2,)) or None."""
    for _ in range(2):
        if len(pts) < 4:
            return None
        c = pts.mean(axis=0)
        _, _, Vt = np.linalg.svd(pts - c)
        d, n = Vt[0], Vt[1]
        r = (pts - c) @ n
        mad = 1.4826 * np.median(np.abs(r - np.median(r)))
        keep = np.abs(r - np.median(r)) <= max(3.0 * mad, 0.05)
        if keep.all():
            break
        pts = pts[keep]
    return c, d


def refine_corners_by_edges(gray: np.ndarray, corners: np.ndarray, bits: int = 6, max_shift_px: float = 3.0) -> np.ndarray:
    """Marker corners (4,2) as intersections of the four border lines fitted to sub-pixel edge points.

    cornerSubPix on the *convex* corner of a blurred black square is biased towards the inside
    of the square (the corner's gradient pattern is not symmetric), which for a 40 px marker is
    ~0.25 px, a 1 % scale error and so a 1 % depth error.  A straight edge blurred by any
    symmetric point-spread function keeps its position at the centroid of its gradient profile,
    so edge points sampled along the middle 70 % of each side (profiles across the edge, centroid
    of the positive derivative) give unbiased lines (cf. Canny 1986; the AprilTag quad fitter,
    Olson, ICRA 2011, uses the same line-intersection idea).  Corners that would move more than
    ``max_shift_px`` are left as they were (a partly occluded side).
    """
    import cv2

    C = np.asarray(corners, dtype=float).reshape(4, 2)
    centre = C.mean(axis=0)
    side = np.mean(np.linalg.norm(C - np.roll(C, -1, axis=0), axis=1))
    cell = side / bits
    reach = float(np.clip(0.8 * cell, 1.5, 8.0))
    offs = np.arange(-reach, reach + 1e-9, 0.25)
    lines = []
    for k in range(4):
        a, b = C[k], C[(k + 1) % 4]
        L = np.linalg.norm(b - a)
        u = (b - a) / max(L, 1e-9)
        n = np.array([u[1], -u[0]])
        if (0.5 * (a + b) - centre) @ n < 0:
            n = -n  # outward
        m = max(8, int(0.7 * L))
        s = np.linspace(0.15, 0.85, m) * L
        base = a + s[:, None] * u  # (m,2)
        P = base[:, None, :] + offs[None, :, None] * n  # (m,D,2)
        mapx = P[..., 0].astype(np.float32)
        mapy = P[..., 1].astype(np.float32)
        prof = cv2.remap(gray, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        g = np.gradient(prof, 0.25, axis=1)  # dark inside -> bright outside: positive
        gmax = g.max(axis=1)
        contrast = prof[:, -4:].mean(axis=1) - prof[:, :4].mean(axis=1)
        # Centroid of the whole positive gradient lobe: for a blurred step this is the edge
        # whatever the blur width; weak gradients (veins, noise) are cut by the 25 % floor.
        w = np.clip(g - 0.25 * gmax[:, None], 0, None)
        den = w.sum(axis=1)
        ok = (gmax > 0) & (contrast > 20) & (den > 0)
        loc = (w * offs[None, :]).sum(axis=1) / np.where(den > 0, den, 1)
        pts = base[ok] + loc[ok, None] * n
        fit = _line_fit(pts)
        if fit is None:
            return C
        lines.append(fit)
    out = C.copy()
    for k in range(4):
        (p1, d1), (p2, d2) = lines[(k - 1) % 4], lines[k]
        A = np.column_stack([d1, -d2])
        if abs(np.linalg.det(A)) < 1e-6:
            continue
        s1, _ = np.linalg.solve(A, p2 - p1)
        q = p1 + s1 * d1
        if np.linalg.norm(q - C[k]) <= max_shift_px:
            out[k] = q
    return out


class ArucoMarkerDetector:
    """Finds ArUco markers in BGR or gray images.

    dictionary: cv2.aruco predefined dictionary name.  corner_refine: "edges" (default:
    OpenCV's sub-pixel corners, then :func:`refine_corners_by_edges`, unbiased under blur) or
    "subpix" (OpenCV's CORNER_REFINE_SUBPIX only).  refine_win_px: cornerSubPix half-window;
    small markers (3 mm at 20–40 mm: 30–60 px, cells of 5–10 px) need a window below one cell.
    """

    def __init__(self, dictionary: str = "DICT_4X4_50", refine_win_px: int = 3, corner_refine: str = "edges"):
        import cv2

        self.dictionary_name = dictionary
        self.dictionary = aruco_dictionary(dictionary)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = int(refine_win_px)
        params.cornerRefinementMaxIterations = 50
        params.cornerRefinementMinAccuracy = 0.01
        # Small markers: allow a perimeter down to ~3 % of the image size (OpenCV's default).
        params.minMarkerPerimeterRate = 0.03
        self.params = params
        if corner_refine not in ("edges", "subpix"):
            raise ValueError(f"unknown corner refinement '{corner_refine}' (edges or subpix)")
        self.corner_refine = corner_refine
        self.bits = int(self.dictionary.markerSize) + 2
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    def detect(self, image: np.ndarray) -> list[MarkerDetection]:
        """All markers of the dictionary in ``image`` (H,W[,3]) uint8, sorted by id."""
        import cv2

        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return []
        out = [MarkerDetection(int(i), np.asarray(c, dtype=float).reshape(4, 2)) for c, i in zip(corners, ids.ravel())]
        if self.corner_refine == "edges":
            g = gray.astype(np.float32)
            for d in out:
                d.corners = refine_corners_by_edges(g, d.corners, self.bits)
        # The same id twice (a reflection, a second print) cannot be told apart: keep neither.
        counts = {}
        for d in out:
            counts[d.id] = counts.get(d.id, 0) + 1
        return sorted((d for d in out if counts[d.id] == 1), key=lambda d: d.id)
