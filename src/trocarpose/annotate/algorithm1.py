"""Real-data annotation: the published Algorithm 1, for one or several capture sessions.

For each session (a folder of images of a static scene: board + eye phantom + trocar, taken from
many camera poses, with one reference image whose trocar keypoints were clicked):

1. T_cam<-trocar(ref) by PnP from the clicked 2-D <-> 3-D model keypoints (:mod:`.pnp`);
2. T_board<-trocar = T_cam<-board(ref)^-1 · T_cam<-trocar(ref)   (the trocar is fixed on the board);
3. for every image: T_cam<-board by robust board PnP (:mod:`.board_pose`), then
   T_cam<-trocar = T_cam<-board · T_board<-trocar; render the model -> mask, mask_visib, boxes ->
   BOP files and COCO labels, and a QA overlay.

Images whose board is not found, whose board reprojection error exceeds ``max_reproj_px``, whose
board pose is ambiguous or whose trocar falls outside the picture are left out and listed in the
report with the reason: never given a wrong pose silently.  Images are undistorted first when the
camera has distortion, and the dataset records the undistorted camera (same K, zero distortion).
Each session becomes one BOP scene.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera, camera_to_dict
from ..datasets.bop import annotation_reports
from ..camera.model import undistort_points
from ..datasets.jsonio import load_json
from ..errors import TrocarposeError
from ..geometry import Rt_to_T, axis_from_R, compose, invert
from ..io.images import opencv_path, shown_name
from .board import BoardSpec
from .board_pose import BoardPose, estimate_board_pose
from .calibrate import read_image
from .pnp import Correspondences, ObjectPose, load_points, pnp_from_points
from .qa import draw_overlay

DEFAULT_MAX_REPROJ_PX = 1.0
# Clicked reference keypoints: careful clicks on a 15-30 px hub fit to about 1 px; a mislabelled or
# slipped point shows as several px.  Warn from the first, refuse from the second (--max-click-rms-px).
CLICK_RMS_WARN_PX = 3.0
DEFAULT_MAX_CLICK_RMS_PX = 6.0
# Written by annotate; with --overwrite these (and only these) are replaced.  Beside another
# split of the same root, only the split's own folder, its qa/<split>/ and its report entry are.
OUTPUTS = ("models", "qa", "camera.json", "annotation_report.json")
REPORT = "annotation_report.json"


@dataclass
class Session:
    """One capture session: images_dir, the reference image (a name in images_dir or a path),
    the POINTS.json clicked on it, and an optional per-session camera file."""

    images_dir: Path
    reference: str
    points: Path
    camera: Path | None = None

    @classmethod
    def parse(cls, text: str) -> "Session":
        """IMAGES_DIR:REFERENCE:POINTS.json"""
        parts = text.split(":")
        if len(parts) != 3 or not all(p.strip() for p in parts):
            raise TrocarposeError(f"--session '{text}': expected IMAGES_DIR:REFERENCE:POINTS.json")
        return cls(Path(parts[0]), parts[1], Path(parts[2]))


def json_type(v) -> str:
    """A JSON value's kind, as a message names it."""
    return "null" if v is None else {bool: "true/false", int: "a number", float: "a number", str: "empty text",
                                     list: "a list", dict: "an object"}.get(type(v), type(v).__name__)


def load_sessions_json(path: str | os.PathLike) -> list[Session]:
    """A sessions file: [{"images": DIR, "reference": IMAGE, "points": POINTS.json, "camera": CAM?}, ...]
    (relative paths are relative to the file's folder)."""
    path = Path(path)
    data = load_json(path, "sessions file")
    if isinstance(data, dict):
        data = data.get("sessions")
    if not isinstance(data, list) or not data:
        raise TrocarposeError(f'{path}: expected a list of {{"images", "reference", "points"}} sessions')
    out = []
    known = ("images", "reference", "points", "camera")
    for i, s in enumerate(data):
        if not isinstance(s, dict) or not all(k in s for k in ("images", "reference", "points")):
            raise TrocarposeError(f'{path}: session {i} needs "images", "reference" and "points"')
        # a misspelt "camra" would silently annotate with --camera's intrinsics
        unknown = [k for k in s if k not in known]
        if unknown:
            import difflib

            close = difflib.get_close_matches(str(unknown[0]), known, 1)
            raise TrocarposeError(f'{path}: session {i}: unknown key "{unknown[0]}"'
                                  + (f' (did you mean "{close[0]}"?)' if close else "")
                                  + f"; a session has {', '.join(known)}")
        for k in known:
            if k in s and not (isinstance(s[k], str) and s[k].strip()) and not (k == "camera" and s[k] is None):
                raise TrocarposeError(f'{path}: session {i}: "{k}" must be a path (text), got {json_type(s[k])}')
        base = path.parent
        cam = s.get("camera")
        out.append(Session(base / s["images"], str(s["reference"]), base / s["points"],
                           None if cam is None else base / cam))
    return out


