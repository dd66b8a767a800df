"""Headless OpenGL renderer (moderngl on EGL): shaded RGB, exact instance masks and depth.

One :class:`Renderer` owns one standalone EGL context and a fixed set of framebuffers that are
reused for every frame (they only grow when a larger image is requested), so a renderer can make
millions of frames without leaking. Create one renderer per process (a GL context cannot cross a
fork): in a worker pool, create it inside each worker.

Passes per frame:

1. shading, supersampled s x s per pixel (s odd, default 3) for anti-aliased RGB, with the
   instance id and camera z written to a second attachment. The centre sample of each pixel's
   block lies exactly on the pixel centre, so reading the ids there gives exact single-sample
   masks: a pixel belongs to an object iff the ray through its centre hits it (what a ray
   caster decides), with occlusion between objects resolved by the depth test;
2. optional unoccluded silhouettes for BOP's ``mask`` (next to ``mask_visib``, the visible part).

Only the image regions the objects can cover are drawn: the boxes of their projected convex
hulls (cut by their clip planes; long thin footprints such as a tilted instrument are covered by
32-px bands instead of one mostly empty box). Each region goes through its own crop camera into
an atlas framebuffer, is read back, box-filtered and composited over the background; the rest
of the image is never touched, which is what makes a 1280x960 frame with a few 20-px trocars
cost milliseconds on llvmpipe.

Cameras follow OpenCV: K with fx, fy, cx, cy and skew, pixel centres at integer coordinates,
poses R_m2c, t_m2c (mm) in the OpenCV camera frame. A crop camera is just another K and size.
"""

from __future__ import annotations

import ctypes.util
import glob
import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
import trimesh

from ..errors import TrocarposeError
from .materials import DEFAULT_LIGHTS, Light, Material
from .projection import check_K, gl_projection_from_K
from .shaders import ID_FS, ID_VS, MASK_FS, SHADE_FS, SHADE_VS

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
MAX_LIGHTS = 4
_MAX_ID = 1 << 24  # ids travel through a float32 channel: exact below 2^24


def egl_error_message(exc: BaseException | str, backend: str = "egl") -> str:
    """The one-line error shown when no OpenGL context can be created.

    Names the Mesa EGL system packages and, where it can tell, which of their libraries is missing.
    """
    missing = []
    if ctypes.util.find_library("EGL") is None:
        missing.append("libEGL.so.1 (package libegl1)")
    if ctypes.util.find_library("EGL_mesa") is None:
        missing.append("libEGL_mesa.so.0 (package libegl-mesa0)")
    dri_patterns = ("/usr/lib*/dri/*_dri.so", "/usr/lib/*/dri/*_dri.so", "/usr/lib*/libgallium*.so", "/usr/lib/*/libgallium*.so")
    if not any(glob.glob(p) for p in dri_patterns):
        missing.append("Mesa DRI drivers (package libgl1-mesa-dri)")
    detail = f"missing: {', '.join(missing)}; " if missing else ""
    reason = " ".join(str(exc).split())  # one line, whatever the driver printed
    return (
        f"could not create an OpenGL context with the {backend!r} backend ({reason}); "
        f"{detail}the renderer needs the Mesa EGL system packages: "
        f"sudo apt-get install {EGL_PACKAGES}"
    )


def create_context(backend: str = "egl", threads: int | None = None):
    """A standalone moderngl context (GL 3.3+) on ``backend``, or a TrocarposeError saying why not.

    threads: rasteriser threads of Mesa's llvmpipe (LP_NUM_THREADS; 0 = in the calling thread);
    None or an LP_NUM_THREADS already in the environment leave llvmpipe's default (one per core).
    llvmpipe reads it when the process's first context is made; GPU drivers ignore it.
    """
    if threads is not None:
        os.environ.setdefault("LP_NUM_THREADS", str(int(threads)))
    try:
        import moderngl
    except ImportError as exc:
        raise TrocarposeError(f"moderngl: not installed ({exc}); pip install moderngl") from None
    try:
        ctx = moderngl.create_standalone_context(backend=backend, require=330)
    except Exception as exc:  # glcontext raises plain Exception/ValueError on a missing libEGL
        raise TrocarposeError(egl_error_message(exc, backend)) from None
    return ctx


