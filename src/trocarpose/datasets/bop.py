"""BOP datasets: write them (synthetic data, annotated real images) and read any of them.

Layout (Hodaň et al., "BOP: Benchmark for 6D Object Pose Estimation", ECCV 2018, and the BOP
toolkit's ``docs/bop_datasets_format.md``)::

    DIR/camera.json                    intrinsics (BOP keys fx, fy, cx, cy, width, height,
                                       depth_scale, plus trocarpose's plain K/dist/width/height)
    DIR/models/models_info.json, obj_000001.ply
    DIR/<split>/<scene_id:06d>/scene_camera.json   {im_id: {cam_K: 9-list, depth_scale}}
                               scene_gt.json       {im_id: [{cam_R_m2c: 9-list row-major,
                                                             cam_t_m2c: [mm], obj_id}]}
                               scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, px_count_all,
                                                             px_count_valid, px_count_visib,
                                                             visib_fract}]}
                               rgb/{im_id:06d}.jpg|.png   (or gray/)
                               mask/{im_id:06d}_{gt_id:06d}.png        full silhouette
                               mask_visib/{im_id:06d}_{gt_id:06d}.png  visible part

Poses map model points to the camera: x_cam = R_m2c @ x_model + t_m2c, in millimetres.
Boxes are (x, y, w, h) in the BOP toolkit's ``calc_2d_bbox`` convention: (x, y) = the smallest
pixel coordinates, w = x_max - x_min, h = y_max - y_min; [-1, -1, -1, -1] when nothing is visible.
What is measured differs for ``bbox_obj``: the datasets trocarpose writes take the projected model
vertices, rounded outwards to whole pixels (``render.project_vertices_bbox``), where the BOP
toolkit's ``calc_gt_info.py`` takes the pixels of the rendered full silhouette.  Ours is 1-3 px
wider and taller (about 15 % on a 17-20 px trocar); the detector was trained on ours.  ``bbox_visib``
comes from the visible mask's pixels, as in BOP.
A scene holds at most 1000 images, as in the BOP releases.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from ..camera import Camera, camera_to_dict, load_camera
from ..errors import TrocarposeError, is_finite_number
from ..io.images import opencv_path, read_image_file, read_image_or_raise
from .jsonio import load_json, save_json

IMAGES_PER_SCENE = 1000
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
PNG_MASK_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # masks are mostly zeros: fast and still small
if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # skipping the per-row filter choice makes mask PNGs 4x faster
    PNG_MASK_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


# --------------------------------------------------------------------------------------------
# Boxes and visibility
# --------------------------------------------------------------------------------------------
def calc_2d_bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """Box (x, y, w, h) [px] of 2-D points, BOP toolkit ``misc.calc_2d_bbox`` (w = x_max - x_min)."""
    xs, ys = np.asarray(xs), np.asarray(ys)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(np.floor(xs.min())), int(np.floor(ys.min()))
    x1, y1 = int(np.floor(xs.max())), int(np.floor(ys.max()))
    return [x0, y0, x1 - x0, y1 - y0]


def mask_bbox(mask: np.ndarray) -> list[int]:
    """BOP box (x, y, w, h) of a boolean mask (H,W); [-1]*4 when empty."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if not m.any():
        return [-1, -1, -1, -1]
    x, y, w, h = cv2.boundingRect(m)  # cv2 counts pixels (w = x_max - x_min + 1)
    return [int(x), int(y), int(w) - 1, int(h) - 1]


def gt_info_from_masks(mask: np.ndarray, mask_visib: np.ndarray, bbox_obj: Sequence[int],
                       px_count_all: int | None = None) -> dict:
    """The scene_gt_info.json record of one instance.

    mask: (H,W) bool full silhouette inside the image (ignoring occlusion); mask_visib: (H,W) bool
    visible part; bbox_obj: BOP box of the model's projected vertices (not clipped to the image);
    px_count_all: pixels of the whole silhouette, the part beyond the image border included (as
    BOP's calc_gt_info.py counts it on an enlarged canvas; see
    trocarpose.render.silhouette_count_all), defaults to mask's count.  Without depth images every
    silhouette pixel inside the image is valid (px_count_valid = mask's count), as in BOP's PBR
    data.  visib_fract = px_count_visib / px_count_all (0 when the object is entirely outside).
    """
    n_in = int(cv2.countNonZero(np.ascontiguousarray(mask, dtype=np.uint8)))
    n_all = n_in if px_count_all is None else max(int(px_count_all), n_in)
    n_vis = int(cv2.countNonZero(np.ascontiguousarray(mask_visib, dtype=np.uint8)))
    return {
        "bbox_obj": [int(v) for v in bbox_obj],
        "bbox_visib": mask_bbox(mask_visib),
        "px_count_all": n_all,
        "px_count_valid": n_in,
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
    }


# What a dataset root holds beside its splits (synth's and annotate's): a split of that name would
# be written over one of them
ROOT_FILES = ("models", "camera.json", "annotation_report.json", "qa")


def check_split_name(split: str) -> str:
    """A BOP split name is one folder below the dataset root: refuse anything that would write
    elsewhere (``../x``, ``a/b``) or over the models folder."""
    if not split or "/" in split or "\\" in split or split in (".", "..") + ROOT_FILES:
        raise TrocarposeError(f"--split: '{split}' is not a valid split name (one folder name, e.g. train"
                              + (f"; {split} is one of the dataset's own files" if split in ROOT_FILES else "") + ")")
    return split


def scene_and_image_id(index: int, images_per_scene: int = IMAGES_PER_SCENE) -> tuple[int, int]:
    """(scene_id, im_id) of the index-th image of a split: 1000 images per scene, as BOP."""
    return index // images_per_scene, index % images_per_scene


