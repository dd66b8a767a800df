"""``trocarpose synth``: synthetic BOP datasets of trocars, rendered and randomised, in parallel.

Per image (index i of the split):

1. a :class:`~trocarpose.synth.scene.Scene` (trocars, tools, occluders, materials, lights);
2. a background from the worker's :class:`~trocarpose.synth.backgrounds.BackgroundPool`, with
   an eyeball painted under the trocars of the ``eye`` layout (and sometimes elsewhere);
3. the objects rendered with 3x3 supersamples per pixel (anti-aliased edges: trocars are only
   15-30 px wide), a soft
   contact shadow, then composited; sometimes a 2-D blob occludes part of a trocar;
4. spotlight, vignette, colour, exposure, blur and noise (:mod:`.augment`); JPEG at a random
   quality 70-95 (its artefacts are part of the randomisation);
5. masks (full and visible, exact for a pinhole camera: from the single-sampled id pass, minus
   2-D occluders; through a lens, resampled bilinearly and cut at half, so a few boundary pixels
   per trocar differ from a lens ray-cast: 403 of 15 276 on 12 images at k1 = -0.18), boxes,
   visibility, COCO annotations.

Determinism: image i draws every random number from ``SeedSequence(seed, spawn_key=(i,))`` and
the background pool and noise tile from ``seed`` alone, so its bytes do not depend on which
worker makes it or when; JSON files are written by the main process from the gathered records.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..datasets.bop import (
    IMAGES_PER_SCENE,
    BopWriter,
    ImageRecord,
    bop_gt_entry,
    check_split_name,
    gt_info_from_masks,
    scene_and_image_id,
    write_camera_json,
    write_image_files,
)
from ..datasets.coco import coco_annotation_from_mask
from ..datasets.jsonio import load_json, save_json
from ..errors import TrocarposeError, tell
from .augment import apply_photometric, make_noise_tile, sample_photometric
from .backgrounds import BackgroundPool, draw_eye, load_user_backgrounds
from .scene import (
    OCCLUDER_DIAMETERS,
    OCCLUDER_LENGTH,
    TOOL_DIAMETER,
    TOOL_LENGTH,
    Scene,
    SceneParams,
    SceneSampler,
)

TOOL_ID0, OCC_ID0, FLOOR_ID0 = 100, 200, 300  # inst ids of the objects that are not annotated
MARKER_FILE = "synth.json"  # written into the split folder: what made it (lets a rerun replace it)


@dataclass
class SynthConfig:
    """What ``trocarpose synth`` makes. camera: the camera the images are made for; its size is
    the image size.  Scenes are rendered with its pinhole model; where it has lens distortion the
    finished image and its masks are then resampled through the lens (``trocarpose synth
    --distort``), as that camera would capture them."""

    out: Path
    count: int
    seed: int = 0
    camera: Camera = field(default_factory=Camera.default)
    split: str = "train"
    max_trocars: int = 3
    tool_fraction: float = 0.5
    backgrounds: Path | None = None
    workers: int = 1
    images_per_scene: int = IMAGES_PER_SCENE
    pool_size: int = 12
    cad: Path | None = None
    cad_scale: float = 1.0

    def validate(self) -> None:
        if self.count < 0:
            raise TrocarposeError(f"--count: must be >= 0, got {self.count}")
        if self.max_trocars < 0:
            raise TrocarposeError(f"--max-trocars: must be >= 0, got {self.max_trocars}")
        if not 0.0 <= self.tool_fraction <= 1.0:
            raise TrocarposeError(f"--tool-fraction: must be in [0, 1], got {self.tool_fraction}")
        if self.workers < 1:
            raise TrocarposeError(f"--workers: must be >= 1, got {self.workers}")
        if not 1 <= self.images_per_scene <= 1_000_000:
            raise TrocarposeError(f"images per scene must be >= 1, got {self.images_per_scene}")
        if self.camera.width < 32 or self.camera.height < 32:
            raise TrocarposeError(f"image size {self.camera.width}x{self.camera.height}: too small (min 32x32)")
        check_split_name(self.split)

    def provenance(self) -> dict:
        """The settings that determine the output (not --workers, which must not change it)."""
        from .. import __version__

        return {
            "generator": f"trocarpose {__version__} synth", "count": self.count, "seed": self.seed,
            "split": self.split, "max_trocars": self.max_trocars, "tool_fraction": self.tool_fraction,
            "width": self.camera.width, "height": self.camera.height, "K": self.camera.K.tolist(),
            **({"dist": self.camera.dist.tolist()} if self.camera.has_distortion else {}),
            "backgrounds": str(self.backgrounds) if self.backgrounds else None,
            "cad": str(self.cad) if self.cad else None, "cad_scale": self.cad_scale,
            "images_per_scene": self.images_per_scene, "pool_size": self.pool_size,
        }


def tools_fit(dims) -> bool:
    """Whether an instrument fits through the hub's channel along its axis (with 0.02 mm to spare)."""
    return dims.lumen_radius > TOOL_DIAMETER / 2.0 + 0.02


