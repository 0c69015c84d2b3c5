"""The lens: what a user may know of it (a focal length or field of view, checked here)
and its radial distortion, OpenCV's k1, k2 on normalised coordinates: x_d = x (1 + k1 r²
+ k2 r⁴). One model for the cameras' projection (`io.Cameras.project`), the renderer's
rays (`render.camera_rays`), the bundle adjustment and the calibration's undistortion."""
from __future__ import annotations

import numpy as np

from .errors import InputError


def check_known_focal(focal_px, fov_deg, names: tuple[str, str] = ("focal_px", "fov_deg")) -> None:
    """InputError naming the setting (`names`) when a known focal length is not a positive
    number of pixels, a field of view not within 5-150°, or both are given."""
    if focal_px is not None and not (isinstance(focal_px, (int, float)) and focal_px > 0):
        raise InputError(names[0], f"must be a positive number of pixels, got {focal_px!r}")
    if fov_deg is not None and not (isinstance(fov_deg, (int, float)) and 5 <= fov_deg <= 150):
        raise InputError(names[1], f"must be between 5 and 150 degrees, got {fov_deg!r}")
    if focal_px is not None and fov_deg is not None:
        raise InputError(names[1], "give the focal length or the field of view, not both")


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
