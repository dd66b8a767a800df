"""Camera calibration from board views (Zhang's method through ``cv2.calibrateCameraExtended``).

Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000: a planar board
seen in several orientations fixes the intrinsics; views whose board normals all point the same way
leave the focal length confounded with the distance, which the diversity check below reports.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..errors import TrocarposeError
from ..geometry import angle_between_deg
from .board import BoardObservation
from .board_pose import OUTLIER_ABS_PX, OUTLIER_REL

MIN_VIEWS = 3
RECOMMENDED_VIEWS = 15  # the README's advice: 15-30 views
LOOSE_DIST_MIN = 0.05  # radial coefficients smaller than this do not matter whatever their spread
MIN_POINTS_PER_VIEW = 8
# Below these the focal length is poorly pinned down (Zhang 2000, §5: accuracy falls off sharply
# when the board planes are nearly parallel).
MIN_NORMAL_SPREAD_DEG = 15.0
MAX_REL_FOCAL_STD = 0.01
# A view whose RMS exceeds both of these stands out (blurred, misdetected): in the warnings and red
# in the plot alike
VIEW_OUTLIER_REL = 2.0
VIEW_OUTLIER_ABS_PX = 1.0

_STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass
class CalibrationResult:
    """Outcome of :func:`calibrate_camera`.

    camera: the calibrated Camera; rms_px: overall RMS reprojection error [px];
    per_view_px: {image name: RMS [px]} for the views used; std: {parameter: 1-sigma} for
    fx, fy, cx, cy [px] and k1, k2, p1, p2, k3; skipped: {image name: reason};
    normal_spread_deg: largest angle between two views' board normals; tilts_deg: per-view angle
    between the board normal and the optical axis; warnings: human-readable diagnostics.
    """

    camera: Camera
    rms_px: float
    per_view_px: dict[str, float]
    std: dict[str, float]
    skipped: dict[str, str]
    normal_spread_deg: float
    tilts_deg: dict[str, float]
    flags: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    rvecs: dict[str, list[float]] = field(default_factory=dict)
    tvecs: dict[str, list[float]] = field(default_factory=dict)
    dropped_points: int = 0
    coverage: float = 1.0  # the fraction of the image's 8x6 cells with a board point of some view
    corners_covered: int = 4  # of the image's four corner regions (the outer fifth each way)

    def to_dict(self) -> dict:
        c = self.camera
        return {
            "camera": {"K": c.K.tolist(), "dist": c.dist.tolist(), "width": c.width, "height": c.height},
            "rms_px": self.rms_px,
            "per_view_px": self.per_view_px,
            "std": self.std,
            "skipped": self.skipped,
            "normal_spread_deg": self.normal_spread_deg,
            "tilts_deg": self.tilts_deg,
            "coverage": self.coverage,
            "corners_covered": self.corners_covered,
            "flags": self.flags,
            "dropped_points": self.dropped_points,
            "warnings": self.warnings,
            "board_poses": {k: {"rvec": self.rvecs[k], "t_mm": self.tvecs[k]} for k in self.rvecs},
        }


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image as BGR uint8 (16-bit by its bit depth, as every reader does); a missing or
    unreadable file raises a one-line TrocarposeError."""
    from ..io.frames import read_bgr8

    return read_bgr8(path)


def view_normal_spread_deg(rvecs: list[np.ndarray]) -> tuple[float, np.ndarray]:
    """Largest pairwise angle between board normals (deg) and each normal's tilt from the optical axis.

    rvecs: board-to-camera rotation vectors (M,3). The board normal in the camera frame is the
    third column of R (board z).
    """
    normals = np.array([cv2.Rodrigues(np.asarray(r, float).reshape(3, 1))[0][:, 2] for r in rvecs])
    tilts = angle_between_deg(normals, np.array([0.0, 0.0, 1.0]))
    if len(normals) < 2:
        return 0.0, tilts
    ang = angle_between_deg(normals[:, None, :], normals[None, :, :])
    return float(ang.max()), tilts