def rgb_name(im_id: int, ext: str = ".jpg") -> str:
    return f"{im_id:06d}{ext}"


def mask_name(im_id: int, gt_id: int) -> str:
    return f"{im_id:06d}_{gt_id:06d}.png"


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
@dataclass
class ImageRecord:
    """Everything the scene JSON files and coco.json need about one written image.

    Produced where the image is written (possibly in a worker process) and gathered by
    :class:`BopWriter`; plain python types only, so it pickles cheaply.
    gt: scene_gt.json entries; gt_info: scene_gt_info.json entries (same order);
    coco_anns: per-instance COCO fields (bbox, area, segmentation, gt_id) of the visible ones.
    """

    scene_id: int
    im_id: int
    rgb_file: str  # relative to the split folder, e.g. "000000/rgb/000000.jpg"
    width: int
    height: int
    cam_K: list
    gt: list = field(default_factory=list)
    gt_info: list = field(default_factory=list)
    coco_anns: list = field(default_factory=list)
    depth_scale: float = 1.0


def bop_gt_entry(R: np.ndarray, t: np.ndarray, obj_id: int = 1) -> dict:
    """A scene_gt.json entry: cam_R_m2c (9, row-major), cam_t_m2c (3, mm), obj_id."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    t = np.asarray(t, dtype=float).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise TrocarposeError(f"pose of object {obj_id} contains NaN or inf")
    return {"cam_R_m2c": R.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": int(obj_id)}


def write_image_files(split_dir: str | os.PathLike, scene_id: int, im_id: int, rgb: np.ndarray,
                      masks: Sequence[np.ndarray], masks_visib: Sequence[np.ndarray],
                      rgb_ext: str = ".jpg", jpeg_quality: int = 90, bgr: bool = False) -> str:
    """Write rgb/{im_id}.jpg|png, mask/ and mask_visib/ PNGs (0/255) of one image; return the
    rgb path relative to ``split_dir``.

    rgb: (H,W,3) uint8 in RGB order (BGR if ``bgr``); masks, masks_visib: per instance (H,W) bool.
    """
    scene_dir = Path(split_dir) / f"{scene_id:06d}"
    for sub in ("rgb", "mask", "mask_visib"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    img = rgb if bgr else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    name = rgb_name(im_id, rgb_ext)
    if rgb_ext.lower() in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    _imwrite(scene_dir / "rgb" / name, img, params)
    for gt_id, (m, mv) in enumerate(zip(masks, masks_visib)):
        _imwrite(scene_dir / "mask" / mask_name(im_id, gt_id), _mask_u8(m), PNG_MASK_PARAMS)
        _imwrite(scene_dir / "mask_visib" / mask_name(im_id, gt_id), _mask_u8(mv), PNG_MASK_PARAMS)
    return f"{scene_id:06d}/rgb/{name}"


def _mask_u8(m: np.ndarray) -> np.ndarray:
    m = np.ascontiguousarray(m)
    if m.dtype == bool:
        return m.view(np.uint8) * np.uint8(255)
    return cv2.compare(m.astype(np.float32) if m.dtype not in (np.uint8, np.int32, np.float32) else m, 0, cv2.CMP_GT)


def _imwrite(path: Path, img: np.ndarray, params: list) -> None:
    if not cv2.imwrite(opencv_path(path), img, params):
        raise TrocarposeError(f"{path}: could not write image")


def bop_camera_dict(camera: Camera) -> dict:
    """camera.json content readable by both the BOP toolkit (fx, fy, cx, cy, width, height,
    depth_scale) and :func:`trocarpose.camera.load_camera` (K, dist, width, height)."""
    d = camera_to_dict(camera)
    d.update(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, depth_scale=1.0)
    return d


def write_camera_json(root: str | os.PathLike, camera: Camera) -> Path:
    path = Path(root) / "camera.json"
    save_json(path, bop_camera_dict(camera))
    return path


class BopWriter:
    """Gathers :class:`ImageRecord` s and writes each scene's JSON files.

    Images may be written anywhere and in any order (e.g. by worker processes with
    :func:`write_image_files`); the JSON output only depends on the records, so it is identical
    whatever the order they arrive in.  Use :meth:`add_image` for simple sequential writing.
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", camera: Camera | None = None,
                 images_per_scene: int = IMAGES_PER_SCENE, rgb_ext: str = ".jpg", jpeg_quality: int = 90):
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        self.images_per_scene = int(images_per_scene)
        self.rgb_ext = rgb_ext
        self.jpeg_quality = jpeg_quality
        self.records: dict[int, dict[int, ImageRecord]] = {}
        self._next_index = 0
        self.split_dir.mkdir(parents=True, exist_ok=True)
        if camera is not None:
            write_camera_json(self.root, camera)

    def add_record(self, rec: ImageRecord) -> None:
        self.records.setdefault(rec.scene_id, {})[rec.im_id] = rec

    def add_image(self, rgb: np.ndarray, K: np.ndarray, instances: Sequence[dict], bgr: bool = False) -> ImageRecord:
        """Write one image with its instances and remember its record.

        instances: dicts with obj_id, R (3,3), t (3,) [mm], mask (H,W) bool, mask_visib (H,W)
        bool and optionally bbox_obj (BOP box of the projected model; defaults to the mask's box,
        which is only right for an untruncated object) and px_count_all (the whole silhouette's
        pixels, the part beyond the image border included; defaults to the mask's count, again
        only right for an untruncated object: see trocarpose.render.silhouette_count_all).
        """
        from .coco import coco_annotation_from_mask

        scene_id, im_id = scene_and_image_id(self._next_index, self.images_per_scene)
        self._next_index += 1
        h, w = rgb.shape[:2]
        masks = [np.asarray(i["mask"], bool) for i in instances]
        masks_visib = [np.asarray(i["mask_visib"], bool) for i in instances]
        rel = write_image_files(self.split_dir, scene_id, im_id, rgb, masks, masks_visib,
                                self.rgb_ext, self.jpeg_quality, bgr=bgr)
        rec = ImageRecord(scene_id, im_id, rel, w, h, np.asarray(K, float).ravel().tolist())
        for gt_id, inst in enumerate(instances):
            rec.gt.append(bop_gt_entry(inst["R"], inst["t"], inst.get("obj_id", 1)))
            box = inst.get("bbox_obj")
            info = gt_info_from_masks(masks[gt_id], masks_visib[gt_id], box if box is not None else mask_bbox(masks[gt_id]),
                                      px_count_all=inst.get("px_count_all"))
            rec.gt_info.append(info)
            if info["px_count_visib"] > 0:
                ann = coco_annotation_from_mask(masks_visib[gt_id])
                ann.update(gt_id=gt_id, obj_id=int(inst.get("obj_id", 1)), visib_fract=info["visib_fract"])
                rec.coco_anns.append(ann)
        self.add_record(rec)
        return rec

    def write_scene(self, scene_id: int) -> None:
        recs = self.records.get(scene_id, {})
        scene_dir = self.split_dir / f"{scene_id:06d}"
        cam = {r.im_id: {"cam_K": r.cam_K, "depth_scale": r.depth_scale} for r in recs.values()}
        save_json(scene_dir / "scene_camera.json", cam)
        save_json(scene_dir / "scene_gt.json", {r.im_id: r.gt for r in recs.values()})
        save_json(scene_dir / "scene_gt_info.json", {r.im_id: r.gt_info for r in recs.values()})

    def all_records(self) -> list[ImageRecord]:
        return [self.records[s][i] for s in sorted(self.records) for i in sorted(self.records[s])]

    def remove_unrecorded(self) -> int:
        """Delete image and mask files in the split that no record lists (an image written when
        Ctrl-C stopped the run before its record came, or a half-written one); returns how many.
        Keeps the rule that every image in rgb/ has its labels."""
        n = 0
        for scene_dir in sorted(p for p in self.split_dir.glob("[0-9]" * 6) if p.is_dir()):
            ids = self.records.get(int(scene_dir.name), {})
            for sub in ("rgb", "mask", "mask_visib"):
                for f in (scene_dir / sub).glob("*"):
                    stem = f.name[:6]
                    if f.is_file() and not (stem.isdigit() and int(stem) in ids):
                        f.unlink()
                        n += 1
        return n

    def close(self, coco: bool = True) -> None:
        """Write every scene's JSON files and (by default) ``<split>/coco.json``."""
        for scene_id in sorted(self.records):
            self.write_scene(scene_id)
        if coco:
            from .coco import coco_from_records

            save_json(self.split_dir / "coco.json", coco_from_records(self.all_records()))

    def __enter__(self) -> "BopWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
