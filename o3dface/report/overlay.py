"""Each photo with the model's outline and the S1 points re-projected over it, so a reader
sees at once whether the calibration fits: the outline is the silhouette of the model ray
cast with the calibrated camera (`raycasting`) at the overlay's resolution, S1's reconstructed points are circles,
the measured (clicked and refined) S1 positions crosses. With radial distortion the
outline and the points are distorted as the camera distorts them (`io.Cameras.project`,
`render.camera_rays`).
Photos are downscaled to keep the page small.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from ..errors import InputError
from ..io import Cameras, resized_pixels
from ..raycasting import mesh_scene
from ..render import camera_rays
from .html import jpeg

OUTLINE, REPROJECTED, MEASURED = (60, 220, 60), (235, 40, 40), (255, 230, 0)  # RGB


@dataclass(frozen=True)
class OverlayParams:
    """max_side: the overlay's longest side in pixels; jpeg_quality: 0-100."""
    max_side: int = 480
    jpeg_quality: int = 85

    def check(self) -> None:
        if not 32 <= self.max_side <= 4096:
            raise InputError("OverlayParams.max_side", f"must be between 32 and 4096 pixels, got {self.max_side}")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError("OverlayParams.jpeg_quality", f"must be between 1 and 100, got {self.jpeg_quality}")


@dataclass(frozen=True)
class Overlay:
    """One view's overlay: `jpeg` bytes, `rms_px` the S1 re-projection error in the
    photo's own pixels (NaN when no S1 point was measured in it), `size` (w, h) of the JPEG."""
    view: str
    jpeg: bytes
    rms_px: float
    size: tuple[int, int]


def overlays(mesh: o3d.geometry.TriangleMesh, cameras: Cameras, photos: dict[str, np.ndarray],
             s1: np.ndarray, measured: dict[str, tuple[np.ndarray, np.ndarray]],
             params: OverlayParams = OverlayParams()) -> list[Overlay]:
    """One Overlay per calibrated view that has a photo. s1 (n, 3) reconstructed S1 points;
    measured: view -> (indices into s1 (k,), their measured pixels (k, 2))."""
    params.check()
    scene = mesh_scene(mesh)
    none = (np.zeros(0, int), np.zeros((0, 2)))
    return [overlay(scene, cameras, name, photos[name], s1, *measured.get(name, none), params=params)
            for name in cameras.views if name in photos]


def overlay(scene: o3d.t.geometry.RaycastingScene, cameras: Cameras, view: str, photo: np.ndarray, s1: np.ndarray,
            index: np.ndarray, measured: np.ndarray, params: OverlayParams = OverlayParams()) -> Overlay:
    """The overlay of `view` (see `overlays`); `scene` holds the model (`raycasting.mesh_scene`)."""
    h, w = photo.shape[:2]
    if (w, h) != tuple(cameras.size):
        raise InputError(view, f"photo is {w}x{h} but the calibration is {cameras.size[0]}x{cameras.size[1]}")
    scale = min(1.0, params.max_side / max(w, h))
    small = (max(1, round(w * scale)), max(1, round(h * scale)))
    image = cv2.resize(photo, small, interpolation=cv2.INTER_AREA) if scale < 1.0 else photo.copy()
    outline = [resized_pixels(c, scale) for c in silhouette_contours(scene, cameras, view, small)]
    cv2.polylines(image, [np.rint(c * 16).astype(np.int32) for c in outline], True, OUTLINE, 1, cv2.LINE_AA, shift=4)
    projected = cameras.project(view, np.asarray(s1, float).reshape(-1, 3))
    _circles(image, resized_pixels(projected, scale), 4.0, REPROJECTED)
    _crosses(image, resized_pixels(measured, scale), 4.0, MEASURED)
    error = np.linalg.norm(projected[index] - measured, axis=1) if len(index) else np.zeros(0)
    rms = float(np.sqrt(np.mean(error ** 2))) if len(error) else float("nan")
    return Overlay(view, jpeg(image, max(small), params.jpeg_quality), rms, small)


def silhouette_contours(scene: o3d.t.geometry.RaycastingScene, cameras: Cameras, view: str,
                        size: tuple[int, int]) -> list[np.ndarray]:
    """The outline of the model in `scene` seen from `view`, ray cast on a `size` (w, h)
    grid over the photo through the camera's lens (`render.camera_rays`, with its
    distortion): a list of (k, 2) polygons in the full-size photo's pixels (centres at integers)."""
    scale = np.array([size[0] / cameras.size[0], size[1] / cameras.size[1]])
    K = cameras.K.copy()
    K[:2] *= scale[:, None]
    K[:2, 2] = resized_pixels(cameras.K[:2, 2], scale)  # the grid's pixel centres at integers
    pose = cameras.views[view]
    hit = np.isfinite(scene.cast_rays(camera_rays(K, pose.R, pose.t, size, cameras.distortion))["t_hit"].numpy())
    contours, _ = cv2.findContours(hit.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [resized_pixels(c.reshape(-1, 2), 1 / scale) for c in contours]


def _circles(image: np.ndarray, centres: np.ndarray, radius: float, colour) -> None:
    """Draw a circle of `radius` pixels around each of `centres` (n, 2), in one call."""
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = radius * np.column_stack([np.cos(angles), np.sin(angles)])
    polygons = np.rint((centres[:, None, :] + ring[None]) * 16).astype(np.int32)
    cv2.polylines(image, list(polygons), True, colour, 1, cv2.LINE_AA, shift=4)


def _crosses(image: np.ndarray, centres: np.ndarray, half: float, colour) -> None:
    """Draw an x of half-width `half` pixels on each of `centres` (n, 2), in one call."""
    arms = half * np.array([[[-1, -1], [1, 1]], [[-1, 1], [1, -1]]], float)
    segments = np.rint((centres[:, None, None, :] + arms[None]) * 16).astype(np.int32).reshape(-1, 2, 2)
    cv2.polylines(image, list(segments), False, colour, 1, cv2.LINE_AA, shift=4)
