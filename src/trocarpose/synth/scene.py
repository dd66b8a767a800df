"""Random scenes: where the trocars, tools and occluders are, and how they are lit.

Two layouts, mixed per image:

* ``eye``: the trocars sit on an eyeball (radius 11-12.5 mm) at 35-65° from its pupil axis
  (the pars plana, 3-4 mm behind the limbus), axes along the sclera's normal +- 20°, as in
  surgery and in the public dataset's phantom images; the eye is drawn under them.
* ``free``: each trocar anywhere in the view, any allowed axis, so a model sees every pose.

Every trocar: depth (camera z) 40-200 mm, 3/4 of them in the 100-200 mm of real use; axis tilt
up to ``max_tilt_deg`` (80°) from the camera's -z (the axis points towards the camera), and no more
than 85° from the line of sight so the hub is never seen from below; projected origin inside the
image (a few near the border, partly cut off); no two trocars intersect (bounding spheres).
A tool passes through some trocars (``instrument_pose_through_trocar``), tilted <= 5° from their
axes and never through another trocar.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera
from ..geometry import R_from_axis
from ..render import Light, Material
from ..trocar import TROCAR_23G, HubExtent, TrocarDims, instrument_pose_through_trocar

TOOL_LENGTH = 30.0
TOOL_DIAMETER = 0.6
OCCLUDER_DIAMETERS = (0.5, 0.9, 1.6)
OCCLUDER_LENGTH = 60.0


@dataclass
class SceneParams:
    """Knobs of the scene sampler (CLI: --max-trocars, --tool-fraction)."""

    max_trocars: int = 3
    tool_fraction: float = 0.5
    empty_fraction: float = 0.05
    eye_fraction: float = 0.6
    depth_range: tuple[float, float] = (40.0, 200.0)
    typical_depth: tuple[float, float] = (100.0, 200.0)
    typical_fraction: float = 0.75
    max_tilt_deg: float = 80.0
    max_view_angle_deg: float = 85.0
    edge_fraction: float = 0.1  # trocars whose origin may sit right at the border (truncated)
    occluder_fraction: float = 0.12  # images with a 3-D shaft crossing in front of a trocar
    dims: TrocarDims | HubExtent = TROCAR_23G  # what the layout reads: height, max_radius, lumen_radius


@dataclass
class Placed:
    R: np.ndarray
    t: np.ndarray


@dataclass
class EyeSpec:
    center: np.ndarray  # (3,) camera frame [mm]
    radius: float  # [mm]
    pupil_axis: np.ndarray  # (3,) unit, camera frame


@dataclass
class Scene:
    """One image's content. trocars: annotated objects (BOP obj_id 1), in order; tools[i]:
    (trocar index, pose); occluders: (mesh index into OCCLUDER_DIAMETERS, pose)."""

    trocars: list[Placed] = field(default_factory=list)
    tools: list[tuple[int, Placed]] = field(default_factory=list)
    occluders: list[tuple[int, Placed]] = field(default_factory=list)
    eye: EyeSpec | None = None
    layout: str = "free"
    trocar_materials: list[Material] = field(default_factory=list)
    tool_material: Material | None = None
    light: Light | None = None
    lights: list[Light] = field(default_factory=list)


def _Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotate_towards(p: np.ndarray, angle: float, azimuth: float) -> np.ndarray:
    """Unit vector at ``angle`` [rad] from unit p, at ``azimuth`` around it."""
    R = R_from_axis(p)
    d = np.array([np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), np.cos(angle)])
    return R @ d


def sample_depth(rng: np.random.Generator, p: SceneParams) -> float:
    if rng.random() < p.typical_fraction:
        return float(rng.uniform(*p.typical_depth))
    lo, hi = p.depth_range
    return float(rng.uniform(lo, p.typical_depth[0]))


def sample_tilted_axis(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """Axis uniform over the spherical cap of half-angle max_tilt around -z (the camera side)."""
    c = rng.uniform(np.cos(np.radians(max_tilt_deg)), 1.0)
    s = np.sqrt(max(0.0, 1 - c * c))
    phi = rng.uniform(0, 2 * np.pi)
    return np.array([s * np.cos(phi), s * np.sin(phi), -c])


class SceneSampler:
    """Draws :class:`Scene` s for one camera; all randomness from the rng passed in."""

    def __init__(self, camera: Camera, params: SceneParams | None = None):
        self.camera = camera
        self.p = params or SceneParams()
        d = self.p.dims
        # Bounding sphere of the hub: centre on the axis at mid-height.
        self.half_h = d.height / 2.0
        self.r_bound = float(np.hypot(d.max_radius, self.half_h))

    # -- validity ----------------------------------------------------------------------------
    def _axis_ok(self, axis: np.ndarray, t: np.ndarray) -> bool:
        p = self.p
        if -axis[2] < np.cos(np.radians(p.max_tilt_deg)) - 1e-9:
            return False
        to_cam = -t / np.linalg.norm(t)
        return float(axis @ to_cam) >= np.cos(np.radians(p.max_view_angle_deg))

    def _inside(self, t: np.ndarray, margin_px: float) -> bool:
        cam = self.camera
        if t[2] <= 0:
            return False
        u, v = cam.project(t[None], distort=False)[0]
        return margin_px <= u <= cam.width - 1 - margin_px and margin_px <= v <= cam.height - 1 - margin_px

    def _centre(self, R, t):
        return t + R[:, 2] * self.half_h

    def _free_of(self, R, t, placed: list[Placed]) -> bool:
        c = self._centre(R, t)
        for q in placed:
            if np.linalg.norm(c - self._centre(q.R, q.t)) < 2 * self.r_bound + 0.2:
                return False
        return True

    # -- layouts -----------------------------------------------------------------------------
    def _margin(self, rng) -> float:
        return 0.0 if rng.random() < self.p.edge_fraction else 0.03 * min(self.camera.width, self.camera.height)

    def _free_trocar(self, rng, placed: list[Placed]) -> Placed | None:
        cam = self.camera
        for _ in range(30):
            z = sample_depth(rng, self.p)
            m = self._margin(rng)
            u = rng.uniform(m, cam.width - 1 - m)
            v = rng.uniform(m, cam.height - 1 - m)
            t = cam.unproject(np.array([[u, v]]), z, undistort=False)[0]
            axis = sample_tilted_axis(rng, self.p.max_tilt_deg)
            if not self._axis_ok(axis, t):
                continue
            R = R_from_axis(axis) @ _Rz(rng.uniform(0, 2 * np.pi))
            if self._free_of(R, t, placed):
                return Placed(R, t)
        return None

    def _eye_layout(self, rng, n: int) -> tuple[EyeSpec | None, list[Placed]]:
        cam = self.camera
        for _ in range(10):
            radius = float(rng.uniform(11.0, 12.5))
            z = sample_depth(rng, self.p)
            m = 0.1 * min(cam.width, cam.height)
            u, v = rng.uniform(m, cam.width - 1 - m), rng.uniform(m, cam.height - 1 - m)
            center = cam.unproject(np.array([[u, v]]), z + radius, undistort=False)[0]
            # Pupil axis: towards the camera, tilted up to 45°, as the eye is seen in surgery.
            pupil = sample_tilted_axis(rng, 45.0)
            placed: list[Placed] = []
            az0 = rng.uniform(0, 2 * np.pi)
            for k in range(40):
                if len(placed) == n:
                    break
                az = az0 + rng.uniform(0, 2 * np.pi) if k else az0
                normal = _rotate_towards(pupil, np.radians(rng.uniform(35, 65)), az)
                t = center + radius * normal
                axis = _rotate_towards(normal, np.radians(rng.uniform(0, 20)), rng.uniform(0, 2 * np.pi))
                lo, hi = self.p.depth_range
                if not (lo <= t[2] <= hi) or not self._axis_ok(axis, t) or not self._inside(t, self._margin(rng)):
                    continue
                if float(normal @ (-t / np.linalg.norm(t))) < 0.25:  # on or behind the ball's limb
                    continue
                R = R_from_axis(axis) @ _Rz(rng.uniform(0, 2 * np.pi))
                if self._free_of(R, t, placed):
                    placed.append(Placed(R, t))
            if placed:
                return EyeSpec(center, radius, pupil), placed
        return None, []

    # -- tools and occluders -----------------------------------------------------------------
    def _tool_clear(self, R_tool, t_tool, others: list[Placed], length: float, radius: float) -> bool:
        """The shaft segment keeps clear of every other trocar's bounding sphere and of the camera."""
        a = R_tool[:, 2]
        end = t_tool + a * length
        if end[2] < 5.0 or t_tool[2] < 5.0:
            return False
        for q in others:
            c = self._centre(q.R, q.t)
            s = np.clip((c - t_tool) @ a, 0.0, length)
            if np.linalg.norm(t_tool + s * a - c) < self.r_bound + radius + 0.2:
                return False
        return True

    def _occluder(self, rng, target: Placed, trocars: list[Placed]) -> tuple[int, Placed] | None:
        """A shaft crossing the line of sight 3-30 mm in front of a trocar, grazing its image."""
        for _ in range(10):
            k = int(rng.integers(len(OCCLUDER_DIAMETERS)))
            c = self._centre(target.R, target.t)
            ray = c / np.linalg.norm(c)
            d = rng.uniform(3.0, min(30.0, c[2] - 10.0))
            p = c - ray * d
            # direction roughly perpendicular to the ray
            tmp = _rotate_towards(ray, np.pi / 2, rng.uniform(0, 2 * np.pi))
            side = np.cross(ray, tmp)
            shrink = (c[2] - d) / c[2]  # offset that grazes the hub in the image
            p = p + side * rng.uniform(-1.2, 1.2) * self.p.dims.max_radius * shrink
            R = R_from_axis(tmp)
            t = p - tmp * OCCLUDER_LENGTH / 2
            if self._tool_clear(R, t, [q for q in trocars if q is not target], OCCLUDER_LENGTH, OCCLUDER_DIAMETERS[k] / 2):
                return k, Placed(R, t)
        return None

    # -- looks -------------------------------------------------------------------------------
    @staticmethod
    def _trocar_material(rng) -> Material:
        if rng.random() < 0.85:  # dark bronze, as the 23G hubs
            base = np.array([0.42, 0.30, 0.16]) * rng.uniform(0.6, 1.35)
            base = base * rng.uniform(0.9, 1.1, 3)
        else:  # other finishes: grey steel, gold, purple/blue anodised
            base = [np.array([0.55, 0.55, 0.57]), np.array([0.75, 0.58, 0.25]),
                    np.array([0.35, 0.25, 0.45]), np.array([0.25, 0.32, 0.5])][int(rng.integers(4))] * rng.uniform(0.7, 1.2)
        return Material(color=tuple(float(c) for c in np.clip(base, 0.02, 1.0)), metallic=float(rng.uniform(0.55, 1.0)),
                        roughness=float(rng.uniform(0.18, 0.6)), specular=float(rng.uniform(0.5, 1.6)))

    @staticmethod
    def _tool_material(rng) -> Material:
        g = rng.uniform(0.45, 0.8)
        return Material(color=(g, g, g * rng.uniform(0.97, 1.05)), metallic=1.0,
                        roughness=float(rng.uniform(0.12, 0.45)), specular=float(rng.uniform(0.7, 1.4)))

    @staticmethod
    def warm_color(rng) -> tuple[float, float, float]:
        """A warm spotlight / halogen-to-neutral white (sRGB 0..1)."""
        warmth = rng.uniform(0.0, 1.0)
        return (1.0, float(1.0 - 0.2 * warmth), float(1.0 - 0.45 * warmth))

    def _light(self, rng) -> Light:
        # From above the camera side: the lamp (or microscope light) shines down on the eye.
        d = sample_tilted_axis(rng, 70.0)
        return Light(direction=tuple(float(x) for x in d), color=self.warm_color(rng),
                     intensity=float(rng.uniform(1.8, 5.0)), ambient=float(rng.uniform(0.03, 0.15)),
                     environment=float(rng.uniform(0.25, 0.8)),
                     env_direction=tuple(float(x) for x in sample_tilted_axis(rng, 50.0)))

    # -- public ------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator) -> Scene:
        p = self.p
        if p.max_trocars <= 0 or rng.random() < p.empty_fraction:
            n = 0
        else:
            n = int(rng.integers(1, p.max_trocars + 1))
        scene = Scene()
        if n and rng.random() < p.eye_fraction:
            scene.eye, scene.trocars = self._eye_layout(rng, n)
            scene.layout = "eye"
        if not scene.trocars:
            scene.layout = "free"
            for _ in range(n):
                q = self._free_trocar(rng, scene.trocars)
                if q is not None:
                    scene.trocars.append(q)
        if scene.trocars and rng.random() < p.tool_fraction:
            order = rng.permutation(len(scene.trocars))
            n_tools = 1 if len(order) < 2 or rng.random() < 0.7 else 2
            for i in order[:n_tools]:
                q = scene.trocars[int(i)]
                for _ in range(5):
                    # The tip stops at the hub's base: below it the tool is inside the eye, hidden by
                    # the sclera, which is only painted behind the scene.
                    R, t = instrument_pose_through_trocar(q.R, q.t, rng, max_misalignment_deg=5.0, insertion_mm=0.0,
                                                          dims=p.dims, tool_diameter=TOOL_DIAMETER)
                    others = [o for o in scene.trocars if o is not q]
                    if self._tool_clear(R, t, others, TOOL_LENGTH, TOOL_DIAMETER / 2):
                        scene.tools.append((int(i), Placed(R, t)))
                        break
            scene.tools.sort(key=lambda it: it[0])
        if scene.trocars and rng.random() < p.occluder_fraction:
            target = scene.trocars[int(rng.integers(len(scene.trocars)))]
            occ = self._occluder(rng, target, scene.trocars)
            if occ is not None:
                scene.occluders.append(occ)
        scene.trocar_materials = [self._trocar_material(rng) for _ in scene.trocars]
        scene.tool_material = self._tool_material(rng)
        scene.light = self._light(rng)
        scene.lights = [scene.light]
        if rng.random() < 0.4:  # a second, weaker fill light
            fill = self._light(rng)
            fill.intensity *= 0.3
            fill.ambient = 0.0
            fill.environment *= 0.3
            scene.lights.append(fill)
        return scene
