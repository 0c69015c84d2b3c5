"""What the report's 3D view shows, as the JSON its viewer reads: the head as glTF holds
it (`gltf.gltf_arrays`: split at texture seams, v down the image), the calibrated cameras
as frusta, and the S1 and S2 points; all mapped into a display frame (the head frame, Y
up, when the reconstruction knows it) and packed as base64 little-endian typed arrays.
"""
from __future__ import annotations

import base64

import cv2
import numpy as np
import open3d as o3d

from ..io import Cameras
from ..outputs.gltf import gltf_arrays
from ..transforms import Similarity
from .html import jpeg

BACKGROUND = "#f4f4f2"


def scene_data(mesh: o3d.geometry.TriangleMesh, to_display: Similarity, *, cameras: Cameras | None = None,
               s1: np.ndarray | None = None, s2: np.ndarray | None = None, frustum_depth: float = 0.12,
               texture_size: int = 1024) -> dict:
    """The viewer's scene. `mesh` and the points s1, s2 (n, 3) are in the frame `cameras`
    describe; `to_display` maps that frame to the one shown; each camera's frustum
    reaches `frustum_depth` x its distance to the head's centre; the view starts far enough
    out to show the head and every camera, turning about a point between them; the texture is sent as a JPEG at most
    `texture_size` pixels a side."""
    attributes, indices, png = gltf_arrays(mesh)
    positions = to_display.apply(attributes["POSITION"])
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
    data = {"background": BACKGROUND, "centre": centre.tolist(), "target": centre.tolist(), "radius": radius, "distance": 5.0 * radius,
            "mesh": {"positions": _packed(positions, np.float32),
                     "normals": _packed(attributes["NORMAL"] @ to_display.R.T, np.float32),
                     "indices": _packed(indices, np.uint32)}}
    if png is not None:
        data["mesh"]["uvs"] = _packed(attributes["TEXCOORD_0"], np.float32)
        texture = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        data["mesh"]["texture"] = "data:image/jpeg;base64," + base64.b64encode(jpeg(texture, texture_size, 90)).decode()
    elif "COLOR_0" in attributes:
        data["mesh"]["colors"] = _packed(attributes["COLOR_0"], np.float32)
    if cameras is not None:
        world_centre = to_display.inverse().apply(centre[None])[0]
        frusta = frustum_lines(cameras, world_centre, frustum_depth)
        data["frusta"] = _packed(to_display.apply(frusta), np.float32)
        seen_from = to_display.apply(np.array([view.centre for view in cameras.views.values()]))
        data["target"] = (centre + 0.4 * (seen_from.mean(axis=0) - centre)).tolist()
        data["distance"] = max(data["distance"], 1.5 * float(np.linalg.norm(seen_from - centre, axis=1).max()))
    for name, points in (("s1", s1), ("s2", s2)):
        if points is not None and len(points):
            data[name] = _packed(to_display.apply(np.asarray(points, float).reshape(-1, 3)), np.float32)
    return data


def frustum_lines(cameras: Cameras, target: np.ndarray, depth: float) -> np.ndarray:
    """(16 n, 3) line-segment end points, 8 segments per view: from the camera centre to
    the image's four corners at `depth` x the distance to `target`, and the image's edges."""
    w, h = cameras.size
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [w - 0.5, h - 0.5, 1.0], [-0.5, h - 0.5, 1.0]])
    rays = corners @ np.linalg.inv(cameras.K).T  # camera frame, z = 1
    segments = []
    for view in cameras.views.values():
        z = depth * np.linalg.norm(target - view.centre)
        far = (rays * z - view.t) @ view.R  # R^T (x - t), row-wise
        ring = np.roll(far, -1, axis=0)
        segments.append(np.vstack([np.column_stack([np.repeat(view.centre[None], 4, 0), far]).reshape(-1, 3),
                                   np.column_stack([far, ring]).reshape(-1, 3)]))
    return np.vstack(segments)


def _packed(array: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()).decode()

