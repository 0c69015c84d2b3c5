"""The camera's side of a photograph: the head composited over the static room with its
motion smear, defocus, exposure and white balance drifting per shot, shot and read
noise, and 8-bit output (JPEG compression happens when the file is written)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..render import Rendering
from .conditions import CaptureConditions
from .lighting import Lights, linear_to_srgb, shade, srgb_to_linear


@dataclass(frozen=True)
class ShotSettings:
    """One view's drawn settings: exposure `gain` (linear) and `white_balance` (3,) gains."""
    gain: float
    white_balance: tuple[float, float, float]


def draw_settings(conditions: CaptureConditions, rng: np.random.Generator) -> ShotSettings:
    """A view's exposure (2 ** N(0, stops)) and white balance (exp N(0, wb) per channel, green held)."""
    gain = float(2.0 ** rng.normal(0.0, conditions.exposure_stops)) if conditions.exposure_stops else 1.0
    wb = np.exp(rng.normal(0.0, conditions.white_balance, 3)) if conditions.white_balance else np.ones(3)
    return ShotSettings(gain, tuple(float(g) for g in wb / wb[1]))


def photograph(rendering: Rendering, background: np.ndarray | None, conditions: CaptureConditions,
               settings: ShotSettings, rng: np.random.Generator, lights: Lights = Lights()) -> np.ndarray:
    """(h, w, 3) uint8 sRGB of an exact unlit `rendering` (colour = albedo) taken as
    `conditions` ask; `background` (h, w, 3) linear RGB, None for white."""
    if not conditions.photometric:
        return np.clip(np.rint(rendering.color * 255.0), 0, 255).astype(np.uint8)
    mask = rendering.mask
    head = srgb_to_linear(rendering.color)
    if conditions.lighting:
        head[mask] = shade(head[mask], rendering.normals[mask], rendering.rays[mask], lights)
    alpha = mask.astype(np.float32)
    head *= alpha[..., None]
    if conditions.motion_px > 0:  # the head moves during the exposure, the room does not
        kernel = _line_kernel(conditions.motion_px)
        head, alpha = cv2.filter2D(head, -1, kernel), cv2.filter2D(alpha, -1, kernel)
    room = np.ones_like(head) if background is None else background
    image = head + (1.0 - alpha)[..., None] * room
    if conditions.defocus_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), conditions.defocus_px)
    image = image * settings.gain * np.asarray(settings.white_balance, np.float32)
    grey = linear_to_srgb(image) * 255.0
    if conditions.sensor_noise > 0:
        grey = grey + rng.standard_normal(grey.shape).astype(np.float32) * noise_std(grey, conditions.sensor_noise)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def noise_std(grey: np.ndarray, sigma_mid: float) -> np.ndarray:
    """Per-pixel noise std (grey levels) at signal `grey` (0-255): read variance sigma²/3
    plus shot variance growing linearly with the signal, 2 sigma²/3 at mid-grey (128)."""
    return np.sqrt(sigma_mid ** 2 / 3.0 + (2.0 * sigma_mid ** 2 / 3.0) * np.clip(grey, 0, 255) / 128.0).astype(np.float32)


def _line_kernel(length: float) -> np.ndarray:
    """A horizontal box of `length` pixels (fractional ends weighted), normalised."""
    half = length / 2.0
    n = int(np.ceil(half)) * 2 + 1
    x = np.arange(n) - n // 2
    weights = np.clip(half + 0.5 - np.abs(x), 0.0, 1.0).astype(np.float32)
    return (weights / weights.sum())[None, :]
