"""A synthetic surgical video with ground truth, for ``trocarpose demo`` and ``trocarpose bench``.

An eye phantom — a 12 mm-radius sphere with a veined sclera and an iris, ray-cast per pixel —
lies on a printed ArUco board (the public dataset's 8x8 DICT_7X7_1000 grid, centre 4x4 markers
not printed) on paper.  Two or three 23G trocars stand in the sclera ~3.5 mm behind the limbus,
their axes along the surface normal tilted by a few degrees; an instrument shaft approaches one
of them, enters it and is pulled back.  The camera (1280x960, f ≈ 1075 px) orbits slowly around
the eye at ~135 mm (``motion="orbit"``) or stands still (``motion="static"``, for jitter tests).
Trocars and instrument are drawn by :class:`trocarpose.render.Renderer` and depth-composited
with the sphere, so the shaft vanishes where it enters the eye.

Frame ``i`` is a pure function of (config, i): the sensor noise of frame i is seeded by i.  The
motion (camera orbit, instrument stroke) is periodic in ``frames``: frame ``frames`` equals frame
0, so a benchmark can cycle a pool of rendered frames without a jump.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from ..errors import TrocarposeError
from ..geometry import R_from_axis, normalize

MM_PER_TEX_PX = 0.1


@dataclass
class SceneConfig:
    """Demo scene settings; sizes in px, lengths in mm, angles in degrees."""

    width: int = 1280
    height: int = 960
    frames: int = 240
    fps: float = 30.0
    trocars: int = 2
    seed: int = 0
    motion: str = "orbit"  # "orbit" | "static"
    instrument: bool = True
    eye_radius: float = 12.0
    distance: float = 135.0
    orbit_deg: tuple[float, float] = (12.0, 7.0)  # yaw, pitch amplitude
    noise: float = 2.0  # sensor noise σ [DN]
    blur: float = 0.6  # optics blur σ [px]

    def __post_init__(self):
        if self.motion not in ("orbit", "static"):
            raise ValueError(f"motion must be 'orbit' or 'static', got {self.motion!r}")
        if not 0 <= self.trocars <= 3:
            raise ValueError(f"trocars must be 0..3, got {self.trocars}")


def check_frame_size(width: int, height: int) -> None:
    """The --width/--height of a rendered sequence: at least 64 px, and even, because the video
    encoder rounds odd sizes down and every frame would then differ from the camera's size."""
    if width < 64 or height < 64:
        raise TrocarposeError(f"--width/--height: need at least 64 x 64 px, got {width} x {height}")
    if width % 2 or height % 2:
        raise TrocarposeError(f"--width/--height: must be even (the video encoder needs it), got {width} x {height}")


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