def trocar_mesh(cfg: SynthConfig):
    from ..trocar import TROCAR_23G, load_cad, make_trocar_mesh

    if cfg.cad is not None:
        return load_cad(cfg.cad, cfg.cad_scale)
    return make_trocar_mesh(TROCAR_23G)


@dataclass
class Composed:
    """One generated image before writing. rgb: (H,W,3) uint8 RGB; per trocar: R, t, full and
    visible masks (H,W) bool, bbox_obj; jpeg_quality for the file."""

    rgb: np.ndarray
    scene: Scene
    masks: list[np.ndarray]
    masks_visib: list[np.ndarray]
    bboxes_obj: list[tuple[int, int, int, int]]
    jpeg_quality: int


class ImageSynthesizer:
    """Makes images of one split; one per process (it owns a GL context)."""

    def __init__(self, cfg: SynthConfig, user_files: list[Path] | None = None):
        from ..render import Material, Renderer
        from ..trocar import TROCAR_23G, HubExtent, make_instrument_mesh

        self.cfg = cfg
        cam = cfg.camera
        self.W, self.H, self.K = cam.width, cam.height, cam.K.copy()
        self.lens_map, self.pad = None, (0, 0, 0, 0)
        self.K_render, self.render_size = self.K, (self.W, self.H)
        if cam.has_distortion:
            # Captured pixel (u, v) shows the pinhole render at K undistort(u, v).  A barrel lens
            # sees past the pinhole frame's edges (tens of px at the corners), so the scene is
            # rendered on a canvas padded to cover all of it (K shifted by the pad).
            self.K_render, self.pad, src = cam.lens_canvas()
            left, top, right, bottom = self.pad
            self.render_size = (self.W + left + right, self.H + top + bottom)
            self.lens_map = (np.ascontiguousarray(src[..., 0]), np.ascontiguousarray(src[..., 1]))
        self.mesh = trocar_mesh(cfg)
        self.vertices = np.asarray(self.mesh.vertices, dtype=float)
        self.renderer = Renderer(self.W, self.H)
        self.renderer.add_mesh("trocar", self.mesh)
        self.renderer.add_mesh("tool", make_instrument_mesh(TOOL_DIAMETER, TOOL_LENGTH))
        for k, d in enumerate(OCCLUDER_DIAMETERS):
            self.renderer.add_mesh(f"occ{k}", make_instrument_mesh(d, OCCLUDER_LENGTH))
        # What is seen down the lumen: the dark inside of the eye (or a valve), not the paper
        # behind the phantom. A thin disc just above the hub's base; not part of the annotated model.
        self.has_floor = cfg.cad is None
        if self.has_floor:
            import trimesh

            floor = trimesh.creation.cylinder(radius=TROCAR_23G.lumen_radius * 0.995, height=0.02, sections=32)
            floor.apply_translation([0.0, 0.0, 0.06])
            self.renderer.add_mesh("lumen_floor", floor)
        if user_files is None and cfg.backgrounds is not None:
            user_files = load_user_backgrounds(cfg.backgrounds)
        self.pool = BackgroundPool(cfg.seed, self.W, self.H, size=cfg.pool_size, user_files=user_files)
        self.noise = make_noise_tile(cfg.seed, self.W, self.H)
        # A CAD model's own extent spaces the trocars and threads the instruments (the 23G hub's
        # let 3x larger models interpenetrate, and would put tools through a narrower one's wall).
        dims = TROCAR_23G if cfg.cad is None else HubExtent.of_mesh(self.mesh)
        tools = cfg.tool_fraction if tools_fit(dims) else 0.0
        self.sampler = SceneSampler(cam, SceneParams(max_trocars=cfg.max_trocars, tool_fraction=tools, dims=dims))
        self._Material = Material
        self.split_dir = Path(cfg.out) / cfg.split

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(int(self.cfg.seed), spawn_key=(int(index),)))

    # -- composition -------------------------------------------------------------------------
    def _objects(self, scene: Scene, rng):
        from ..render import RenderObject

        objs = [RenderObject("trocar", q.R, q.t, m, inst_id=i + 1)
                for i, (q, m) in enumerate(zip(scene.trocars, scene.trocar_materials))]
        objs += [RenderObject("tool", q.R, q.t, scene.tool_material, inst_id=TOOL_ID0 + k)
                 for k, (_, q) in enumerate(scene.tools)]
        if self.has_floor:
            for i, q in enumerate(scene.trocars):
                if rng.random() < 0.85:  # the dark vitreous cavity
                    g = rng.uniform(0.02, 0.12)
                    mat = self._Material(color=(g * 1.2, g, g * 0.9), metallic=0.0, roughness=0.9, specular=0.2)
                else:  # a translucent-looking silicone valve
                    g = rng.uniform(0.3, 0.7)
                    mat = self._Material(color=(g, g, g * rng.uniform(0.9, 1.1)), metallic=0.0, roughness=0.5)
                objs.append(RenderObject("lumen_floor", q.R, q.t, mat, inst_id=FLOOR_ID0 + i))
        for k, (mi, q) in enumerate(scene.occluders):
            g = rng.uniform(0.1, 0.8)
            mat = self._Material(color=(g, g * rng.uniform(0.85, 1.0), g * rng.uniform(0.75, 1.0)),
                                 metallic=float(rng.uniform(0, 1)), roughness=float(rng.uniform(0.2, 0.8)))
            objs.append(RenderObject(f"occ{mi}", q.R, q.t, mat, inst_id=OCC_ID0 + k))
        return objs

    def _paint_eye(self, bg, scene: Scene, rng, offset: tuple[int, int] = (0, 0)) -> tuple[float, float] | None:
        """Paint the eyeball (or a sclera-like ball) on ``bg``, whose pixel (offset) is the image's
        (0, 0) (a lens canvas's pad); returns the eye's centre in image pixels, or None."""
        cam = self.cfg.camera
        ox, oy = offset
        light = np.asarray(scene.light.direction if scene.light else (0, -0.5, -1), float)
        sprite = self.pool.random_eye(rng)
        if scene.eye is not None:
            e = scene.eye
            uv = cam.project(e.center[None], distort=False)[0]
            d = float(np.linalg.norm(e.center))
            r_px = cam.fx * e.radius / np.sqrt(max(d * d - e.radius**2, 1e-6))
            draw_eye(bg, sprite, rng, (uv[0] + ox, uv[1] + oy), r_px, e.pupil_axis, light)
            return float(uv[0]), float(uv[1])
        if rng.random() < 0.35:  # a sclera-like ball somewhere, trocars on or beside it
            uv = (rng.uniform(0, self.W), rng.uniform(0, self.H))
            r_px = rng.uniform(0.06, 0.35) * self.W
            pupil = np.array([rng.normal(0, 0.4), rng.normal(0, 0.4), -1.0])
            draw_eye(bg, sprite, rng, (uv[0] + ox, uv[1] + oy), r_px, pupil, light)
        return None

    def _shadow_and_composite(self, bg, res, scene: Scene, rng) -> np.ndarray:
        """bg (H,W,3) uint8 -> composite of the rendered objects over it, with contact shadows."""
        alpha8 = np.ascontiguousarray(np.clip(res.alpha * 255.0 + 0.5, 0, 255).astype(np.uint8))
        pts = cv2.findNonZero(alpha8)
        if pts is None:
            return bg
        x, y, w, h = cv2.boundingRect(pts)
        n = len(scene.trocars)
        L = np.asarray(scene.light.direction, float)
        L = L / np.linalg.norm(L)
        z_mean = float(np.mean([q.t[2] for q in scene.trocars])) if n else 150.0
        h_px = self.cfg.camera.fx * self.sampler.p.dims.height / z_mean
        off = -L[:2] / max(abs(L[2]), 0.35) * h_px * rng.uniform(0.25, 0.6)
        sigma = 0.25 * h_px + rng.uniform(0.5, 2.0)
        pad = int(np.ceil(np.abs(off).max() + 3 * sigma)) + 2
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(bg.shape[1], x + w + pad), min(bg.shape[0], y + h + pad)
        out = bg.copy()
        roi = out[y0:y1, x0:x1]
        if n:
            inst = res.inst[y0:y1, x0:x1]
            src = cv2.inRange(inst, 1, n)  # trocar pixels, 0/255
            src = cv2.dilate(src, np.ones((3, 3), np.uint8))
            M = np.float32([[1, 0, off[0]], [0, 1, off[1]]])
            sh = cv2.warpAffine(src, M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
            sh = cv2.GaussianBlur(sh, (0, 0), sigma)
            keep = cv2.addWeighted(sh, -rng.uniform(0.25, 0.6), sh, 0.0, 255.0)  # 255 (1 - k sh)
            roi[:] = cv2.multiply(roi, cv2.merge([keep, keep, keep]), scale=1.0 / 255.0)
        # Premultiplied "over": out = bg (1 - alpha) + rgb, in uint8 SIMD arithmetic.
        inv = cv2.subtract(255, alpha8[y0:y1, x0:x1])
        roi[:] = cv2.add(cv2.multiply(roi, cv2.merge([inv, inv, inv]), scale=1.0 / 255.0), res.rgb[y0:y1, x0:x1])
        return out

    def _blob_occluders(self, img, masks_visib, rng) -> None:
        """Sometimes paint a soft 2-D blob (an out-of-focus finger, swab, debris) over part of a
        trocar; the covered pixels leave its visible mask. In place."""
        for m in masks_visib:
            if rng.random() >= 0.1:
                continue
            pts = cv2.findNonZero(m.view(np.uint8))
            if pts is None:
                continue
            bx, by, bw, bh = cv2.boundingRect(pts)
            size = max(bw, bh)
            cx = bx + bw / 2 + rng.uniform(-0.8, 0.8) * size
            cy = by + bh / 2 + rng.uniform(-0.8, 0.8) * size
            ax = rng.uniform(0.3, 1.2) * size
            ay = ax * rng.uniform(0.3, 1.0)
            pad = int(ax + 8)
            x0, y0 = max(0, int(cx) - pad), max(0, int(cy) - pad)
            x1, y1 = min(img.shape[1], int(cx) + pad + 1), min(img.shape[0], int(cy) + pad + 1)
            if x1 <= x0 or y1 <= y0:
                continue
            a = np.zeros((y1 - y0, x1 - x0), np.float32)
            cv2.ellipse(a, ((cx - x0, cy - y0), (2 * ax, 2 * ay), rng.uniform(0, 180)), 1.0, -1, cv2.LINE_AA)
            a = cv2.GaussianBlur(a, (0, 0), rng.uniform(0.5, 2.0))
            if rng.random() < 0.5:
                col = img[int(rng.integers(img.shape[0])), int(rng.integers(img.shape[1]))].astype(np.float32)
            else:  # glove / skin / swab colours
                col = np.array([[230, 200, 170], [90, 140, 200], [245, 245, 240], [200, 150, 130]][int(rng.integers(4))], np.float32)
            col = col * rng.uniform(0.7, 1.1)
            roi = img[y0:y1, x0:x1].astype(np.float32)
            img[y0:y1, x0:x1] = np.clip(roi * (1 - a[..., None]) + col * a[..., None] + 0.5, 0, 255).astype(np.uint8)
            covered = a > 0.5
            for mm in masks_visib:
                mm[y0:y1, x0:x1] &= ~covered

    def compose(self, index: int) -> Composed:
        from ..render import project_vertices_bbox

        rng = self.rng(index)
        scene = self.sampler.sample(rng)
        bg = self.pool.sample(rng)
        if self.lens_map is None:
            focus = self._paint_eye(bg, scene, rng)
        else:  # the background seen past the pinhole frame: its reflection, with the eye painted
            # over the whole canvas (painted first, a mirrored half-eyeball lined the border)
            left, top, right, bottom = self.pad
            bg = cv2.copyMakeBorder(bg, top, bottom, left, right, cv2.BORDER_REFLECT_101)
            focus = self._paint_eye(bg, scene, rng, (left, top))
        n = len(scene.trocars)
        if n and focus is None:
            focus = tuple(self.cfg.camera.project(scene.trocars[0].t[None], distort=False)[0])
        objects = self._objects(scene, rng)
        masks, masks_visib, boxes = [], [], []
        if objects:
            res = self.renderer.render(self.K_render, objects, *self.render_size, light=scene.lights, background=None,
                                       full_masks=len(objects) > 1)
            img = self._shadow_and_composite(bg, res, scene, rng)
            for i in range(n):
                mv = res.inst == (i + 1)
                if res.full_masks is not None:
                    # The visible part lies inside the silhouette by definition; two GL programs may
                    # rasterise a boundary pixel differently, so enforce it.
                    masks.append(res.full_masks[i] | mv)
                else:
                    masks.append(mv.copy())
                masks_visib.append(mv)
                boxes.append(project_vertices_bbox(self.vertices, self.K, scene.trocars[i].R, scene.trocars[i].t))
            self._blob_occluders(img, masks_visib, rng)
        else:
            img = bg
        if self.lens_map is not None:
            img, masks, masks_visib, boxes, focus = self._through_lens(img, masks, masks_visib, scene, focus)
        tint = SceneSampler.warm_color(rng)
        p = sample_photometric(rng, self.W, self.H, focus, tint)
        img = apply_photometric(img, p, self.noise, rng)
        return Composed(img, scene, masks, masks_visib, boxes, p.jpeg_quality)

    def _through_lens(self, img, masks, masks_visib, scene: Scene, focus):
        """The (padded) pinhole composite as the distorting camera captures it: image and masks
        resampled through the lens, amodal boxes from the vertices projected with the distortion."""
        mx, my = self.lens_map
        cam = self.cfg.camera
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

        def warp(m):
            # the silhouette's edge interpolated between pixel centres, cut at half: nearest-neighbour
            # sampling moved it by up to half a pixel (IoU 0.93-0.98 against a lens ray-cast)
            v = cv2.remap(m.view(np.uint8) * np.uint8(255), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            return v >= 128

        boxes = []
        for q in scene.trocars:
            uv = cam.project(self.vertices @ q.R.T + q.t)
            lo, hi = np.floor(uv.min(axis=0)), np.ceil(uv.max(axis=0))  # as project_vertices_bbox rounds
            boxes.append((int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1])))
        if focus is not None:
            focus = tuple(cam.raw_pixels(np.asarray(focus, float)))
        return img, [warp(m) for m in masks], [warp(m) for m in masks_visib], boxes, focus

    # -- writing -----------------------------------------------------------------------------
    def write(self, index: int) -> ImageRecord:
        c = self.compose(index)
        scene_id, im_id = scene_and_image_id(index, self.cfg.images_per_scene)
        rel = write_image_files(self.split_dir, scene_id, im_id, c.rgb, c.masks, c.masks_visib,
                                ".jpg", c.jpeg_quality)
        rec = ImageRecord(scene_id, im_id, rel, self.W, self.H, self.K.ravel().tolist())
        from ..render import RenderObject, project_vertices_bbox, silhouette_count_all

        for gt_id, q in enumerate(c.scene.trocars):
            rec.gt.append(bop_gt_entry(q.R, q.t, 1))
            n_in = int(np.count_nonzero(c.masks[gt_id]))
            # with a lens, around the pinhole box, each pixel taken through the lens (the
            # distorted box lies tens of pixels from the pinhole silhouette at the border)
            lens = self.lens_map is not None
            box = project_vertices_bbox(self.vertices, self.K, q.R, q.t) if lens else c.bboxes_obj[gt_id]
            n_all = silhouette_count_all(self.renderer, self.K, RenderObject("trocar", q.R, q.t), box, self.W, self.H,
                                         n_in, to_captured=self.cfg.camera.raw_pixels if lens else None)
            info = gt_info_from_masks(c.masks[gt_id], c.masks_visib[gt_id], c.bboxes_obj[gt_id], px_count_all=n_all)
            rec.gt_info.append(info)
            if info["px_count_visib"] > 0:
                bx, by, bw, bh = cv2.boundingRect(c.masks_visib[gt_id].view(np.uint8))
                crop = c.masks_visib[gt_id][by:by + bh, bx:bx + bw]
                ann = coco_annotation_from_mask(crop, "rle", offset=(bx, by), image_size=(self.W, self.H))
                ann.update(gt_id=gt_id, obj_id=1, visib_fract=info["visib_fract"])
                rec.coco_anns.append(ann)
        return rec

    def close(self) -> None:
        self.renderer.release()


