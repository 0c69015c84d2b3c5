"""Open3D `RaycastingScene` from plain arrays: the one way every stage builds it (ray
casting, closest points, distances), with its float32 / uint32 conversions."""
from __future__ import annotations

import numpy as np
import open3d as o3d


def raycasting_scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A scene holding one mesh: vertices (n, 3), triangles (m, 3)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(float_tensor(vertices), o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))
    return scene


def mesh_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A scene holding `mesh`'s triangles."""
    return raycasting_scene(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


def float_tensor(array: np.ndarray) -> o3d.core.Tensor:
    """(…, k) array -> contiguous float32 Open3D tensor (points, rays)."""
    return o3d.core.Tensor(np.ascontiguousarray(array, dtype=np.float32))


def first_hits(scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(n, 3) ray origins and unit directions -> (n,) distance to the first hit (inf: none)."""
    return scene.cast_rays(float_tensor(np.hstack([origins, directions])))["t_hit"].numpy().astype(float)