def calibrate_camera(
    observations: dict[str, BoardObservation | None],
    image_size: tuple[int, int],
    fix_aspect: bool = False,
    zero_distortion: bool = False,
    fix_principal_point: bool = False,
    skipped: dict[str, str] | None = None,
    fix_k3: bool = False,
) -> CalibrationResult:
    """Calibrate from board observations.

    observations: {image name: BoardObservation or None (board not found)}; image_size: (W, H)
    [px]. fix_aspect keeps fx/fy = 1; zero_distortion fixes k1, k2, k3, p1, p2 = 0; fix_k3 fixes
    k3 = 0 only (the usual cure for a k2/k3 pair that over-fits views not reaching the corners).
    Raises TrocarposeError when fewer than MIN_VIEWS views have the board.
    """
    skipped = dict(skipped or {})
    names, objs, imgs = [], [], []
    for name, obs in observations.items():
        if obs is None:
            skipped[name] = "board not found"
            continue
        if obs.n_points < MIN_POINTS_PER_VIEW:
            skipped[name] = f"only {obs.n_points} board points (need {MIN_POINTS_PER_VIEW})"
            continue
        names.append(name)
        objs.append(np.ascontiguousarray(obs.obj_points, dtype=np.float32).reshape(-1, 1, 3))
        imgs.append(np.ascontiguousarray(obs.img_points, dtype=np.float32).reshape(-1, 1, 2))
    if len(names) < MIN_VIEWS:
        # two reasons, not every image's: a wrong SPEC gives each image the same long one
        listed = "; ".join(f"{k}: {v}" for k, v in list(skipped.items())[:2])
        raise TrocarposeError(
            f"calibration needs at least {MIN_VIEWS} views with the board, got {len(names)}"
            + (f" ({len(skipped)} skipped: {listed}{' ...' if len(skipped) > 2 else ''})" if skipped else "")
        )
    flags, flag_names = 0, []
    K0 = np.eye(3)
    if fix_aspect:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
        flag_names.append("fix_aspect")
    if zero_distortion:
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
        flag_names.append("zero_distortion")
    if fix_k3 and not zero_distortion:
        flags |= cv2.CALIB_FIX_K3
        flag_names.append("fix_k3")
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_USE_INTRINSIC_GUESS
        W, H = image_size
        # A rough focal length to start from: the intrinsic guess replaces Zhang's closed form.
        K0 = np.array([[max(W, H), 0, (W - 1) / 2.0], [0, max(W, H), (H - 1) / 2.0], [0, 0, 1.0]])
        flag_names.append("fix_principal_point")
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    groups = [np.asarray(observations[n].groups) for n in names]

    def run(objs, imgs):
        cv2.setNumThreads(1)  # deterministic sums in the Schur-complement engine (OpenCV docs)
        try:
            return cv2.calibrateCameraExtended(
                objs, imgs, tuple(int(v) for v in image_size), K0.copy(), np.zeros(5), flags=flags, criteria=criteria
            )
        except cv2.error as exc:
            raise TrocarposeError(
                f"calibration failed ({str(exc).strip().splitlines()[-1]}); the views may be too few or too alike"
            ) from None
        finally:
            cv2.setNumThreads(-1)

    out = run(objs, imgs)
    # Second pass without the markers that misfit (partly occluded or misdetected corners): one
    # bad marker would otherwise bend the distortion model for every view.
    dropped = 0
    _, K1, dist1, rvecs1, tvecs1 = out[:5]
    new_objs, new_imgs = [], []
    for o, im, g, rv, tv in zip(objs, imgs, groups, rvecs1, tvecs1):
        proj, _ = cv2.projectPoints(o, rv, tv, K1, dist1)
        res = np.linalg.norm(proj.reshape(-1, 2) - im.reshape(-1, 2), axis=1)
        gids = np.unique(g)
        g_rms = {k: float(np.sqrt(np.mean(res[g == k] ** 2))) for k in gids}
        med = float(np.median(list(g_rms.values())))
        bad = {k for k, e in g_rms.items() if e > max(OUTLIER_ABS_PX, OUTLIER_REL * med)}
        keep = ~np.isin(g, list(bad)) if bad else np.ones(len(g), bool)
        if keep.sum() < MIN_POINTS_PER_VIEW:
            keep = np.ones(len(g), bool)
        dropped += int((~keep).sum())
        new_objs.append(np.ascontiguousarray(o[keep]))
        new_imgs.append(np.ascontiguousarray(im[keep]))
    if dropped:
        out = run(new_objs, new_imgs)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = out
    dist = np.asarray(dist, float).ravel()[:5]
    camera = Camera(K=np.asarray(K, float), dist=dist, width=image_size[0], height=image_size[1])
    std_in = np.asarray(std_in, float).ravel()
    std = {n: float(std_in[i]) for i, n in enumerate(_STD_NAMES) if i < len(std_in)}
    if fix_aspect and "fy" in std and camera.fy > 0:
        # fx is fy times the fixed ratio, so OpenCV reports no deviation of its own for it
        std["fx"] = std["fy"] * camera.fx / camera.fy
    spread, tilts = view_normal_spread_deg(rvecs)
    per_view = np.asarray(per_view, float).ravel()
    result = CalibrationResult(
        camera=camera,
        rms_px=float(rms),
        per_view_px={n: float(e) for n, e in zip(names, per_view)},
        std=std,
        skipped=skipped,
        normal_spread_deg=spread,
        tilts_deg={n: float(t) for n, t in zip(names, tilts)},
        flags=flag_names,
        rvecs={n: np.asarray(r, float).ravel().tolist() for n, r in zip(names, rvecs)},
        tvecs={n: np.asarray(t, float).ravel().tolist() for n, t in zip(names, tvecs)},
    )
    result.dropped_points = dropped
    used = new_imgs if dropped else imgs
    result.coverage, result.corners_covered = image_coverage(np.concatenate([u.reshape(-1, 2) for u in used]),
                                                             image_size[0], image_size[1])
    result.warnings = diagnose(result, len(names))
    return result