def list_images(folder: Path) -> list[Path]:
    """The images of a folder, in natural name order."""
    if not folder.exists():
        raise TrocarposeError(f"{folder}: images folder not found")
    if not folder.is_dir():
        raise TrocarposeError(f"{folder}: not a folder")
    from ..io.frames import IMAGE_SUFFIXES, image_files

    files = image_files(folder)
    if not files:
        raise TrocarposeError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


@dataclass
class FrameResult:
    """One image of a session: annotated (ok) or left out (reason)."""

    image: str
    ok: bool
    reason: str | None = None
    im_id: int | None = None
    n_markers: int = 0
    board_reproj_px: float | None = None
    T_cam_board: np.ndarray | None = None
    T_cam_obj: np.ndarray | None = None
    visib_fract: float | None = None
    qa: str | None = None

    def to_json(self) -> dict:
        d = {"image": shown_name(self.image), "ok": self.ok}
        if self.reason:
            d["reason"] = self.reason
        d.update(im_id=self.im_id, n_markers=self.n_markers, board_reproj_px=self.board_reproj_px)
        if self.T_cam_obj is not None:
            d["cam_R_m2c"] = self.T_cam_obj[:3, :3].tolist()
            d["cam_t_m2c"] = self.T_cam_obj[:3, 3].tolist()
            d["visib_fract"] = self.visib_fract
        d["qa"] = self.qa
        return d


@dataclass
class SessionResult:
    """Outcome of one session (one BOP scene)."""

    scene_id: int
    session: Session
    reference: str
    pnp: ObjectPose
    points: Correspondences
    T_board_obj: np.ndarray
    reference_board: BoardPose
    frames: list[FrameResult] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    reference_path: Path | None = None
    uv: np.ndarray | None = None  # the clicked points in the undistorted reference image

    @property
    def annotated(self) -> list[FrameResult]:
        return [f for f in self.frames if f.ok]

    @property
    def left_out(self) -> list[FrameResult]:
        return [f for f in self.frames if not f.ok]

    def to_json(self) -> dict:
        return {
            "scene_id": self.scene_id,
            "images_dir": str(self.session.images_dir),
            # where the photos are, whatever folder a later command runs in (a validation set
            # annotated from the same photos is refused by the trainers)
            "images_dir_resolved": str(Path(self.session.images_dir).resolve()),
            "reference": self.reference,
            "points": str(self.session.points),
            "pnp": {
                "method": self.pnp.method,
                "rms_px": self.pnp.rms_px,
                "residuals_px": {n: float(r) for n, r in zip(self.points.names, self.pnp.residuals_px)},
                "ambiguous": self.pnp.ambiguous,
                "alternatives": self.pnp.alternatives,
            },
            "reference_board_reproj_px": self.reference_board.reproj_rms_px,
            "T_cam_obj_reference": Rt_to_T(self.pnp.R, self.pnp.t).tolist(),
            "T_board_obj": self.T_board_obj.tolist(),
            "axis_in_board": axis_from_R(self.T_board_obj[:3, :3]).tolist(),
            "n_images": len(self.frames),
            "n_annotated": len(self.annotated),
            "left_out": [{"image": shown_name(f.image), "reason": shown_name(f.reason)} for f in self.left_out],
            "warnings": self.warnings,
            "images": [f.to_json() for f in self.frames],
        }


@dataclass
class AnnotationReport:
    out_dir: Path
    camera: Camera
    undistorted: bool
    board: str
    max_reproj_px: float
    sessions: list[SessionResult]
    interrupted: bool = False  # Ctrl-C: the dataset and this report hold the images done before it
    n_listed: int = 0  # the images of every session's folder, gone through or not
    split: str = "train"  # the split folder written (another run may add another split beside it)

    def to_json(self) -> dict:
        return {
            "out_dir": str(self.out_dir),
            "split": self.split,
            "interrupted": self.interrupted,
            "camera": camera_to_dict(self.camera),
            "undistorted": self.undistorted,
            "board": self.board,
            "max_reproj_px": self.max_reproj_px,
            "n_images": sum(len(s.frames) for s in self.sessions),
            "n_annotated": sum(len(s.annotated) for s in self.sessions),
            "left_out": [
                {"scene_id": s.scene_id, "image": shown_name(s.session.images_dir / f.image), "reason": shown_name(f.reason)}
                for s in self.sessions for f in s.left_out
            ],
            "sessions": [s.to_json() for s in self.sessions],
        }

    def summary(self) -> str:
        lines = []
        for s in self.sessions:
            lines.append(
                f"scene {s.scene_id:06d} ({s.session.images_dir}): {len(s.annotated)}/{len(s.frames)} images annotated, "
                f"reference {s.reference}: PnP RMS {s.pnp.rms_px:.2f} px over {len(s.points)} points "
                f"({s.pnp.method}), board RMS {s.reference_board.reproj_rms_px:.2f} px"
            )
            for f in s.left_out:
                lines.append(f"  left out {f.image}: {f.reason}")
            lines += [f"  warning: {w}" for w in s.warnings]
        n = sum(len(s.frames) for s in self.sessions)
        k = sum(len(s.annotated) for s in self.sessions)
        if self.interrupted:
            lines.append(f"interrupted: {n} of the sessions' {self.n_listed} images were gone through")
        lines.append(f"{k} of {n} images annotated in {len(self.sessions)} scene(s) -> {self.out_dir} "
                     f"(QA overlays in {self.out_dir / 'qa' / self.split}, report {self.out_dir / REPORT})")
        return "\n".join(lines)


