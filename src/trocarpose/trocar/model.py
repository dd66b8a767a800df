"""Parametric trocar hub: a spool-shaped surface of revolution with the lumen through it.

Model frame (the package-wide convention, also used by the BOP models):

* z is the symmetry axis, pointing out of the eye;
* the origin is the entry point: the centre of the hub's base, which sits on the sclera;
* the base is the plane z = 0 and the top of the flange is z = ``dims.height``
  (= body_height + flange_height = 1.7672 mm for the 23G hub).

Half profile of the default 23G hub (radius r right, height z up, mm); revolving it about the
z axis gives the hub, the lumen wall being the left edge::

    z = 1.7672   .------------.    top face: flat annulus; rounded outer edge and lumen lead-in
                 |   flange   |    r up to flange_radius = 1.215, z = 1.2725 .. 1.7672
    z = 1.2725   |       .----'    flange underside: flat annulus (a rim that catches light)
                 |       (         waist: concave groove, r = waist_radius = 0.97 at mid-height
    z = 0.25     |        '.
                 |          |      base collar: r = outer_radius = 1.215
    z = 0        '----------'      base: flat annulus, rounded outer edge
               r = 0.68   r = 1.215

The numbers named in the public 23G dataset (outer radius 1.215, lumen radius 0.68, body height
1.2725, top flange 0.4947) are kept exactly; the waist, collar and rounded edges are this model's own
choice to give it the spool look of a real valved cannula hub, and every one can be changed.
``outer_radius`` is the largest radius, so the hub is 2.43 mm across, the port size quoted for 23G.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from ..errors import TrocarposeError


@dataclass(frozen=True)
class TrocarDims:
    """Named dimensions of a trocar hub, all in millimetres.

    outer_radius: radius of the base collar (the hub's outside where it meets the sclera).
    lumen_radius: radius of the through hole (the cannula's lumen) the instrument passes through.
    body_height: height of the body, from the base (z = 0) to the underside of the flange.
    flange_height: height of the top flange (cap), from body_height to the top.
    flange_radius: radius of the top flange (1.215 mm, 2.43 mm across, as the base collar of the
      23G hub; it does not follow outer_radius when that is changed).
    waist_radius: radius of the body's concave waist at mid-height (< outer_radius): the spool's
      groove between the base collar and the flange.
    base_collar_height: height of the straight collar at the base before the waist starts.
    edge_round: radius of the rounded outer edges (top face, flange underside, base): rounded
      metal edges catch the light from many directions, which makes the bright rims of a photo.
    lumen_round: radius of the rounded edge where the lumen meets the top face (the lead-in).
    round_segments: straight segments per rounded edge (quarter circle).
    waist_segments: half the number of straight segments approximating the waist's curve.
    """

    outer_radius: float = 1.215
    lumen_radius: float = 0.68
    body_height: float = 1.2725
    flange_height: float = 0.4947
    flange_radius: float = 1.215
    waist_radius: float = 0.97
    base_collar_height: float = 0.25
    edge_round: float = 0.08
    lumen_round: float = 0.10
    round_segments: int = 3
    waist_segments: int = 4

    @property
    def height(self) -> float:
        """Total height of the hub [mm]: body_height + flange_height."""
        return self.body_height + self.flange_height

    @property
    def max_radius(self) -> float:
        """Largest radius of the hub [mm]."""
        return max(self.outer_radius, self.flange_radius)

    def validate(self) -> None:
        """Raise TrocarposeError when the dimensions cannot form a hub."""
        for k, v in asdict(self).items():
            if not np.isfinite(v) or v < 0 or (v == 0 and k not in ("edge_round", "lumen_round")):
                raise TrocarposeError(f"TrocarDims.{k}: must be a positive finite number, got {v}")
        if not self.lumen_radius + self.lumen_round < self.waist_radius <= self.outer_radius:
            raise TrocarposeError(
                f"TrocarDims: need lumen_radius + lumen_round < waist_radius <= outer_radius, got "
                f"{self.lumen_radius} + {self.lumen_round}, {self.waist_radius}, {self.outer_radius}"
            )
        if self.flange_radius < self.waist_radius + self.edge_round:
            raise TrocarposeError(f"TrocarDims.flange_radius: {self.flange_radius} must exceed the waist")
        if self.flange_radius - self.edge_round <= self.lumen_radius + self.lumen_round:
            raise TrocarposeError(f"TrocarDims.flange_radius: {self.flange_radius} leaves no top face")
        if self.base_collar_height <= self.edge_round or self.base_collar_height >= self.body_height:
            raise TrocarposeError(
                f"TrocarDims.base_collar_height: must be in (edge_round, body_height), got {self.base_collar_height}"
            )
        if 2 * self.edge_round >= self.flange_height or self.lumen_round + self.edge_round >= self.flange_height:
            raise TrocarposeError("TrocarDims: edge_round/lumen_round too large for flange_height")
        if self.round_segments < 1 or self.waist_segments < 1:
            raise TrocarposeError("TrocarDims: round_segments and waist_segments must be >= 1")


TROCAR_23G = TrocarDims()


def _round_corner(corner, d_in, d_out, radius: float, segments: int) -> list[tuple[float, float]]:
    """Points of a quarter-circle fillet replacing a 90° profile corner (d_in, d_out unit, (r, z))."""
    c, di, do = (np.asarray(v, dtype=float) for v in (corner, d_in, d_out))
    if radius <= 0:
        return [tuple(c)]
    centre = c - radius * di + radius * do
    phi = np.linspace(0.0, np.pi / 2.0, segments + 1)
    pts = centre[None] - radius * np.cos(phi)[:, None] * do[None] + radius * np.sin(phi)[:, None] * di[None]
    return [tuple(p) for p in pts]


def trocar_profile(dims: TrocarDims = TROCAR_23G) -> np.ndarray:
    """Closed (r, z) profile of the hub, counter-clockwise, first point repeated last: (N, 2) [mm].

    Revolving it about z gives the hub; counter-clockwise order makes the normals point outwards.
    """
    dims.validate()
    R, Rf, Rw, Rl = dims.outer_radius, dims.flange_radius, dims.waist_radius, dims.lumen_radius
    e, el, n_r = dims.edge_round, dims.lumen_round, dims.round_segments
    H, hb, z0 = dims.height, dims.body_height, dims.base_collar_height
    right, up, left, down = (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)
    pts: list[tuple[float, float]] = [(Rl, 0.0)]
    pts += _round_corner((R, 0.0), right, up, e, n_r)  # base outer edge
    pts += [(R, z0)]
    # Waist: from the collar (R at z0) in to ~Rw at mid-height and out again to r_top under the
    # flange, a linear blend plus a sine bump (smooth, no kink inside the groove).
    r_top = Rw + 0.4 * (min(R, Rf) - Rw)
    s = np.linspace(0.0, 1.0, 2 * dims.waist_segments + 1)[1:]
    r = R + (r_top - R) * s + (Rw - 0.5 * (R + r_top)) * np.sin(np.pi * s)
    pts += list(zip(r.tolist(), (z0 + (hb - z0) * s).tolist()))
    pts += _round_corner((Rf, hb), right, up, e, n_r)  # flange underside outer edge
    pts += _round_corner((Rf, H), up, left, e, n_r)  # top outer edge
    pts += _round_corner((Rl, H), left, down, el, n_r)  # lumen lead-in
    pts += [(Rl, 0.0)]
    return np.asarray(pts, dtype=float)


def make_trocar_mesh(dims: TrocarDims = TROCAR_23G, sections: int = 64) -> trimesh.Trimesh:
    """Watertight hub mesh (genus 1: the lumen goes through) in the model frame, in mm.

    sections: number of angular steps of the revolution (a multiple of 4 puts the 0/90/180/270°
    keypoints exactly on vertices). Vertices are in mm; normals point outwards.
    """
    if int(sections) < 8:
        raise TrocarposeError(f"sections: need at least 8 angular sections, got {sections}")
    mesh = trimesh.creation.revolve(trocar_profile(dims), sections=int(sections))
    mesh.merge_vertices()
    mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:  # a profile given clockwise; keep normals outwards whatever the dims
        mesh.invert()
    return mesh


def _ring(r: float, z: float, prefix: str) -> dict[str, np.ndarray]:
    out = {}
    for a in (0, 90, 180, 270):
        t = np.deg2rad(a)
        out[f"{prefix}_{a}deg"] = np.array([r * np.cos(t), r * np.sin(t), z])
    return out


def trocar_keypoints(dims: TrocarDims = TROCAR_23G) -> dict[str, np.ndarray]:
    """Named 3-D model keypoints [mm] for PnP annotation, in a stable order.

    Rings of 4 points at 0/90/180/270° about z (0° on +x, 90° on +y):
      top_outer_*: outer edge of the flat top face (where the rounded top edge starts);
      top_inner_*: inner edge of the flat top face (where the lumen's rounded lead-in starts);
      flange_bottom_*: outer edge of the flange's flat underside (where its rounded edge starts);
      base_outer_*: outer edge of the flat base (where the rounded base edge starts).
    All of these lie on the surface (on vertices when ``sections`` is a multiple of 4).
    base_center (the origin, the entry point) and top_center lie on the axis, inside the lumen,
    not on the surface.
    """
    dims.validate()
    H = dims.height
    kp: dict[str, np.ndarray] = {}
    kp.update(_ring(dims.flange_radius - dims.edge_round, H, "top_outer"))
    kp.update(_ring(dims.lumen_radius + dims.lumen_round, H, "top_inner"))
    kp.update(_ring(dims.flange_radius - dims.edge_round, dims.body_height, "flange_bottom"))
    kp.update(_ring(dims.outer_radius - dims.edge_round, 0.0, "base_outer"))
    kp["base_center"] = np.zeros(3)
    kp["top_center"] = np.array([0.0, 0.0, H])
    return kp
