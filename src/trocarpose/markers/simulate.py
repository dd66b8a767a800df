"""Synthetic marker-based trocar localisation sequences, rendered with OpenCV only.

The sclera is a plane (the trocar frame's z = 0) carrying a procedurally generated texture
(pinkish white, low-frequency shading, branching veins) and the printed ArUco markers of the
layout.  Each frame warps the texture into the image with the plane's exact homography
H = K [r₁ r₂ t] A (A: texel -> plane mm), rendered at ``supersample``× and area-averaged down
(anti-aliasing), from a texture pyramid level that is never minified by more than 2× (no
aliasing at grazing angles).  The 23G trocar hub is drawn in 3-D (cylinder silhouette, flange,
lumen), then an instrument may pass over the markers, then lighting, defocus/motion blur and
sensor noise are applied.

Motion ("pivot"): the camera on the instrument moves on a sphere about the trocar, tilting
±45° from the trocar axis while its azimuth, distance (23–37 mm) and roll drift, with glances
that take one marker, now and then both, out of view.  "static": a fixed viewpoint with
physiological hand tremor (8–12 Hz, ~30 µm) and slow drift.

Also writes what the paper's experiment needs: a simulated EM tracker stream of the trocar in
the tracker frame (own clock offset and, with ``clock_drift_ppm``, rate, 40 Hz, 0.48 mm RMS noise, a few dropouts) and repeated,
outlier-contaminated measurements of 9 fiducials in both frames for the registration.

A real rig's errors (:class:`SimErrors`, all 0 by default, which keeps every output as it was):
a camera calibration off the true lens, radial distortion the calibration did not model, markers
printed at another scale than the layout says and stuck off their layout places.  Their draws
come from a generator of their own, the same whichever are on (so that a run with all of them
has exactly the errors of the runs with each alone), and are written to ``simulated_errors.json``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, camera_to_dict, save_camera
from ..errors import TrocarposeError
from .layout import MarkerLayout, MarkerSpec, aruco_dictionary, save_layout

HUB_RADIUS_MM = 1.215
LUMEN_RADIUS_MM = 0.68
HUB_HEIGHT_MM = 1.2725


MAX_K1 = 0.1  # beyond it the 77-degree field's corners lie past the fold of r (1 + k1 r^2)


@dataclass
class SimErrors:
    """Error sources of a real rig, each 0 for none.

    calib_pct: the camera.json written for tracking has fx and fy off the rendering camera's by
    P % (one sign for both, drawn; their ratio off by up to P/5 %) and the principal point off by
    P % of the focal length in a drawn direction (4 px at 1 % and f = 400 px).
    distortion_k1: the rendering lens's radial k1 (normalised image coordinates: r = 1 is the
    image corner at the default 77-degree field); ``distortion_known`` writes it into camera.json
    too, else the calibration ignores it (a residual of the lens model).
    print_scale_pct: every marker printed (1 + S/100) x the layout's size about its centre (one
    print job, signed: the stickers are then stuck at the layout's centres).
    placement_mm, placement_deg: each marker stuck M mm off its layout centre in a drawn
    direction in the sclera plane, and turned by ±D degrees (sign drawn) about its normal.
    """

    calib_pct: float = 0.0
    distortion_k1: float = 0.0
    distortion_known: bool = False
    print_scale_pct: float = 0.0
    placement_mm: float = 0.0
    placement_deg: float = 0.0

    def any(self) -> bool:
        return bool(self.calib_pct or self.distortion_k1 or self.print_scale_pct or self.placement_mm
                    or self.placement_deg)


# What an experimenter meets with a checkerboard calibration, an office printer and stickers placed
# by hand under a microscope (assumptions, see the README's error budget).
ERROR_PRESETS = {
    "none": SimErrors(),
    "typical": SimErrors(calib_pct=0.75, distortion_k1=-0.02, print_scale_pct=1.0, placement_mm=0.25,
                         placement_deg=2.0),
}


@dataclass
class ErrorDraws:
    """The seeded draws behind :class:`SimErrors` (unit sizes; each error is its size times these).

    focal_sign: ±1; aspect: [-1, 1]; pp_angle [rad]: direction of the principal point's shift;
    marker_angle [rad] and marker_sign (±1) per layout marker: direction of its placement shift and
    sign of its turn."""

    focal_sign: float
    aspect: float
    pp_angle: float
    marker_angle: np.ndarray
    marker_sign: np.ndarray

    @classmethod
    def draw(cls, seed: int, n_markers: int) -> "ErrorDraws":
        # A stream of its own: the scene, motion, noise and EM draws stay those of the error-free run.
        rng = np.random.default_rng([int(seed), 0x5E55])
        return cls(float(rng.choice([-1.0, 1.0])), float(rng.uniform(-1, 1)), float(rng.uniform(0, 2 * np.pi)),
                   rng.uniform(0, 2 * np.pi, n_markers), rng.choice([-1.0, 1.0], n_markers))


def calibrated_camera(true: Camera, err: SimErrors, draws: ErrorDraws) -> Camera:
    """The camera file a calibration off by ``err.calib_pct`` % (and ignoring or knowing the lens's
    k1) would give for the ``true`` pinhole camera."""
    p = err.calib_pct / 100.0
    f = 1.0 + draws.focal_sign * p
    K = true.K.copy()
    K[0, 0] *= f
    K[1, 1] *= f * (1.0 + draws.aspect * p / 5.0)
    shift = p * true.fx  # px
    K[0, 2] += shift * np.cos(draws.pp_angle)
    K[1, 2] += shift * np.sin(draws.pp_angle)
    dist = lens_dist(err.distortion_k1) if err.distortion_known else np.zeros(5)
    return Camera(K=K, width=true.width, height=true.height, dist=dist)


def lens_dist(k1: float) -> np.ndarray:
    """OpenCV distortion vector (k1, k2, p1, p2, k3) of a lens with radial k1 only."""
    return np.array([float(k1), 0.0, 0.0, 0.0, 0.0])


def as_built_layout(layout: MarkerLayout, err: SimErrors, draws: ErrorDraws) -> MarkerLayout:
    """The markers as printed and stuck: sizes scaled by the print error, centres shifted and turned
    about the sclera normal by the placement error.  The trocar stays at the frame's origin."""
    scale = 1.0 + err.print_scale_pct / 100.0
    out = []
    for k, m in enumerate(layout.markers):
        a, turn = draws.marker_angle[k], np.radians(err.placement_deg) * draws.marker_sign[k]
        c, s_ = np.cos(turn), np.sin(turn)
        Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        centre = m.center_mm + err.placement_mm * np.array([np.cos(a), np.sin(a), 0.0])
        out.append(MarkerSpec(m.id, m.size_mm * scale, centre, Rz @ m.rotation))
    return MarkerLayout(out, layout.dictionary)