def crease_normals(mesh: trimesh.Trimesh, crease_deg: float = 35.0) -> np.ndarray:
    """Per-corner normals (F*3, 3): smooth across edges flatter than ``crease_deg``, sharp at creases.

    Each corner's normal averages the normals of the faces around its vertex that lie within
    crease_deg of its own face, weighted by their angle at the vertex (Thürmer & Wüthrich 1998),
    so a revolved hub is round around its axis yet keeps crisp rims at its profile corners.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    fn = np.asarray(mesh.face_normals, dtype=float)
    ang = np.asarray(mesh.face_angles, dtype=float)
    vf = np.asarray(mesh.vertex_faces)
    corner_v = faces.reshape(-1)
    corner_f = np.repeat(np.arange(len(faces)), 3)
    cos_c = math.cos(math.radians(crease_deg))
    out = np.empty((len(corner_v), 3))
    step = max(1, 2_000_000 // max(1, vf.shape[1]))
    for s in range(0, len(corner_v), step):
        cv, cf = corner_v[s : s + step], corner_f[s : s + step]
        nb = vf[cv]
        valid = nb >= 0
        nbc = np.where(valid, nb, 0)
        nfn = fn[nbc]
        dots = np.einsum("cdk,ck->cd", nfn, fn[cf])
        w_ang = (ang[nbc] * (faces[nbc] == cv[:, None, None])).sum(-1)
        w = np.where(valid & (dots >= cos_c), w_ang, 0.0)
        n = np.einsum("cd,cdk->ck", w, nfn)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        out[s : s + step] = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), fn[cf])
    return out


@dataclass
class RenderObject:
    """One object to draw: a mesh added with Renderer.add_mesh, its pose and look.

    mesh_key: key given to add_mesh; R: (3,3) R_m2c; t: (3,) t_m2c [mm]; material: None = default
    bronze; inst_id: the value of this object's pixels in RenderResult.inst (1 .. 2^24-1);
    clip_plane: optional (4,) plane (n, d) in the camera frame [mm]: only the part of the object
    with n . x + d >= 0 is drawn (e.g. an instrument cut at the sclera, see
    trocarpose.trocar.sclera_clip_plane); masks and depth follow the cut.
    """

    mesh_key: str
    R: np.ndarray
    t: np.ndarray
    material: Material | None = None
    inst_id: int = 1
    clip_plane: np.ndarray | None = None


@dataclass
class RenderResult:
    """One rendered frame (H = height, W = width).

    rgb: (H,W,3) uint8, the shaded objects composited over the background (or black);
    alpha: (H,W) float32 anti-aliased coverage in [0, 1] (the fraction of the pixel's supersamples
      that hit an object; with supersample=1 exactly the inst mask);
    inst: (H,W) int32, 0 = background, else the inst_id of the object seen at the pixel centre;
    depth: (H,W) float32 camera z [mm] of that surface point, 0 where empty;
    inst_ids: the objects' inst_id, in the order they were given;
    full_masks: per object (same order), its (H,W) bool silhouette ignoring occlusion, when
      requested (render(..., full_masks=True)), else None.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    inst: np.ndarray
    depth: np.ndarray
    inst_ids: list[int]
    full_masks: list[np.ndarray] | None = None
    # Pixel boxes written by the renderer, so that render(..., out=this) clears only those.
    _dirty: list = field(default_factory=list, repr=False)
    _mask_dirty: list = field(default_factory=list, repr=False)
    _background: bool = field(default=False, repr=False)

    def mask_visib(self, i: int) -> np.ndarray:
        """(H,W) bool: the visible part of object i (index in the objects list)."""
        return self.inst == self.inst_ids[i]

    def masks_all(self, i: int) -> np.ndarray:
        """(H,W) bool: the full silhouette of object i, ignoring occlusion by other objects."""
        if self.full_masks is None:
            raise TrocarposeError("masks_all: render with full_masks=True to get unoccluded masks")
        return self.full_masks[i]


@dataclass
class _Mesh:
    buffers: list
    vao_shade: object
    vao_id: object
    vao_mask: object
    hull: np.ndarray  # (M,3) convex-hull vertices [mm], for the screen-space bound
    hull_edges: np.ndarray  # (E,2) vertex pairs of the hull's edges (to clip it by a plane)
    closed: bool  # watertight with outward normals: back faces can be culled


@dataclass
class _Item:
    index: int
    obj: RenderObject
    R: np.ndarray
    t: np.ndarray
    region: tuple[int, int, int, int] | None  # (x, y, w, h) in image pixels, None = not visible
    mesh: _Mesh = field(repr=False, default=None)
    clip: np.ndarray = field(repr=False, default=None)  # (4,) float32 clip plane (n, d)
    tiles: list = field(repr=False, default_factory=list)  # boxes covering the footprint