def _resolve_reference(session: Session, images: list[Path]) -> Path:
    """The reference image: a name in the session's folder, or a path."""
    for cand in (session.images_dir / session.reference, Path(session.reference)):
        if cand.is_file():
            return cand
    raise TrocarposeError(f"{session.reference}: reference image not found (in {session.images_dir} or as a path)")


_SCENE_PARTS = ("rgb", "gray", "mask", "mask_visib", "depth")


def _os_litter(q: Path) -> bool:
    """Files a file browser leaves in any folder (.DS_Store, Thumbs.db, desktop.ini, ._x)."""
    return q.name.startswith(".") or q.name.lower() in ("thumbs.db", "desktop.ini")


def _ours_scene(q: Path) -> bool:
    """A BOP scene folder as annotate writes it, also one a killed run left before writing its
    scene_*.json: digit-named, holding only those files and rgb/mask/... folders of numbered files."""
    if not (q.is_dir() and q.name.isdigit()):
        return False
    for e in q.iterdir():
        if _os_litter(e) or (e.is_file() and e.name.startswith("scene_") and e.suffix == ".json"):
            continue
        if not (e.is_dir() and e.name in _SCENE_PARTS
                and all(_os_litter(f) or f.stem.replace("_", "").isdigit() for f in e.iterdir())):
            return False
    return True


def _check_same_camera(out_dir: Path, cam: Camera, others: list[str]) -> bool:
    """Beside other splits, whether out_dir/camera.json is to be kept (True) rather than written:
    the dataset's camera is theirs; a camera of another size would make their images unreadable
    (refused), and one of other intrinsics is noted (each image's own K is in scene_camera.json)."""
    path = out_dir / "camera.json"
    if not others or not path.is_file():
        return False
    try:
        d = json.loads(path.read_text())
        size = (int(d["width"]), int(d["height"]))
        K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], float)
    except (OSError, ValueError, KeyError, TypeError):
        raise TrocarposeError(f"{path}: not the BOP camera annotate writes; annotate this split into another --out") from None
    names = ", ".join(others)
    if size != tuple(cam.size):
        raise TrocarposeError(f"{out_dir}: its split{'s' if len(others) > 1 else ''} {names} {'are' if len(others) > 1 else 'is'} "
                              f"{size[0]}x{size[1]} images, these {cam.size[0]}x{cam.size[1]}: one dataset has one image "
                              "size (its camera.json); annotate them into another --out")
    if not np.allclose(K, cam.K, rtol=1e-6, atol=1e-6):
        print(f"annotate: {path} keeps the camera of {names}; this split's images carry their own K in "
              "scene_camera.json (as every BOP reader takes it)", file=sys.stderr)
    return True


def _not_ours(p: Path, split_dir: Path) -> str | None:
    """Why ``p`` (one of the paths annotate writes) is not what an earlier annotate run left
    there, or None: the split folder ``split_dir`` must hold BOP scenes only, and camera.json be a
    BOP camera."""
    if p == split_dir and p.is_dir():
        other = [q for q in p.iterdir() if not (_ours_scene(q) or q.name == "coco.json" or _os_litter(q))]
        if other:
            n = len(other)
            return (f"it holds {n} {'item that is not a BOP scene' if n == 1 else 'items that are not BOP scenes'}, "
                    f"such as {sorted(other)[0].name}")
    elif p.name == "camera.json" and p.is_file():
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            return "it is not a JSON camera file written by annotate"
        if not (isinstance(d, dict) and "depth_scale" in d and "fx" in d):
            return "it is a camera file, not the BOP camera.json annotate writes"
    return None


def _other_splits(out_dir: Path, split: str) -> list[str]:
    """The splits besides ``split`` that an earlier annotate run wrote into out_dir (folders of
    BOP scenes only), which annotating ``split`` must leave as they are."""
    if not out_dir.is_dir():
        return []
    return sorted(q.name for q in out_dir.iterdir()
                  if q.is_dir() and q.name not in OUTPUTS and q.name != split and not _os_litter(q)
                  and any(_ours_scene(e) for e in q.iterdir()) and _not_ours(q, q) is None)