@dataclass
class SimConfig:
    frames: int = 300
    fps: float = 30.0
    motion: str = "pivot"  # pivot | static
    width: int = 640
    height: int = 480
    focal_px: float = 400.0
    seed: int = 0
    layout: MarkerLayout = field(default_factory=MarkerLayout.default)
    supersample: int = 2
    texture_ppm: float = 32.0  # texels per mm at pyramid level 0
    plane_half_mm: float = 40.0
    noise_dn: float = 2.0
    em_rate_hz: float = 40.0
    em_noise_rms_mm: float = 0.48
    # The EM clock runs at (1 + ppm·1e-6) x the camera's (crystals differ by tens to a few hundred
    # ppm): t_em = (1 + d) t_cam + offset.  0 keeps every output as it was.
    clock_drift_ppm: float = 0.0
    n_fiducials: int = 9
    fiducial_rows: int = 7
    outlier_fraction: float = 0.10
    errors: SimErrors = field(default_factory=SimErrors)

    def camera(self) -> Camera:
        s = self.width / 640.0
        f = self.focal_px * s
        K = np.array([[f, 0, (self.width - 1) / 2.0], [0, f, (self.height - 1) / 2.0], [0, 0, 1.0]])
        return Camera(K=K, width=self.width, height=self.height)


# ---------------------------------------------------------------------------------------------
# Texture
def _smooth_noise(rng, shape, cells):
    import cv2

    small = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def make_texture(cfg: SimConfig, rng: np.random.Generator, layout: MarkerLayout | None = None) -> np.ndarray:
    """(N, N, 3) uint8 BGR sclera texture with the markers of ``layout`` (default the config's; the
    as-built one where markers are printed or stuck off it), plane row 0 = max y."""
    import cv2

    ppm = cfg.texture_ppm
    n = int(round(2 * cfg.plane_half_mm * ppm))
    base = np.array([200.0, 208.0, 236.0], np.float32)  # BGR pinkish white
    shade = 1.0 + 0.06 * _smooth_noise(rng, (n, n), 6) + 0.03 * _smooth_noise(rng, (n, n), 24)
    tex = base[None, None, :] * shade[..., None]
    tint = 0.5 + 0.5 * np.clip(_smooth_noise(rng, (n, n), 8), -1, 1)  # pinker patches
    tex[..., 0] -= 18 * tint
    tex[..., 1] -= 14 * tint
    # Veins: branching random walks, darker red, thickness 0.05–0.2 mm.
    veins = np.zeros((n, n), np.float32)
    for _ in range(40):
        p = rng.uniform(0, n, 2)
        ang = rng.uniform(0, 2 * np.pi)
        width = rng.uniform(0.05, 0.2) * ppm
        pts = [p.copy()]
        for _ in range(int(rng.integers(20, 60))):
            ang += rng.normal(0, 0.35)
            p = p + 0.4 * ppm * np.array([np.cos(ang), np.sin(ang)])
            pts.append(p.copy())
        pts = np.asarray(pts)
        cv2.polylines(veins, [np.round(pts * 16).astype(np.int32)], False, float(rng.uniform(0.4, 1.0)),
                      thickness=max(1, int(round(width))), lineType=cv2.LINE_AA, shift=4)
    veins = cv2.GaussianBlur(veins, (0, 0), 0.03 * ppm + 0.5)
    vein_col = np.array([70.0, 70.0, 165.0], np.float32)
    a = np.clip(veins, 0, 1)[..., None] * 0.7
    tex = tex * (1 - a) + vein_col * a
    tex += rng.normal(0, 2.0, tex.shape).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.6)
    # Printed markers (black 30, white 235 DN) on a white sticker with a 0.3 mm margin.
    layout = cfg.layout if layout is None else layout
    dictionary = aruco_dictionary(layout.dictionary)
    for m in layout.markers:
        if abs(m.rotation[2, 2] - 1) > 1e-9 or abs(m.center_mm[2]) > 1e-9:
            raise TrocarposeError(f"simulate: marker {m.id} is not in the trocar's z = 0 plane")
        tex = _paste_sticker(tex, cfg, dictionary, m)
    return np.clip(tex, 0, 255).astype(np.uint8)