@dataclass
class BopInstance:
    """One annotated object in an image.

    R: (3,3) R_m2c; t: (3,) t_m2c [mm]; bbox_obj, bbox_visib: (4,) BOP boxes or None when the
    dataset has no scene_gt_info.json; visib_fract in [0,1] or None; mask paths None when absent.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    bbox_obj: np.ndarray | None = None
    bbox_visib: np.ndarray | None = None
    visib_fract: float | None = None
    mask_path: Path | None = None
    mask_visib_path: Path | None = None
    px_count_visib: int | None = None
    gt_id: int = 0  # index in scene_gt.json (mask file numbering), kept when instances are filtered

    @property
    def axis(self) -> np.ndarray:
        """Symmetry axis (model z) in the camera frame, (3,)."""
        return self.R[:, 2].copy()


@dataclass
class BopSample:
    """One image of a BOP dataset with its camera and instances; pixels are loaded on demand.

    K: (3,3) intrinsics [px] for this image; dist: distortion of the images (zeros for BOP data,
    which is undistorted); width, height: image size [px].
    """

    scene_id: int
    im_id: int
    rgb_path: Path
    K: np.ndarray
    width: int
    height: int
    instances: list[BopInstance]
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    depth_path: Path | None = None
    depth_scale: float = 1.0

    @property
    def camera(self) -> Camera:
        return Camera(K=self.K, width=self.width, height=self.height, dist=self.dist)

    def load_rgb(self, bgr: bool = False) -> np.ndarray:
        """The image as (H,W,3) uint8, RGB order (BGR with ``bgr=True``); grey images are expanded,
        16-bit ones scaled by their bit depth as ``predict`` does (:func:`~trocarpose.io.frames.read_bgr8`)."""
        from ..io.frames import read_bgr8

        img = read_bgr8(self.rgb_path)
        if (img.shape[1], img.shape[0]) != (self.width, self.height):
            raise TrocarposeError(
                f"{self.rgb_path}: image is {img.shape[1]}x{img.shape[0]} but the camera is {self.width}x{self.height}"
            )
        return img if bgr else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def load_mask(self, i: int, visible: bool = True) -> np.ndarray:
        """Instance i's visible (default) or full mask as (H,W) bool."""
        if not 0 <= i < len(self.instances):
            raise TrocarposeError(f"{self.rgb_path}: no instance {i} (the image has {len(self.instances)})")
        inst = self.instances[i]
        path = inst.mask_visib_path if visible else inst.mask_path
        if path is None:
            kind = "mask_visib" if visible else "mask"
            raise TrocarposeError(
                f"{self.rgb_path.parent.parent / kind / mask_name(self.im_id, inst.gt_id)}: mask not in the dataset"
            )
        m = read_image_or_raise(path, "mask", cv2.IMREAD_GRAYSCALE)
        if (m.shape[1], m.shape[0]) != (self.width, self.height):
            raise TrocarposeError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, image is {self.width}x{self.height}")
        return m > 0

    def load_masks(self, visible: bool = True) -> list[np.ndarray]:
        return [self.load_mask(i, visible) for i in range(len(self.instances))]

    def load_depth(self) -> np.ndarray:
        """Depth (H,W) float32 [mm] (0 = no measurement)."""
        if self.depth_path is None:
            raise TrocarposeError(f"{self.rgb_path}: no depth image in the dataset")
        d = read_image_or_raise(self.depth_path, "depth image", cv2.IMREAD_UNCHANGED)
        return d.astype(np.float32) * np.float32(self.depth_scale)


