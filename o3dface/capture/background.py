"""A static, cluttered room behind the head: the camera is fixed, so one picture serves
every view. Procedural (seeded), so it needs no photograph and no licence: a painted wall
with a light gradient and stains, a bookcase, framed pictures, a door frame, a plant and
a lamp, slightly out of focus as a background is."""
from __future__ import annotations

import cv2
import numpy as np

from .lighting import srgb_to_linear


def cluttered_room(size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(h, w, 3) float32 linear RGB of a room seen by a `size` (w, h) camera."""
    w, h = size
    s = min(w, h)
    wall = rng.uniform(0.6, 0.85) * (1 + rng.normal(0, 0.04, 3)) * [1.02, 1.0, 0.94]  # off-white paint
    gradient = np.linspace(1.08, 0.82, w, dtype=np.float32)[None, :, None] * np.linspace(1.05, 0.9, h, dtype=np.float32)[:, None, None]
    stains = cv2.resize(rng.normal(0, 1, (h // 64 + 2, w // 64 + 2)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    image = np.ascontiguousarray(wall * gradient * (1 + 0.03 * stains[..., None]), np.float32)
    _bookcase(image, rng, x0=int(w * rng.uniform(0.0, 0.08)), width=int(w * rng.uniform(0.22, 0.3)), s=s)
    for _ in range(int(rng.integers(2, 4))):  # framed pictures, upper half, either side
        fw, fh = int(s * rng.uniform(0.12, 0.22)), int(s * rng.uniform(0.1, 0.18))
        x = int(rng.choice([rng.uniform(0.02, 0.3), rng.uniform(0.62, 0.9)]) * w)
        y = int(rng.uniform(0.03, 0.35) * h)
        cv2.rectangle(image, (x, y), (x + fw, y + fh), rng.uniform(0.05, 0.5, 3).tolist(), -1)
        border = max(2, s // 80)
        _paste(image, _painting(rng, (fw - 2 * border, fh - 2 * border)), x + border, y + border)
    door = int(w * rng.uniform(0.72, 0.86))
    cv2.rectangle(image, (door, int(0.08 * h)), (door + int(0.2 * s), h), (0.9, 0.88, 0.84), max(3, s // 60))
    _plant(image, rng, centre=(int(w * rng.uniform(0.84, 0.95)), int(h * 0.78)), s=s)
    lamp = (int(w * rng.uniform(0.6, 0.7)), int(h * 0.12))
    cv2.ellipse(image, lamp, (int(0.05 * s), int(0.03 * s)), 0, 180, 360, (0.98, 0.95, 0.85), -1)
    image = cv2.GaussianBlur(image, (0, 0), max(0.8, s / 700))
    return srgb_to_linear(np.clip(image, 0, 1))


def _bookcase(image: np.ndarray, rng: np.random.Generator, x0: int, width: int, s: int) -> None:
    """Shelves of books of random widths, heights and colours, in place (sRGB)."""
    h = image.shape[0]
    cv2.rectangle(image, (x0, int(0.05 * h)), (x0 + width, h), (0.35, 0.22, 0.12), -1)
    shelf = int(0.16 * h)
    for top in range(int(0.07 * h), h - shelf // 2, shelf):
        x = x0 + max(2, s // 100)
        while x < x0 + width - s // 40:
            bw = int(s * rng.uniform(0.008, 0.03))
            bh = int(shelf * rng.uniform(0.6, 0.92))
            colour = rng.uniform(0.05, 0.8, 3)
            cv2.rectangle(image, (x, top + shelf - bh), (x + bw, top + shelf - 4), colour.tolist(), -1)
            if rng.uniform() < 0.5:  # a title band
                band = top + shelf - int(bh * rng.uniform(0.3, 0.7))
                cv2.rectangle(image, (x, band), (x + bw, band + max(1, bh // 12)), (colour * 0.4 + 0.5).tolist(), -1)
            x += bw + int(rng.integers(0, 3))
        cv2.rectangle(image, (x0, top + shelf - 4), (x0 + width, top + shelf), (0.25, 0.15, 0.08), -1)


def _paste(image: np.ndarray, patch: np.ndarray, x: int, y: int) -> None:
    """Copy `patch` into `image` with its top-left corner at (x, y), clipped to the image."""
    h, w = image.shape[:2]
    ph, pw = min(patch.shape[0], h - y), min(patch.shape[1], w - x)
    if ph > 0 and pw > 0:
        image[y:y + ph, x:x + pw] = patch[:ph, :pw]


def _painting(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) sRGB: smooth colour fields with a few hard-edged shapes."""
    w, h = max(size[0], 1), max(size[1], 1)
    fields = cv2.resize(rng.uniform(0.1, 0.9, (3, 3, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(4):
        centre = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.circle(fields, centre, int(rng.uniform(0.05, 0.3) * min(w, h)) + 1, rng.uniform(0, 1, 3).tolist(), -1)
    return np.clip(fields, 0, 1)


def _plant(image: np.ndarray, rng: np.random.Generator, centre: tuple[int, int], s: int) -> None:
    """A pot with leaves, in place (sRGB)."""
    cx, cy = centre
    pot = int(0.05 * s)
    cv2.rectangle(image, (cx - pot, cy), (cx + pot, cy + 2 * pot), (0.55, 0.3, 0.2), -1)
    for _ in range(14):
        angle = rng.uniform(-150, -30)
        length = rng.uniform(0.06, 0.16) * s
        tip = (int(cx + length * np.cos(np.radians(angle))), int(cy + length * np.sin(np.radians(angle))))
        mid = ((cx + tip[0]) // 2, (cy + tip[1]) // 2)
        axes = (int(length / 2), max(2, int(length / 7)))
        cv2.ellipse(image, mid, axes, angle, 0, 360, (rng.uniform(0.05, 0.2), rng.uniform(0.3, 0.55), rng.uniform(0.05, 0.2)), -1)