def image_coverage(points: np.ndarray, width: int, height: int) -> tuple[float, int]:
    """(fraction of the image's 8x6 cells holding a point, how many of its four corner regions -
    the outer fifth of the width and height - do) for board points (N,2) [px]."""
    p = np.asarray(points, float).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    u, v = p[:, 0] / width, p[:, 1] / height
    inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
    u, v = u[inside], v[inside]
    cells = {(int(a * 8), int(b * 6)) for a, b in zip(u, v)}
    corners = sum(bool(np.any(((u < 0.2) if right == 0 else (u >= 0.8)) & ((v < 0.2) if low == 0 else (v >= 0.8))))
                  for right in (0, 1) for low in (0, 1))
    return len(cells) / 48.0, int(corners)


def diagnose(result: CalibrationResult, n_views: int) -> list[str]:
    """Warnings about a calibration a user should not trust blindly."""
    w = []
    cam = result.camera
    rel_f = max(result.std.get("fx", 0.0) / cam.fx, result.std.get("fy", 0.0) / cam.fy)
    alike = result.normal_spread_deg < MIN_NORMAL_SPREAD_DEG
    if alike or rel_f > MAX_REL_FOCAL_STD:
        why = []
        if alike:
            why.append(f"the board normals span only {result.normal_spread_deg:.1f}° (want >= {MIN_NORMAL_SPREAD_DEG:.0f}°)")
        if rel_f > MAX_REL_FOCAL_STD:
            why.append(f"the focal length is uncertain to {100 * rel_f:.1f}% (1 sigma)")
        # square pixels remove one unknown, which helps tilted views with few points, not planes that
        # are all parallel: their focal length stays confounded with the distance
        hint = "" if "fix_aspect" in result.flags or alike else " or pass --fix-aspect"
        w.append(
            "views too alike to pin down the focal length: " + " and ".join(why)
            + f"; add views with the board tilted 20-45° in different directions{hint}"
        )
    # Radial terms that the views do not pin down (1-sigma above half their size) bend the rays far
    # from the board's footprint, typically in the image corners, without raising the RMS.
    loose = [f"{n} = {v:+.3g} ± {result.std[n]:.2g}" for n, v in zip(("k1", "k2", "k3"), cam.dist[[0, 1, 4]])
             if n in result.std and abs(v) > LOOSE_DIST_MIN and result.std[n] > 0.5 * abs(v)]
    if loose:
        hint = "" if "fix_k3" in result.flags else "pass --fix-k3, or "
        w.append("distortion poorly determined (" + ", ".join(loose) + f"): {hint}add views with the board in the "
                 "image corners")
    if "zero_distortion" not in result.flags and (result.coverage < 0.5 or result.corners_covered < 2):
        # a low RMS says nothing out there: a lens model fitted on the centre can bend the corner
        # rays tens of pixels (k2, k3 trade off against each other where no point holds them)
        what = [f"cover only {100 * result.coverage:.0f}% of the image"] if result.coverage < 0.5 else []
        if result.corners_covered < 2:
            what.append(f"reach {result.corners_covered} of its 4 corners")
        w.append(f"the board points {' and '.join(what)}: the distortion is extrapolated beyond them; add views "
                 "with the board near the edges and corners" + ("" if "fix_k3" in result.flags else ", or pass --fix-k3"))
    if n_views < RECOMMENDED_VIEWS:
        w.append(f"only {n_views} views used; {RECOMMENDED_VIEWS} or more give a more reliable calibration")
    if result.rms_px > 1.0:
        w.append(f"RMS reprojection error {result.rms_px:.2f} px is high (expect < 0.5 px): check the board SPEC "
                 "(sizes in mm, COLSxROWS) and the image sharpness")
    if result.per_view_px:
        med = float(np.median(list(result.per_view_px.values())))
        bad = [n for n, e in result.per_view_px.items() if e > max(VIEW_OUTLIER_REL * med, VIEW_OUTLIER_ABS_PX)]
        if bad:
            w.append(f"views with a much larger error than the others (blurred or misdetected?): {', '.join(bad)}")
    return w