class BopDataset(Sequence[BopSample]):
    """The samples of one split (a list: ``len``, indexing, slicing, iteration) plus the
    dataset's camera, model files and models_info."""

    def __init__(self, root: Path, split_dir: Path, samples: list[BopSample], camera: Camera | None,
                 models_info: dict[int, dict]):
        self.root = root
        self.split_dir = split_dir
        self.split = split_dir.name
        self.samples = samples
        self.camera = camera
        self.models_info = models_info
        self.models_info_path: Path | None = _models_info_path(root)
        self.unlisted_images: list[Path] = []

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.samples[i]
        return self.samples[i]

    def __iter__(self) -> Iterator[BopSample]:
        return iter(self.samples)

    def __repr__(self) -> str:
        n = sum(len(s.instances) for s in self.samples)
        return f"BopDataset({self.split_dir}, {len(self)} images, {n} instances)"

    @property
    def scene_ids(self) -> list[int]:
        return sorted({s.scene_id for s in self.samples})

    @property
    def obj_ids(self) -> list[int]:
        """The objects the samples' instances are of."""
        return sorted({i.obj_id for s in self.samples for i in s.instances})

    def symmetry(self, obj_id: int = 1):
        """obj_id's symmetry as models_info.json states it (a :class:`trocarpose.geometry.symmetry.
        Symmetry`), or None where the dataset has no models_info entry for it (nothing stated)."""
        if obj_id not in self.models_info:
            return None
        return _entry_symmetry(self.models_info[obj_id], self.models_info_path, obj_id)

    def model_path(self, obj_id: int = 1) -> Path:
        for folder in ("models", "models_eval", "models_cad"):
            p = self.root / folder / f"obj_{obj_id:06d}.ply"
            if p.is_file():
                return p
        raise TrocarposeError(f"{self.root / 'models' / f'obj_{obj_id:06d}.ply'}: model file not found")


def dataset_fingerprint(root: str | os.PathLike, split: str | None = None, mtimes: bool = True) -> str:
    """A short digest of a BOP dataset (or of one split): its label files' bytes, and the name,
    size and modification time of each image and mask.  What a cache of crops cut from it is
    keyed on: a dataset regenerated or extended in place (same path), one whose masks were
    added or removed (which decides which instances get a crop), or one whose images alone were
    replaced (synth with the same seed and other --backgrounds writes the same labels) must not
    reuse the crops of the old one.  ``mtimes=False``: names and sizes only, the same for a copy,
    and the cameras (scene_camera.json) as well (what ``compare`` asks: the same data, wherever it
    lies; an image changed in place at the same size is not seen)."""
    import hashlib

    base = Path(root)
    if split and (base / split).is_dir():  # (a scene or split folder given as root has no split below it)
        base = base / split
    h = hashlib.sha1()
    # os.walk, following links: a scene folder may be a symlink, which Path.rglob does not enter
    for top, _, files in sorted(os.walk(base, followlinks=True)):
        rel = Path(top).relative_to(base).as_posix()
        folder = Path(top).name
        for name in sorted(files):
            labels = name.startswith("scene_gt") or (not mtimes and name.startswith("scene_camera"))
            if labels and name.endswith(".json"):  # (compare: the cameras too, a 10 % focal change is other data)
                h.update(f"{rel}/{name}".encode())
                h.update((Path(top) / name).read_bytes())
            elif folder in ("rgb", "gray", "mask", "mask_visib"):
                try:
                    st = os.stat(Path(top) / name)
                except FileNotFoundError:  # a broken link: what reads it says so, not the fingerprint
                    h.update(f"|{rel}/{name}:missing".encode())
                    continue
                h.update(f"|{rel}/{name}:{st.st_size}{f':{st.st_mtime_ns}' if mtimes else ''}".encode())
    return h.hexdigest()[:12]


def _data_folder(root, split: str | None) -> Path:
    base = Path(root)
    return (base / split if split and (base / split).is_dir() else base).resolve()


def folders_overlap(a_roots, a_split: str | None, b_roots, b_split: str | None) -> bool:
    """Whether a folder of the datasets ``a_roots`` (their ``a_split``) is, holds or lies in one of
    ``b_roots``'s: only then can the two share images (a cheap test before comparing them)."""
    fa = [_data_folder(r, a_split) for r in a_roots]
    fb = [_data_folder(r, b_split) for r in b_roots]
    return any(x == y or x in y.parents or y in x.parents for x in fa for y in fb)


def shared_images(a_roots, a_split: str | None, b_roots, b_split: str | None) -> list[Path]:
    """The images (resolved paths) of the datasets ``b_roots`` that are also in ``a_roots``'s: a
    validation set must share none with the training set."""
    if not folders_overlap(a_roots, a_split, b_roots, b_split):
        return []
    a = {s.rgb_path.resolve() for r in a_roots for s in load_bop(r, a_split)}
    return [p for r in b_roots for s in load_bop(r, b_split) if (p := s.rgb_path.resolve()) in a]


