"""Board pose T_camera<-board from one image: detection, IPPE, Levenberg-Marquardt, outlier rejection.

IPPE: Collins & Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014 — the
closed form for planar targets, which returns the two candidate poses a plane admits; the better
one is refined by ``cv2.solvePnPRefineLM`` (Levenberg-Marquardt on the reprojection error).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from ..geometry import Rt_to_T, rotation_error_deg
from .board import BoardObservation, BoardSpec

# A marker whose corners reproject worse than this (and much worse than the rest) is a
# misdetection or partly occluded; it is dropped and the pose re-estimated.
OUTLIER_ABS_PX = 1.0
OUTLIER_REL = 4.0
# IPPE's second solution within this error ratio, at a clearly different rotation: the plane's
# two-fold ambiguity is not resolved (a small or fronto-parallel board far away).
AMBIGUITY_RATIO = 1.5
# A board pose this far off (RMS px, after outliers are dropped) is no blur or misdetection: the
# marker ids sit elsewhere on the printed board than the SPEC puts them.
SPEC_SUSPECT_PX = 10.0
AMBIGUITY_MIN_DEG = 5.0


@dataclass
class BoardPose:
    """The board in one image.

    ok: whether a pose was found; reason: why not (or a caution); n_markers: markers (ChArUco:
    markers; checkerboard: corners) found; n_used: points used after outlier rejection;
    R (3,3), t_mm (3,), rvec (3,): T_camera<-board (x_cam = R x_board + t) [mm];
    reproj_rms_px: RMS reprojection error of the points used; ambiguous: IPPE could not tell
    the plane's two poses apart.
    """

    image: str
    ok: bool
    n_markers: int = 0
    reason: str | None = None
    R: np.ndarray | None = None
    t_mm: np.ndarray | None = None
    rvec: np.ndarray | None = None
    reproj_rms_px: float | None = None
    n_used: int = 0
    ambiguous: bool = False

    @property
    def T(self) -> np.ndarray:
        """4x4 T_camera<-board."""
        return Rt_to_T(self.R, self.t_mm)

    def to_json(self) -> dict:
        """The POSES.json entry: image, ok, reason (when not ok), note (when ok, with something to
        say: markers dropped or left out, an ambiguous pose), n_markers, R, t_mm, rvec, reproj_rms_px."""
        d = {"image": self.image, "ok": bool(self.ok)}
        if not self.ok:
            d["reason"] = self.reason or "no pose"
        elif self.reason:
            d["note"] = self.reason
        d["n_markers"] = int(self.n_markers)
        d["R"] = None if self.R is None else np.asarray(self.R).tolist()
        d["t_mm"] = None if self.t_mm is None else np.asarray(self.t_mm).ravel().tolist()
        d["rvec"] = None if self.rvec is None else np.asarray(self.rvec).ravel().tolist()
        d["reproj_rms_px"] = None if self.reproj_rms_px is None else float(self.reproj_rms_px)
        return d


def _residuals(obj, img, rvec, tvec, K, dist) -> np.ndarray:
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)
    return np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)


def _ippe_lm(obj, img, K, dist):
    """Both IPPE candidates, the better refined by LM. Returns (rvec, tvec, rms, ambiguous)."""
    obj = np.ascontiguousarray(obj, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(img, dtype=np.float64).reshape(-1, 1, 2)
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if n < 1:
        raise cv2.error("IPPE found no pose")
    errs = np.asarray(errs, float).ravel()
    order = np.argsort(errs)
    best = int(order[0])
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvecs[best].copy(), tvecs[best].copy(),
                                      (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-10))
    ambiguous = False
    if n > 1:
        other = int(order[1])
        R1 = cv2.Rodrigues(rvecs[best])[0]
        R2 = cv2.Rodrigues(rvecs[other])[0]
        close = errs[other] < AMBIGUITY_RATIO * max(errs[best], 0.05)
        ambiguous = bool(close and rotation_error_deg(R1, R2) > AMBIGUITY_MIN_DEG)
    res = _residuals(obj.reshape(-1, 3), img.reshape(-1, 2), rvec, tvec, K, dist)
    return rvec.ravel(), tvec.ravel(), float(np.sqrt(np.mean(res**2))), ambiguous


def _pnp(obj, img, K, dist, planar: bool):
    if planar:
        return _ippe_lm(obj, img, K, dist)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    res = _residuals(obj, img, rvec, tvec, K, dist)
    return rvec.ravel(), tvec.ravel(), float(np.sqrt(np.mean(res**2))), False


def board_kind_is_aruco(obs: BoardObservation) -> bool:
    """True when the observation's groups are ArUco markers (4 points each)."""
    _, counts = np.unique(np.asarray(obs.groups), return_counts=True)
    return bool(len(counts) and np.all(counts == 4))