def _sticker(dictionary, m, ppm: float, k: int = 1):
    """(sticker image at k x ppm texels per mm, half its side in mm): the marker with its margin.

    The black square spans ``side`` texels: its mm per texel, not 1/ppm, where the size's texel
    count was rounded to whole cells (a 3.03-mm print is 96 texels, as 3 mm is)."""
    import cv2

    bits = dictionary.markerSize + 2
    side = int(round(m.size_mm * ppm))
    side = max(side - side % bits, bits)
    img = cv2.aruco.generateImageMarker(dictionary, m.id, bits).astype(np.float32)
    img = cv2.resize(img, (side * k, side * k), interpolation=cv2.INTER_NEAREST)
    img = 30 + (235 - 30) * (img / 255.0)
    o = int(0.3 * ppm)
    sticker = np.full((k * (side + 2 * o),) * 2, 238.0, np.float32)
    sticker[k * o:k * (o + side), k * o:k * (o + side)] = img
    return sticker, m.size_mm / 2 + o * (m.size_mm / side)


def _sticker_texels(cfg: SimConfig, m, h: float) -> np.ndarray:
    """(4,2) texture coordinates of the sticker's corners TL, TR, BR, BL (as the detector sees them)."""
    ppm = cfg.texture_ppm
    local = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    plane = local @ m.rotation.T + m.center_mm
    return np.stack([(plane[:, 0] + cfg.plane_half_mm) * ppm - 0.5, (cfg.plane_half_mm - plane[:, 1]) * ppm - 0.5], 1)


def _paste_sticker(tex: np.ndarray, cfg: SimConfig, dictionary, m) -> np.ndarray:
    """A marker and its sticker warped into the (N, N, 3) texture in place of what was there."""
    import cv2

    n = tex.shape[0]
    sticker, h = _sticker(dictionary, m, cfg.texture_ppm)
    sh = sticker.shape[0]
    src = np.array([[-0.5, -0.5], [sh - 0.5, -0.5], [sh - 0.5, sh - 0.5], [-0.5, sh - 0.5]], np.float32)
    M = cv2.getPerspectiveTransform(src, _sticker_texels(cfg, m, h).astype(np.float32))
    warped = cv2.warpPerspective(sticker, M, (n, n), flags=cv2.INTER_AREA)
    mask = cv2.warpPerspective(np.ones_like(sticker), M, (n, n), flags=cv2.INTER_LINEAR)
    return tex * (1 - mask[..., None]) + warped[..., None] * mask[..., None]

# ---------------------------------------------------------------------------------------------
# Motion
def _bump(t, t0, dur):
    """Raised-cosine bump: 0 outside [t0, t0+dur], 1 in the middle."""
    x = np.clip((t - t0) / dur, 0, 1)
    return 0.5 - 0.5 * np.cos(2 * np.pi * x)


class Motion:
    """Camera pose as a smooth function of time: ``pose(t) -> (R_c_p, t_c_p)`` (plane/trocar ->
    camera, mm), so any sensor (camera at 30 fps, EM at 40 Hz) can sample the same truth."""

    def __init__(self, kind: str, duration_s: float, rng: np.random.Generator):
        if kind not in ("pivot", "static"):
            raise TrocarposeError(f"unknown motion '{kind}' (static or pivot)")
        self.kind, self.T = kind, float(duration_s)
        self.phase = rng.uniform(0, 2 * np.pi, 16)
        self.az0 = rng.uniform(0, 2 * np.pi)
        self.trem_f = rng.uniform(8, 12, 6)
        self.trem_dir = rng.normal(size=(6, 3))
        self.events = []  # (t0, duration, offset_x_mm, offset_y_mm) look-target excursions
        self.occluders = []  # (t0, duration, angle)
        if kind == "pivot":
            t = rng.uniform(0.8, 2.0)
            while t < self.T - 1.0:
                dur = rng.uniform(1.3, 2.0)
                ang = rng.uniform(0, 2 * np.pi)
                amp = rng.uniform(0.75, 1.0)  # in units of the half field of view, see look_target
                self.events.append((t, dur, amp * np.cos(ang), amp * np.sin(ang)))
                t += dur + rng.uniform(1.5, 3.0)
        t = rng.uniform(2.0, 4.0)
        while t < self.T - 0.5:
            self.occluders.append((t, rng.uniform(0.35, 0.5), rng.uniform(-0.4, 0.4)))
            t += rng.uniform(3.5, 6.0)

    def center_and_target(self, t: float):
        ph = self.phase
        if self.kind == "pivot":
            tilt = np.radians(45.0) * np.sin(2 * np.pi * t / 5.0 + ph[0])
            az = self.az0 + 2 * np.pi * t / 17.0
            rho = 30.0 + 7.0 * np.sin(2 * np.pi * t / 7.0 + ph[1])
            target = np.array([1.2 * np.sin(2 * np.pi * t / 3.1 + ph[2]), 1.0 * np.sin(2 * np.pi * t / 4.3 + ph[3]), 0.0])
            roll = np.radians(25.0) * np.sin(2 * np.pi * t / 9.0 + ph[4])
            d = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            C = rho * d
            for t0, dur, ox, oy in self.events:
                b = _bump(t, t0, dur)
                if b > 0:
                    # Shift the look target by ~ the half field of view at this distance so that
                    # the markers on the far side leave the image.
                    target = target + b * (0.62 * rho + 4.0) * np.array([ox, oy, 0.0])
        else:
            tilt, az = np.radians(22.0), self.az0
            C = 28.0 * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
            drift = 0.15 * np.array([np.sin(2 * np.pi * t / 11 + ph[5]), np.sin(2 * np.pi * t / 13 + ph[6]), np.sin(2 * np.pi * t / 7 + ph[7])])
            trem = sum(0.012 * self.trem_dir[k] * np.sin(2 * np.pi * self.trem_f[k] * t + ph[8 + k % 8]) for k in range(6))
            C = C + drift + trem
            target = np.array([0.3, -0.2, 0.0]) + 0.5 * trem
            roll = np.radians(10.0) + np.radians(0.1) * np.sin(2 * np.pi * 9.3 * t + ph[9])
        return C, target, roll

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        C, target, roll = self.center_and_target(t)
        z = target - C
        z /= np.linalg.norm(z)
        ref = np.array([0.0, 1.0, 0.0])
        if abs(ref @ z) > 0.95:
            ref = np.array([1.0, 0.0, 0.0])
        y = -(ref - (ref @ z) * z)
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        c, s = np.cos(roll), np.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
        R_p_c = np.column_stack([x, y, z])
        R_c_p = R_p_c.T
        return R_c_p, -R_c_p @ C

    def occluder(self, t: float):
        """(progress in [0,1], angle) of an instrument passing over the markers, or None."""
        for t0, dur, ang in self.occluders:
            if t0 <= t <= t0 + dur:
                return (t - t0) / dur, ang
        return None