def _prepare_out(out_dir: Path, split: str, overwrite: bool, inputs: list[Path] = (),
                 others: list[str] = ()) -> dict[str, dict]:
    """Clear what an earlier run wrote to out_dir (with ``overwrite``), never an input: ``inputs``
    (images, reference, points, cameras, models) inside a path about to be removed, or a path
    that does not look like annotate's own output, are refused before anything is deleted.

    Beside other splits (a train split annotated before this val one) only this split's folder,
    its QA overlays and its report entry are replaced, and a new split needs no ``overwrite``
    (``others``: :func:`_other_splits`).  Returns the other splits' reports, to keep in the new one."""
    reports = annotation_reports(out_dir) if out_dir.is_dir() else {}
    if others:
        old = reports.get(split, {})
        # its overlays: qa/<split>/, and those an older run wrote straight into qa/ (named by its report)
        # (a file name straight in qa/, nothing else: a damaged report's "qa/.." is not a path to remove)
        names = [im["qa"][3:] for s in old.get("sessions", []) if isinstance(s, dict)
                 for im in s.get("images", []) if isinstance(im, dict) and isinstance(im.get("qa"), str)
                 and im["qa"].startswith("qa/")]
        legacy = [out_dir / "qa" / n for n in names if n not in ("", ".", "..") and "/" not in n and "\\" not in n
                  and (out_dir / "qa" / n).is_file()]
        ours = [out_dir / split, out_dir / "qa" / split] + legacy
    else:
        ours = [out_dir / n for n in OUTPUTS] + [out_dir / split]
    existing = [p for p in ours if p.exists()]
    resolved = [(Path(i), Path(i).resolve()) for i in inputs if i is not None and Path(i).exists()]
    for p in existing:
        r = p.resolve()
        hit = next(((i, ri == r) for i, ri in resolved if ri == r or r in ri.parents), None)
        if hit is not None:
            what = "is an input of this run" if hit[1] else f"holds the input {hit[0]}"
            raise TrocarposeError(f"{p}: {what}, and annotating into {out_dir} would replace it; write the "
                                  "dataset to another --out")
        why = _not_ours(p, out_dir / split)
        if why is not None:
            raise TrocarposeError(f"{p}: not an earlier annotation ({why}); choose another --out")
    if existing and not overwrite:
        if others:
            raise TrocarposeError(f"{out_dir}: already holds the split '{split}'; pass --overwrite to replace it "
                                  f"(the split{'s' if len(others) > 1 else ''} {', '.join(others)} stay{'' if len(others) > 1 else 's'})")
        raise TrocarposeError(f"{out_dir}: already holds an annotation ({existing[0].name}); pass --overwrite to replace it")
    for p in existing:
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)
    return {k: v for k, v in reports.items() if k in others}


def _same_geometry(a, b, rel: float = 1e-6) -> bool:
    """Whether two meshes are one shape, however stored (an OBJ and the dataset's float PLY of it
    differ in bytes and vertex order): bounds and surface centroid within ``rel`` of the size, area
    within 10 x ``rel`` (a mesh scaled by 1.0001 is another model)."""
    ba, bb = np.asarray(a.bounds, float), np.asarray(b.bounds, float)
    tol = rel * max(1e-9, float(np.ptp(ba, axis=0).max()))
    ca, cb = (np.asarray(m.triangles_center, float).T @ np.asarray(m.area_faces, float) / max(1e-12, float(m.area))
              for m in (a, b))
    return (bool(np.all(np.abs(ba - bb) <= tol)) and bool(np.all(np.abs(ca - cb) <= tol))
            and abs(float(a.area) - float(b.area)) <= 10 * rel * max(1e-12, float(a.area)))


def _check_same_model(out_dir: Path, mesh, obj_id: int, others: list[str]) -> None:
    """The other splits' ground truth refers to models/: a different model for the same obj_id
    would silently change what their poses are poses of."""
    from ..trocar import read_bop_model

    ply = out_dir / "models" / f"obj_{int(obj_id):06d}.ply"
    if others and ply.is_file() and not _same_geometry(read_bop_model(ply), mesh):
        raise TrocarposeError(f"{ply}: the split{'s' if len(others) > 1 else ''} {', '.join(others)} of {out_dir} "
                              f"{'were' if len(others) > 1 else 'was'} annotated with another model for obj_id "
                              f"{obj_id}; annotate this one into another --out, or with an --obj-id of its own")


def _load_undistorted(p: Path, cam: Camera) -> np.ndarray:
    img = read_image(p)
    cam.check_image(img, str(p))
    return cam.undistort_image(img) if cam.has_distortion else img