def pose_from_observation(
    obs: BoardObservation | None,
    camera: Camera,
    image: str = "",
    min_markers: int = 1,
    min_points: int = 4,
) -> BoardPose:
    """Robust board pose from an observation: IPPE -> LM, then drop outlying markers and refit.

    min_markers: fewest markers (ArUco grid / ChArUco) to accept a pose.
    """
    if obs is None:
        return BoardPose(image, False, 0, reason="board not found")
    if obs.n_markers < min_markers:
        return BoardPose(image, False, obs.n_markers, reason=f"only {obs.n_markers} markers found (need {min_markers})")
    obj = np.asarray(obs.obj_points, float)
    img = np.asarray(obs.img_points, float)
    groups = np.asarray(obs.groups)
    if len(obj) < min_points:
        return BoardPose(image, False, obs.n_markers, reason=f"only {len(obj)} board points (need {min_points})")
    planar = bool(np.ptp(obj[:, 2]) < 1e-9)
    K, dist = camera.K, camera.dist
    keep = np.ones(len(obj), bool)
    try:
        rvec, tvec, rms, ambiguous = _pnp(obj, img, K, dist, planar)
        for _ in range(max(1, len(np.unique(groups)) // 3)):
            res = _residuals(obj, img, rvec, tvec, K, dist)
            gids = np.unique(groups[keep])
            g_rms = np.array([np.sqrt(np.mean(res[keep & (groups == g)] ** 2)) for g in gids])
            med = float(np.median(g_rms))
            worst = int(np.argmax(g_rms))
            if g_rms[worst] <= max(OUTLIER_ABS_PX, OUTLIER_REL * med) or len(gids) <= 1:
                break
            trial = keep & (groups != gids[worst])
            if trial.sum() < min_points:
                break
            keep = trial
            rvec, tvec, rms, ambiguous = _pnp(obj[keep], img[keep], K, dist, planar)
    except cv2.error as exc:
        return BoardPose(image, False, obs.n_markers, reason=f"PnP failed ({str(exc).strip().splitlines()[-1]})")
    R = cv2.Rodrigues(rvec.reshape(3, 1))[0]
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(tvec))) or tvec[2] <= 0:
        return BoardPose(image, False, obs.n_markers, reason="PnP gave a pose behind the camera (check the board "
                         "SPEC: COLSxROWS, marker and gap sizes in mm, as printed)")
    dropped = len(np.unique(groups)) - len(np.unique(groups[keep]))
    pose = BoardPose(image, True, obs.n_markers, R=R, t_mm=tvec, rvec=rvec, reproj_rms_px=rms,
                     n_used=int(keep.sum()), ambiguous=ambiguous)
    if dropped:
        unit = "marker" if board_kind_is_aruco(obs) else "corner"
        pose.reason = f"{dropped} outlying {unit}(s) dropped"
    if rms > SPEC_SUSPECT_PX:  # the markers' places do not fit any pose: another board than the SPEC says
        pose.reason = ((pose.reason + "; ") if pose.reason else "") + (
            "no pose fits the board points: check the board SPEC (COLSxROWS, marker and gap sizes in mm, as printed)")
    elif ambiguous:
        pose.reason = ((pose.reason + "; ") if pose.reason else "") + "pose ambiguous (IPPE's two solutions fit alike)"
    if obs.duplicate_ids:
        d = obs.duplicate_ids
        pose.reason = (((pose.reason + "; ") if pose.reason else "") + f"marker id(s) {', '.join(map(str, d[:8]))}"
                       f"{' ...' if len(d) > 8 else ''} seen more than once, left out")
    return pose


def estimate_board_pose(image: np.ndarray, camera: Camera, board: BoardSpec, name: str = "",
                        min_markers: int = 1, max_reproj_px: float | None = None) -> BoardPose:
    """Detect the board in ``image`` (BGR/gray, the camera's size) and estimate T_camera<-board;
    a pose whose corner reprojection RMS exceeds ``max_reproj_px`` (None: any) is not ok."""
    camera.check_image(image, name or "image")
    obs = board.detect(image, camera.K, camera.dist)
    bp = pose_from_observation(obs, camera, name, min_markers=min_markers)
    if obs is None and getattr(board, "last_miss", None):
        bp.reason = f"board not found: {board.last_miss}"
    if bp.ok and max_reproj_px is not None and bp.reproj_rms_px > max_reproj_px:
        # the board was found but the pose does not fit its own corners: not a pose to use
        bp.ok = False
        bp.reason = (f"reprojection error {bp.reproj_rms_px:.2f} px exceeds --max-reproj-px {max_reproj_px:g}"
                     + (f" ({bp.reason})" if bp.reason else ""))
    return bp