# --------------------------------------------------------------------------------------------
# Worker pool
# --------------------------------------------------------------------------------------------
_WORKER: ImageSynthesizer | None = None


def _init_worker(cfg: SynthConfig, user_files, n_workers: int) -> None:
    global _WORKER
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    if n_workers > 1:
        cv2.setNumThreads(1)  # the cores are shared out between workers, not inside an image
    _WORKER = ImageSynthesizer(cfg, user_files)


def _work(index: int) -> ImageRecord:
    return _WORKER.write(index)


@dataclass
class SynthReport:
    """Timing of a run: wall seconds (with the start-up until the first image), and the CPU
    seconds of this process and its workers (a load-independent cost on a shared machine)."""

    count: int
    seconds: float
    startup_seconds: float
    out: Path
    cpu_seconds: float = float("nan")

    @property
    def images_per_s(self) -> float:
        return self.count / self.seconds if self.seconds > 0 else float("inf")

    @property
    def steady_images_per_s(self) -> float:
        t = self.seconds - self.startup_seconds
        return (self.count - 1) / t if self.count > 1 and t > 0 else self.images_per_s

    def summary(self) -> str:
        cpu = f", {1000 * self.cpu_seconds / self.count:.0f} ms CPU per image" if self.count and self.cpu_seconds == self.cpu_seconds else ""
        return (f"{self.count} images in {self.seconds:.1f} s: {self.images_per_s:.1f} images/s "
                f"({self.steady_images_per_s:.1f} images/s after {self.startup_seconds:.1f} s of start-up{cpu})")