# ---------------------------------------------------------------------------------------------
# Rendering
class Renderer:
    """Renders the plane, hub and instrument through the config's pinhole camera, then, with
    ``cfg.errors.distortion_k1``, through that radial lens (a pinhole canvas wide enough for the
    lens's field, resampled at the supersampled resolution so that the anti-aliasing holds)."""

    def __init__(self, cfg: SimConfig, texture: np.ndarray):
        import cv2

        self.cfg = cfg
        self.cam = cfg.camera()
        self.levels = [texture]
        while len(self.levels) < 4:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.background = (55, 62, 95)
        s = cfg.supersample
        self.offset = (0.0, 0.0)  # supersampled pinhole canvas px of the image's own (0, 0)
        self.canvas = (cfg.width * s, cfg.height * s)
        self.lens_maps = None
        if cfg.errors.distortion_k1:
            self._set_up_lens(cfg.errors.distortion_k1)

    def _set_up_lens(self, k1: float) -> None:
        """remap() tables from each supersampled distorted pixel to the pinhole canvas."""
        cfg, s, cam = self.cfg, self.cfg.supersample, self.cam
        yy, xx = np.mgrid[0:cfg.height * s, 0:cfg.width * s].astype(np.float64)
        # supersampled pixel -> image pixel -> normalised distorted coordinates
        xd = ((xx - (s - 1) / 2.0) / s - cam.cx) / cam.fx
        yd = ((yy - (s - 1) / 2.0) / s - cam.cy) / cam.fy
        xu, yu = undistort_radial(xd, yd, k1)
        X = s * (cam.fx * xu + cam.cx) + (s - 1) / 2.0
        Y = s * (cam.fy * yu + cam.cy) + (s - 1) / 2.0
        ox, oy = max(0.0, np.ceil(-X.min()) + 2), max(0.0, np.ceil(-Y.min()) + 2)
        self.offset = (float(ox), float(oy))
        self.canvas = (int(np.ceil(X.max() + ox)) + 3, int(np.ceil(Y.max() + oy)) + 3)
        # r_d = r_u (1 + k1 r_u^2) turns back where 1 + 3 k1 r_u^2 <= 0: pixels beyond that have no ray
        r2 = xu * xu + yu * yu
        back = xu * (1 + k1 * r2) - xd, yu * (1 + k1 * r2) - yd
        if np.any(1 + 3 * k1 * r2 <= 0.05) or max(np.abs(back[0]).max(), np.abs(back[1]).max()) > 1e-6:
            raise TrocarposeError(f"--distortion {k1:g}: this lens folds the image over inside its corners at "
                                  f"focal length {cam.fx:g} px (use a smaller |k1| or a longer --focal)")
        self.lens_maps = ((X + ox).astype(np.float32), (Y + oy).astype(np.float32))

    def _homography(self, R, t, level: int) -> np.ndarray:
        cfg = self.cfg
        s = cfg.supersample
        n = self.levels[level].shape[0]
        scale = 2 * cfg.plane_half_mm / n  # mm per texel of this level
        # texel centre (c, r) -> plane (X, Y): X = -half + (c + 0.5) scale, Y = half - (r + 0.5) scale
        A = np.array([[scale, 0, -cfg.plane_half_mm + 0.5 * scale], [0, -scale, cfg.plane_half_mm - 0.5 * scale], [0, 0, 1]])
        S = np.array([[s, 0, (s - 1) / 2.0], [0, s, (s - 1) / 2.0], [0, 0, 1]])
        if self.lens_maps is not None:
            S[:2, 2] += self.offset
        P = np.column_stack([R[:, 0], R[:, 1], t])
        return S @ self.cam.K @ P @ A

    def _project_ss(self, pts, R, t):
        s = self.cfg.supersample
        pc = pts @ R.T + t
        uv = pc[:, :2] / pc[:, 2:3] * [self.cam.fx, self.cam.fy] + [self.cam.cx, self.cam.cy]
        uv = uv * s + (s - 1) / 2.0
        if self.lens_maps is not None:
            uv = uv + self.offset
        return uv, pc[:, 2]

    def render(self, R, t, time_s: float, motion: Motion, rng, image_velocity_px=0.0, blur_dir=(1.0, 0.0)) -> np.ndarray:
        import cv2

        cfg, s = self.cfg, self.cfg.supersample
        W, H = self.canvas
        depth = float(t[2]) / max(abs(R[2, 2]), 0.3)
        px_per_mm = s * self.cam.fx / max(depth, 1e-3)  # rough texel footprint near the trocar
        level = 0  # finest pyramid level that is minified by at most 2x
        while level < len(self.levels) - 1 and cfg.texture_ppm / 2**level > 2 * px_per_mm:
            level += 1
        Hm = self._homography(R, t, level)
        img = cv2.warpPerspective(self.levels[level], Hm, (W, H), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=self.background)
        # Horizon guard: pixels whose ray meets the plane behind the camera (homogeneous w < 0
        # of the inverse homography) would show a mirrored texture; they see the background.
        Hi = np.linalg.inv(Hm)
        uvc, _ = self._project_ss(np.zeros((1, 3)), R, t)
        sgn = np.sign(Hi[2] @ [uvc[0, 0], uvc[0, 1], 1.0])
        corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], float)
        if np.any(sgn * (corners @ Hi[2]) <= 0):  # w is linear in (x, y): corners decide
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            img[sgn * (Hi[2, 0] * xx + Hi[2, 1] * yy + Hi[2, 2]) <= 0] = self.background
        self._draw_trocar(img, R, t)
        occ = motion.occluder(time_s)
        if occ is not None:
            self._draw_occluder(img, R, t, *occ)
        if self.lens_maps is not None:
            img = cv2.remap(img, *self.lens_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=self.background)
        img = cv2.resize(img, (cfg.width, cfg.height), interpolation=cv2.INTER_AREA).astype(np.float32)
        # Lighting: slow global changes, a moving gradient and vignetting.
        ph = motion.phase
        gain = 1.0 + 0.12 * np.sin(2 * np.pi * time_s / 3.7 + ph[10]) + 0.05 * np.sin(2 * np.pi * time_s / 1.3 + ph[11])
        yy, xx = np.mgrid[0:cfg.height, 0:cfg.width].astype(np.float32)
        xn, yn = (xx - cfg.width / 2) / cfg.width, (yy - cfg.height / 2) / cfg.height
        ga = 2 * np.pi * time_s / 6.0 + ph[12]
        field_ = gain * (1 + 0.18 * (np.cos(ga) * xn + np.sin(ga) * yn)) * (1 - 0.35 * (xn**2 + yn**2))
        img *= field_[..., None]
        # Defocus grows away from the 30 mm focus; motion blur along the image motion.
        sigma = 0.35 + 0.035 * abs(depth - 30.0)
        img = cv2.GaussianBlur(img, (0, 0), sigma)
        L = 0.25 * float(image_velocity_px)  # exposure: a quarter of the frame interval
        if L > 0.8:
            k = int(np.ceil(L)) | 1
            ker = np.zeros((k, k), np.float32)
            c = k // 2
            d = np.asarray(blur_dir, float)
            d = d / (np.linalg.norm(d) + 1e-12)
            p0 = (c - d * L / 2, c + d * L / 2)
            cv2.line(ker, (int(round(p0[0][0] * 16)), int(round(p0[0][1] * 16))),
                     (int(round(p0[1][0] * 16)), int(round(p0[1][1] * 16))), 1.0, 1, cv2.LINE_AA, shift=4)
            if ker.sum() > 0:
                img = cv2.filter2D(img, -1, ker / ker.sum())
        # Sensor noise: read noise plus shot noise.
        noise = rng.standard_normal(img.shape).astype(np.float32)
        img += noise * np.sqrt(cfg.noise_dn**2 + 0.02 * np.maximum(img, 0))
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    def _draw_trocar(self, img, R, t):
        import cv2

        a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
        bottom = ring * HUB_RADIUS_MM
        top = bottom + [0, 0, HUB_HEIGHT_MM]
        ub, zb = self._project_ss(bottom, R, t)
        ut, zt = self._project_ss(top, R, t)
        if np.any(zb <= 0.5) or np.any(zt <= 0.5):
            return
        pts = np.concatenate([ub, ut])
        hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
        cv2.fillPoly(img, [hull], (38, 62, 92), cv2.LINE_AA, shift=4)
        flange = np.round(ut * 16).astype(np.int32)
        cv2.fillPoly(img, [flange], (70, 110, 150), cv2.LINE_AA, shift=4)
        inner = (ring * (HUB_RADIUS_MM * 0.85)) + [0, 0, HUB_HEIGHT_MM]
        ui, _ = self._project_ss(inner, R, t)
        cv2.fillPoly(img, [np.round(ui * 16).astype(np.int32)], (52, 86, 120), cv2.LINE_AA, shift=4)
        lumen = ring * LUMEN_RADIUS_MM + [0, 0, HUB_HEIGHT_MM]
        ul, _ = self._project_ss(lumen, R, t)
        cv2.fillPoly(img, [np.round(ul * 16).astype(np.int32)], (14, 18, 24), cv2.LINE_AA, shift=4)

    def _draw_occluder(self, img, R, t, progress, angle):
        """A 4 mm wide instrument shaft 3 mm above the sclera sweeping across the markers."""
        import cv2

        c, s_ = np.cos(angle), np.sin(angle)
        along = np.array([c, s_, 0.0])
        across = np.array([-s_, c, 0.0])
        y = -12.0 + 24.0 * progress
        centre = across * y + [0, 0, 3.0]
        half_w, half_l = 2.0, 14.0
        corners = np.array([centre - along * half_l - across * half_w, centre + along * half_l - across * half_w,
                            centre + along * half_l + across * half_w, centre - along * half_l + across * half_w])
        uv, z = self._project_ss(corners, R, t)
        if np.any(z <= 0.5):
            return
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], (120, 124, 128), cv2.LINE_AA, shift=4)
        mid = np.array([centre - along * half_l, centre + along * half_l])
        um, _ = self._project_ss(mid, R, t)
        cv2.line(img, tuple(np.round(um[0] * 16).astype(int)), tuple(np.round(um[1] * 16).astype(int)), (190, 195, 200),
                 max(1, int(0.15 * np.linalg.norm(uv[0] - uv[3]))), cv2.LINE_AA, shift=4)


