"""Headless renderer (moderngl on Mesa EGL): shaded metal RGB, exact instance masks, depth.

Takes OpenCV intrinsics and BOP poses (R_m2c, t_m2c in mm) directly; see
:mod:`trocarpose.render.renderer` for the passes and :mod:`trocarpose.render.projection` for the
pixel convention (pixel centres at integer coordinates).
"""

from .materials import DEFAULT_LIGHT, DEFAULT_LIGHTS, Light, Material
from .projection import gl_projection_from_K, project_points, project_vertices_bbox
from .renderer import (
    EGL_PACKAGES,
    Renderer,
    RenderObject,
    RenderResult,
    create_context,
    crease_normals,
    egl_error_message,
    silhouette_count_all,
)

__all__ = [
    "DEFAULT_LIGHT", "DEFAULT_LIGHTS", "Light", "Material",
    "gl_projection_from_K", "project_points", "project_vertices_bbox",
    "EGL_PACKAGES", "Renderer", "RenderObject", "RenderResult", "create_context", "crease_normals",
    "egl_error_message", "silhouette_count_all",
]