def _cpu_seconds() -> float:
    """CPU time of this process plus its finished (joined) children."""
    import resource

    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


def _check_shared_camera(cfg: SynthConfig) -> None:
    """The root camera.json serves every split of a dataset: readers take the image size from it,
    and its distortion for the images whose K matches.  A split made for another image size, or
    with another lens (or none where the others have one), would silently change the existing
    splits' images, so it must go to another --out.  Pinhole cameras that differ only in K are
    fine: every image's scene_camera.json keeps its own K."""
    from ..datasets.bop import _load_root_camera, _scene_dirs

    out = Path(cfg.out)
    if not out.is_dir():
        return
    others = sorted(p.name for p in out.iterdir()
                    if p.is_dir() and p.name not in ("models", cfg.split) and _scene_dirs(p))
    old = _load_root_camera(out) if others else None
    if old is None:
        return
    new = cfg.camera
    n = max(old.dist.size, new.dist.size)
    d_old, d_new = (np.pad(np.ravel(c.dist), (0, n - c.dist.size)) for c in (old, new))
    lens_differs = not np.allclose(d_old, d_new) or (
        (old.has_distortion or new.has_distortion) and not np.allclose(old.K, new.K))
    if old.size == new.size and not lens_differs:
        return

    def name(c):
        return f"{c.width}x{c.height}, fx {c.fx:g}, " + (f"dist {np.round(c.dist, 4).tolist()}" if c.has_distortion else "no distortion")

    raise TrocarposeError(
        f"{out / 'camera.json'}: the split(s) {', '.join(others)} were made for another camera ({name(old)}) than "
        f"this one ({name(new)}) and share camera.json with it; write this split to another --out")