def undistort_radial(xd: np.ndarray, yd: np.ndarray, k1: float, iterations: int = 40):
    """Normalised undistorted coordinates of distorted ones under x_d = x_u (1 + k1 r_u^2).

    Fixed-point iteration; for |k1| <= MAX_K1 and r_d <= 1.3 its step contracts (factor < 0.4)."""
    xu, yu = xd.copy(), yd.copy()
    for _ in range(iterations):
        f = 1.0 + k1 * (xu * xu + yu * yu)
        xu, yu = xd / f, yd / f
    return xu, yu


# ---------------------------------------------------------------------------------------------
def random_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=np.random.RandomState(int(rng.integers(2**31)))).as_matrix()


def _write_csv(path: Path, header, rows):
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _f(v):
    return "nan" if not np.isfinite(v) else f"{v:.6f}"


def _render_frames(cfg: SimConfig, cam, motion, renderer, render_rng, writer, gt_rows: list, visible: list,
                   progress: bool, lens: Camera | None = None, built: MarkerLayout | None = None) -> None:
    """Render and write every frame, appending its ground-truth row and visible marker ids
    (``lens``: the rendering camera with its distortion, and ``built``: the markers as stuck, which
    decide what is in view; default ``cam`` and the config's layout)."""
    from tqdm import tqdm

    for i in tqdm(range(cfg.frames), desc="simulate", unit="frame", disable=not progress):

        ts = i / cfg.fps
        R, t = motion.pose(ts)
        # Image motion of the trocar over one frame (for motion blur): project at t ± half a frame.
        _, t2 = motion.pose(ts + 0.5 / cfg.fps)
        _, t1 = motion.pose(ts - 0.5 / cfg.fps)
        d = cam.project(t2[None])[0] - cam.project(t1[None])[0]
        img = renderer.render(R, t, ts, motion, render_rng, float(np.linalg.norm(d)), d)
        writer.write(img)
        gt_rows.append([i, f"{ts:.6f}", _f(t[0]), _f(t[1]), _f(t[2])])
        vis = []
        for m in (built or cfg.layout).markers:
            c = m.corners_trocar() @ R.T + t
            uv = (lens or cam).project(c)
            if np.all(c[:, 2] > 0) and np.all((uv >= 0) & (uv <= [cfg.width - 1, cfg.height - 1])):
                vis.append(m.id)
        visible.append(vis)


