"""Light fixed in the room: the camera is fixed too, so the lights keep their directions
in camera axes while the head turns under them, and shading and highlights move across
the face from view to view (Lambert plus a Blinn-Phong specular lobe, in linear light)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Lights:
    """Directions are the way the light travels, camera axes (x right, y down, z forward):
    the key comes from the camera's upper left, 45 degrees to the side; the fill, weaker
    and cooler, from the right. `specular` and `shininess` make skin's soft highlight."""
    key_direction: tuple[float, float, float] = (0.65, 0.35, 0.65)
    key_colour: tuple[float, float, float] = (1.0, 0.96, 0.90)
    key: float = 0.85
    fill_direction: tuple[float, float, float] = (-0.8, 0.1, 0.6)
    fill_colour: tuple[float, float, float] = (0.90, 0.95, 1.0)
    fill: float = 0.25
    ambient: float = 0.18
    specular: float = 0.12
    shininess: float = 30.0


def shade(albedo: np.ndarray, normals: np.ndarray, rays: np.ndarray, lights: Lights = Lights()) -> np.ndarray:
    """Linear RGB (n, 3) of surface points with linear `albedo` (n, 3), unit `normals`
    (n, 3) turned towards the camera and viewing `rays` (n, 3), all in camera axes."""
    to_viewer = -rays / np.linalg.norm(rays, axis=1, keepdims=True)
    colour = np.full_like(albedo, lights.ambient)
    for direction, tint, strength in ((lights.key_direction, lights.key_colour, lights.key),
                                      (lights.fill_direction, lights.fill_colour, lights.fill)):
        to_light = -np.asarray(direction) / np.linalg.norm(direction)
        colour += strength * np.clip(normals @ to_light, 0.0, None)[:, None] * np.asarray(tint)
    to_key = -np.asarray(lights.key_direction) / np.linalg.norm(lights.key_direction)
    half = to_viewer + to_key
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    lobe = np.clip(np.sum(normals * half, axis=1), 0.0, None) ** lights.shininess * (normals @ to_key > 0)
    return albedo * colour + lights.specular * lights.key * lobe[:, None] * np.asarray(lights.key_colour)


def srgb_to_linear(srgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> linear light (IEC 61966-2-1)."""
    srgb = np.asarray(srgb, np.float32)
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> sRGB in [0, 1]."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055).astype(np.float32)
