"""Radial lens distortion, OpenCV's k1, k2 on normalised coordinates: x_d = x (1 + k1 r²
+ k2 r⁴). One model for the cameras' projection (`io.Cameras.project`), the renderer's
rays (`render.camera_rays`), the bundle adjustment and the calibration's undistortion."""
from __future__ import annotations

import numpy as np


def bend(x: np.ndarray, k) -> np.ndarray:
    """(...,) the factor 1 + k1 r² + k2 r⁴ at normalised points x (..., 2)."""
    r2 = np.sum(x * x, axis=-1)
    return 1 + r2 * (k[0] + k[1] * r2)


def straighten(distorted: np.ndarray, k) -> np.ndarray:
    """Normalised points (..., 2) seen through the lens -> where a pinhole sees the same
    rays: fixed-point iteration on x = x_d / bend(x), which converges while the lens moves
    a point by less than its radius (lenses short of a fisheye); 30 rounds settle |k1| ≤ 0.4
    to 1e-9 inside the image."""
    x = np.array(distorted, float)
    for _ in range(30):
        x = distorted / bend(x, k)[..., None]
    return x


def _normalised(xy, K: np.ndarray) -> np.ndarray:
    return (np.asarray(xy, float) - K[:2, 2]) / np.diag(K)[:2]  # zero skew (io.Cameras)


def distort(xy: np.ndarray, K: np.ndarray, k) -> np.ndarray:
    """(n, 2) pixels of a pinhole with `K` -> where the lens with distortion `k` puts the
    same rays."""
    x = _normalised(xy, K)
    return x * bend(x, k)[:, None] * np.diag(K)[:2] + K[:2, 2]


def undistort(xy: np.ndarray, K: np.ndarray, k) -> np.ndarray:
    """(n, 2) pixels seen through the distortion `k` of the camera `K` -> the pixels of
    the same rays through a pinhole with `K`."""
    return straighten(_normalised(xy, K), k) * np.diag(K)[:2] + K[:2, 2]