MIN_FPS, MAX_FPS = 1.0, 1000.0
MAX_DURATION_S = 3600.0
MIN_EM_RATE_HZ, MAX_EM_RATE_HZ = 1.0, 1000.0
MAX_CLOCK_DRIFT_PPM = 1e5  # 10 %: beyond any crystal, and (1 + d) stays well away from 0

ERRORS_FILE = "simulated_errors.json"
SIDE_FILES = ("ground_truth.csv", "em_tracker.csv", "fiducials_camera.csv", "fiducials_tracker.csv",
              "T_tracker_from_camera.json", ERRORS_FILE)
MAX_CALIB_PCT, MAX_PRINT_PCT, MAX_PLACEMENT_MM, MAX_PLACEMENT_DEG = 20.0, 20.0, 2.0, 30.0


def check_errors(err: SimErrors) -> None:
    """One-line errors for error sizes the simulator cannot render (or that are typos)."""
    checks = (("--calib-error-pct", err.calib_pct, 0.0, MAX_CALIB_PCT), ("--distortion", err.distortion_k1, -MAX_K1, MAX_K1),
              ("--print-scale-pct", err.print_scale_pct, -MAX_PRINT_PCT, MAX_PRINT_PCT),
              ("--placement-mm", err.placement_mm, 0.0, MAX_PLACEMENT_MM),
              ("--placement-deg", err.placement_deg, 0.0, MAX_PLACEMENT_DEG))
    for name, v, lo, hi in checks:
        if not (np.isfinite(v) and lo <= v <= hi):
            raise TrocarposeError(f"{name} must be within {lo:g} to {hi:g}, got {v:g}")