def format_report(result: CalibrationResult) -> str:
    """The printed summary of a calibration."""
    c = result.camera
    s = result.std
    lines = [
        f"calibrated {len(result.per_view_px)} views ({len(result.skipped)} skipped), "
        f"image {c.width}x{c.height}, RMS reprojection error {result.rms_px:.3f} px",
        f"  fx = {c.fx:.2f} ± {s.get('fx', 0):.2f} px   fy = {c.fy:.2f} ± {s.get('fy', 0):.2f} px",
        f"  cx = {c.cx:.2f} ± {s.get('cx', 0):.2f} px   cy = {c.cy:.2f} ± {s.get('cy', 0):.2f} px",
        "  dist (k1 k2 p1 p2 k3) = " + " ".join(f"{v:+.5f}" for v in c.dist[:5])
        + "  ± " + " ".join(f"{s.get(n, 0):.5f}" for n in ("k1", "k2", "p1", "p2", "k3")),
        f"  {result.dropped_points} outlying board points left out (partly hidden or misdetected markers)\n"
        if result.dropped_points else "",
        f"  board normals span {result.normal_spread_deg:.1f}°; tilts "
        f"{min(result.tilts_deg.values()):.0f}-{max(result.tilts_deg.values()):.0f}°",
        "  per-view RMS [px]:",
    ]
    for name, e in result.per_view_px.items():
        lines.append(f"    {e:7.3f}  tilt {result.tilts_deg[name]:5.1f}°  {name}")
    if result.skipped:
        lines.append("  skipped:")
        lines += [f"    {name}: {why}" for name, why in result.skipped.items()]
    lines += [f"warning: {w}" for w in result.warnings]
    return "\n".join(x.rstrip("\n") for x in lines if x)


