"""CAD model I/O: load STL/OBJ/PLY meshes and write/read models in the BOP format.

BOP model format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):
``models/obj_{obj_id:06d}.ply`` with vertices in mm and per-vertex normals (x, y, z, nx, ny, nz,
triangle faces as ``vertex_indices``), and ``models/models_info.json`` with, per object id, the
``diameter`` (largest distance between two vertices, mm), the axis-aligned extents
``min_x/min_y/min_z/size_x/size_y/size_z`` (mm) and the symmetries; a trocar has a continuous
symmetry about its model z axis: ``{"axis": [0, 0, 1], "offset": [0, 0, 0]}``.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.distance import pdist

from ..errors import TrocarposeError

CAD_SUFFIXES = (".stl", ".obj", ".ply")
# The extent [mm] a model may have: a 23G hub is 2.4 mm across; an instrument head or a larger
# port is a few cm.  Outside this the file is in another unit.
CAD_SIZE_MM = (0.2, 300.0)


def load_cad(path: str | os.PathLike, scale: float = 1.0) -> trimesh.Trimesh:
    """Load a triangle mesh from an STL, OBJ or PLY file; vertices are multiplied by ``scale``.

    The result is in millimetres when the file is in mm and scale = 1 (use scale = 1000 for a
    file in metres). Multi-part files (OBJ groups, scenes) are merged into one mesh. Raises
    TrocarposeError for a missing, unsupported, unreadable or empty file.
    """
    p = Path(path)
    if not p.exists():
        raise TrocarposeError(f"{p}: CAD file not found")
    if not p.is_file():
        raise TrocarposeError(f"{p}: not a file")
    if p.suffix.lower() not in CAD_SUFFIXES:
        raise TrocarposeError(f"{p}: unsupported CAD format {p.suffix!r} (use .stl, .obj or .ply)")
    if not np.isfinite(scale) or scale <= 0:
        raise TrocarposeError(f"scale: must be a positive number, got {scale}")
    try:
        loaded = trimesh.load(str(p), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise TrocarposeError(f"{p}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise TrocarposeError(f"{p}: file holds no triangle mesh")
    mesh = loaded
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise TrocarposeError(f"{p}: mesh is empty (no triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise TrocarposeError(f"{p}: mesh has NaN or infinite vertices")
    if scale != 1.0:
        mesh.apply_scale(float(scale))
    # A closed mesh wound inside out is turned right (BOP tools shade by the normals); an open
    # one has no inside to tell by, and is kept as it is.
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    # A model in metres (the commonest CAD mistake) renders to no pixel at all, and a dataset of
    # empty instances would be written without a word: its size says which unit it is in.
    size = float(np.ptp(np.asarray(mesh.vertices, dtype=float), axis=0).max())
    if not CAD_SIZE_MM[0] <= size <= CAD_SIZE_MM[1]:
        if scale != 1.0:  # the file itself is size / scale units across: say so, not another guess
            hint = (f"the file is {size / scale:.4g} units across; give the --cad-scale (annotate: --model-scale) "
                    "that turns its unit into mm (1000 for metres, 1 for mm)")
        elif size < CAD_SIZE_MM[0]:
            hint = "in metres? pass --cad-scale 1000 (--model-scale for annotate)"
        else:
            hint = "in micrometres? pass --cad-scale 0.001 (--model-scale for annotate)"
        raise TrocarposeError(f"{p}: the model is {size:.4g} mm across after scaling by {scale:g}, "
                              f"not a trocar's size ({CAD_SIZE_MM[0]:g}-{CAD_SIZE_MM[1]:g} mm): {hint}")
    return mesh


@dataclass(frozen=True)
class HubExtent:
    """What the scene layout needs of a hub [mm], like :class:`~trocarpose.trocar.TrocarDims`:
    ``height`` along the model z (base at z = 0), ``max_radius`` from the z-axis, and
    ``lumen_radius``, the radius of the free channel along the z-axis (0 when a ray along the axis
    hits the model: no through hole an instrument could pass)."""

    height: float
    max_radius: float
    lumen_radius: float

    @classmethod
    def of_mesh(cls, mesh: trimesh.Trimesh) -> "HubExtent":
        v = np.asarray(mesh.vertices, dtype=float).reshape(-1, 3)
        if len(v) == 0:
            raise TrocarposeError("HubExtent: the mesh has no vertices")
        r = np.hypot(v[:, 0], v[:, 1])
        return cls(float(np.ptp(v[:, 2])), float(r.max()), channel_radius(v, np.asarray(mesh.faces)))


def channel_radius(vertices: np.ndarray, faces: np.ndarray, n_dirs: int = 32) -> float:
    """Radius [mm] of the free channel along the model z-axis of a mesh (V,3), (F,3): the distance
    from the axis to the nearest edge of the triangles seen along z, or 0 when a triangle covers
    the axis or the material does not surround it (seen from the axis, some of ``n_dirs``
    directions in the xy plane meet no edge: the axis runs beside the object, not through it)."""
    if len(faces) == 0:
        return 0.0
    tri = vertices[faces][:, :, :2]
    a, b = tri.reshape(-1, 2), np.roll(tri, -1, axis=1).reshape(-1, 2)  # each triangle's 3 edges
    cr = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]  # edge x origin: a triangle holds (0, 0) if all share a sign
    cr = cr.reshape(-1, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # a face standing in a plane along z projects to a segment (no area): it covers no point
    flat = area <= 1e-12 * max(float(np.ptp(vertices[:, :2])), 1e-12) ** 2
    if np.any(~flat & (np.all(cr >= 0, axis=1) | np.all(cr <= 0, axis=1))):
        return 0.0
    d = b - a
    t = np.clip(-(a * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-300), 0.0, 1.0)
    clearance = float(np.hypot(*(a + t[:, None] * d).T).min())
    # surrounded: a ray from the axis in each direction crosses some edge (a x d != 0 and
    # the crossing lies on the ray, within the edge)
    ang = np.linspace(0.0, 2.0 * np.pi, n_dirs, endpoint=False)
    for u in np.stack([np.cos(ang), np.sin(ang)], axis=1):
        den = u[0] * d[:, 1] - u[1] * d[:, 0]
        ok = np.abs(den) > 1e-15
        s_edge = np.where(ok, (u[1] * a[:, 0] - u[0] * a[:, 1]) / np.where(ok, den, 1.0), -1.0)
        s_ray = np.where(ok, (a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]) / np.where(ok, den, 1.0), -1.0)
        if not np.any(ok & (s_edge >= 0) & (s_edge <= 1) & (s_ray > 0)):
            return 0.0
    return clearance


def frame_note(mesh: trimesh.Trimesh, name: str = "the CAD model") -> str | None:
    """A note when a mesh does not look like it follows the model frame (origin at the centre of
    the hub's base, z along its axis out of the eye), else None: every pose is of the mesh's own
    origin and axis, so a model centred at mid-height gives positions that far from the entry point."""
    v = np.asarray(mesh.vertices, dtype=float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float(np.ptp(v, axis=0).max())
    tol = 0.02 * size
    problems = []
    if abs(lo[2]) > tol:
        problems.append(f"its lowest point is at z = {lo[2]:.3g} mm, not 0")
    centre = (lo[:2] + hi[:2]) / 2.0
    if np.hypot(*centre) > tol:
        problems.append(f"its footprint is centred at x, y = {centre[0]:.3g}, {centre[1]:.3g} mm, not on the z-axis")
    if not problems:
        return None
    return (f"note: {name}: {' and '.join(problems)}; poses are of its own origin and z-axis (the model frame "
            "wants the origin at the centre of the hub's base and z along its axis, out of the eye)")


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two of the vertices (N,3) [mm] (BOP's model ``diameter``).

    The farthest pair always lies on the convex hull, so only hull vertices are compared.
    """
    v = np.asarray(vertices, dtype=float).reshape(-1, 3)
    if len(v) < 2:
        return 0.0
    try:
        hv = trimesh.convex.convex_hull(v).vertices if len(v) > 2000 else v
    except Exception:  # degenerate (flat) point sets: fall back to all points
        hv = v
    return float(pdist(hv).max())


def is_symmetric_about_z(mesh: trimesh.Trimesh, tol: float = 0.02, n: int = 20000, seed: int = 0) -> bool:
    """Whether the model is (continuously) rotationally symmetric about its z axis: surface
    samples turned by 7°, 45°, 90° and 133° about z lie no farther from a second sample set than
    unturned ones do, give or take ``tol`` x its width about z (twice its largest distance from
    the axis); distances as 95th percentiles to the nearest sample.  The sampling's own spacing
    is taken off, so a tall or long part (a cannula) is judged by its shape, not its sample
    density.  An octagonal prism passes (its corners stand 3.8 % out: 0.05 mm on a 2.4 mm port,
    under half a pixel at 150 mm); a hexagonal one does not, however tall.

    What BOP's models_info "symmetries_continuous" says, and what the S² codebook and the
    symmetric axis error assume: a box or a non-round CAD model is not, and evaluating it as if
    it were would count every rotation about z as right."""
    if len(mesh.faces) == 0:
        return False
    width = _width_about_z(mesh)
    return _round_about_z(*_surface_samples(mesh, n, seed, 0.5 * tol * width), tol * width)


def _width_about_z(mesh: trimesh.Trimesh) -> float:
    """Twice the largest distance of a vertex from the model z axis [mm]."""
    v = np.asarray(mesh.vertices, dtype=float)
    return 2.0 * float(np.hypot(v[:, 0], v[:, 1]).max())


def _rz(deg: float) -> np.ndarray:
    c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def _round_about_z(tree, probe: np.ndarray, floor: float, allowed_mm: float) -> bool:
    """:func:`is_symmetric_about_z`'s test on samples from :func:`_surface_samples`."""
    return all(float(np.percentile(tree.query(probe @ _rz(deg).T)[0], 95)) <= floor + allowed_mm
               for deg in (7.0, 45.0, 90.0, 133.0))


def round_elsewhere(mesh: trimesh.Trimesh, tol: float = 0.02) -> tuple[np.ndarray, np.ndarray] | None:
    """(point (3,) [mm], unit direction (3,)) of a line other than the model's z axis about which
    the model is round, or None.  Lines tried: through its centre (of mass, if closed; else of its
    bounding box) along x, y, z and its principal axes of inertia, the axis of a solid of
    revolution being one of those.  For the note that a CAD file exported lying down (y up) or
    off the origin is a round part in the wrong frame, not one to train as non-round (so3)."""
    from ..geometry import rotation_between

    if len(mesh.faces) == 0:
        return None
    v = np.asarray(mesh.vertices, dtype=float)
    centre = np.asarray(mesh.center_mass, float) if mesh.is_watertight else (v.min(axis=0) + v.max(axis=0)) / 2.0
    dirs = [np.eye(3)[k] for k in range(3)]
    try:
        dirs += [np.asarray(d, float) for d in mesh.principal_inertia_vectors]
    except Exception:  # degenerate (flat, open) meshes have no usable inertia
        pass
    seen: list[np.ndarray] = []
    for d in dirs:
        d = d / np.linalg.norm(d)
        if any(abs(float(d @ e)) > 0.9999 for e in seen):
            continue
        seen.append(d)
        R = rotation_between(d, np.array([0.0, 0.0, 1.0]))  # the line onto the z axis
        moved = mesh.copy()
        moved.vertices = (v - centre) @ R.T
        if is_symmetric_about_z(moved, tol=tol):
            return centre, (d if d[np.argmax(np.abs(d))] > 0 else -d)
    return None


def not_round_note(mesh: trimesh.Trimesh) -> str:
    """What to add to "not rotationally symmetric about z": where the model is round, if it is."""
    found = round_elsewhere(mesh)
    if found is None:
        return ""
    c, d = (np.round(x, 4) + 0.0 for x in found)  # + 0.0: no "-0"; rounded: no "1e-17"
    return (f"; it is round about the line through ({c[0]:.3g}, {c[1]:.3g}, {c[2]:.3g}) mm along "
            f"({d[0]:.3g}, {d[1]:.3g}, {d[2]:.3g}): if that is the trocar's axis, turn and move the model so that "
            "the line is its z axis (the model frame: origin at the centre of the hub's base, z out of the eye)")


MAX_SAMPLES = 400_000  # surface samples at most (a 40 mm cannula at 2.4 mm wide needs about 300k)


def _surface_samples(mesh: trimesh.Trimesh, n: int, seed: int, spacing_mm: float):
    """(KD-tree of n surface samples, a second set of n probes, the probes' 95th-percentile
    distance to the tree [mm]: the sampling's own resolution).  Where that resolution is coarser
    than ``spacing_mm`` (a long part), n grows (spacing ~ 1/sqrt(n)) up to MAX_SAMPLES, so that
    shape, not sample density, decides the symmetry tests."""
    from scipy.spatial import cKDTree

    for _ in range(2):
        tree = cKDTree(trimesh.sample.sample_surface(mesh, n, seed=seed)[0])
        probe = trimesh.sample.sample_surface(mesh, n, seed=seed + 1)[0]
        floor = float(np.percentile(tree.query(probe)[0], 95))
        if floor <= spacing_mm or n >= MAX_SAMPLES:
            break
        n = int(min(MAX_SAMPLES, np.ceil(n * (floor / spacing_mm) ** 2)))
    return tree, probe, floor


MAX_FOLD = 12  # the largest n-fold symmetry about z looked for (a valve's slits, a hexagonal hub)


def symmetry_of_mesh(mesh: trimesh.Trimesh, n: int = 20000, seed: int = 0, slack: float = 1.3, tol: float = 0.02):
    """The model's symmetry in BOP's terms (a :class:`trocarpose.geometry.symmetry.Symmetry`):
    continuous about z (:func:`is_symmetric_about_z`), else the largest n-fold turn about z
    (n <= 12) that keeps its shape; and half a turn about a horizontal axis through the middle of
    its height (a spool with equal ends), along x for a round model, and for another along the
    horizontal line (searched to 0.05°) that fits best.  Axes through the model origin's z line
    only; every face counts, so the internal faces of a CAD file made of touching bodies can hide
    a symmetry (one closed shell is what to export).

    The test: surface samples moved by the candidate must lie as close to the surface as a second,
    unmoved set of samples does (95th percentile of the nearest-sample distance, within ``slack``
    of it): the samples' own spacing is the resolution, so a hexagonal prism is 6-fold and not
    7-fold (1.9x the spacing), and the 23G hub, whose flange is on one end, does not turn over
    (2.9x)."""
    from ..geometry.symmetry import NONE, make_symmetry

    if len(mesh.faces) == 0:
        return NONE
    v = np.asarray(mesh.vertices, dtype=float)
    width = _width_about_z(mesh)
    tree, probe, floor = _surface_samples(mesh, n, seed, 0.5 * tol * width)
    continuous = _round_about_z(tree, probe, floor, tol * width)
    # candidates screened on a few thousand probes (their own resolution), the winner confirmed on all
    few = probe[:: max(1, len(probe) // 4000)]
    floor_few = float(np.percentile(tree.query(few)[0], 95))

    def keeps(R: np.ndarray, t: np.ndarray, pts: np.ndarray = few, base: float = floor_few) -> bool:
        return float(np.percentile(tree.query(pts @ R.T + t)[0], 95)) <= slack * base

    def n_fold(k: int, pts: np.ndarray = few, base: float = floor_few) -> bool:
        return all(keeps(_rz(360.0 * j / k), np.zeros(3), pts, base) for j in range(1, k))

    fold = 1
    if not continuous:  # every power of the turn, so that a near miss (7-fold of a hexagon) is not taken
        fold = next((k for k in range(MAX_FOLD, 1, -1) if n_fold(k) and n_fold(k, probe, floor)), 1)
    turns = [_rz(360.0 * k / fold) for k in range(1, fold)]
    offsets = [np.zeros(3)] * len(turns)
    # half a turn about a horizontal line through the middle of the height: z -> 2c - z, about the
    # line at angle a in the xy plane: any a for a round part; for another, the a (repeating every
    # 180/n degrees) found by a 1° scan, then refined to 0.05°
    flip_t = np.array([0.0, 0.0, v[:, 2].min() + v[:, 2].max()])

    def flip(a: float) -> np.ndarray:
        return _rz(a) @ np.diag([1.0, -1.0, -1.0]) @ _rz(-a)

    def misfit(a: float) -> float:
        return float(np.percentile(tree.query(few @ flip(a).T + flip_t)[0], 95))

    a = 0.0
    if not continuous:
        scan = np.arange(0.0, 180.0 / fold, 1.0)
        a = float(scan[int(np.argmin([misfit(x) for x in scan]))])
        for step in (0.25, 0.05):
            near = a + step * np.arange(-4, 5)
            a = float(near[int(np.argmin([misfit(x) for x in near]))])
    if keeps(flip(a), flip_t) and keeps(flip(a), flip_t, probe, floor):
        flips = [_rz(360.0 * k / fold) @ flip(a) for k in range(fold)]
        turns += flips
        offsets += [flip_t] * len(flips)
    return make_symmetry(turns, offsets, continuous, size_mm=mesh_diameter(v))


def models_info_entry(mesh: trimesh.Trimesh, symmetric=True) -> dict:
    """The models_info.json entry of one model: diameter, extents and its symmetries.

    ``symmetric``: True (the continuous symmetry about z alone), False (none), or a
    :class:`trocarpose.geometry.symmetry.Symmetry` (e.g. :func:`symmetry_of_mesh`'s)."""
    v = np.asarray(mesh.vertices, dtype=float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    info = {
        "diameter": mesh_diameter(v),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(hi[0] - lo[0]),
        "size_y": float(hi[1] - lo[1]),
        "size_z": float(hi[2] - lo[2]),
    }
    from ..geometry.symmetry import ABOUT_Z, NONE

    if isinstance(symmetric, bool):
        symmetric = ABOUT_Z if symmetric else NONE
    # (its own "diameter" is the mesh's, written above)
    info.update({k: v for k, v in symmetric.to_json().items() if k != "diameter"})
    return info


def ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """ASCII PLY of the mesh with x, y, z, nx, ny, nz per vertex, as the BOP toolkit writes it.

    Deterministic: the same mesh gives the same bytes.
    """
    v = np.asarray(mesh.vertices, dtype=float)
    n = np.asarray(mesh.vertex_normals, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    buf = io.StringIO()
    buf.write(
        "ply\nformat ascii 1.0\ncomment trocarpose model, units: mm\n"
        f"element vertex {len(v)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    np.savetxt(buf, np.hstack([v, n]), fmt="%.6f")
    np.savetxt(buf, np.hstack([np.full((len(f), 1), 3), f]), fmt="%d")
    return buf.getvalue().encode("ascii")


def write_bop_models(
    models_dir: str | os.PathLike, mesh: trimesh.Trimesh, obj_id: int = 1, symmetric=True
) -> Path:
    """Write ``models_dir/obj_{obj_id:06d}.ply`` and add/replace its entry in models_info.json
    (``symmetric`` as in :func:`models_info_entry`).

    Existing entries of other objects in models_info.json are kept. Returns the PLY's path.
    """
    if len(mesh.faces) == 0:
        raise TrocarposeError("write_bop_models: mesh is empty")
    d = Path(models_dir)
    d.mkdir(parents=True, exist_ok=True)
    ply_path = d / f"obj_{int(obj_id):06d}.ply"
    ply_path.write_bytes(ply_bytes(mesh))
    info_path = d / "models_info.json"
    info = {}
    if info_path.exists():
        try:
            info = json.loads(info_path.read_text())
        except json.JSONDecodeError as exc:
            raise TrocarposeError(f"{info_path}: not valid JSON ({exc})") from None
    info[str(int(obj_id))] = models_info_entry(mesh, symmetric=symmetric)
    info = {k: info[k] for k in sorted(info, key=int)}
    info_path.write_text(json.dumps(info, indent=2) + "\n")
    return ply_path


def read_bop_model(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a BOP model PLY (vertices in mm, vertex order kept) as a trimesh.Trimesh."""
    p = Path(path)
    if not p.is_file():
        raise TrocarposeError(f"{p}: BOP model file not found")
    try:
        mesh = trimesh.load(str(p), file_type="ply", force="mesh", process=False)
    except Exception as exc:
        raise TrocarposeError(f"{p}: cannot read PLY ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TrocarposeError(f"{p}: PLY holds no triangles")
    return mesh


def read_models_info(path: str | os.PathLike) -> dict[int, dict]:
    """models_info.json as {obj_id: entry}."""
    from ..datasets.jsonio import load_json

    raw = load_json(path, "models_info.json")
    return {int(k): v for k, v in raw.items()}
