"""Trocar pose from detected ArUco markers: per-marker IPPE, the published midpoint, joint PnP.

Per-marker poses come from ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` (Collins & Bartoli,
"Infinitesimal Plane-Based Pose Estimation", IJCV 109, 2014), which returns both solutions of
the planar two-fold ambiguity.  The ambiguity is resolved by (1) refining every candidate over
*all* visible markers' corners jointly (the other markers vote), then (2) where the best two
remain statistically indistinguishable (Δχ² below a threshold), by the rotation closest to a
prior (the previous frame).

Joint PnP: all visible corners, expressed in the trocar frame through the layout, go into one
Levenberg–Marquardt refinement (cv2.solvePnPRefineLM), so any subset of markers, a single one
included, yields the trocar's position and axis.  Covariance: Gauss–Newton approximation
Σ = σ² (JᵀJ)⁻¹ with J the reprojection Jacobian from cv2.projectPoints (Hartley & Zisserman,
Multiple View Geometry, 2nd ed., §5.2.3); σ² is the residual variance pooled with a prior corner
noise σ₀ (a 4-corner single-marker fit has only 2 degrees of freedom to estimate σ from).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..geometry import R_to_rvec, angle_between_deg, project_to_SO3, rvec_to_R
from .detect import MarkerDetection
from .layout import MarkerLayout, square_corners


@dataclass
class TrocarMeasurement:
    """A trocar pose measured in one image, in the camera frame.

    position_mm: (3,) trocar origin [mm]; R: (3,3) R_m2c of the trocar frame (its z column is the
    axis); axis: (3,) unit trocar axis; reproj_px: RMS reprojection error over the used corners
    [px]; cov_mm: (3,3) position covariance [mm²]; axis_sigma_deg: 1-σ axis uncertainty [deg];
    markers_used: ids; method: "joint" | "midpoint"; ambiguous: the planar ambiguity could not be
    resolved from this image alone (and no prior decided it).
    """

    position_mm: np.ndarray
    R: np.ndarray
    reproj_px: float
    cov_mm: np.ndarray
    axis_sigma_deg: float
    markers_used: list[int]
    method: str
    ambiguous: bool = False
    extras: dict = field(default_factory=dict)

    @property
    def axis(self) -> np.ndarray:
        return self.R[:, 2].copy()

    @property
    def sigma_mm(self) -> float:
        """sqrt(trace Σ): 1-σ radius of the position uncertainty [mm]."""
        return float(np.sqrt(max(np.trace(self.cov_mm), 0.0)))


@dataclass
class _Candidate:
    rvec: np.ndarray
    tvec: np.ndarray
    sse: float


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def _project(obj, rvec, tvec, camera: Camera):
    import cv2

    uv, jac = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec.reshape(3, 1), tvec.reshape(3, 1), camera.K, camera.dist)
    return uv.reshape(-1, 2), jac[:, :6]


def _sse(obj, img, rvec, tvec, camera) -> float:
    uv, _ = _project(obj, rvec, tvec, camera)
    return float(np.sum((uv - img) ** 2))


def marker_candidates(det: MarkerDetection, size_mm: float, camera: Camera) -> list[_Candidate]:
    """Both IPPE_SQUARE solutions (marker-in-camera rvec, tvec, SSE [px²]), best first."""
    import cv2

    obj = square_corners(size_mm)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            obj, det.corners.reshape(4, 1, 2), camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error:
        return []
    out = []
    for r, t in zip(rvecs[:n], tvecs[:n]):
        r, t = np.asarray(r, float).ravel(), np.asarray(t, float).ravel()
        if t[2] <= 0 or not np.all(np.isfinite(r)) or not np.all(np.isfinite(t)):
            continue
        out.append(_Candidate(r, t, _sse(obj, det.corners, r, t, camera)))
    return sorted(out, key=lambda c: c.sse)


def _marker_to_trocar(c: _Candidate, T_trocar_marker: np.ndarray) -> _Candidate:
    T_c_m = _T(rvec_to_R(c.rvec), c.tvec)
    T_c_t = T_c_m @ np.linalg.inv(T_trocar_marker)
    return _Candidate(R_to_rvec(T_c_t[:3, :3]), T_c_t[:3, 3].copy(), c.sse)


def _axis_sigma_deg(rvec, cov_r) -> float:
    # Numerical Jacobian of the axis (z column of R(rvec)) with respect to rvec.
    J = np.zeros((3, 3))
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        J[:, k] = (rvec_to_R(rvec + d)[:, 2] - rvec_to_R(rvec - d)[:, 2]) / (2 * h)
    C = J @ cov_r @ J.T
    return float(np.degrees(np.sqrt(max(np.trace(C), 0.0))))


def _sigma2(sse: float, n_res: int, n_par: int, sigma0_px: float, nu0: float = 4.0) -> float:
    dof = max(n_res - n_par, 0)
    return (sse + nu0 * sigma0_px**2) / (dof + nu0)


class MarkerPoseEstimator:
    """Trocar pose from the markers of one image.

    method: "joint" (one PnP over all visible markers' corners) or "midpoint" (the published
    method: midpoint of the per-marker centres, extended to a single marker through its layout
    offset).  corner_sigma_px: prior corner noise σ₀ [px].  ambiguity_chi2: Δχ² below which two
    pose candidates count as indistinguishable.  max_reproj_px: fits worse than this are
    rejected (a misdetected marker is dropped and the fit retried without it).
    """

    def __init__(
        self,
        layout: MarkerLayout,
        camera: Camera,
        method: str = "joint",
        corner_sigma_px: float = 0.3,
        ambiguity_chi2: float = 9.0,
        max_reproj_px: float = 3.0,
    ):
        if method not in ("joint", "midpoint"):
            raise ValueError(f"unknown method '{method}' (joint or midpoint)")
        self.layout, self.camera, self.method = layout, camera, method
        self.sigma0 = float(corner_sigma_px)
        self.ambiguity_chi2 = float(ambiguity_chi2)
        self.max_reproj_px = float(max_reproj_px)

    # -----------------------------------------------------------------------------------------
    def estimate(
        self,
        detections: list[MarkerDetection],
        prior_R: np.ndarray | None = None,
        prior_position: np.ndarray | None = None,
    ) -> TrocarMeasurement | None:
        """The trocar pose, or None when no layout marker gives an acceptable fit.

        prior_R: the previous frame's trocar rotation (settles the planar ambiguity);
        prior_position: the tracker's predicted position, which decides which marker to drop
        when the visible markers disagree (without it, two disagreeing markers give None).
        """
        dets = [d for d in detections if self.layout.get(d.id) is not None]
        return self._estimate_subset(dets, prior_R, prior_position)

    def _acceptable(self, m: TrocarMeasurement | None) -> bool:
        return (
            m is not None
            and m.position_mm[2] > 0
            and m.reproj_px <= self.max_reproj_px
            and max(m.extras.get("per_marker_px", [0.0])) <= 1.5 * self.max_reproj_px
        )

    def _estimate_subset(self, dets, prior_R, prior_position) -> TrocarMeasurement | None:
        if not dets:
            return None
        m = self._joint(dets, prior_R) if self.method == "joint" else self._midpoint(dets, prior_R)
        if self._acceptable(m):
            return m
        if len(dets) == 1:
            return None
        if len(dets) > 5:  # too many subsets to try: drop the worst-fitting marker
            worst = int(np.argmax(m.extras["per_marker_px"])) if m is not None else 0
            return self._estimate_subset(dets[:worst] + dets[worst + 1 :], prior_R, prior_position)
        # The markers disagree (a misdetection, a marker that came off): try leaving each out.
        results = [r for r in (self._estimate_subset(dets[:i] + dets[i + 1 :], prior_R, prior_position)
                               for i in range(len(dets))) if r is not None]
        if not results:
            return None
        if prior_position is not None:
            return min(results, key=lambda r: float(np.linalg.norm(r.position_mm - prior_position)))
        if len(dets) == 2:
            return None  # nothing to arbitrate between two disagreeing markers
        return min(results, key=lambda r: (-len(r.markers_used), r.reproj_px))

    # -----------------------------------------------------------------------------------------
    def _choose(self, cands: list[_Candidate], prior_R, sigma2_ref: float):
        """Best candidate by SSE; the prior decides between statistically tied candidates."""
        cands = sorted(cands, key=lambda c: c.sse)
        distinct = [cands[0]]
        for c in cands[1:]:
            if all(angle_between_deg(rvec_to_R(c.rvec)[:, 2], rvec_to_R(d.rvec)[:, 2]) > 1.0 for d in distinct):
                distinct.append(c)
        best = distinct[0]
        tied = [c for c in distinct[1:] if (c.sse - best.sse) / sigma2_ref < self.ambiguity_chi2]
        if not tied:
            return best, False
        if prior_R is None:
            return best, True
        pool = [best] + tied
        z0 = np.asarray(prior_R)[:, 2]
        return min(pool, key=lambda c: angle_between_deg(rvec_to_R(c.rvec)[:, 2], z0)), False

    def _joint(self, dets, prior_R) -> TrocarMeasurement | None:
        import cv2

        specs = [self.layout.get(d.id) for d in dets]
        obj = np.concatenate([s.corners_trocar() for s in specs])
        img = np.concatenate([d.corners for d in dets])
        starts = []
        for d, s in zip(dets, specs):
            starts += [_marker_to_trocar(c, s.T_trocar_marker()) for c in marker_candidates(d, s.size_mm, self.camera)]
        if not starts:
            return None
        if prior_R is not None:
            # Same position as the best start, prior rotation: lets the prior pull a tied fit.
            starts.append(_Candidate(R_to_rvec(np.asarray(prior_R)), starts[0].tvec.copy(), np.inf))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-10)
        refined = []
        for c in starts:
            r, t = c.rvec.reshape(3, 1).copy(), c.tvec.reshape(3, 1).copy()
            try:
                r, t = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), self.camera.K, self.camera.dist, r, t, crit)
            except cv2.error:
                continue
            r, t = np.asarray(r, float).ravel(), np.asarray(t, float).ravel()
            if t[2] > 0 and np.all(np.isfinite(r)) and np.all(np.isfinite(t)):
                refined.append(_Candidate(r, t, _sse(obj, img, r, t, self.camera)))
        if not refined:
            return None
        best, ambiguous = self._choose(refined, prior_R, self.sigma0**2)
        uv, J = _project(obj, best.rvec, best.tvec, self.camera)
        res = uv - img
        n = len(img)
        s2 = _sigma2(best.sse, 2 * n, 6, self.sigma0)
        try:
            cov6 = s2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov6 = np.full((6, 6), np.inf)
        per_marker = np.sqrt(np.mean(np.sum(res**2, axis=1).reshape(-1, 4), axis=1))
        return TrocarMeasurement(
            position_mm=best.tvec.copy(),
            R=rvec_to_R(best.rvec),
            reproj_px=float(np.sqrt(best.sse / n)),
            cov_mm=cov6[3:, 3:].copy(),
            axis_sigma_deg=_axis_sigma_deg(best.rvec, cov6[:3, :3]),
            markers_used=[d.id for d in dets],
            method="joint",
            ambiguous=ambiguous,
            extras={"per_marker_px": per_marker.tolist()},
        )

    def _midpoint(self, dets, prior_R) -> TrocarMeasurement | None:
        """Midpoint of the marker centres (published method); R̄ = chordal mean of the markers'
        trocar rotations carries the layout offset when the visible markers are not centred."""
        specs = [self.layout.get(d.id) for d in dets]
        per = []  # (trocar-frame candidate chosen, marker candidate, spec, det)
        ref_R = prior_R
        # Markers with a decisive IPPE solution go first so that they can settle the others.
        order = []
        for d, s in zip(dets, specs):
            cands = marker_candidates(d, s.size_mm, self.camera)
            if not cands:
                continue
            margin = (cands[1].sse - cands[0].sse) if len(cands) > 1 else np.inf
            order.append((margin, d, s, cands))
        if not order:
            return None
        order.sort(key=lambda o: -o[0])
        any_ambiguous = False
        for _, d, s, cands in order:
            tro = [_marker_to_trocar(c, s.T_trocar_marker()) for c in cands]
            best, amb = self._choose(tro, ref_R, self.sigma0**2)
            any_ambiguous |= amb
            k = next(i for i, c in enumerate(tro) if c is best)
            per.append((best, cands[k], s, d))
            if ref_R is None:
                ref_R = rvec_to_R(best.rvec)
        Rs = np.stack([rvec_to_R(p[0].rvec) for p in per])
        R_bar = project_to_SO3(Rs.sum(axis=0))
        centres = np.stack([p[1].tvec for p in per])
        c_bar = np.mean([p[2].center_mm for p in per], axis=0)
        pos = centres.mean(axis=0) - R_bar @ c_bar
        # Covariance: each marker's own 4-corner fit, propagated to its term of the mean.
        n = len(per)
        cov = np.zeros((3, 3))
        sse_total, npts, per_px, cov_r = 0.0, 0, [], np.zeros((3, 3))
        for best_t, mc, s, d in per:
            obj = square_corners(s.size_mm)
            uv, J = _project(obj, mc.rvec, mc.tvec, self.camera)
            sse = float(np.sum((uv - d.corners) ** 2))
            sse_total += sse
            npts += 4
            per_px.append(np.sqrt(sse / 4))
            try:
                cov6 = _sigma2(sse, 8, 6, self.sigma0) * np.linalg.inv(J.T @ J)
            except np.linalg.LinAlgError:
                cov6 = np.full((6, 6), np.inf)
            Rtm = s.rotation
            Jr = np.zeros((3, 3))
            h = 1e-6
            for k in range(3):
                e = np.zeros(3)
                e[k] = h
                Jr[:, k] = ((rvec_to_R(mc.rvec + e) - rvec_to_R(mc.rvec - e)) @ Rtm.T @ (-c_bar)) / (2 * h)
            Ji = np.hstack([Jr, np.eye(3)])
            cov += Ji @ cov6 @ Ji.T / n**2
            cov_r += cov6[:3, :3] / n**2
        return TrocarMeasurement(
            position_mm=pos,
            R=R_bar,
            reproj_px=float(np.sqrt(sse_total / npts)),
            cov_mm=cov,
            axis_sigma_deg=_axis_sigma_deg(R_to_rvec(R_bar), cov_r),
            markers_used=sorted(p[3].id for p in per),
            method="midpoint",
            ambiguous=any_ambiguous,
            extras={"per_marker_px": [dict(zip([p[3].id for p in per], per_px)).get(d.id, np.inf) for d in dets]},
        )