def reprojection_residuals(result: CalibrationResult, observations: dict[str, BoardObservation | None]
                           ) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (N,2), residuals (N,2) [px]) of every board point of the views used, reprojected
    with the calibrated camera and each view's board pose (residual = reprojected - detected)."""
    cam = result.camera
    uv, res = [], []
    for name, rv in result.rvecs.items():
        obs = observations.get(name)
        if obs is None:
            continue
        proj, _ = cv2.projectPoints(np.asarray(obs.obj_points, np.float64).reshape(-1, 3), np.asarray(rv),
                                    np.asarray(result.tvecs[name]), cam.K, cam.dist)
        p = np.asarray(obs.img_points, float).reshape(-1, 2)
        uv.append(p)
        res.append(proj.reshape(-1, 2) - p)
    if not uv:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.vstack(uv), np.vstack(res)


def plot_calibration(result: CalibrationResult, observations: dict[str, BoardObservation | None], path) -> None:
    """Three panels a user checks a calibration by: the per-view RMS (a bad view stands out), where
    on the sensor the board's points fell, coloured by their reprojection error (distortion is
    only pinned down where points are: empty corners mean an extrapolated lens), and the lens
    model's displacement over the image (how far each pixel moves when undistorted)."""
    from ..evaluate.plots import _plt

    plt = _plt()
    cam = result.camera
    W, H = cam.width, cam.height
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.6), gridspec_kw={"width_ratios": [1.1, 1, 1]})
    names = list(result.per_view_px)
    errs = np.array([result.per_view_px[n] for n in names])
    outlier = errs > max(VIEW_OUTLIER_REL * float(np.median(errs)), VIEW_OUTLIER_ABS_PX) if len(errs) else errs > 0
    ax[0].bar(np.arange(len(names)), errs, color=np.where(outlier, "tab:red", "tab:blue"))
    ax[0].axhline(result.rms_px, color="k", lw=0.8, ls="--", label=f"overall RMS {result.rms_px:.3f} px")
    ax[0].set_xticks(np.arange(len(names)))
    ax[0].set_xticklabels([Path(n).name for n in names], rotation=90, fontsize=6)
    ax[0].set_ylabel("RMS reprojection error [px]")
    ax[0].set_title(f"{len(names)} views used, {len(result.skipped)} skipped (red: over "
                    f"{VIEW_OUTLIER_REL:g}x the median and {VIEW_OUTLIER_ABS_PX:g} px)", fontsize=10)
    ax[0].legend(fontsize=8)
    uv, res = reprojection_residuals(result, observations)
    e = np.linalg.norm(res, axis=1)
    sc = ax[1].scatter(uv[:, 0], uv[:, 1], c=e, s=3, cmap="viridis", vmin=0, vmax=max(float(np.percentile(e, 99)) if len(e) else 1, 1e-3))
    fig.colorbar(sc, ax=ax[1], label="reprojection error [px]")
    ax[1].set_title(f"board points on the sensor ({len(uv)})")
    gx, gy = np.meshgrid(np.linspace(0, W - 1, 41), np.linspace(0, H - 1, 31))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    if cam.has_distortion:
        ideal = cam.ideal_pixels(grid)
        d = np.linalg.norm(ideal - grid, axis=1).reshape(gx.shape)
    else:
        d = np.zeros(gx.shape)
    cs = ax[2].contourf(gx, gy, d, levels=12, cmap="magma")
    fig.colorbar(cs, ax=ax[2], label="lens displacement [px]")
    step = (slice(None, None, 5), slice(None, None, 5))
    if cam.has_distortion:
        v = (ideal - grid).reshape(gx.shape + (2,))
        ax[2].quiver(gx[step], gy[step], v[step][..., 0], v[step][..., 1], color="w", width=0.003, angles="xy")
    k = ", ".join(f"{n} {v:.3g}" for n, v in zip(("k1", "k2", "p1", "p2", "k3"), cam.dist))
    ax[2].set_title(f"lens model:\n{k}", fontsize=8)  # two lines: five coefficients overrun one panel
    for a in ax[1:]:
        a.set_xlim(0, W)
        a.set_ylim(H, 0)
        a.set_aspect("equal")
        a.set_xlabel("u [px]")
        a.set_ylabel("v [px]")
    fig.suptitle(f"calibration: fx {cam.fx:.1f}, fy {cam.fy:.1f}, cx {cam.cx:.1f}, cy {cam.cy:.1f} px "
                 f"({W}x{H})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