class Renderer:
    """Headless renderer on one standalone EGL context (see the module docstring).

    width, height: default image size [px]; larger sizes can be requested per call.
    supersample: anti-aliasing of the RGB: each object region is shaded with s x s samples per
      pixel (an ordered grid) and box-filtered; odd values only (1 = off, 3 = 9 samples), so that
      the centre sample of every pixel lies on the pixel centre and gives the exact mask.
    ss_budget: most shaded samples per frame; when the object regions are larger than
      ss_budget / s^2 pixels the frame falls back to s = 1 (big close-ups need no anti-aliasing).
    near, far: clipping planes [mm] (camera z); depth resolution ~ z^2 / (near * 2^24) mm.
    backend: moderngl/glcontext backend ('egl'; other names only to test the error path).
    crease_angle_deg: edges sharper than this are shaded as creases (flat on each side).
    threads: llvmpipe rasteriser threads (see create_context). The default 0 rasterises in the
      calling thread: as fast for frames of small objects, and steady when other processes (or
      parallel synth workers) compete for the cores; None keeps llvmpipe's one thread per core.
    """

    def __init__(
        self,
        width: int,
        height: int,
        supersample: int = 3,
        near: float = 1.0,
        far: float = 2000.0,
        backend: str = "egl",
        crease_angle_deg: float = 35.0,
        ss_budget: int = 1_000_000,
        threads: int | None = 0,
    ):
        if int(width) <= 0 or int(height) <= 0:
            raise TrocarposeError(f"Renderer: image size must be positive, got {width}x{height}")
        if not 0 < near < far:
            raise TrocarposeError(f"Renderer: need 0 < near < far, got near={near}, far={far}")
        if int(supersample) < 1 or int(supersample) % 2 == 0:
            raise TrocarposeError(f"Renderer: supersample must be odd and >= 1 (1, 3, 5), got {supersample}")
        import moderngl

        self._mgl = moderngl
        self.ctx = create_context(backend, threads)
        self._released = False
        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self.crease_angle_deg = float(crease_angle_deg)
        self.supersample = int(supersample)
        self.ss_budget = int(ss_budget)
        self.max_size = int(self.ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 8192))
        self.prog_shade = self.ctx.program(vertex_shader=SHADE_VS, fragment_shader=SHADE_FS)
        self.prog_id = self.ctx.program(vertex_shader=ID_VS, fragment_shader=ID_FS)
        self.prog_mask = self.ctx.program(vertex_shader=ID_VS, fragment_shader=MASK_FS)
        self._meshes: dict[str, _Mesh] = {}
        self._cap = (0, 0)
        self._fbos: list = []
        self._ensure_capacity(self.width, self.height)
        self.ctx.enable(moderngl.DEPTH_TEST)
        # The projection keeps OpenCV's y-down image rows as GL rows (no flip), which mirrors
        # the winding: outward faces seen from outside are clockwise in GL window coordinates.
        self.ctx.front_face = "cw"
        self.ctx.cull_face = "back"
        self.ctx.disable(moderngl.CULL_FACE)
        self._culling = False
        self.ctx.enable_direct(0x3000)  # GL_CLIP_DISTANCE0, for RenderObject.clip_plane

    # -- resources ---------------------------------------------------------------------------
    def _ensure_capacity(self, w: int, h: int) -> None:
        if w <= self._cap[0] and h <= self._cap[1]:
            return
        if w > self.max_size or h > self.max_size:
            raise TrocarposeError(f"Renderer: {w}x{h} exceeds the GL limit of {self.max_size} px per side")
        cw, ch = max(w, self._cap[0]), max(h, self._cap[1])
        for obj in self._fbos:
            obj.release()
        ctx = self.ctx
        # Atlas: the supersampled object regions are packed side by side into it; it also holds
        # full-frame renders, so it is at least the image size.
        aw, ah = min(self.max_size, max(cw, 2048)), min(self.max_size, max(ch, 2048))
        color = ctx.renderbuffer((aw, ah), components=4)
        idz = ctx.renderbuffer((aw, ah), components=2, dtype="f4")
        depth = ctx.depth_renderbuffer((aw, ah))
        self.fbo_atlas = ctx.framebuffer([color, idz], depth)
        # Mask-only passes (render_masks / render_depth, silhouettes) in image coordinates.
        m_idz = ctx.renderbuffer((cw, ch), components=2, dtype="f4")
        m_depth = ctx.depth_renderbuffer((cw, ch))
        self.fbo_id = ctx.framebuffer([m_idz], m_depth)
        m_sil = ctx.renderbuffer((cw, ch), components=4)
        self.fbo_sil = ctx.framebuffer([m_sil])
        self._fbos = [self.fbo_atlas, color, idz, depth, self.fbo_id, m_idz, m_depth, self.fbo_sil, m_sil]
        self._atlas = (aw, ah)
        self._stage_u8 = np.empty(aw * ah * 4, dtype=np.uint8)
        self._stage_f4 = np.empty(aw * ah * 2, dtype=np.float32)
        self._cap = (cw, ch)

    def add_mesh(self, key: str, mesh: trimesh.Trimesh) -> None:
        """Upload a mesh (vertices in mm) once under ``key``; an existing key is replaced."""
        self._check_alive()
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise TrocarposeError(f"add_mesh({key!r}): need a non-empty trimesh.Trimesh")
        v = np.asarray(mesh.vertices, dtype=float)
        if not np.all(np.isfinite(v)):
            raise TrocarposeError(f"add_mesh({key!r}): mesh has NaN or infinite vertices")
        if key in self._meshes:
            self.remove_mesh(key)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        # Shading vertices: one per distinct (position, crease normal) pair, drawn indexed.
        corners = np.hstack([v[faces.reshape(-1)], crease_normals(mesh, self.crease_angle_deg)]).astype("f4")
        uniq, inverse = np.unique(corners, axis=0, return_inverse=True)
        ctx = self.ctx
        vbo = ctx.buffer(uniq.tobytes())
        ibo = ctx.buffer(inverse.reshape(-1).astype("i4").tobytes())
        vao_shade = ctx.vertex_array(self.prog_shade, [(vbo, "3f 3f", "in_pos", "in_normal")], ibo)
        # Mask/depth vertices: the mesh's own vertices and faces.
        vbo_pos = ctx.buffer(v.astype("f4").tobytes())
        ibo_pos = ctx.buffer(faces.astype("i4").tobytes())
        vao_id = ctx.vertex_array(self.prog_id, [(vbo_pos, "3f", "in_pos")], ibo_pos)
        vao_mask = ctx.vertex_array(self.prog_mask, [(vbo_pos, "3f", "in_pos")], ibo_pos)
        try:
            ch = mesh.convex_hull
            hull, hull_edges = np.asarray(ch.vertices, dtype=float), np.asarray(ch.edges_unique)
        except Exception:  # flat or degenerate meshes have no 3-D hull: bound all vertices
            hull, hull_edges = v, np.asarray(mesh.edges_unique)
        # Back faces of a closed, consistently wound mesh are never visible: skip them.
        closed = bool(mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)
        self._meshes[key] = _Mesh([vbo, ibo, vbo_pos, ibo_pos], vao_shade, vao_id, vao_mask, hull, hull_edges, closed)

    def remove_mesh(self, key: str) -> None:
        """Free a mesh added with add_mesh (no-op for an unknown key)."""
        m = self._meshes.pop(key, None)
        if m is not None:
            for obj in (m.vao_shade, m.vao_id, m.vao_mask, *m.buffers):
                obj.release()

    def release(self) -> None:
        """Free every GL object and the context; the renderer cannot be used afterwards."""
        if getattr(self, "_released", True):
            return
        for key in list(self._meshes):
            self.remove_mesh(key)
        for obj in self._fbos:
            obj.release()
        for prog in (self.prog_shade, self.prog_id, self.prog_mask):
            prog.release()
        self.ctx.release()
        self._released = True

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _check_alive(self) -> None:
        if self._released:
            raise TrocarposeError("Renderer: used after release()")

    # -- per-frame preparation ---------------------------------------------------------------
    def _prepare(self, K, objects: Sequence[RenderObject], W: int, H: int):
        self._check_alive()
        K = check_K(K)
        if W <= 0 or H <= 0:
            raise TrocarposeError(f"render: image size must be positive, got {W}x{H}")
        self._ensure_capacity(W, H)
        items = []
        seen_ids: set[int] = set()
        for i, obj in enumerate(objects):
            mesh = self._meshes.get(obj.mesh_key)
            if mesh is None:
                raise TrocarposeError(f"render: unknown mesh key {obj.mesh_key!r} (add it with add_mesh first)")
            R = np.asarray(obj.R, dtype=float)
            t = np.asarray(obj.t, dtype=float).reshape(-1)
            if R.shape != (3, 3) or t.shape != (3,):
                raise TrocarposeError(f"render: object {i}: R must be 3x3 and t a 3-vector, got {R.shape}, {t.shape}")
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
                raise TrocarposeError(f"render: object {i}: pose contains NaN or inf")
            iid = int(obj.inst_id)
            if not 0 < iid < _MAX_ID:
                raise TrocarposeError(f"render: object {i}: inst_id must be in 1..{_MAX_ID - 1}, got {obj.inst_id}")
            if iid in seen_ids:
                raise TrocarposeError(f"render: object {i}: inst_id {iid} is used twice")
            seen_ids.add(iid)
            clip = _NO_CLIP
            if obj.clip_plane is not None:
                clip = np.asarray(obj.clip_plane, dtype=float).reshape(-1)
                if clip.shape != (4,) or not np.all(np.isfinite(clip)):
                    raise TrocarposeError(f"render: object {i}: clip_plane must be 4 finite numbers (n, d)")
                clip = clip.astype("f4")
            region, tiles = self._screen_region(mesh, K, R, t, None if obj.clip_plane is None else clip, W, H)
            items.append(_Item(i, obj, R, t, region, mesh, clip, tiles))
        return K, items

    def _screen_region(self, mesh: _Mesh, K, R, t, clip, W, H):
        """Pixel box (x, y, w, h) containing every pixel the object can touch (or None), and tiles.

        The tiles are boxes that together cover the projected convex hull (clipped by the
        object's clip plane): bands across a long thin footprint such as a tilted instrument
        shaft, whose bounding box would otherwise be mostly empty pixels to shade and read.
        """
        X = mesh.hull @ R.T + t
        if clip is not None:
            dist = X @ clip[:3].astype(float) + float(clip[3])
            e = mesh.hull_edges
            d0, d1 = dist[e[:, 0]], dist[e[:, 1]]
            cross = (d0 < 0) != (d1 < 0)
            f = d0[cross] / (d0[cross] - d1[cross])
            cut = X[e[cross, 0]] + f[:, None] * (X[e[cross, 1]] - X[e[cross, 0]])
            X = np.vstack([X[dist >= 0], cut])
            if len(X) == 0:
                return None, []
        z = X[:, 2]
        if z.max() <= self.near or z.min() >= self.far:
            return None, []
        if z.min() <= self.near * 1.001:  # crosses the near plane: the projection is unbounded
            return (0, 0, W, H), [(0, 0, W, H)]
        uvw = X @ K.T
        uv = uvw[:, :2] / z[:, None]
        box = _pixel_box(uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max(), W, H)
        if box is None:
            return None, []
        if max(box[2], box[3]) <= 2 * _BAND:
            return box, [box]
        # Bands across the longer side of the box; each band gets the x (or y) extent of the
        # hull polygon within it.
        poly = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
        axis = 1 if box[3] >= box[2] else 0  # band along v (rows) for a tall footprint
        lo_all, hi_all = poly[:, axis].min(), poly[:, axis].max()
        nxt = np.roll(poly, -1, axis=0)
        tiles = []
        for b0 in np.arange(lo_all, hi_all, _BAND):
            b1 = min(b0 + _BAND, hi_all)
            pts = [poly[(poly[:, axis] >= b0) & (poly[:, axis] <= b1)]]
            for level in (b0, b1):
                a0, a1 = poly[:, axis] - level, nxt[:, axis] - level
                m = (a0 * a1) <= 0
                m &= a0 != a1
                fr = a0[m] / (a0[m] - a1[m])
                pts.append(poly[m] + fr[:, None] * (nxt[m] - poly[m]))
            pts = np.vstack(pts)
            if len(pts) == 0:
                continue
            other = 1 - axis
            if axis == 1:
                tb = _pixel_box(pts[:, other].min(), pts[:, other].max(), b0, b1, W, H)
            else:
                tb = _pixel_box(b0, b1, pts[:, other].min(), pts[:, other].max(), W, H)
            if tb is not None:
                tiles.append(tb)
        return box, tiles

    @staticmethod
    def _regions(items: list[_Item], W: int, H: int) -> list[tuple[int, int, int, int]]:
        """Boxes covering all visible objects: their tiles, minus tiles inside another one."""
        boxes = sorted({b for it in items for b in it.tiles}, key=lambda b: -b[2] * b[3])
        if not boxes:
            return []
        if sum(b[2] * b[3] for b in boxes) > 0.5 * W * H:
            return [(0, 0, W, H)]
        kept: list[tuple[int, int, int, int]] = []
        for b in boxes:
            inside = any(
                k[0] <= b[0] and k[1] <= b[1] and b[0] + b[2] <= k[0] + k[2] and b[1] + b[3] <= k[1] + k[3]
                for k in kept
            )
            if not inside:
                kept.append(b)
        return kept

    @staticmethod
    def _overlaps(a, b) -> bool:
        return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]

    def _draw(self, it: "_Item", vao) -> None:
        # A cut (clip plane) opens a closed mesh: its inside may then be seen.
        cull = it.mesh.closed and it.clip is _NO_CLIP
        if cull != self._culling:
            (self.ctx.enable if cull else self.ctx.disable)(self._mgl.CULL_FACE)
            self._culling = cull
        vao.render(self._mgl.TRIANGLES)

    @staticmethod
    def _set_pose(prog, P, it: "_Item") -> None:
        prog["u_P"].write(np.ascontiguousarray(P.T, dtype="f4").tobytes())
        prog["u_R"].write(np.ascontiguousarray(it.R.T, dtype="f4").tobytes())
        prog["u_t"].write(np.asarray(it.t, dtype="f4").tobytes())
        prog["u_clip"].write(it.clip.tobytes())

    def _set_lights(self, light) -> None:
        if light is None:
            lights = list(DEFAULT_LIGHTS)
        elif isinstance(light, Light):
            lights = [light]
        else:
            lights = list(light)
        if not lights or len(lights) > MAX_LIGHTS:
            raise TrocarposeError(f"render: give 1..{MAX_LIGHTS} lights, got {len(lights)}")
        ldir = np.zeros((MAX_LIGHTS, 3), dtype="f4")
        lrad = np.zeros((MAX_LIGHTS, 3), dtype="f4")
        ambient, env, envdir = np.zeros(3), np.zeros(3), np.zeros(3)
        for i, L in enumerate(lights):
            col = _linear(L.color)
            ldir[i] = L.unit_direction()
            lrad[i] = col * float(L.intensity)
            ambient += col * float(L.ambient)
            env += col * float(L.environment)
            d = np.asarray(L.env_direction, dtype=float)
            envdir += d / max(np.linalg.norm(d), 1e-12) * max(float(L.environment), 1e-6)
        envdir /= max(np.linalg.norm(envdir), 1e-12)
        p = self.prog_shade
        p["u_nlights"].value = len(lights)
        p["u_ldir"].write(ldir.tobytes())
        p["u_lrad"].write(lrad.tobytes())
        p["u_ambient"].value = tuple(ambient)
        p["u_env"].value = tuple(env)
        p["u_envdir"].value = tuple(envdir)

    def _set_material(self, m: Material | None) -> None:
        m = m or _DEFAULT_MATERIAL
        p = self.prog_shade
        p["u_base"].value = tuple(_linear(m.color))
        p["u_metallic"].value = float(np.clip(m.metallic, 0.0, 1.0))
        p["u_roughness"].value = float(np.clip(m.roughness, 0.0, 1.0))
        p["u_specular"].value = float(max(m.specular, 0.0))

    # -- passes ------------------------------------------------------------------------------
    # llvmpipe defers work until a read, and every flush has a fixed cost; so each pass clears
    # all its regions, draws every object and only then reads the regions back.
    @staticmethod
    def _pack(sizes, aw, ah):
        """Shelf-pack rectangles (w, h) into an aw x ah atlas: their corners, or None if full."""
        order = sorted(range(len(sizes)), key=lambda i: -sizes[i][1])
        pos: list = [None] * len(sizes)
        x = y = shelf = 0
        for i in order:
            w, h = sizes[i]
            if w > aw:
                return None
            if x + w > aw:
                x, y, shelf = 0, y + shelf, 0
            if y + h > ah:
                return None
            pos[i] = (x, y)
            x += w
            shelf = max(shelf, h)
        return pos

    def _layout(self, regions, W, H):
        """Supersampling factor and atlas corners of the regions."""
        area = sum(r[2] * r[3] for r in regions)
        s = self.supersample
        while s > 1 and area * s * s > self.ss_budget:
            s -= 2
        aw, ah = self._atlas
        while True:
            pos = self._pack([(r[2] * s, r[3] * s) for r in regions], aw, ah)
            if pos is not None:
                return s, regions, pos
            if s == 1:  # regions too large to pack side by side: one full-frame region
                return 1, [(0, 0, W, H)], [(0, 0)]
            s -= 2

    def _shade_pass(self, K, items, regions, W, H, rgb, alpha, inst, depth, background) -> list:
        """Shade each region through its own supersampled crop camera; ids and z come along.

        Returns the regions written (the layout may replace them by one full-frame region).
        """
        s, regions, pos = self._layout(regions, W, H)
        fbo, prog = self.fbo_atlas, self.prog_shade
        fbo.use()
        for region, (ax, ay) in zip(regions, pos):
            x0, y0, w, h = region
            vp = (ax, ay, w * s, h * s)
            fbo.viewport = vp
            fbo.scissor = vp
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            # Crop camera of the region with s samples per pixel side: crop sample c maps to
            # image coordinate x0 + (c + 0.5) / s - 0.5, so sample c = s*i + s//2 is pixel i's centre.
            Kc = K.copy()
            Kc[0, :2] *= s
            Kc[1, 1] *= s
            Kc[0, 2] = (K[0, 2] - x0 + 0.5) * s - 0.5
            Kc[1, 2] = (K[1, 2] - y0 + 0.5) * s - 0.5
            P = gl_projection_from_K(Kc, w * s, h * s, self.near, self.far)
            for it in items:
                if it.region is None or not self._overlaps(it.region, region):
                    continue
                self._set_pose(prog, P, it)
                self._set_material(it.obj.material)
                prog["u_id"].value = float(it.obj.inst_id)
                self._draw(it, it.mesh.vao_shade)
        fbo.scissor = None
        c = s // 2
        for region, (ax, ay) in zip(regions, pos):
            x, y, w, h = region
            vp = (ax, ay, w * s, h * s)
            n = w * h * s * s
            buf = self._stage_u8[: n * 4]
            fbo.read_into(buf, viewport=vp, components=4, attachment=0, dtype="f1")
            a = buf.reshape(h * s, w * s, 4)
            if s > 1:  # box filter: cv2's INTER_AREA is the exact block mean for integer factors
                a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
            cov = a[..., 3]
            alpha[y : y + h, x : x + w] = cov * np.float32(1.0 / 255.0)
            if background is None:
                rgb[y : y + h, x : x + w] = a[..., :3]  # premultiplied colour over black
            else:
                bg = background[y : y + h, x : x + w].astype(np.uint16)
                inv = (255 - cov).astype(np.uint16)[..., None]
                rgb[y : y + h, x : x + w] = np.minimum((bg * inv + 127) // 255 + a[..., :3], 255)
            fb = self._stage_f4[: n * 2]
            fbo.read_into(fb, viewport=vp, components=2, attachment=1, dtype="f4")
            ids = fb.reshape(h * s, w * s, 2)[c::s, c::s]
            inst[y : y + h, x : x + w] = ids[..., 0]
            depth[y : y + h, x : x + w] = ids[..., 1]
        return regions

    def _id_pass(self, K, items, regions, W, H, inst, depth) -> None:
        """Instance ids and z at the pixel centres only (no shading), in image coordinates."""
        fbo, prog = self.fbo_id, self.prog_id
        fbo.use()
        fbo.viewport = (0, 0, W, H)
        for region in regions:
            fbo.scissor = region
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        fbo.scissor = None
        P = gl_projection_from_K(K, W, H, self.near, self.far)
        for it in items:
            if it.region is None:
                continue
            self._set_pose(prog, P, it)
            prog["u_id"].value = float(it.obj.inst_id)
            self._draw(it, it.mesh.vao_id)
        for region in regions:
            x, y, w, h = region
            buf = self._stage_f4[: w * h * 2]
            fbo.read_into(buf, viewport=region, components=2, dtype="f4")
            a = buf.reshape(h, w, 2)
            inst[y : y + h, x : x + w] = a[..., 0]
            depth[y : y + h, x : x + w] = a[..., 1]

    def _silhouettes(self, K, items, W, H, inst, masks=None) -> list[np.ndarray]:
        """Each object's unoccluded mask.

        An object whose screen box overlaps no other object's cannot be occluded: its mask is its
        visible mask. The others are drawn alone into one colour channel each (4 per pass, MAX
        blending, no depth test), which is the same rasterisation as in the id pass.
        """
        if masks is None:
            masks = [np.zeros((H, W), dtype=bool) for _ in items]
        vis = [it for it in items if it.region is not None]
        shared = []
        for it in vis:
            if any(o is not it and self._overlaps(it.region, o.region) for o in vis):
                shared.append(it)
            else:
                x, y, w, h = it.region
                masks[it.index][y : y + h, x : x + w] = inst[y : y + h, x : x + w] == it.obj.inst_id
        if not shared:
            return masks
        mgl, ctx = self._mgl, self.ctx
        fbo, prog = self.fbo_sil, self.prog_mask
        P = gl_projection_from_K(K, W, H, self.near, self.far)
        ctx.disable(mgl.DEPTH_TEST)
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.ONE, mgl.ONE
        ctx.blend_equation = mgl.MAX
        try:
            for g in range(0, len(shared), 4):
                group = shared[g : g + 4]
                fbo.use()
                fbo.viewport = (0, 0, W, H)
                for it in group:
                    fbo.scissor = it.region
                    fbo.clear(0.0, 0.0, 0.0, 0.0)
                fbo.scissor = None
                for k, it in enumerate(group):
                    onehot = [0.0, 0.0, 0.0, 0.0]
                    onehot[k] = 1.0
                    self._set_pose(prog, P, it)
                    prog["u_onehot"].value = tuple(onehot)
                    self._draw(it, it.mesh.vao_mask)
                for k, it in enumerate(group):
                    x, y, w, h = it.region
                    buf = self._stage_u8[: w * h * 4]
                    fbo.read_into(buf, viewport=it.region, components=4, dtype="f1")
                    masks[it.index][y : y + h, x : x + w] = buf.reshape(h, w, 4)[..., k] > 127
        finally:
            ctx.blend_equation = mgl.FUNC_ADD
            ctx.disable(mgl.BLEND)
            ctx.enable(mgl.DEPTH_TEST)
        return masks

    # -- public API --------------------------------------------------------------------------
    def render(
        self,
        K: np.ndarray,
        objects: Sequence[RenderObject],
        width: int | None = None,
        height: int | None = None,
        light: Light | Sequence[Light] | None = None,
        background: np.ndarray | None = None,
        full_masks: bool = False,
        out: RenderResult | None = None,
    ) -> RenderResult:
        """Render the objects seen by a pinhole camera K (3,3) at width x height (default: the renderer's).

        objects: RenderObjects (pose R_m2c, t_m2c in mm, OpenCV camera frame; distinct inst_ids).
        background: (H,W,3) uint8 RGB image (or (H,W) grey) to composite over; None = black.
        light: a Light or up to 4 of them (default: DEFAULT_LIGHTS, a warm key light above-left of
          the camera and a weak cool fill from the right).
        full_masks: also give every object's unoccluded silhouette (RenderResult.masks_all).
        out: a previous result of the same size to overwrite instead of allocating new arrays
          (saves ~1 ms per 1280x960 frame; the previous result's contents are lost).
        """
        W = int(width or self.width)
        H = int(height or self.height)
        K, items = self._prepare(K, objects, W, H)
        if background is not None:
            background = np.asarray(background)
            if background.ndim == 2:
                background = np.repeat(background[..., None], 3, axis=2)
            if background.shape != (H, W, 3) or background.dtype != np.uint8:
                raise TrocarposeError(
                    f"background: expected a {W}x{H} RGB uint8 image (shape ({H}, {W}, 3)), "
                    f"got shape {background.shape} dtype {background.dtype}"
                )
        res = self._reuse(out, W, H, background, len(items) if full_masks else None)
        res.inst_ids = [int(o.inst_id) for o in objects]
        regions = self._regions(items, W, H)
        if regions:
            self._set_lights(light)
            res._dirty = self._shade_pass(K, items, regions, W, H, res.rgb, res.alpha, res.inst, res.depth, background)
        if full_masks:
            masks = self._silhouettes(K, items, W, H, res.inst, res.full_masks)
            # The visible ids come from the supersampled crop cameras, the silhouettes from the
            # image camera: a pixel centre lying exactly on an edge may round either way, so
            # keep mask_visib inside mask by construction.
            for it, m in zip(items, masks):
                if it.region is not None:
                    x, y, w, h = it.region
                    m[y : y + h, x : x + w] |= res.inst[y : y + h, x : x + w] == it.obj.inst_id
            res.full_masks = masks
            res._mask_dirty = [it.region for it in items if it.region is not None]
        return res

    @staticmethod
    def _reuse(out, W, H, background, n_masks) -> RenderResult:
        """Output arrays: fresh ones, or ``out``'s with only its written boxes cleared."""
        if out is None or out.rgb.shape != (H, W, 3):
            rgb = background.copy() if background is not None else np.zeros((H, W, 3), np.uint8)
            res = RenderResult(
                rgb, np.zeros((H, W), np.float32), np.zeros((H, W), np.int32), np.zeros((H, W), np.float32), []
            )
        else:
            res = out
            if background is not None:
                np.copyto(res.rgb, background)
            elif res._background:
                res.rgb.fill(0)
            for x, y, w, h in res._dirty:
                if background is None:
                    res.rgb[y : y + h, x : x + w] = 0
                res.alpha[y : y + h, x : x + w] = 0
                res.inst[y : y + h, x : x + w] = 0
                res.depth[y : y + h, x : x + w] = 0
        res._dirty = []
        res._background = background is not None
        if n_masks is None:
            res.full_masks = None
        elif res.full_masks is not None and len(res.full_masks) == n_masks:
            for m in res.full_masks:
                for x, y, w, h in res._mask_dirty:
                    m[y : y + h, x : x + w] = False
        else:
            res.full_masks = [np.zeros((H, W), dtype=bool) for _ in range(n_masks)]
        res._mask_dirty = []
        return res

    def render_depth(
        self, K: np.ndarray, objects: Sequence[RenderObject], width: int | None = None, height: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """No shading: (inst (H,W) int32 of the visible object per pixel, depth (H,W) float32 z [mm])."""
        _, _, inst, depth = self._visible(K, objects, width, height)
        return inst, depth

    def _visible(self, K, objects, width, height):
        """The id/depth pass shared by render_depth and render_masks: (K, items, inst, depth)."""
        W = int(width or self.width)
        H = int(height or self.height)
        K, items = self._prepare(K, objects, W, H)
        inst = np.zeros((H, W), dtype=np.int32)
        depth = np.zeros((H, W), dtype=np.float32)
        regions = self._regions(items, W, H)
        if regions:
            self._id_pass(K, items, regions, W, H, inst, depth)
        return K, items, inst, depth

    def render_masks(
        self, K: np.ndarray, objects: Sequence[RenderObject], width: int | None = None, height: int | None = None
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Masks only: (inst (H,W) int32 of visible pixels, [unoccluded (H,W) bool mask per object]).

        ``inst == obj.inst_id`` is BOP's mask_visib, the list entry its mask (ignoring occlusion).
        """
        K, items, inst, _ = self._visible(K, objects, width, height)
        H, W = inst.shape
        return inst, self._silhouettes(K, items, W, H, inst)


def silhouette_count_all(renderer: "Renderer", K: np.ndarray, obj: RenderObject, bbox_obj, width: int, height: int,
                         count_in_image: int, to_captured=None) -> int:
    """BOP's px_count_all of one object: the pixels of its whole silhouette, the part beyond the
    image border included (BOP toolkit ``calc_gt_info.py`` renders on an enlarged canvas), so that
    visib_fract = px_count_visib / px_count_all is small for a sliver at the edge instead of 1.

    obj: the object alone (occlusion ignored); bbox_obj: its amodal box (x, y, w, h) [px] in the
    pinhole (K) image; count_in_image: its silhouette pixels inside the width x height image, as
    the caller's masks count them.  The silhouette is rendered once more, alone, on a canvas
    covering the box (pinhole K), and the count scaled by the share of it that lies inside: exact
    for a pinhole camera.  ``to_captured``: for a lens camera, a map of pinhole pixels (N,2) to
    the captured image's (``Camera.raw_pixels``), through which each silhouette pixel is taken
    before the inside test (the lens's magnification is near constant across a small object);
    the distorted and the pinhole box lie tens of pixels apart at the border."""
    x, y, w, h = (int(v) for v in bbox_obj)
    if to_captured is None and x >= 0 and y >= 0 and x + w <= width and y + h <= height:
        return int(count_in_image)  # nothing beyond the border
    x0, y0 = x - 2, y - 2
    Kc = np.asarray(K, dtype=float).copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    _, full = renderer.render_masks(Kc, [obj], w + 5, h + 5)
    vv, uu = np.nonzero(full[0])
    n_full = len(uu)
    if n_full == 0:
        return int(count_in_image)
    uv = np.stack([uu + x0, vv + y0], axis=1).astype(float)
    if to_captured is not None:
        uv = to_captured(uv)
    inside = int(np.count_nonzero((uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5)
                                  & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5)))
    if inside == n_full:
        return int(count_in_image)
    if inside == 0:  # none inside here, a few in the caller's (lens-resampled) masks
        return int(count_in_image) + n_full
    return max(int(count_in_image), int(round(count_in_image * n_full / inside)))


def _linear(srgb) -> np.ndarray:
    """Display colour (0..1) to linear light with the shader's gamma 2 encoding."""
    return np.clip(np.asarray(srgb, dtype=float).reshape(3), 0.0, 1.0) ** 2


def _pixel_box(u0: float, u1: float, v0: float, v1: float, W: int, H: int):
    """Integer box (x, y, w, h) of the pixels within 2 px of [u0, u1] x [v0, v1], clipped to the image.

    2 px margin: supersamples reach +-0.5 px past a pixel centre, plus float rounding.
    """
    x0, y0 = max(0, math.floor(u0) - 2), max(0, math.floor(v0) - 2)
    x1, y1 = min(W, math.ceil(u1) + 3), min(H, math.ceil(v1) + 3)
    if x0 >= x1 or y0 >= y1:
        return None
    return (x0, y0, x1 - x0, y1 - y0)


_BAND = 32  # px: footprints longer than 2 bands are covered by bands of this width

_DEFAULT_MATERIAL = Material()
_NO_CLIP = np.array([0.0, 0.0, 0.0, 1.0], dtype="f4")
