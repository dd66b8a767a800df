"""Trocar model: the parametric 23G hub, an instrument shaft, CAD loading and BOP model files.

Model frame: z is the symmetry axis pointing out of the eye; the origin is the entry point at the
centre of the hub's base (z = 0); the top of the flange is at z = dims.height. Units: mm.
"""

from .cad import (
    HubExtent,
    frame_note,
    load_cad,
    mesh_diameter,
    models_info_entry,
    read_bop_model,
    read_models_info,
    write_bop_models,
)
from .instrument import instrument_pose_through_trocar, make_instrument_mesh, sclera_clip_plane
from .model import TROCAR_23G, TrocarDims, make_trocar_mesh, trocar_keypoints, trocar_profile

__all__ = [
    "TROCAR_23G", "TrocarDims", "make_trocar_mesh", "trocar_keypoints", "trocar_profile",
    "instrument_pose_through_trocar", "make_instrument_mesh", "sclera_clip_plane",
    "HubExtent", "frame_note", "load_cad", "mesh_diameter", "models_info_entry", "read_bop_model", "read_models_info",
    "write_bop_models",
]