def annotation_reports(base: Path) -> dict[str, dict]:
    """Every split's ``trocarpose annotate`` report in ``base``/annotation_report.json: the last
    run's at its top level, the other splits' under ``"other_splits"``; a report from before
    reports named their split belongs to the root's split only if it has just one (else to none).
    An unreadable or missing report: none."""
    try:
        d = json.loads((Path(base) / "annotation_report.json").read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(d, dict):
        return {}
    d = dict(d)
    if "split" not in d:
        splits = [q.name for q in Path(base).iterdir() if q.is_dir() and _scene_dirs(q)]
        if len(splits) != 1:
            return {}
        d["split"] = splits[0]
    if not isinstance(d["split"], str):
        return {}
    others = d.pop("other_splits", None)
    out = {k: v for k, v in others.items() if isinstance(v, dict)} if isinstance(others, dict) else {}
    out[d["split"]] = d
    return out


def _annotated_sources(root, split: str | None) -> dict[Path, str]:
    """The photos (resolved paths) that ``trocarpose annotate`` made a dataset's images from, each
    with the dataset (root and split) that holds it, as a message names it; none for other datasets."""
    try:
        base, split_dir, _ = _find_split(Path(root), split)
    except TrocarposeError:
        return {}
    report = annotation_reports(base).get(split_dir.name)
    if report is None:
        return {}
    out = {}
    for s in report.get("sessions", []):
        # only where the report says where the photos were (an older one has the folder as typed,
        # relative to a working folder no longer known: two captures typed alike are not the same)
        folder = s.get("images_dir_resolved") if isinstance(s, dict) else None
        if not isinstance(folder, str) or not Path(folder).is_absolute():
            continue
        folder = Path(folder)
        for im in s.get("images", []):
            if isinstance(im, dict) and im.get("ok", True) and isinstance(im.get("image"), str):
                out[(folder / im["image"]).resolve()] = f"split {split_dir.name} of {base}"
    return out


def _synth_settings(root, split: str | None) -> tuple[Path, dict] | None:
    """(split folder, ``synth.json`` without its count and split) of a set ``trocarpose synth``
    made: two sets with the same settings hold the same scenes (each image is drawn from the seed
    and its index alone)."""
    try:
        folder = _find_split(Path(root), split)[1]
        d = json.loads((folder / "synth.json").read_text())
    except (TrocarposeError, OSError, ValueError):
        return None
    if not isinstance(d, dict) or "seed" not in d:
        return None
    return folder, {k: v for k, v in d.items() if k not in ("count", "split")}


def _file_size(path: Path) -> int | None:
    try:
        return path.stat().st_size
    except OSError:
        return None


def _file_digest(path: Path) -> str | None:
    """SHA-1 of a file's bytes, or None when it cannot be read (a capture moved since)."""
    import hashlib

    try:
        return hashlib.sha1(path.read_bytes()).hexdigest()
    except OSError:
        return None


def same_origin(a_roots, a_split: str | None, b_roots, b_split: str | None) -> str | None:
    """Why the datasets ``b_roots`` (a validation set) hold the same pictures as ``a_roots`` (the
    training data) in other files, or None: annotated from the same photos (a re-annotation with
    another camera file, a copied folder), or rendered by ``synth`` with the same seed and
    settings.  :func:`shared_images` catches the same files; this, their copies."""
    src = {}
    for r in a_roots:
        src.update(_annotated_sources(r, a_split))
    if src:
        val = {}
        for r in b_roots:
            val.update(_annotated_sources(r, b_split))
        for photo, where in val.items():
            if photo in src:
                return (f"{where} was annotated from the photos {src[photo]} was (e.g. {photo}; their "
                        "annotation_report.json): validate on photos of another capture")
        # copies of the photos (cp -r of the capture folder): the same bytes under another name;
        # only files of a size some validation photo has are read (none at all without one)
        sizes = {n for p in val if (n := _file_size(p)) is not None}
        digests = {}
        for photo, where in src.items():
            if _file_size(photo) in sizes and (h := _file_digest(photo)) is not None:
                digests[h] = (photo, where)
        for photo, where in (val.items() if digests else ()):
            if (h := _file_digest(photo)) is not None and h in digests:
                return (f"{where} was annotated from copies of the photos {digests[h][1]} was (e.g. {photo} "
                        f"is {digests[h][0]} byte for byte): validate on photos of another capture")
    made = [m for r in a_roots if (m := _synth_settings(r, a_split))]
    for r in b_roots:
        m = _synth_settings(r, b_split) if made else None
        if m is None:
            continue
        for folder, settings in made:
            if settings == m[1]:
                return (f"{m[0]} was rendered by synth with the same seed ({settings['seed']}) and settings "
                        f"as {folder}, so it holds the same scenes: make it with another --seed")
    return None


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and ((p / "scene_gt.json").is_file() or (p / "scene_camera.json").is_file())


def _by_image_id(d: dict, path: Path) -> dict[int, object]:
    """A scene file's mapping re-keyed by integer image id; a key that is not an integer, or two
    keys for one id ("3" and "003"), raise TrocarposeError naming the file."""
    out: dict[int, object] = {}
    for k, v in d.items():
        try:
            i = int(str(k).strip())
        except ValueError:
            raise TrocarposeError(f"{path}: image id {k!r} is not an integer") from None
        if i in out:
            raise TrocarposeError(f"{path}: image {i} appears under two keys")
        out[i] = v
    return out


def _scene_dirs(split_dir: Path) -> list[Path]:
    return sorted(p for p in split_dir.iterdir() if p.name.isdigit() and _is_scene_dir(p))


def _find_split(root: Path, split: str | None) -> tuple[Path, Path, list[Path]]:
    """(dataset root, split dir, scene dirs) for a dataset root, a split dir or a scene dir."""
    if not root.exists():
        raise TrocarposeError(f"{root}: dataset folder not found")
    if not root.is_dir():
        raise TrocarposeError(f"{root}: not a folder")
    if _is_scene_dir(root):
        return root.parent.parent, root.parent, [root]
    if split is not None:
        if not split or "/" in split or "\\" in split or split in (".", ".."):
            # a path here would evaluate another dataset while every report names this one
            raise TrocarposeError(f"split {split!r}: a split is a folder name inside {root} (e.g. test), not a path")
        split_dir = root / split
        if not split_dir.is_dir():
            found = [p.name for p in sorted(root.iterdir()) if p.is_dir() and _scene_dirs(p)]
            hint = ""
            from ..io.frames import IMAGE_SUFFIXES

            if not found and _scene_dirs(root):  # given DATASET/test instead of DATASET
                hint = f"; {root} is itself a split: give its parent folder {root.parent} and --split {root.name}"
            elif not found and any(q.suffix.lower() in IMAGE_SUFFIXES for q in root.iterdir()):
                hint = (f"; {root} holds plain images, not a BOP dataset (SPLIT/000000/scene_gt.json ...): "
                        "use `trocarpose predict` for images without ground truth")
            raise TrocarposeError(f"{split_dir}: split not found (splits here: {', '.join(found) or 'none'}){hint}")
        scenes = _scene_dirs(split_dir)
        if not scenes:
            raise TrocarposeError(f"{split_dir}: no BOP scenes (000000/scene_gt.json ...) in this split")
        return root, split_dir, scenes
    scenes = _scene_dirs(root)
    if scenes:  # root is a split folder
        return root.parent, root, scenes
    splits = [p for p in sorted(root.iterdir()) if p.is_dir() and _scene_dirs(p)]
    if not splits:
        raise TrocarposeError(f"{root}: not a BOP dataset (no <split>/000000/scene_gt.json found)")
    if len(splits) > 1:
        raise TrocarposeError(f"{root}: several splits ({', '.join(p.name for p in splits)}); choose one with split=")
    return root, splits[0], _scene_dirs(splits[0])


def _load_root_camera(root: Path) -> Camera | None:
    for name in ("camera.json", "camera_calibration.json"):
        p = root / name
        if p.is_file():
            return load_camera(p)  # ours, the BOP toolkit's (fx, fy, cx, cy) or the Colibri5 release's
    return None


def _models_info_path(root: Path) -> Path | None:
    for folder in ("models", "models_eval"):
        p = root / folder / "models_info.json"
        if p.is_file():
            return p
    return None


def stated_symmetry(root: str | os.PathLike, split: str | None = None, obj_id: int | None = None):
    """The symmetry models_info.json states for the dataset's object (a :class:`trocarpose.geometry.
    symmetry.Symmetry`), or None where it has no models_info.json (nothing stated) or, with
    ``obj_id``, no entry of that object.  A pose network learns one object: without ``obj_id``,
    entries of several objects with different symmetries are an error."""
    from ..geometry.symmetry import same_symmetry

    base, _, _ = _find_split(Path(root), split)
    p = _models_info_path(base)
    info = _load_models_info(base)
    if p is None or not info:
        return None
    if obj_id is not None:
        return _entry_symmetry(info[obj_id], p, obj_id) if obj_id in info else None
    syms = {k: _entry_symmetry(v, p, k) for k, v in sorted(info.items())}
    first = next(iter(syms.values()))
    other = [k for k, v in syms.items() if not same_symmetry(v, first)]
    if other:
        raise TrocarposeError(f"{p}: objects {min(syms)} and {other[0]} have different symmetries; a pose network "
                              "learns one object (give a dataset of one)")
    return first


def _entry_symmetry(entry: dict, path: Path | None, obj_id: int):
    """The symmetry of one models_info.json entry, errors naming the file and the object."""
    from ..geometry.symmetry import symmetry_from_info

    return symmetry_from_info(entry, f"{path or 'models/models_info.json'}: object {obj_id}")


def _load_models_info(root: Path) -> dict[int, dict]:
    p = _models_info_path(root)
    if p is None:
        return {}
    d = load_json(p, "models_info.json")
    try:
        return {int(k): v for k, v in d.items()}
    except (AttributeError, ValueError):
        raise TrocarposeError(f"{p}: expected {{obj_id: {{diameter, ...}}}}") from None


def _floats(value, n: int, what: str, path: Path, im_id) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.size != n or not np.all(np.isfinite(arr)):
        need = "a finite number" if n == 1 else f"{n} finite numbers"
        raise TrocarposeError(f"{path}: image {im_id}: '{what}' must be {need}")
    return arr


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) [px] of an image file from its header (stored size: EXIF orientation is
    ignored, as every reader here decodes it)."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except Exception:
        img, _ = read_image_file(path, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise TrocarposeError(f"{path}: cannot read image (missing or corrupt)") from None
        return img.shape[1], img.shape[0]


def load_bop(root: str | os.PathLike, split: str | None = None, scene_ids: Sequence[int] | None = None,
             obj_ids: Sequence[int] | None = None, require_gt: bool = True) -> BopDataset:
    """Load the samples of one split of any BOP dataset (trocarpose's own, the BOP releases,
    the public Colibri5 release).

    root: the dataset folder (with ``<split>/``), a split folder or a single scene folder.
    split: which split (e.g. "train", "test", "train_pbr"); may be omitted when there is one.
    scene_ids: only these scenes; obj_ids: keep only instances of these objects (the ``gt_id``
    numbering of the masks is preserved through ``mask_path``).
    require_gt: a scene without scene_gt.json is an error (else its images get no instances).

    Intrinsics come from each image's ``cam_K`` (scene_camera.json), else from the root
    ``camera.json`` (BOP or trocarpose form) or ``camera_calibration.json``; the image size from
    the root camera file, else from the first image's header.  Images may be .png or .jpg, in
    ``rgb/`` or ``gray/``; masks are optional.  Missing or malformed files raise a
    TrocarposeError naming the file.
    """
    root = Path(root)
    root, split_dir, scenes = _find_split(root, split)
    camera = _load_root_camera(root)
    models_info = _load_models_info(root)
    keep_obj = None if obj_ids is None else {int(o) for o in obj_ids}
    samples: list[BopSample] = []
    unlisted: list[Path] = []
    for scene_dir in scenes:
        scene_id = int(scene_dir.name)
        if scene_ids is not None and scene_id not in scene_ids:
            continue
        scene, extra = _load_scene(scene_dir, scene_id, camera, keep_obj, require_gt, models_info)
        samples.extend(scene)
        unlisted += extra
    ds = BopDataset(root, split_dir, samples, camera, models_info)
    ds.unlisted_images = unlisted  # in rgb/ but in no scene file: not samples, and said so by eval
    return ds


def _listing(folder: Path) -> dict[str, Path]:
    """stem -> path of the images in a folder (one directory listing instead of many stats)."""
    if not folder.is_dir():
        return {}
    out = {}
    for entry in os.scandir(folder):
        stem, ext = os.path.splitext(entry.name)
        if ext.lower() in IMAGE_EXTS and stem not in out:
            out[stem] = Path(entry.path)
    return out


def note_unlisted(ds: "BopDataset", root) -> None:
    """One note for the images of ``ds`` that scene_gt.json leaves out: a frame nobody annotated may
    well show trocars, so it is neither a trocar-free image nor silently dropped."""
    if ds.unlisted_images:
        from ..errors import tell
        from ..io.images import shown_name

        tell(f"note: {len(ds.unlisted_images)} image(s) of {root} have no scene_gt.json entry and are left out "
             f"(first: {shown_name(ds.unlisted_images[0])})")


def load_trocars(root, split: str | None, obj_id: int | None, scored_as: str) -> "BopDataset":
    """:func:`load_bop` keeping only the trocar's instances: those of ``obj_id``, or where it is
    None the dataset's only object.  Several objects and no ``obj_id`` is an error naming them:
    each would be ``scored_as`` (e.g. "a missed trocar" in eval, "a trocar to find" in training),
    silently.  An ``obj_id`` the split does not hold is an error naming those it does."""
    if obj_id is None:
        ds = load_bop(root, split)
        if len(ds.obj_ids) > 1:
            raise TrocarposeError(f"{root}: scene_gt.json lists objects {', '.join(map(str, ds.obj_ids))}: pass "
                                  f"--obj-id with the trocar's (every other object would count as {scored_as})")
        return ds
    # filtered while read: the others need no models_info.json entry
    ds = load_bop(root, split, obj_ids=[obj_id])
    if obj_id not in ds.obj_ids:
        held = load_bop(root, split).obj_ids  # (only to name them)
        raise TrocarposeError(f"--obj-id {obj_id}: no instance of it in {root} split '{ds.split}' (its objects: "
                              f"{', '.join(map(str, held)) or 'none'})")
    return ds


def _integral(v) -> bool:
    """An object id as BOP files hold it: an integer, or a number or text of one ("1", 1.0), as
    some converters write; not a name ("trocar") or a fraction."""
    if isinstance(v, str):
        return v.strip().lstrip("+-").isdigit()
    return is_finite_number(v) and float(v).is_integer()


def _load_scene(scene_dir: Path, scene_id: int, camera: Camera | None, keep_obj, require_gt: bool,
                models_info: dict[int, dict] | None = None) -> tuple[list[BopSample], list[Path]]:
    """(the scene's samples, its images that no scene file lists)."""
    cam_path, gt_path, info_path = (scene_dir / n for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"))
    scene_cam = load_json(cam_path, "scene_camera.json") if cam_path.is_file() else {}
    if gt_path.is_file():
        scene_gt = load_json(gt_path, "scene_gt.json")
    elif require_gt:
        raise TrocarposeError(f"{gt_path}: scene_gt.json not found")
    else:
        scene_gt = {}
    scene_info = load_json(info_path, "scene_gt_info.json") if info_path.is_file() else {}
    for p, d in ((cam_path, scene_cam), (gt_path, scene_gt), (info_path, scene_info)):
        if not isinstance(d, dict):
            raise TrocarposeError(f"{p}: expected a mapping of image ids")
    rgb_dir = scene_dir / "rgb" if (scene_dir / "rgb").is_dir() else scene_dir / "gray"
    images = _listing(rgb_dir)
    masks, masks_visib = _listing(scene_dir / "mask"), _listing(scene_dir / "mask_visib")
    depths = _listing(scene_dir / "depth")
    # Keys are image ids as text: "3" in BOP's files, "000003" in some converters' (both mean 3)
    scene_cam, scene_gt, scene_info = (_by_image_id(d, p) for p, d in
                                       ((cam_path, scene_cam), (gt_path, scene_gt), (info_path, scene_info)))
    # An image that scene_gt.json leaves out is one nobody annotated, not one without trocars (that
    # is an empty list): it is not a sample, and is reported with the images no file lists.
    im_ids = sorted(set(scene_gt) if gt_path.is_file() else set(scene_cam))
    if not im_ids and images and not gt_path.is_file():
        im_ids = sorted(int(s) for s in images if s.isdigit())
    size = (camera.width, camera.height) if camera is not None else None  # else: this scene's first image
    out = []
    for im_id in im_ids:
        key, stem = im_id, f"{im_id:06d}"
        rgb_path = images.get(stem)
        if rgb_path is None:
            if not rgb_dir.is_dir():
                raise TrocarposeError(f"{scene_dir}: no rgb/ (or gray/) folder with the scene's images")
            raise TrocarposeError(f"{rgb_dir / (stem + '.png')}: image not found (nor .jpg)")
        cam = scene_cam.get(key)
        dist = np.zeros(5)
        depth_scale = 1.0
        if cam is not None and not isinstance(cam, dict):
            raise TrocarposeError(f"{cam_path}: image {im_id}: expected an object with cam_K, got {type(cam).__name__}")
        if cam is not None and "cam_K" in cam:
            K = _floats(cam["cam_K"], 9, "cam_K", cam_path, im_id).reshape(3, 3)
            depth_scale = float(_floats(cam.get("depth_scale", 1.0), 1, "depth_scale", cam_path, im_id)[0])
            if camera is not None and np.allclose(camera.K, K):
                dist = camera.dist
        elif camera is not None:
            K, dist = camera.K, camera.dist
        else:
            raise TrocarposeError(f"{cam_path}: no cam_K for image {im_id} and no camera.json at the dataset root")
        if size is None:
            size = image_size(rgb_path)
        try:
            problem = Camera(K=K, width=size[0], height=size[1], dist=dist).intrinsics_problem()
        except TrocarposeError as exc:
            raise TrocarposeError(f"{cam_path}: image {im_id}: {exc}") from None
        if problem:
            raise TrocarposeError(f"{cam_path}: image {im_id}: cam_K: {problem}")
        insts = []
        gts = scene_gt.get(key, [])
        infos = scene_info.get(key, [])
        if not isinstance(gts, list) or not isinstance(infos, list):
            raise TrocarposeError(f"{gt_path}: image {im_id}: expected a list of instances")
        if infos and len(infos) != len(gts):
            raise TrocarposeError(f"{info_path}: image {im_id}: {len(infos)} entries for the {len(gts)} instances "
                                  "of scene_gt.json (one per instance, in the same order)")
        for gt_id, g in enumerate(gts):
            if isinstance(g, dict) and "obj_id" in g and not _integral(g["obj_id"]):
                raise TrocarposeError(f"{gt_path}: image {im_id}: instance {gt_id}: obj_id must be an integer, "
                                      f"got {g['obj_id']!r}")
            try:
                obj_id = int(g["obj_id"])
                R = _floats(g["cam_R_m2c"], 9, "cam_R_m2c", gt_path, im_id).reshape(3, 3)
                t = _floats(g["cam_t_m2c"], 3, "cam_t_m2c", gt_path, im_id)
            except (KeyError, TypeError, ValueError):
                raise TrocarposeError(f"{gt_path}: image {im_id}: instance {gt_id} needs obj_id, cam_R_m2c and cam_t_m2c") from None
            # A pose that cannot be one would be scored as if it were (e.g. an all-zero R has no axis
            # error to speak of), so it is refused here, naming the file.
            if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
                raise TrocarposeError(f"{gt_path}: image {im_id}: instance {gt_id}: cam_R_m2c is not a rotation matrix")
            if t[2] <= 0:
                raise TrocarposeError(f"{gt_path}: image {im_id}: instance {gt_id}: cam_t_m2c puts the object behind "
                                      f"the camera (z = {t[2]:g} mm)")
            if keep_obj is not None and obj_id not in keep_obj:  # an object left out needs no model
                continue
            if models_info and obj_id not in models_info:
                raise TrocarposeError(f"{gt_path}: image {im_id}: instance {gt_id}: unknown obj_id {obj_id} "
                                      f"(models_info.json lists {', '.join(map(str, sorted(models_info)))})")
            info = infos[gt_id] if gt_id < len(infos) else {}
            if not isinstance(info, dict):
                raise TrocarposeError(f"{info_path}: image {im_id}: instance {gt_id}: expected an object, got {type(info).__name__}")
            where = f"{info_path}: image {im_id}: instance {gt_id}"
            vf = _floats(info["visib_fract"], 1, "visib_fract", info_path, im_id)[0] if "visib_fract" in info else None
            if vf is not None and not 0.0 <= vf <= 1.0:
                raise TrocarposeError(f"{where}: visib_fract must lie in [0, 1], got {vf:g}")
            mname = f"{stem}_{gt_id:06d}"
            insts.append(BopInstance(
                obj_id=obj_id, R=R, t=t,
                bbox_obj=_floats(info["bbox_obj"], 4, "bbox_obj", info_path, im_id).astype(int) if "bbox_obj" in info else None,
                bbox_visib=_floats(info["bbox_visib"], 4, "bbox_visib", info_path, im_id).astype(int) if "bbox_visib" in info else None,
                visib_fract=None if vf is None else float(vf),
                px_count_visib=int(_floats(info["px_count_visib"], 1, "px_count_visib", info_path, im_id)[0])
                if "px_count_visib" in info else None,
                mask_path=masks.get(mname), mask_visib_path=masks_visib.get(mname), gt_id=gt_id,
            ))
        out.append(BopSample(scene_id, im_id, rgb_path, np.asarray(K, float), size[0], size[1], insts,
                             dist=np.asarray(dist, float), depth_path=depths.get(stem), depth_scale=depth_scale))
    listed = {f"{q.im_id:06d}" for q in out}
    return out, [p for stem, p in sorted(images.items()) if stem not in listed]
