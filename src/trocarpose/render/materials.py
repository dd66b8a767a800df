"""Surface materials and lights for the renderer (metallic Cook-Torrance shading).

Colours are display (sRGB-encoded) values in 0..1, as one would pick them from a photo; the
shader linearises them, shades in linear light and encodes the result back to sRGB.
Light directions are in the OpenCV camera frame (x right, y down, z forward) and point from the
surface towards the light, so (0, -1, -1) is a light above the camera shining down and forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Material:
    """A metallic-roughness material (the glTF / Disney model, Cook-Torrance GGX specular).

    color: base colour, sRGB in 0..1 (default: the dark bronze of a 23G hub).
    metallic: 0 = dielectric (diffuse + 4 % white specular), 1 = metal (coloured specular only).
    roughness: GGX perceptual roughness in (0, 1]; small = tight, bright highlights.
    specular: multiplier on every specular term (1 = physically based).
    """

    color: tuple[float, float, float] = (0.42, 0.30, 0.16)
    metallic: float = 0.85
    roughness: float = 0.33
    specular: float = 1.0

    @classmethod
    def bronze(cls) -> "Material":
        """The default dark bronze trocar hub."""
        return cls()

    @classmethod
    def steel(cls) -> "Material":
        """Polished stainless steel, for instrument shafts."""
        return cls(color=(0.82, 0.82, 0.84), metallic=1.0, roughness=0.32, specular=1.0)


@dataclass
class Light:
    """A directional light (a distant spotlight) plus the ambient and environment terms it brings.

    direction: (3,) camera frame, from the surface towards the light (normalised by the renderer).
    color: sRGB colour in 0..1 (default warm halogen-like white).
    intensity: radiance scale of the directional light.
    ambient: uniform ambient light (scaled by color), lights surfaces facing away from the light.
    environment: strength of a soft studio-like environment reflected by metal: bright towards
      ``env_direction`` (by default the camera side and above, like a microscope's lamp), dim elsewhere.
    env_direction: (3,) camera frame, where the environment's bright side is.
    """

    direction: tuple[float, float, float] = (-0.35, -0.55, -1.0)
    color: tuple[float, float, float] = (1.0, 0.86, 0.68)
    intensity: float = 3.2
    ambient: float = 0.06
    environment: float = 0.55
    env_direction: tuple[float, float, float] = (0.0, -0.45, -1.0)

    def unit_direction(self) -> np.ndarray:
        d = np.asarray(self.direction, dtype=float).reshape(3)
        n = np.linalg.norm(d)
        return d / n if n > 0 else np.array([0.0, 0.0, -1.0])


DEFAULT_LIGHT = Light()
# Key light plus a weak cool fill from the other side, so that shafts show a highlight stripe
# whatever their direction; the renderer's default.
DEFAULT_LIGHTS = (
    Light(),
    Light(direction=(0.7, 0.25, -0.6), color=(0.85, 0.92, 1.0), intensity=1.2, ambient=0.0, environment=0.0),
)