def _prepare_output(cfg: SynthConfig, overwrite: bool) -> None:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise TrocarposeError(f"{out}: exists and is not a folder")
    split_dir = out / cfg.split
    _check_shared_camera(cfg)
    if split_dir.exists() and any(split_dir.iterdir()):
        marker = split_dir / MARKER_FILE
        if not (overwrite or marker.is_file()):
            raise TrocarposeError(
                f"{split_dir}: already holds files not made by trocarpose synth; "
                "choose another --out/--split or pass --overwrite to replace them")
        if marker.is_file():
            load_json(marker, "synth.json")  # a corrupt marker is reported, not trusted silently
        shutil.rmtree(split_dir)
    split_dir.mkdir(parents=True, exist_ok=True)


def generate(cfg: SynthConfig, progress: bool = True, overwrite: bool = False) -> SynthReport:
    """Write the dataset described by ``cfg``; returns timing figures."""
    from tqdm import tqdm

    from ..trocar import write_bop_models
    from ..geometry.symmetry import ABOUT_Z
    from ..trocar.cad import HubExtent, frame_note, not_round_note, symmetry_of_mesh

    cfg.validate()
    user_files = load_user_backgrounds(cfg.backgrounds) if cfg.backgrounds is not None else None
    mesh = trocar_mesh(cfg)
    _prepare_output(cfg, overwrite)
    out = Path(cfg.out)
    symmetry = ABOUT_Z if cfg.cad is None else symmetry_of_mesh(mesh)  # a --cad model need not be the hub's
    if cfg.cad is not None:
        note = frame_note(mesh, str(cfg.cad))
        if note:
            tell(f"synth: {note}")
        if cfg.tool_fraction > 0 and not tools_fit(HubExtent.of_mesh(mesh)):
            tell(f"synth: {cfg.cad} has no channel along its z-axis wide enough for the {TOOL_DIAMETER:g} mm "
                 "instrument: no instruments through it (--tool-fraction is ignored)")
    if not symmetry.continuous_z:
        tell("synth: the CAD model is not rotationally symmetric about z: models_info.json lists no continuous "
             "symmetry (train its pose network with --codebook so3)" + not_round_note(mesh))
    if symmetry.discrete:
        tell(f"synth: the CAD model looks the same in {len(symmetry.rotations)} poses: models_info.json lists "
             f"{len(symmetry.rotations) - 1} symmetries_discrete (training and eval count each as right)")
    write_bop_models(out / "models", mesh, obj_id=1, symmetric=symmetry)
    write_camera_json(out, cfg.camera)
    writer = BopWriter(out, cfg.split, camera=None, images_per_scene=cfg.images_per_scene)
    t0 = time.perf_counter()
    cpu0 = _cpu_seconds()
    startup = 0.0
    pool = None
    workers = min(cfg.workers, max(1, cfg.count))
    done = 0
    try:
        if cfg.count == 0:
            it = iter(())
        elif workers == 1:
            synth = ImageSynthesizer(cfg, user_files)
            it = (synth.write(i) for i in range(cfg.count))
        else:
            import signal
            import threading

            # Spawned workers inherit an ignored SIGINT from the start (a Ctrl-C while they import
            # would otherwise print a traceback from each); the main process restores its own.
            main_thread = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
            try:
                pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(cfg, user_files, workers))
            finally:
                if main_thread:
                    signal.signal(signal.SIGINT, previous)
            it = pool.imap(_work, range(cfg.count), chunksize=1)
        bar = tqdm(it, total=cfg.count, file=sys.stderr, unit="img", desc="synth", disable=not progress,
                   dynamic_ncols=True)
        for rec in bar:
            if done == 0:
                startup = time.perf_counter() - t0
            done += 1
            writer.add_record(rec)
            if rec.im_id == cfg.images_per_scene - 1:
                writer.write_scene(rec.scene_id)
        bar.close()
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        writer.remove_unrecorded()  # an image in flight when Ctrl-C came has no labels: not kept
        writer.close(coco=True)  # what was made stays usable, even after an interruption
        save_json(out / cfg.split / MARKER_FILE, dict(cfg.provenance(), count=done))
    seconds = time.perf_counter() - t0
    return SynthReport(done, seconds, startup, out, _cpu_seconds() - cpu0)


from .workers import default_workers  # noqa: E402  (light: synth.cli reads it for --help)


__all__ = ["SynthConfig", "ImageSynthesizer", "generate", "SynthReport", "default_workers"]