def errors_record(cfg: SimConfig, draws: ErrorDraws, rendered: Camera, written: Camera, built: MarkerLayout) -> dict:
    """What ``simulated_errors.json`` holds: the error sizes, the draws and what they made (the
    rendering and the written camera, the markers as stuck) [px, mm, degrees]."""
    e = cfg.errors
    rendered_d = camera_to_dict(rendered)
    rendered_d["dist"] = lens_dist(e.distortion_k1).tolist()
    return {
        "seed": int(cfg.seed),
        "calib_error_pct": e.calib_pct, "distortion_k1": e.distortion_k1, "distortion_known": e.distortion_known,
        "print_scale_pct": e.print_scale_pct, "placement_mm": e.placement_mm, "placement_deg": e.placement_deg,
        "camera_rendered": rendered_d, "camera_written": camera_to_dict(written),
        "markers_as_built": built.to_dict()["markers"],
        "draws": {"focal_sign": draws.focal_sign, "aspect": draws.aspect, "principal_point_angle_rad": draws.pp_angle,
                  "marker_angle_rad": draws.marker_angle.tolist(), "marker_turn_sign": draws.marker_sign.tolist()},
    }


def simulate(out: str | Path, cfg: SimConfig, progress: bool = True) -> dict:
    """Render a sequence into ``out`` and write all the side files; returns a summary dict.

    Ctrl-C keeps the frames rendered: the side files then cover those (summary ``"interrupted":
    True``, ``"frames"``: how many)."""
    from ..io.writers import ImageWriter

    out = Path(out)
    if cfg.frames < 1:
        raise TrocarposeError(f"--frames must be at least 1, got {cfg.frames}")
    if not MIN_FPS <= cfg.fps <= MAX_FPS:
        raise TrocarposeError(f"--fps must be {MIN_FPS:g}-{MAX_FPS:g} frames/s, got {cfg.fps:g}")
    if cfg.frames / cfg.fps > MAX_DURATION_S:  # the EM stream and motion are sampled over the whole duration
        raise TrocarposeError(f"--frames {cfg.frames} at --fps {cfg.fps:g} is {cfg.frames / cfg.fps:.0f} s of recording; "
                              f"at most {MAX_DURATION_S:.0f} s")
    if not (MIN_EM_RATE_HZ <= cfg.em_rate_hz <= MAX_EM_RATE_HZ and np.isfinite(cfg.em_noise_rms_mm)
            and cfg.em_noise_rms_mm >= 0):
        raise TrocarposeError(f"the EM tracker needs a rate of {MIN_EM_RATE_HZ:g}-{MAX_EM_RATE_HZ:g} Hz and a noise "
                              f">= 0 mm, got {cfg.em_rate_hz:g} Hz and {cfg.em_noise_rms_mm:g} mm")
    if not (np.isfinite(cfg.clock_drift_ppm) and abs(cfg.clock_drift_ppm) <= MAX_CLOCK_DRIFT_PPM):
        raise TrocarposeError(f"--clock-drift-ppm must be within ±{MAX_CLOCK_DRIFT_PPM:g} ppm, got {cfg.clock_drift_ppm:g}")
    check_errors(cfg.errors)
    frames_dir = out / "frames"
    if frames_dir.exists() and any(frames_dir.iterdir()):
        for p in frames_dir.glob("*.png"):
            p.unlink()
        (frames_dir / "timestamps.csv").unlink(missing_ok=True)
    # An earlier run's side files must not outlive its frames: a run stopped before writing its own
    # would leave new frames beside old ground truth, which `markers evaluate` would score silently.
    for name in SIDE_FILES:
        (out / name).unlink(missing_ok=True)
    rng = np.random.default_rng(cfg.seed)
    cam = cfg.camera()
    err = cfg.errors
    draws = ErrorDraws.draw(cfg.seed, len(cfg.layout.markers))
    built = as_built_layout(cfg.layout, err, draws) if err.print_scale_pct or err.placement_mm or err.placement_deg \
        else cfg.layout
    texture = make_texture(cfg, rng, built)
    duration = cfg.frames / cfg.fps
    motion = Motion(cfg.motion, duration, rng)
    renderer = Renderer(cfg, texture)
    lens = Camera(K=cam.K, width=cam.width, height=cam.height, dist=lens_dist(err.distortion_k1))
    # the files a tracker is given describe the rig as designed and calibrated, not as it is
    written = calibrated_camera(cam, err, draws) if err.calib_pct or err.distortion_known else cam
    save_camera(written, out / "camera.json")
    save_layout(cfg.layout, out / "layout.json")

    writer = ImageWriter(frames_dir)
    gt_rows, visible = [], []
    render_rng = np.random.default_rng(cfg.seed + 1)
    try:
        _render_frames(cfg, cam, motion, renderer, render_rng, writer, gt_rows, visible, progress, lens, built)
    except KeyboardInterrupt:  # keep the frames rendered, with side files that cover just them
        if not gt_rows:
            raise
        (frames_dir / writer.pattern.format(len(gt_rows))).unlink(missing_ok=True)  # written, not yet recorded
    n_done = len(gt_rows)
    duration = n_done / cfg.fps
    _write_csv(out / "ground_truth.csv", ["frame", "timestamp_s", "x_mm", "y_mm", "z_mm"], gt_rows)
    # the frames' times beside them: `markers track` reads a folder at 30 fps without them, and an
    # EM stream synchronised to frames of another rate would be stretched in time, silently
    _write_csv(frames_dir / "timestamps.csv", ["name", "timestamp_s"],
               [[writer.pattern.format(int(r[0])), r[1]] for r in gt_rows])

    # EM tracker: the trocar sensor seen from the instrument's EM sensor, i.e. a frame rigidly
    # attached to the camera, so T_tracker_from_camera is constant.
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-150, 150, 3)
    offset = float(rng.uniform(2.0, 6.0))  # EM clock = (1 + drift) x camera clock + offset
    drift = cfg.clock_drift_ppm * 1e-6
    sigma = cfg.em_noise_rms_mm / np.sqrt(3.0)
    t_cam = np.arange(-0.25, duration + 0.25, 1.0 / cfg.em_rate_hz)
    if drift:
        # The tracker samples at its rate on its own clock: every 1 / (rate (1 + drift)) s of the
        # camera's.  As many samples as without drift, so that the noise drawn, and every file
        # after (fiducials), are those of the drift-free run with that seed.
        t_cam = -0.25 + np.arange(len(t_cam)) / (cfg.em_rate_hz * (1.0 + drift))
    em_rows = []
    for tc in t_cam:
        R, t = motion.pose(float(tc))
        p = T[:3, :3] @ t + T[:3, 3] + rng.normal(0, sigma, 3)
        if rng.random() < 0.01:
            p = np.full(3, np.nan)  # sensor dropout
        em_rows.append([f"{(1.0 + drift) * tc + offset:.6f}", _f(p[0]), _f(p[1]), _f(p[2])])
    _write_csv(out / "em_tracker.csv", ["timestamp_s", "x_mm", "y_mm", "z_mm"], em_rows)

    # Fiducials: 9 points in the camera's working volume, repeated noisy measurements in both
    # frames, ~10 % gross outliers (a slipped pointer, a misdetected marker).
    F = np.column_stack([rng.uniform(-12, 12, cfg.n_fiducials), rng.uniform(-9, 9, cfg.n_fiducials), rng.uniform(22, 45, cfg.n_fiducials)])
    cam_rows, trk_rows = [], []
    for k, p in enumerate(F):
        for rows, q, noise in ((cam_rows, p, np.array([0.08, 0.08, 0.2])), (trk_rows, T[:3, :3] @ p + T[:3, 3], np.full(3, 0.15))):
            n_out = rng.binomial(cfg.fiducial_rows, cfg.outlier_fraction)
            n_out = min(n_out, (cfg.fiducial_rows - 1) // 2)
            for j in range(cfg.fiducial_rows):
                x = q + rng.normal(0, 1, 3) * noise
                if j < n_out:
                    v = rng.normal(size=3)
                    x = x + v / np.linalg.norm(v) * rng.uniform(3, 15)
                rows.append([k, _f(x[0]), _f(x[1]), _f(x[2])])
    order_c = rng.permutation(len(cam_rows))
    order_t = rng.permutation(len(trk_rows))
    _write_csv(out / "fiducials_camera.csv", ["id", "x_mm", "y_mm", "z_mm"], [cam_rows[i] for i in order_c])
    _write_csv(out / "fiducials_tracker.csv", ["id", "x_mm", "y_mm", "z_mm"], [trk_rows[i] for i in order_t])
    truth = {"T": T.tolist(), "clock_offset_s": offset}
    if cfg.clock_drift_ppm:  # (absent: 0, as every file written before the option says)
        truth["clock_drift_ppm"] = float(cfg.clock_drift_ppm)
    (out / "T_tracker_from_camera.json").write_text(json.dumps(truth, indent=2) + "\n")
    if err.any() or err.distortion_known:  # (absent: none, as every folder written before the options)
        record = errors_record(cfg, draws, cam, written, built)
        (out / ERRORS_FILE).write_text(json.dumps(record, indent=2) + "\n")
    ids = cfg.layout.ids
    all_visible = int(sum(all(i in v for i in ids) for v in visible))
    return {
        "frames": n_done,
        "interrupted": n_done < cfg.frames,
        "all_visible": all_visible,
        "both_visible": all_visible,  # the earlier name, kept for callers
        "one_visible": int(sum(0 < len(v) < len(ids) for v in visible)),
        "none_visible": int(sum(len(v) == 0 for v in visible)),
        "occluded_frames": int(sum(motion.occluder(i / cfg.fps) is not None for i in range(n_done))),
        "em_clock_offset_s": offset,
        "em_clock_drift_ppm": float(cfg.clock_drift_ppm),
        "errors": err.any(),
    }
