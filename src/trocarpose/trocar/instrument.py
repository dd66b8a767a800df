"""A surgical instrument (a thin straight shaft) and its pose when inserted through a trocar.

Instrument model frame: the shaft's axis is +z, the tip is at the origin and the shaft runs from
z = 0 (tip, inside the eye) to z = length (towards the surgeon). Units: mm.

Half of the public dataset's images show a tool in the trocar, so a pose network trained with
tools learns the trocar's axis, not the (nearly parallel, much longer) tool's.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import TrocarposeError
from ..geometry import R_from_axis
from .model import TROCAR_23G, TrocarDims


def make_instrument_mesh(diameter: float = 0.6, length: float = 30.0, sections: int = 24) -> trimesh.Trimesh:
    """Watertight shaft of ``diameter`` [mm] along +z from the tip (z = 0) to z = ``length`` [mm].

    The tip has a small 45° chamfer (10 % of the radius) so that its end face catches light like a
    real ground shaft end.
    """
    if not (np.isfinite(diameter) and np.isfinite(length)) or diameter <= 0 or length <= 0:
        raise TrocarposeError(f"instrument: diameter and length must be positive, got {diameter}, {length}")
    if int(sections) < 6:
        raise TrocarposeError(f"instrument: need at least 6 sections, got {sections}")
    r = diameter / 2.0
    c = min(0.1 * r, 0.25 * length)
    profile = np.array([[0.0, 0.0], [r - c, 0.0], [r, c], [r, length], [0.0, length]])
    mesh = trimesh.creation.revolve(profile, sections=int(sections))
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def instrument_pose_through_trocar(
    R_trocar: np.ndarray,
    t_trocar: np.ndarray,
    rng: np.random.Generator,
    max_misalignment_deg: float = 5.0,
    insertion_mm: float | tuple[float, float] = (3.0, 12.0),
    dims: TrocarDims = TROCAR_23G,
    tool_diameter: float = 0.6,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose (R_m2c (3,3), t_m2c (3,) mm) of an instrument passing through a trocar's lumen.

    R_trocar, t_trocar: the trocar's R_m2c, t_m2c. The tool's axis deviates from the trocar's +z
    by an angle drawn uniformly over the spherical cap of half-angle ``max_misalignment_deg``
    (uniform in cos), towards a uniform azimuth. The shaft crosses the middle of the hub at a
    random offset from the axis, small enough that the shaft stays inside the lumen over the whole
    hub height (when the misalignment allows it). The tip is ``insertion_mm`` below the base
    (z_trocar = -insertion, inside the eye; a scalar or a (low, high) range drawn uniformly),
    and the shaft leaves through the top along ~ +z of the trocar. The rotation of the tool about
    its own axis is random (it is symmetric anyway).
    """
    R_trocar = np.asarray(R_trocar, dtype=float).reshape(3, 3)
    t_trocar = np.asarray(t_trocar, dtype=float).reshape(3)
    if np.ndim(insertion_mm) == 0:
        insertion = float(insertion_mm)
    else:
        lo, hi = (float(v) for v in insertion_mm)
        insertion = float(rng.uniform(lo, hi))
    if not np.isfinite(insertion) or insertion < 0:
        raise TrocarposeError(f"insertion_mm: must be >= 0, got {insertion_mm}")
    if not 0.0 <= max_misalignment_deg < 90.0:
        raise TrocarposeError(f"max_misalignment_deg: must be in [0, 90), got {max_misalignment_deg}")

    cos_max = np.cos(np.deg2rad(max_misalignment_deg))
    cos_t = rng.uniform(cos_max, 1.0)
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    phi = rng.uniform(0.0, 2.0 * np.pi)
    d = np.array([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])

    # Shaft line: through `pivot` (mid-height of the hub) along d. Over half the hub height the
    # tilted line drifts by (H/2) tan(theta); the rest of the clearance is free for an offset.
    H = dims.height
    clearance = dims.lumen_radius - tool_diameter / 2.0
    drift = 0.5 * H * sin_t / cos_t
    off_max = max(0.0, clearance - drift - 0.02)
    rho = off_max * np.sqrt(rng.uniform())
    psi = rng.uniform(0.0, 2.0 * np.pi)
    pivot = np.array([rho * np.cos(psi), rho * np.sin(psi), 0.5 * H])
    lam = (-insertion - pivot[2]) / cos_t
    tip = pivot + lam * d

    R_rel = R_from_axis(d) @ _Rz(rng.uniform(0.0, 2.0 * np.pi))
    return R_trocar @ R_rel, R_trocar @ tip + t_trocar


def sclera_clip_plane(R_trocar: np.ndarray, t_trocar: np.ndarray) -> np.ndarray:
    """Plane (n, d) (4,) in the camera frame of the trocar's base (the sclera at the entry point).

    n = the trocar's axis (R_trocar[:, 2]), d = -n . t_trocar: camera points x with n . x + d >= 0
    are outside the eye. Give it as RenderObject.clip_plane of an inserted instrument so that the
    part of the shaft inside the eye is not drawn.
    """
    n = np.asarray(R_trocar, dtype=float).reshape(3, 3)[:, 2]
    return np.append(n, -float(n @ np.asarray(t_trocar, dtype=float).reshape(3)))
