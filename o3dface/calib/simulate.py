"""Synthetic calibration problems with a known answer: points on a head-sized
ellipsoid, a head turning about its vertical axis in front of a fixed camera.

Head frame as in DESIGN.md (Y up, +Z out of the face, metres); the camera looks
at the head along -Z, OpenCV axes. Views see only the points whose surface normal
faces them, so tracks are missing from some views, as with real faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .observations import Observations


@dataclass(frozen=True)
class SceneParams:
    """n_points: points on the front of the ellipsoid; semi_axes: (x, y, z) metres;
    yaw_deg: head yaw of each view; focal_px, image_size: the camera; distance: metres
    from camera to the head's centre; noise_px: Gaussian pixel noise (std)."""
    n_points: int = 300
    semi_axes: tuple[float, float, float] = (0.08, 0.11, 0.10)
    yaw_deg: tuple[float, ...] = tuple(np.linspace(-40.0, 40.0, 9).tolist())
    focal_px: float = 1800.0
    image_size: tuple[int, int] = (1024, 1024)
    distance: float = 0.9
    noise_px: float = 0.0


@dataclass(frozen=True)
class Scene:
    """K (3,3); R (n,3,3), t (n,3): x_cam = R X + t; points (m,3) metres;
    observations in pixels (noisy if asked)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    observations: Observations
    image_size: tuple[int, int]


def make_scene(params: SceneParams = SceneParams(), seed: int = 0) -> Scene:
    """A head-like point cloud seen from views turning about the vertical axis."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(params.n_points, 3))
    direction[:, 2] = np.abs(direction[:, 2]) + 0.3
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    axes = np.asarray(params.semi_axes)
    points = direction * axes
    normals = points / axes**2
    w, h = params.image_size
    K = np.array([[params.focal_px, 0, (w - 1) / 2], [0, params.focal_px, (h - 1) / 2], [0, 0, 1]])
    flip = np.diag([1.0, -1.0, -1.0])
    R = flip @ Rotation.from_euler("y", np.asarray(params.yaw_deg)[:, None], degrees=True).as_matrix()
    t = np.tile([0.0, 0.0, params.distance], (len(R), 1))
    return Scene(K, R, t, points, _observe(K, R, t, points, normals, params, rng),
                 params.image_size)


def _observe(K, R, t, points, normals, params: SceneParams, rng) -> Observations:
    centres = -np.einsum("nji,nj->ni", R, t)
    to_camera = centres[:, None, :] - points[None]
    visible = np.einsum("nmk,mk->nm", to_camera, normals) > 0
    cam = np.einsum("nij,mj->nmi", R, points) + t[:, None, :]
    pix = cam @ K.T
    xy = pix[..., :2] / pix[..., 2:3]
    w, h = params.image_size
    visible &= (xy[..., 0] >= 0) & (xy[..., 0] <= w - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= h - 1)
    view, track = np.nonzero(visible)
    noisy = xy[view, track] + rng.normal(scale=params.noise_px, size=(len(view), 2))
    return Observations.from_arrays(view, track, noisy)


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Largest error (degrees) of the relative rotations R_b R_a^T over all view pairs
    (gauge free); R_est, R_true (n,3,3)."""
    rel_est = np.einsum("aij,bkj->abik", R_est, R_est)
    rel_true = np.einsum("aij,bkj->abik", R_true, R_true)
    cos = (np.einsum("abij,abij->ab", rel_est, rel_true) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())