def _clicks_in_stored_grid(pts: Correspondences, ref_path: Path, W: int, H: int) -> Correspondences:
    """The clicks in the reference's stored pixel grid (what the camera's intrinsics describe).

    A phone photo carries an EXIF orientation that every viewer applies: clicks taken in one
    are turned against the stored pixels, yet fit a pose just as well (in an audit, 0.1 px RMS
    and every frame 44 mm / 42° off).  So for such a reference POINTS.json must say which grid
    its clicks are in; "exif_oriented": true maps them back."""
    from ..io.images import exif_display_to_stored, exif_orientation

    o = exif_orientation(ref_path)
    if o == 1 or pts.exif_oriented is False:
        return pts
    if pts.exif_oriented is None:
        shown = f"{H}x{W}" if o >= 5 else f"{W}x{H}"
        raise TrocarposeError(
            f"{pts.source}: the reference {ref_path.name} has EXIF orientation {o}, so viewers show it turned "
            f"({shown}) while its pixels are stored {W}x{H}; say which the clicks are in: \"exif_oriented\": true "
            "(clicked in a viewer) or false (in the stored grid), or click with --gui")
    uv = exif_display_to_stored(pts.uv, o, W, H)
    return Correspondences(pts.names, uv, pts.xyz, pts.undistorted, pts.image, pts.source, False)


def _anchor_session(scene_id, s: Session, ref_path: Path, pts, cam: Camera, wcam: Camera, board: BoardSpec, mesh,
                    keypoints, max_reproj_px: float, min_markers: int, gui: bool, axis_len: float,
                    max_click_rms_px: float = DEFAULT_MAX_CLICK_RMS_PX) -> "SessionResult":
    """Steps 1-2: T_cam<-obj in the reference by PnP, then T_board<-obj."""
    if pts is not None and not gui and pts.image and Path(pts.image).name != ref_path.name:
        # Points clicked on another image would anchor every frame to a wrong pose without a sign.
        raise TrocarposeError(f"{s.points}: the points were clicked on {pts.image!r}, but the reference is "
                              f"{ref_path.name!r}; pass --reference {Path(pts.image).name} (or re-click with --gui)")
    ref_img = _load_undistorted(ref_path, cam)
    ref_board = estimate_board_pose(ref_img, wcam, board, ref_path.name, min_markers=min_markers)
    if not ref_board.ok:
        hint = "" if "board SPEC" in (ref_board.reason or "") else "; choose another reference"
        raise TrocarposeError(f"{ref_path}: reference image: {ref_board.reason}{hint}")
    if ref_board.reproj_rms_px > max_reproj_px:
        raise TrocarposeError(
            f"{ref_path}: reference image: board reprojection error {ref_board.reproj_rms_px:.2f} px exceeds "
            f"--max-reproj-px {max_reproj_px}; choose another reference"
        )
    if ref_board.ambiguous:
        raise TrocarposeError(f"{ref_path}: reference image: the board pose is ambiguous; choose another reference")
    if pts is not None and not gui:
        H, W = ref_img.shape[:2]
        pts = _clicks_in_stored_grid(pts, ref_path, W, H)
        off = [(n, u, v) for n, (u, v) in zip(pts.names, pts.uv) if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5)]
        if off:
            n, u, v = off[0]
            raise TrocarposeError(f"{s.points}: point {n!r} at ({u:g}, {v:g}) lies outside the {W}x{H} reference image "
                                  f"{ref_path.name} (clicked on an image of another size?)")
    uv = None if pts is None else pts.uv
    if pts is not None and cam.has_distortion and not pts.undistorted:
        # Clicked on the image as captured: move them to the undistorted image the dataset holds.
        uv = undistort_points(uv, cam.K, cam.dist, wcam.K)
    warnings = []
    if gui:
        from .gui import annotate_reference
        from .pnp import save_points

        all_kp = dict(keypoints or {})
        if pts is not None:
            all_kp.update(zip(pts.names, pts.xyz))
        if len(all_kp) < 4:
            raise TrocarposeError("--gui: the model has no keypoints to click; give POINTS.json entries with \"xyz\"")
        initial = {} if pts is None else dict(zip(pts.names, uv))
        names, uv, T_ref = annotate_reference(ref_img, wcam, mesh, all_kp, initial, axis_len, title=ref_path.name)
        save_points(s.points, names, uv, undistorted=True, image=ref_path.name)
        pts = Correspondences(names, np.asarray(uv, float), np.array([all_kp[n] for n in names]), True,
                              ref_path.name, str(s.points))
        pose = pnp_from_points(pts.xyz, pts.uv, wcam.K)
        pose.R, pose.t = T_ref[:3, :3].copy(), T_ref[:3, 3].copy()
        proj = cv2.projectPoints(pts.xyz, cv2.Rodrigues(pose.R)[0], pose.t, wcam.K, None)[0].reshape(-1, 2)
        pose.residuals_px = np.linalg.norm(proj - pts.uv, axis=1)
        pose.rms_px = float(np.sqrt(np.mean(pose.residuals_px**2)))
        pose.method += "+manual"
    else:
        from .pnp import coplanar

        if len(pts.xyz) >= 3 and coplanar(pts.xyz):
            # one rim's points fit the hub tilted either way almost equally (a 2.4 mm circle looks
            # near-affine from 100 mm): 1 in 20 noisy clicks chose the mirror, 100° off, unflagged
            raise TrocarposeError(f"{s.points}: the {len(pts.xyz)} clicked points all lie in one plane of the model "
                                  f"({', '.join(pts.names[:4])}{', ...' if len(pts.names) > 4 else ''}): they fit the "
                                  "trocar tilted either way; add points at another height (the base as well as the top rim)")
        try:
            pose = pnp_from_points(pts.xyz, uv, wcam.K)
        except TrocarposeError as exc:
            raise TrocarposeError(f"{s.points}: {exc}") from None
    if pose.ambiguous:
        warnings.append(
            "the clicked points also fit a clearly different axis almost as well "
            f"({pose.alternatives[0]['axis_diff_deg']:.1f}° away); click points at different heights "
            "(top and base) or check the QA overlay of the reference"
        )
    worst = int(np.argmax(pose.residuals_px)) if len(pose.residuals_px) else None
    worst_txt = (f"; worst: {pts.names[worst]!r} at {pose.residuals_px[worst]:.1f} px" if worst is not None else "")
    if pose.rms_px > CLICK_RMS_WARN_PX and not gui:
        from .pnp import relabel_hint

        # the largest residual often sits on a right point that a wrong one pulled the fit from
        hint = relabel_hint(pts.xyz, uv, wcam.K, list(pts.names))
        if hint is not None and hint[1] < min(0.5 * pose.rms_px, CLICK_RMS_WARN_PX):
            worst_txt = (f"; likeliest: {hint[0]} (the fit without that: {hint[1]:.1f} px; largest residual: "
                         f"{pts.names[worst]!r} at {pose.residuals_px[worst]:.1f} px)")
    if pose.rms_px > max_click_rms_px:
        # The reference pose is propagated to every image: one mislabelled click spoils them all.
        raise TrocarposeError(f"{s.points}: the clicked points fit with {pose.rms_px:.1f} px RMS (more than "
                              f"--max-click-rms-px {max_click_rms_px:g}){worst_txt}; correct the points file or re-click with --gui")
    if pose.rms_px > CLICK_RMS_WARN_PX:
        warnings.append(f"the clicked points fit with {pose.rms_px:.1f} px RMS{worst_txt}: a point may be mislabelled")
    T_board_obj = compose(invert(ref_board.T), Rt_to_T(pose.R, pose.t))
    sres = SessionResult(scene_id, s, ref_path.name, pose, pts, T_board_obj, ref_board, warnings=warnings)
    sres.reference_path = ref_path
    sres.uv = np.asarray(uv, float)
    return sres


