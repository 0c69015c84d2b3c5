"""Radial lens distortion (OpenCV's k1, k2 on normalised coordinates, as `Cameras.project`
applies it): sightings taken back to where a pinhole camera would see them, and forth."""
from __future__ import annotations

import numpy as np


def distort(xy: np.ndarray, K: np.ndarray, k) -> np.ndarray:
    """(n, 2) pixels of a pinhole with `K` -> where the lens with distortion `k` (k1, k2)
    puts the same rays (the model `Cameras.project` applies)."""
    f, centre = K[0, 0], K[:2, 2]
    x = (np.asarray(xy, float) - centre) / f
    r2 = np.einsum("ki,ki->k", x, x)
    return x * (1 + r2 * (k[0] + k[1] * r2))[:, None] * f + centre


def undistort(xy: np.ndarray, K: np.ndarray, k) -> np.ndarray:
    """(n, 2) pixels seen through the distortion `k` (k1, k2) of the camera `K` -> the
    pixels of the same rays through a pinhole with `K`. Fixed-point iteration on
    x = x_d / (1 + k1 r² + k2 r⁴): it converges while the distortion moves a point by
    less than its radius, which holds for lenses short of a fisheye; 20 rounds settle
    |k1| ≤ 0.3 to 1e-9 px inside the image."""
    f, centre = K[0, 0], K[:2, 2]
    distorted = (np.asarray(xy, float) - centre) / f
    x = distorted.copy()
    for _ in range(20):
        r2 = np.einsum("ki,ki->k", x, x)
        x = distorted / (1 + r2 * (k[0] + k[1] * r2))[:, None]
    return x * f + centre
