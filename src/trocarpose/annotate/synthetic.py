"""Synthetic board captures with exact ground truth, to check calibration, board pose and annotation.

A printed board is a plane, so its image is the board drawing warped by the exact homography
H = K [r1 r2 t] (Hartley & Zisserman, "Multiple View Geometry", 2nd ed., §8.1.1 / eq. 8.1); the
trocar is rendered by :class:`trocarpose.render.Renderer` over it. Everything is drawn at
``supersample`` x the resolution and reduced by pixel averaging (anti-aliasing); lens distortion is
applied afterwards by remapping with the OpenCV model, so a captured image is what a real camera
with that calibration would record.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..camera import Camera
from ..camera.model import undistort_points
from ..geometry import Rt_to_T, invert, normalize
from ..io.images import opencv_path
from .board import BoardSpec, board_image


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, -1.0, 0.0)) -> np.ndarray:
    """T_cam<-world (4,4) of an OpenCV camera at ``eye`` looking at ``target`` (world frame, mm).

    ``up`` is the world direction that should appear upwards (image -y) in the picture.
    """
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = normalize(target - eye)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along "up": pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = normalize(x)
    y = np.cross(z, x)
    R_world_cam = np.column_stack([x, y, z])
    return invert(Rt_to_T(R_world_cam, eye))


def view_around(target: np.ndarray, distance: float, tilt_deg: float, azimuth_deg: float,
                roll_deg: float = 0.0) -> np.ndarray:
    """T_cam<-board of a camera ``distance`` mm from ``target`` (board frame), seen from the
    board's printed side (board -z), ``tilt_deg`` from the board normal at azimuth ``azimuth_deg``,
    rolled by ``roll_deg`` about its optical axis."""
    th, ph = np.radians(tilt_deg), np.radians(azimuth_deg)
    direction = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
    eye = np.asarray(target, float) + distance * direction
    T = look_at(eye, target, up=(0.0, -1.0, 0.0) if tilt_deg < 80 else (0.0, 0.0, -1.0))
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return Rz @ T


@dataclass
class SyntheticScene:
    """A printed board (and optionally a trocar standing on it) seen by a camera.

    camera: the true camera (with its distortion); board: the board; T_board_trocar (4,4): the
    trocar in the board frame (None: no trocar); supersample: render factor.
    """

    camera: Camera
    board: BoardSpec
    T_board_trocar: np.ndarray | None = None
    trocar_mesh: object = None
    supersample: int = 2
    board_px_per_mm: float = 60.0
    seed: int = 0
    noise_sigma: float = 1.5
    blur_sigma_px: float = 0.5
    _pyramid: list = field(default_factory=list, repr=False)
    _renderer: object = field(default=None, repr=False)
    _maps: tuple | None = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)
    _lut: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        self._lut = np.clip(np.rint(25.0 + (225.0 - 25.0) * np.arange(256) / 255.0), 0, 255).astype(np.uint8)
        img, A = board_image(self.board, self.board_px_per_mm)
        # Mip levels keep the warp from aliasing when the board is seen small.
        self._pyramid = [(img, A)]
        while min(img.shape) > 64:
            img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
            # A pixel centre u' of the halved image is at u = 2u' + 0.5 of the previous level.
            A = A @ np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1.0]])
            self._pyramid.append((img, A))

    @property
    def K_ss(self) -> np.ndarray:
        return self.camera.scaled(self.camera.width * self.supersample, self.camera.height * self.supersample).K

    def _distort_maps(self):
        if self._maps is None:
            s = self.supersample
            W, H = self.camera.width * s, self.camera.height * s
            K = self.K_ss
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            und = undistort_points(pts, K, self.camera.dist, K)
            und = und.reshape(H, W, 2).astype(np.float32)
            self._maps = (und[..., 0].copy(), und[..., 1].copy())
        return self._maps

    def _background(self, rng: np.random.Generator, W: int, H: int) -> np.ndarray:
        """A dull, mottled table top (grey-green), low frequency so it holds no fake corners."""
        small = rng.normal(0, 1, (H // 32 + 2, W // 32 + 2, 3)).astype(np.float32)
        small = 0.6 * small + 0.4 * small.mean(axis=2, keepdims=True)  # mostly luminance mottling
        base = np.array([95, 110, 100], np.float32)
        small = np.clip(base + 12 * small, 0, 255).astype(np.uint8)
        mid = cv2.resize(small, (W // 4, H // 4), interpolation=cv2.INTER_CUBIC)
        return cv2.resize(mid, (W, H), interpolation=cv2.INTER_LINEAR)

    def _shading(self, W: int, H: int) -> np.ndarray:
        """Paper brightness: a soft light falloff across the image, (H,W) float32."""
        key = ("shade", W, H)
        if key not in self._cache:
            x = ((np.arange(W, dtype=np.float32) - W * 0.4) / W) ** 2
            y = ((np.arange(H, dtype=np.float32) - H * 0.45) / H) ** 2
            self._cache[key] = (1.0 - 0.12 * (y[:, None] + x[None, :])).astype(np.float32)
        return self._cache[key]

    def render(self, T_cam_board: np.ndarray, index: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
        """The captured image (H,W,3 BGR uint8) for a camera pose, and T_cam<-trocar (or None)."""
        s = self.supersample
        W, H = self.camera.width * s, self.camera.height * s
        K = self.K_ss
        rng = np.random.default_rng([self.seed, index])
        R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
        H_board = K @ np.column_stack([R[:, 0], R[:, 1], t])  # board (X, Y, 1) [mm] -> pixels
        # Pick the mip level whose pixels are about one image pixel at the board's centre.
        img0, A0 = self._pyramid[0]
        J = H_board @ A0
        c = np.array([img0.shape[1] / 2, img0.shape[0] / 2, 1.0])
        w = J[2] @ c
        jac = (J[:2, :2] * w - np.outer(J[:2] @ c, J[2, :2])) / w**2
        scale = np.sqrt(abs(np.linalg.det(jac)))  # image px per level-0 canvas px
        level = int(np.clip(np.floor(np.log2(max(1.0 / max(scale, 1e-9), 1.0))), 0, len(self._pyramid) - 1))
        canvas, A = self._pyramid[level]
        Hc = H_board @ A
        warp = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        board = cv2.warpPerspective(canvas, Hc, (W, H), **warp)
        cover = cv2.warpPerspective(np.full(canvas.shape, 255, np.uint8), Hc, (W, H), **warp)
        # Paper is not pure white nor ink pure black.
        paper = cv2.multiply(cv2.LUT(board, self._lut).astype(np.float32), self._shading(W, H))
        paper = cv2.cvtColor(np.clip(paper, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
        wgt = cover.astype(np.float32) * np.float32(1.0 / 255.0)
        rgb = cv2.blendLinear(paper, self._background(rng, W, H), wgt, 1.0 - wgt)
        T_cam_trocar = None
        if self.T_board_trocar is not None:
            from ..render import RenderObject, Renderer

            T_cam_trocar = T_cam_board @ self.T_board_trocar
            if self._renderer is None:
                self._renderer = Renderer(W, H)
                self._renderer.add_mesh("trocar", self.trocar_mesh)
            res = self._renderer.render(K, [RenderObject("trocar", T_cam_trocar[:3, :3], T_cam_trocar[:3, 3])],
                                        background=rgb)
            rgb = res.rgb
        if self.camera.has_distortion:
            mx, my = self._distort_maps()
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = cv2.resize(rgb, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)
        img = img.astype(np.float32)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        if self.noise_sigma > 0:
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR), T_cam_trocar

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None


def trocar_on_board(position_xy_mm: tuple[float, float], tilt_deg: float, azimuth_deg: float,
                    spin_deg: float = 0.0, lift_mm: float | None = None, radius_mm: float = 1.215) -> np.ndarray:
    """T_board<-trocar (4,4) of a trocar standing on the board at (x, y) [mm], its axis tilted
    ``tilt_deg`` from the board normal (towards azimuth ``azimuth_deg``), spun ``spin_deg`` about
    its own axis. The board's z points into the board, so the trocar's axis points along -z;
    ``lift_mm`` (default: just enough for the tilted base to touch) raises it off the surface."""
    th, ph = np.radians(tilt_deg), np.radians(azimuth_deg)
    axis = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
    from ..geometry import R_from_axis

    c, s = np.cos(np.radians(spin_deg)), np.sin(np.radians(spin_deg))
    R = R_from_axis(axis) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    if lift_mm is None:
        lift_mm = radius_mm * np.sin(th)
    return Rt_to_T(R, np.array([position_xy_mm[0], position_xy_mm[1], -lift_mm]))


def visible_keypoints(T_cam_obj: np.ndarray, keypoints: dict[str, np.ndarray], n: int = 6) -> list[str]:
    """The keypoints a user would click on a standing trocar: the four top-rim points plus the base
    points that face the camera most (rings named ``<ring>_<angle>deg``, as trocar_keypoints)."""
    cam_in_model = -T_cam_obj[:3, :3].T @ T_cam_obj[:3, 3]

    def facing(name: str) -> float:
        a = np.radians(float(name.rsplit("_", 1)[1].removesuffix("deg")))
        normal = np.array([np.cos(a), np.sin(a), 0.0])
        return float(normal @ normalize(cam_in_model - keypoints[name]))

    top = [k for k in keypoints if k.startswith("top_outer_")]
    base = sorted((k for k in keypoints if k.startswith("base_outer_")), key=facing, reverse=True)
    return (top + base)[:n]


def make_capture(
    out_dir,
    camera: Camera | None = None,
    board_spec: str = "aruco-grid:7x7:DICT_4X4_50:2:0.5",
    n_views: int = 20,
    seed: int = 1,
    reference_index: int = 7,
    reference_distance_mm: float = 20.0,
    trocar_xy_mm: tuple[float, float] | None = None,
    trocar_tilt_deg: float = 15.0,
    trocar_azimuth_deg: float = 30.0,
    distance_mm: tuple[float, float] = (40.0, 65.0),
    tilt_deg: tuple[float, float] = (15.0, 45.0),
    n_clicks: int = 6,
    click_noise_px: float = 1.0,
    board_px_per_mm: float = 60.0,
) -> dict:
    """Write a synthetic capture session: ``images/view_XX.png`` (a board with a trocar standing on
    it, from ``n_views`` camera poses, one of them a close-up reference), ``points.json`` (the
    reference's keypoints "clicked" with uniform ±``click_noise_px`` noise), ``camera_true.yaml``
    and ``truth.json`` (every pose). Returns the truth as a dict of numpy arrays.

    The default camera is 640x480, f ≈ 1000 px with mild barrel distortion; the default board a
    7x7 grid of 2 mm DICT_4X4_50 markers, so that a 20 mm close-up shows the 2.4 mm trocar about
    130 px wide while still seeing a dozen markers.
    """
    import json
    from pathlib import Path

    from ..camera import save_camera
    from ..trocar import TROCAR_23G, make_trocar_mesh, trocar_keypoints

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    if camera is None:
        camera = Camera(K=np.array([[1000.0, 0, 322.0], [0, 1002.0, 237.5], [0, 0, 1]]), width=640, height=480,
                        dist=np.array([-0.08, 0.05, 0.0, 0.0, 0.0]))
    board = BoardSpec.parse(board_spec)
    x0, y0, x1, y1 = board.extent_mm()
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    xy = centre[:2] if trocar_xy_mm is None else np.asarray(trocar_xy_mm, float)
    T_bt = trocar_on_board(tuple(xy), trocar_tilt_deg, trocar_azimuth_deg, spin_deg=10.0,
                           radius_mm=TROCAR_23G.outer_radius)
    scene = SyntheticScene(camera, board, T_bt, make_trocar_mesh(TROCAR_23G), board_px_per_mm=board_px_per_mm,
                           seed=seed)
    rng = np.random.default_rng(seed)
    views = []
    for _ in range(n_views - 1):
        target = np.r_[xy + rng.uniform(-3, 3, 2), 0.0]
        views.append(view_around(target, rng.uniform(*distance_mm), rng.uniform(*tilt_deg), rng.uniform(0, 360),
                                 rng.uniform(-30, 30)))
    mid = (T_bt @ np.array([0, 0, TROCAR_23G.height / 2, 1.0]))[:3]
    views.insert(reference_index, view_around(mid, reference_distance_mm, 35.0, trocar_azimuth_deg + 170.0, 10.0))
    truth = {"camera": {"K": camera.K.tolist(), "dist": camera.dist.tolist(), "width": camera.width,
                        "height": camera.height},
             "board": board.text, "T_board_trocar": T_bt.tolist(), "images": {}}
    names = []
    try:
        for i, T in enumerate(views):
            img, T_ct = scene.render(T, i)
            name = f"view_{i:02d}.png"
            cv2.imwrite(opencv_path(out / "images" / name), img)
            truth["images"][name] = {"T_cam_board": T.tolist(), "T_cam_trocar": T_ct.tolist()}
            names.append(name)
    finally:
        scene.close()
    ref = names[reference_index]
    T_ref = np.asarray(truth["images"][ref]["T_cam_trocar"])
    kp = trocar_keypoints(TROCAR_23G)
    clicked = visible_keypoints(T_ref, kp, n_clicks)
    P = np.array([kp[n] for n in clicked])
    uv, _ = cv2.projectPoints(P, cv2.Rodrigues(T_ref[:3, :3])[0], T_ref[:3, 3].reshape(3, 1), camera.K, camera.dist)
    uv = uv.reshape(-1, 2) + np.random.default_rng([seed, 99]).uniform(-click_noise_px, click_noise_px, (len(P), 2))
    (out / "points.json").write_text(json.dumps(
        {"image": ref, "points": [{"name": n, "uv": [float(u), float(v)]} for n, (u, v) in zip(clicked, uv)]}, indent=1))
    truth["reference"] = ref
    truth["clicked"] = clicked
    save_camera(camera, out / "camera_true.yaml")
    (out / "truth.json").write_text(json.dumps(truth))  # last: its presence marks a complete capture
    return truth