def annotate(
    sessions: list[Session],
    camera: Camera,
    board: BoardSpec,
    out_dir: str | os.PathLike,
    mesh=None,
    keypoints: dict[str, np.ndarray] | None = None,
    max_reproj_px: float = DEFAULT_MAX_REPROJ_PX,
    min_markers: int = 4,
    max_click_rms_px: float | None = None,
    split: str = "train",
    rgb_ext: str = ".png",
    obj_id: int = 1,
    gui: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    camera_loader=None,
    input_paths: tuple = (),
) -> AnnotationReport:
    """Run Algorithm 1 on every session and write one BOP dataset (a scene per session).

    camera: the calibrated camera (with distortion); mesh: the model (trimesh, mm, model frame);
    keypoints: {name: (3,) mm} for POINTS.json names; max_reproj_px: board RMS above which an
    image is left out; min_markers: fewest board markers for a usable pose; max_click_rms_px: PnP RMS
    of the clicked reference points above which the session is refused (default
    ``DEFAULT_MAX_CLICK_RMS_PX``).
    input_paths: other files the run reads (the camera, model, keypoints and sessions files), which
    ``overwrite`` must not delete.
    Returns the report (also written to out_dir/annotation_report.json).
    """
    from tqdm import tqdm

    from ..datasets.bop import BopWriter, ImageRecord, gt_info_from_masks, write_image_files
    from ..datasets.coco import coco_annotation_from_mask
    from ..render import Renderer, RenderObject, project_vertices_bbox, silhouette_count_all
    from ..trocar import write_bop_models
    from ..trocar.cad import not_round_note, symmetry_of_mesh

    if not sessions:
        raise TrocarposeError("annotate: no session given (IMAGES_DIR with --reference/--correspondences, or --session)")
    seen: dict[Path, int] = {}
    for i, s in enumerate(sessions):
        key = Path(s.images_dir).resolve()
        if key in seen:  # the same images in two scenes would leak between a train and a test split
            raise TrocarposeError(f"{s.images_dir}: given as session {seen[key] + 1} and again as session {i + 1}")
        seen[key] = i
    if not board.orientation_unique:
        raise TrocarposeError(
            f"board '{board.text}': a checkerboard's frame can flip by 180° between views, which would give "
            "wrong trocar poses; use an aruco-grid or charuco board for annotation"
        )
    if not np.isfinite(max_reproj_px) or max_reproj_px <= 0:
        raise TrocarposeError(f"--max-reproj-px: must be a positive number, got {max_reproj_px}")
    max_click_rms_px = DEFAULT_MAX_CLICK_RMS_PX if max_click_rms_px is None else float(max_click_rms_px)
    if not np.isfinite(max_click_rms_px) or max_click_rms_px <= 0:
        raise TrocarposeError(f"--max-click-rms-px: must be a positive number, got {max_click_rms_px}")
    if mesh is None:
        from ..trocar import TROCAR_23G, make_trocar_mesh, trocar_keypoints

        mesh = make_trocar_mesh(TROCAR_23G)
        keypoints = trocar_keypoints(TROCAR_23G) if keypoints is None else keypoints
    out_dir = Path(out_dir)
    verts = np.asarray(mesh.vertices, float)
    axis_len = float(max(np.ptp(verts, axis=0)) * 1.5)
    # Steps 1 and 2 for every session before anything is written: a bad reference or points file
    # fails the run without leaving a half-written dataset.
    anchored = []
    for scene_id, s in enumerate(sessions):
        images = list_images(s.images_dir)
        ref = _resolve_reference(s, images)
        pts = None if (gui and not s.points.exists()) else load_points(s.points, keypoints)
        if s.camera is None:
            cam = camera
        else:
            from ..camera import load_camera

            cam = (camera_loader or load_camera)(s.camera)
        wcam = cam.undistorted() if cam.has_distortion else cam
        sres = _anchor_session(scene_id, s, ref, pts, cam, wcam, board, mesh, keypoints, max_reproj_px,
                               min_markers, gui, axis_len, max_click_rms_px)
        anchored.append((sres, images, cam, wcam))
    size0 = anchored[0][3].size
    for *_, c in anchored[1:]:
        if c.size != size0:
            raise TrocarposeError(f"sessions use different image sizes ({size0} vs {c.size}); annotate them into separate datasets")
    inputs = [p for sres, images, _, _ in anchored for p in (sres.session.images_dir, sres.reference_path,
                                                             sres.session.points, sres.session.camera)]
    others = _other_splits(out_dir, split)
    _check_same_model(out_dir, mesh, obj_id, others)
    keep_camera = _check_same_camera(out_dir, anchored[0][3], others)
    kept_reports = _prepare_out(out_dir, split, overwrite, inputs + list(input_paths), others)
    symmetry = symmetry_of_mesh(mesh)  # a user's CAD model need not be round (a box is not)
    if not symmetry.continuous_z:
        print("annotate: the model is not rotationally symmetric about z: models_info.json lists no continuous "
              "symmetry (BOP's tools and symmetry-aware training then treat its rotation about z as observable)"
              + not_round_note(mesh), file=sys.stderr)
    if symmetry.discrete:
        print(f"annotate: the model looks the same in {len(symmetry.rotations)} poses: models_info.json lists "
              f"{len(symmetry.rotations) - 1} symmetries_discrete", file=sys.stderr)
    write_bop_models(out_dir / "models", mesh, obj_id=obj_id, symmetric=symmetry)
    writer = BopWriter(out_dir, split=split, camera=None if keep_camera else anchored[0][3], rgb_ext=rgb_ext)
    qa_dir = out_dir / "qa" / split  # beside another split's scenes, which are numbered from 0 too
    qa_dir.mkdir(parents=True, exist_ok=True)
    W, H = size0
    renderer = Renderer(W, H)
    renderer.add_mesh("obj", mesh)
    results: list[SessionResult] = []
    interrupted = False
    try:
        for sres, images, cam, wcam in anchored:
            results.append(sres)  # its frames so far count even if Ctrl-C stops this session
            s, scene_id, pose, pts, T_board_obj = sres.session, sres.scene_id, sres.pnp, sres.points, sres.T_board_obj
            ref_path = sres.reference_path
            uv = sres.uv

            # -- step 3 ---------------------------------------------------------------------------
            im_id = 0
            qa_names: set[str] = set()
            bar = tqdm(images, desc=f"annotate scene {scene_id}", unit="img", file=sys.stderr, disable=not progress)
            for p in bar:
                fr = FrameResult(p.name, False)
                sres.frames.append(fr)
                qa_name = f"{scene_id:06d}_{p.stem}.jpg"
                if qa_name in qa_names:  # a.png next to a.jpg
                    qa_name = f"{scene_id:06d}_{p.stem}_{p.suffix.lstrip('.')}.jpg"
                qa_names.add(qa_name)
                try:
                    img = _load_undistorted(p, cam)
                except TrocarposeError as exc:  # the report names the image already
                    fr.reason = str(exc).removeprefix(f"{p}: ")
                    continue
                bp = estimate_board_pose(img, wcam, board, p.name, min_markers=min_markers)
                fr.n_markers = bp.n_markers
                fr.board_reproj_px = bp.reproj_rms_px
                lines = [f"{s.images_dir.name}/{p.name}"]
                if not bp.ok:
                    # "board not found", "only 3 markers found": say "board" once
                    fr.reason = bp.reason if "board" in bp.reason else f"board: {bp.reason}"
                elif bp.reproj_rms_px > max_reproj_px:
                    fr.reason = f"board reprojection error {bp.reproj_rms_px:.2f} px > {max_reproj_px} px"
                elif bp.ambiguous:
                    fr.reason = "board pose ambiguous (IPPE's two solutions fit alike)"
                if fr.reason is None:
                    T = compose(bp.T, T_board_obj)
                    fr.T_cam_board = bp.T
                    Xc = verts @ T[:3, :3].T + T[:3, 3]
                    if np.any(Xc[:, 2] <= renderer.near):
                        fr.reason = "trocar behind or too close to the camera"
                    else:
                        inst, full = renderer.render_masks(wcam.K, [RenderObject("obj", T[:3, :3], T[:3, 3], inst_id=1)], W, H)
                        mask_visib = inst == 1
                        mask = full[0]
                        if not mask_visib.any():
                            # annotate works in the undistorted frame, whose border is not the photo's
                            fr.reason = ("trocar outside the undistorted image (the frame labels are written in)"
                                         if cam.has_distortion else "trocar outside the image")
                        else:
                            bbox_obj = project_vertices_bbox(verts, wcam.K, T[:3, :3], T[:3, 3])
                            rel = write_image_files(writer.split_dir, scene_id, im_id, img, [mask], [mask_visib],
                                                    rgb_ext, bgr=True)
                            rec = ImageRecord(scene_id, im_id, rel, W, H, wcam.K.ravel().tolist())
                            rec.gt.append({"cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": T[:3, 3].tolist(),
                                           "obj_id": int(obj_id)})
                            n_all = silhouette_count_all(renderer, wcam.K, RenderObject("obj", T[:3, :3], T[:3, 3]),
                                                         bbox_obj, W, H, int(np.count_nonzero(mask)))
                            info = gt_info_from_masks(mask, mask_visib, bbox_obj, px_count_all=n_all)
                            rec.gt_info.append(info)
                            ann = coco_annotation_from_mask(mask_visib)
                            ann.update(gt_id=0, obj_id=int(obj_id), visib_fract=info["visib_fract"])
                            rec.coco_anns.append(ann)
                            writer.add_record(rec)
                            fr.ok, fr.im_id, fr.T_cam_obj, fr.visib_fract = True, im_id, T, info["visib_fract"]
                            im_id += 1
                            lines.append(f"scene {scene_id} im {fr.im_id}  board {bp.n_markers} markers "
                                         f"{bp.reproj_rms_px:.2f} px")
                            clicked = reproj = None
                            if p.resolve() == ref_path.resolve():
                                lines.append(f"reference: PnP {pose.rms_px:.2f} px")
                                clicked = uv
                                reproj = cv2.projectPoints(pts.xyz, cv2.Rodrigues(pose.R)[0], pose.t, wcam.K, None)[0]
                            cv2.imwrite(opencv_path(qa_dir / qa_name), draw_overlay(
                                img, wcam.K, mask, T, bp.T, axis_len, max(board.marker_mm, board.square_mm) * 2,
                                lines, clicked, reproj))
                            fr.qa = f"qa/{split}/{qa_name}"
                            continue
                # Left out: still draw what was found, so the reason can be seen.
                lines.append(f"LEFT OUT: {fr.reason}")
                cv2.imwrite(opencv_path(qa_dir / qa_name), draw_overlay(img, wcam.K, None, None, bp.T if bp.ok else None,
                                                                lines=lines, ok=False))
                fr.qa = f"qa/{split}/{qa_name}"
    except KeyboardInterrupt:  # as in `synth`: what was annotated stays a usable dataset
        interrupted = True
        results = [r for r in results if r.frames]
        if results and not results[-1].frames[-1].ok and results[-1].frames[-1].qa is None:
            results[-1].frames.pop()  # the image being worked on when it came: neither annotated nor left out
    finally:
        renderer.release()
    if interrupted:
        writer.remove_unrecorded()
    writer.close(coco=True)
    report = AnnotationReport(out_dir, anchored[0][3], any(c.has_distortion for _, _, c, _ in anchored), board.text,
                              max_reproj_px, results, interrupted, sum(len(images) for _, images, _, _ in anchored),
                              split)
    from ..datasets.jsonio import save_json

    d = report.to_json()
    if kept_reports:  # nothing of the other splits is lost: their trainers' same-photos check reads it
        d["other_splits"] = kept_reports
    save_json(out_dir / REPORT, d)
    return report