class EyeScene:
    """Renders frame i -> (BGR image, ground truth list).  Use as a context manager (GL context)."""

    def __init__(self, config: SceneConfig | None = None, camera: Camera | None = None):
        from ..render import Light, Material, Renderer
        from ..trocar import TROCAR_23G, make_instrument_mesh, make_trocar_mesh

        self.cfg = cfg = config or SceneConfig()
        self.camera = camera or Camera.default(cfg.width, cfg.height)
        self.K = self.camera.K
        self.Kinv = np.linalg.inv(self.K)
        rng = np.random.default_rng([cfg.seed, 4711])
        self.rng_seed = cfg.seed
        self.renderer = Renderer(cfg.width, cfg.height)
        self.renderer.add_mesh("trocar", make_trocar_mesh())
        self.renderer.add_mesh("tool", make_instrument_mesh(length=40.0))
        self.mat_trocar, self.mat_tool = Material.bronze(), Material.steel()
        self.light = Light(direction=(-0.35, -0.55, -1.0))
        self.dims = TROCAR_23G
        self._hull = np.asarray(make_trocar_mesh(sections=32).vertices)
        self.sclera = self._sclera_texture(rng)
        self.board = self._board_texture(rng)
        self.trocars_w = self._place_trocars(rng)
        self.vignette = self._vignette()
        u, v = np.meshgrid(np.arange(cfg.width, dtype=np.float64), np.arange(cfg.height, dtype=np.float64))
        self._rays = np.stack([u, v, np.ones_like(u)], -1) @ self.Kinv.T  # (H, W, 3), z = 1

    def close(self) -> None:
        self.renderer.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- construction --------------------------------------------------------------------
    def _sclera_texture(self, rng) -> np.ndarray:
        from ..synth.backgrounds import draw_veins, fbm

        h, w = 512, 1024  # equirectangular: rows = polar angle 0..180°, cols = azimuth 0..360°
        f = cv2.resize(fbm(rng, h // 2, w // 2, octaves=4, base=3), (w, h))
        base = np.array([238, 226, 220], np.float32)
        tex = np.clip(base - np.clip(f, 0, None)[..., None] * np.array([0, 50, 45]) - 8 * f[..., None], 0, 255).astype(np.uint8)
        draw_veins(rng, tex, n=18, scale=w * 0.6)
        tex = tex.astype(np.float32)
        rows = (np.arange(h) + 0.5) / h * 180.0
        iris_col = np.array([70, 95, 120], np.float32) * (1 + 0.25 * f[..., None])  # RGB blue-grey iris
        iris = (rows < 32.0)[:, None, None]
        tex = np.where(iris, iris_col, tex)
        pupil = (rows < 14.0)[:, None, None]
        tex = np.where(pupil, np.float32(12.0), tex)
        limbus = np.exp(-((rows - 32.0) / 2.0) ** 2)[:, None, None]
        tex = tex * (1 - 0.5 * limbus)
        return np.clip(tex, 0, 255).astype(np.uint8)  # RGB

    def _board_texture(self, rng) -> np.ndarray:
        from ..synth.backgrounds import paper

        n = 2200  # 220 mm square at 0.1 mm/px
        tex = paper(rng, n, n)
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_7X7_1000)
        m_px, g_px = int(round(9.62 / MM_PER_TEX_PX)), int(round(2.03 / MM_PER_TEX_PX))
        board = cv2.aruco.GridBoard((8, 8), float(m_px), float(g_px), d)
        size = 8 * m_px + 7 * g_px
        art = board.generateImage((size, size), marginSize=0, borderBits=1)
        a, b = 2 * (m_px + g_px) - g_px // 2, 6 * (m_px + g_px) - g_px // 2
        art[a:b, a:b] = 255  # centre 4x4 not printed: the eye lies there
        o = (n - size) // 2
        ink = (255 - art).astype(np.float32)[..., None] / 255.0
        region = tex[o:o + size, o:o + size].astype(np.float32)
        tex[o:o + size, o:o + size] = np.clip(region * (1 - ink) + 25.0 * ink, 0, 255).astype(np.uint8)
        return tex  # RGB

    def _place_trocars(self, rng) -> list[tuple[np.ndarray, np.ndarray]]:
        """Trocar (entry point, axis) in the eye frame: ~3.5 mm behind the limbus (polar ~49°)."""
        R = self.cfg.eye_radius
        polar = np.radians(49.0)
        azimuths = [150.0, 30.0, 270.0][: self.cfg.trocars]
        out = []
        for k, az in enumerate(azimuths):
            a = np.radians(az + rng.uniform(-8, 8))
            n = np.array([np.sin(polar) * np.cos(a), -np.sin(polar) * np.sin(a), -np.cos(polar)])
            tilt_axis = normalize(np.cross(n, rng.normal(size=3)))
            tilt = np.radians(rng.uniform(4, 12))
            axis = n * np.cos(tilt) + np.cross(tilt_axis, n) * np.sin(tilt)
            out.append((n * (R - 0.05), normalize(axis)))
        return out

    def _vignette(self) -> np.ndarray:
        """Warm spotlight falloff (H, W, 3) float32 multiplier (RGB)."""
        W, H = self.cfg.width, self.cfg.height
        y, x = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((x - 0.45 * W) / (0.75 * W)) ** 2 + ((y - 0.4 * H) / (0.75 * H)) ** 2
        g = np.exp(-r2 * 1.2)
        return (0.55 + 0.5 * g)[..., None] * np.array([1.0, 0.95, 0.85], np.float32)

    # -- motion ----------------------------------------------------------------------------
    def camera_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(R_w2c, t_w2c) of frame i; world = eye frame (cornea pole towards -z)."""
        cfg = self.cfg
        if cfg.motion == "static":
            yaw, pitch, roll, dist = 4.0, -3.0, 2.0, cfg.distance
        else:
            s = i / max(cfg.frames, 1)
            yaw = cfg.orbit_deg[0] * np.sin(2 * np.pi * s)
            pitch = cfg.orbit_deg[1] * np.sin(2 * np.pi * s + 0.6)  # all terms periodic in `frames`
            roll = 4.0 * np.sin(2 * np.pi * s + 1.0)
            dist = cfg.distance + 8.0 * np.sin(2 * np.pi * s + 2.0)
        # camera at distance along -z, rotated about the eye centre; looks at a point near the centre
        Rc = _rot("y", yaw) @ _rot("x", pitch)  # camera-to-world rotation before roll
        Rc = Rc @ _rot("z", roll)
        R_w2c = Rc.T
        look = np.array([1.5, -2.0, 0.0])  # the eye sits a little off the image centre
        cam_pos = Rc @ np.array([0.0, 0.0, -dist]) + look
        t_w2c = -R_w2c @ cam_pos
        return R_w2c, t_w2c

    def tool_insertion(self, i: int) -> float | None:
        """Insertion depth of the tool tip below the trocar base [mm] (negative: still outside), or None."""
        if not self.cfg.instrument or not self.trocars_w:
            return None
        s = i / max(self.cfg.frames, 1)
        if not 0.2 <= s <= 0.8:
            return None
        phase = (s - 0.2) / 0.6  # 0 -> 1: approach, enter, withdraw
        return -18.0 + 24.0 * np.sin(np.pi * phase)  # from 18 mm above to 6 mm inside and back

    # -- rendering -------------------------------------------------------------------------
    def ground_truth(self, i: int) -> list[dict]:
        """Per trocar: id (1-based, fixed), position_mm, axis (camera frame), bbox_obj (x, y, w, h)."""
        R_w2c, t_w2c = self.camera_pose(i)
        out = []
        for k, (p, a) in enumerate(self.trocars_w):
            pc, ac = R_w2c @ p + t_w2c, R_w2c @ a
            Rm = R_from_axis(ac)
            uv = self.camera.project(self._hull @ Rm.T + pc, distort=False)
            x0, y0 = uv.min(0)
            x1, y1 = uv.max(0)
            out.append({"trocar": k + 1, "position_mm": pc, "axis": ac,
                        "bbox_obj": np.array([x0, y0, x1 - x0, y1 - y0])})
        return out

    def render(self, i: int) -> tuple[np.ndarray, list[dict]]:
        """Frame i as (H, W, 3) BGR uint8 and its ground truth (+ visib_px, bbox_visib, visible)."""
        from ..render import RenderObject

        cfg = self.cfg
        R_w2c, t_w2c = self.camera_pose(i)
        img, depth = self._background(R_w2c, t_w2c)
        gt = self.ground_truth(i)
        objs = []
        for g in gt:
            objs.append(RenderObject("trocar", R_from_axis(g["axis"]), g["position_mm"], self.mat_trocar, g["trocar"]))
        ins = self.tool_insertion(i)
        if ins is not None:
            from ..trocar import instrument_pose_through_trocar

            g = gt[0]
            Rt = R_from_axis(g["axis"])
            R_tool, t0 = instrument_pose_through_trocar(Rt, g["position_mm"], np.random.default_rng([cfg.seed, 99]),
                                                        max_misalignment_deg=3.0, insertion_mm=0.0)
            t_tool = t0 - R_tool[:, 2] * ins  # slide the tip along the tool's own axis
            objs.append(RenderObject("tool", R_tool, t_tool, self.mat_tool, 50))
        res = self.renderer.render(self.K, objs, light=self.light)
        # depth-composite with the sphere: render pixels behind the sclera are hidden
        a = res.alpha
        ys, xs = np.nonzero(a > 0)
        if len(ys):
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            sl = (slice(y0, y1), slice(x0, x1))
            rd, sd = res.depth[sl], depth[sl]
            front = (rd == 0) | (sd == 0) | (rd < sd + 0.02)
            # pixels covered only at their edge keep the coverage of the nearest object sample
            al = (a[sl] * front)[..., None]
            img[sl] = img[sl] * (1 - al) + res.rgb[sl].astype(np.float32) * al
            inst = np.where(front, res.inst[sl], 0)
        else:
            sl, inst = None, None
        for g in gt:
            m = (inst == g["trocar"]) if inst is not None else None
            n = int(m.sum()) if m is not None else 0
            g["visib_px"] = n
            if n:
                yy, xx = np.nonzero(m)
                g["bbox_visib"] = np.array([xx.min() + sl[1].start, yy.min() + sl[0].start,
                                            xx.max() - xx.min() + 1, yy.max() - yy.min() + 1], float)
            else:
                g["bbox_visib"] = np.full(4, np.nan)
            g["visible"] = bool(n >= 20)
        img *= self.vignette
        if cfg.blur > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur)
        if cfg.noise > 0:
            noise = np.empty(img.shape[:2], np.float32)
            cv2.setRNGSeed(int((cfg.seed * 100003 + i) % 2**31))  # a C int: seeds up to 2**32 are allowed
            cv2.randn(noise, 0.0, float(cfg.noise))
            img += noise[..., None]
        bgr = np.clip(img[..., ::-1], 0, 255).astype(np.uint8)
        return np.ascontiguousarray(bgr), gt

    def _background(self, R_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Board plane + eye sphere: (H, W, 3) float32 RGB and the sphere's depth [mm] (0 = no eye)."""
        cfg = self.cfg
        W, H = cfg.width, cfg.height
        R = cfg.eye_radius
        # the board: world plane z = +R (under the eye), texture centred on the eye
        n = self.board.shape[0]
        s = MM_PER_TEX_PX
        A = np.array([[s, 0, -s * (n - 1) / 2], [0, s, -s * (n - 1) / 2], [0, 0, 1]])  # tex px -> plane mm
        Hm = self.K @ np.column_stack([R_w2c[:, 0], R_w2c[:, 1], R_w2c[:, 2] * R + t_w2c]) @ A
        img = cv2.warpPerspective(self.board, Hm, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        img = img.astype(np.float32) * 0.9
        # the eye: ray-cast only inside the sphere's image bound
        c = t_w2c  # eye centre in the camera frame
        depth = np.zeros((H, W), np.float32)
        r_px = self.K[0, 0] * R / max(c[2] - R, 1.0) * 1.1 + 4
        uv = self.camera.project(c[None], distort=False)[0]
        x0, x1 = int(max(0, uv[0] - r_px)), int(min(W, uv[0] + r_px + 1))
        y0, y1 = int(max(0, uv[1] - r_px)), int(min(H, uv[1] + r_px + 1))
        if x1 <= x0 or y1 <= y0:
            return img, depth
        d = self._rays[y0:y1, x0:x1]
        dd = np.einsum("ijk,ijk->ij", d, d)
        dc = d @ c
        disc = dc * dc - dd * (c @ c - R * R)
        hit = disc > 0
        tt = np.where(hit, (dc - np.sqrt(np.where(hit, disc, 0))) / dd, 0)
        X = d * tt[..., None]
        nrm = (X - c) / R
        n_eye = nrm @ R_w2c  # = R_w2cᵀ n
        polar = np.degrees(np.arccos(np.clip(-n_eye[..., 2], -1, 1)))
        az = np.degrees(np.arctan2(-n_eye[..., 1], n_eye[..., 0])) % 360.0
        th, tw = self.sclera.shape[:2]
        mx = (az / 360.0 * tw).astype(np.float32)
        my = (polar / 180.0 * th).astype(np.float32)
        col = cv2.remap(self.sclera, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(np.float32)
        L = self.light.unit_direction()  # from the surface towards the light
        lam = np.clip(nrm @ L, 0, 1)
        view = -normalize(X.reshape(-1, 3) + 1e-9).reshape(X.shape)
        hvec = normalize((view + L).reshape(-1, 3)).reshape(X.shape)
        spec = np.clip(np.einsum("ijk,ijk->ij", nrm, hvec), 0, 1) ** 60
        shade = (0.35 + 0.8 * lam)[..., None] * col + 180.0 * spec[..., None]
        # soft edge (anti-aliasing) from the ray's distance to the silhouette
        edge = np.clip(disc / (dd * 0.02 * R), 0, 1)[..., None]
        sub = img[y0:y1, x0:x1]
        img[y0:y1, x0:x1] = np.where(hit[..., None], sub * (1 - edge) + shade * edge, sub)
        depth[y0:y1, x0:x1] = np.where(hit, X[..., 2], 0).astype(np.float32)
        return img, depth
