"""Object pose from clicked 2-D keypoints (step 1 of the published Algorithm 1).

POINTS.json::

    {"points": [{"name": "top_outer_0deg", "uv": [u, v]}, ...],
     "image": "ref.png",          (optional: the reference image these were clicked on)
     "undistorted": false,        (optional: true when clicked on the undistorted image,
                                   as ``--gui`` does; default: on the image as captured)
     "exif_oriented": false}      (optional: true when clicked on a photo turned as viewers
                                   show it by its EXIF orientation, false when in its stored
                                   pixel grid; required for a reference that has one)

A point may give its own model coordinates ``"xyz": [x, y, z]`` (mm, model frame), which lets any
CAD model be annotated without a keypoint list; otherwise ``name`` is looked up in the model's
keypoints (:func:`trocarpose.trocar.trocar_keypoints` for the default trocar).

Solvers: SQPNP (Terzakis & Lourakis, "A Consistently Fast and Globally Optimal Solution to the
Perspective-n-Point Problem", ECCV 2020), EPnP, and IPPE when the points are coplanar, each refined
by Levenberg-Marquardt; the candidate with the smallest reprojection error wins.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..datasets.jsonio import load_json
from ..errors import TrocarposeError
from ..geometry import angle_between_deg

MIN_POINTS = 4
AMBIGUITY_RATIO = 1.5


@dataclass
class Correspondences:
    """Clicked keypoints: names (N,), uv (N,2) [px], xyz (N,3) model points [mm]."""

    names: list[str]
    uv: np.ndarray
    xyz: np.ndarray
    undistorted: bool = False
    image: str | None = None
    source: str = ""
    exif_oriented: bool | None = None  # None: not said (a problem only for an EXIF-turned reference)

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class ObjectPose:
    """A model pose from PnP: R (3,3), t (3,) [mm] (T_cam<-model); rms_px and residuals_px (N,)
    of the points; ambiguous: a second, clearly different pose fits almost as well."""

    R: np.ndarray
    t: np.ndarray
    rms_px: float
    residuals_px: np.ndarray
    method: str = ""
    ambiguous: bool = False
    alternatives: list = field(default_factory=list)


def _finite_vec(value, n: int, what: str, src: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.size != n or not np.all(np.isfinite(a)):
        raise TrocarposeError(f"{src}: {what} must be {n} finite numbers, got {value!r}")
    return a


def parse_points(data: dict, keypoints: dict[str, np.ndarray] | None, src: str = "POINTS.json") -> Correspondences:
    """Validate a POINTS.json mapping and attach model coordinates."""
    if not isinstance(data, dict) or not isinstance(data.get("points"), list):
        raise TrocarposeError(f'{src}: expected {{"points": [{{"name": ..., "uv": [u, v]}}, ...]}}')
    names, uvs, xyzs = [], [], []
    for i, p in enumerate(data["points"]):
        if not isinstance(p, dict) or "uv" not in p or ("name" not in p and "xyz" not in p):
            raise TrocarposeError(f'{src}: point {i} needs "name" and "uv"')
        name = str(p.get("name", f"point_{i}"))
        if name in names:
            raise TrocarposeError(f"{src}: keypoint '{name}' is given twice")
        uv = _finite_vec(p["uv"], 2, f"point '{name}' uv", src)
        if "xyz" in p:
            xyz = _finite_vec(p["xyz"], 3, f"point '{name}' xyz", src)
        else:
            if not keypoints or name not in keypoints:
                known = ", ".join(keypoints) if keypoints else "none: give each point an \"xyz\""
                raise TrocarposeError(f"{src}: unknown keypoint '{name}' (the model's keypoints: {known})")
            xyz = np.asarray(keypoints[name], float)
        names.append(name)
        uvs.append(uv)
        xyzs.append(xyz)
    if len(names) < MIN_POINTS:
        raise TrocarposeError(f"{src}: {len(names)} points given, PnP needs at least {MIN_POINTS} (6 or more recommended)")
    # Clicks that (nearly) coincide or lie on one line pin no pose; PnP would return a wild one
    # that later reads as "trocar outside the image".
    uv_arr = np.array(uvs)
    sv = np.linalg.svd(uv_arr - uv_arr.mean(0), compute_uv=False)
    if sv[0] < 1.0:
        raise TrocarposeError(f"{src}: all {len(names)} clicks lie within a pixel of each other; click each keypoint where it is")
    if sv[1] < 0.5:
        raise TrocarposeError(f"{src}: the {len(names)} clicks lie on one line in the image; they cannot fix a pose")
    und = data.get("undistorted", False)
    if not isinstance(und, bool):
        raise TrocarposeError(f'{src}: "undistorted" must be true or false')
    exif = data.get("exif_oriented")
    if exif is not None and not isinstance(exif, bool):
        raise TrocarposeError(f'{src}: "exif_oriented" must be true or false')
    img = data.get("image")
    return Correspondences(names, np.array(uvs), np.array(xyzs), und, None if img is None else str(img), src, exif)


def load_points(path: str | os.PathLike, keypoints: dict[str, np.ndarray] | None) -> Correspondences:
    """Read POINTS.json (see the module docstring)."""
    path = Path(path)
    data = load_json(path, "correspondences file")
    return parse_points(data, keypoints, str(path))


def save_points(path: str | os.PathLike, names: list[str], uv: np.ndarray, undistorted: bool,
                image: str | None = None) -> None:
    """Write POINTS.json."""
    # our own viewer shows the stored pixel grid, whatever the file's EXIF orientation
    d = {"points": [{"name": n, "uv": [float(u), float(v)]} for n, (u, v) in zip(names, np.asarray(uv, float))],
         "undistorted": bool(undistorted), "exif_oriented": False}
    if image is not None:
        d["image"] = image
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(d, indent=2) + "\n")


def _residuals(xyz, uv, rvec, tvec, K, dist):
    proj, _ = cv2.projectPoints(xyz.reshape(-1, 1, 3), rvec, tvec, K, dist)
    return np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)


def _spread(xyz: np.ndarray) -> np.ndarray:
    """Singular values (3,) of model points (N,3) [mm] about their mean, largest first."""
    p = np.asarray(xyz, float).reshape(-1, 3)
    return np.linalg.svd(p - p.mean(axis=0), compute_uv=False)


def coplanar(xyz: np.ndarray) -> bool:
    """Whether model points (N,3) [mm] lie in one plane (to 1e-6 of their spread): the case where
    PnP has two nearly equal poses, a circle tilted one way or its mirror (IPPE; Collins &
    Bartoli 2014), which a 2.4 mm rim seen from 100 mm cannot tell apart."""
    sv = _spread(xyz)
    return bool(sv[2] < 1e-6 * max(sv[0], 1e-12))


def relabel_hint(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, names: list[str]) -> tuple[str, float] | None:
    """What most likely went wrong in clicks that fit badly, and the RMS [px] of the fit once it is
    undone: two points clicked in each other's place (each pair's labels swapped and refitted), else
    one wrong point (the one whose removal fits best, judged only where 6 or more points stay).
    A wrong click pulls the fit towards itself, so the largest residual often sits on a right one."""
    uv = np.asarray(uv, float)
    rms = lambda x, u: pnp_from_points(x, u, K).rms_px  # noqa: E731
    swaps = []
    for i in range(len(xyz)):
        for j in range(i + 1, len(xyz)):
            u = uv.copy()
            u[[i, j]] = u[[j, i]]
            try:
                swaps.append((rms(xyz, u), i, j))
            except TrocarposeError:
                continue
    drops = []
    for k in range(len(xyz)) if len(xyz) >= 7 else ():
        keep = np.arange(len(xyz)) != k
        try:
            drops.append((rms(xyz[keep], uv[keep]), k))
        except TrocarposeError:
            continue
    swap, drop = min(swaps, default=None), min(drops, default=None)
    if swap is not None and (drop is None or swap[0] <= drop[0]):
        return f"{names[swap[1]]!r} and {names[swap[2]]!r} swapped", swap[0]
    if drop is not None:
        return f"{names[drop[1]]!r}", drop[0]
    return None


def pnp_from_points(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> ObjectPose:
    """Pose T_cam<-model from N >= 4 model points xyz (N,3) [mm] and their pixels uv (N,2).

    Tries SQPNP, EPnP, iterative DLT and (coplanar points) IPPE, refines each with LM, keeps the
    candidates in front of the camera and returns the one with the smallest RMS error.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(xyz) != len(uv):
        raise TrocarposeError(f"PnP: {len(xyz)} model points but {len(uv)} image points")
    if len(xyz) < MIN_POINTS:
        raise TrocarposeError(f"PnP: need at least {MIN_POINTS} points, got {len(xyz)}")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(uv))):
        raise TrocarposeError("PnP: points contain NaN or inf")
    K = np.asarray(K, float)
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    sv = _spread(xyz)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        raise TrocarposeError("PnP: the model points are collinear; click points on different sides of the object")
    planar = bool(sv[2] < 1e-6 * max(sv[0], 1e-12))
    methods = [("sqpnp", cv2.SOLVEPNP_SQPNP), ("epnp", cv2.SOLVEPNP_EPNP)]
    if planar:
        methods.append(("ippe", cv2.SOLVEPNP_IPPE))
    elif len(xyz) >= 6:
        methods.append(("iterative", cv2.SOLVEPNP_ITERATIVE))
    cands = []
    for name, flag in methods:
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(xyz.reshape(-1, 1, 3), uv.reshape(-1, 1, 2), K, dist, flags=flag)
        except cv2.error:
            continue
        for rv, tv in zip(rvecs[:n], tvecs[:n]):
            try:
                rv, tv = cv2.solvePnPRefineLM(xyz.reshape(-1, 1, 3), uv.reshape(-1, 1, 2), K, dist, rv.copy(), tv.copy(),
                                              (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12))
            except cv2.error:
                continue
            R = cv2.Rodrigues(rv)[0]
            Xc = xyz @ R.T + tv.ravel()
            if not np.all(np.isfinite(Xc)) or np.any(Xc[:, 2] <= 0):
                continue
            res = _residuals(xyz, uv, rv, tv, K, dist)
            cands.append((float(np.sqrt(np.mean(res**2))), name, R, tv.ravel().copy(), res))
    if not cands:
        raise TrocarposeError("PnP found no pose with every point in front of the camera; check the point names")
    cands.sort(key=lambda c: c[0])
    rms, name, R, t, res = cands[0]
    alternatives = []
    ambiguous = False
    for c in cands[1:]:
        ang = float(angle_between_deg(R[:, 2], c[2][:, 2]))
        if ang > 5.0:
            alternatives.append({"rms_px": c[0], "axis_diff_deg": ang, "method": c[1]})
            if c[0] < AMBIGUITY_RATIO * max(rms, 0.3):
                ambiguous = True
    return ObjectPose(R, t, rms, res, name, ambiguous, alternatives)
