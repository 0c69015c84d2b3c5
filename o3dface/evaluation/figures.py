"""Pictures of meshes that come with the numbers: model-and-scan sheets (the paper's
figures 3 and 5) and error heat maps (histograms and sheets of tiles: `charts`). Meshes
are in the head frame (Y up, +Z out of the face); views are ray cast (exact, never
stall) with Lambertian light.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from ..io import write_image
from ..render import RenderParams, intrinsics, orbit_pose, raycast
from .charts import captioned, colour_bar, colour_map

VIEWS = (("front", 0.0), ("three-quarter", 45.0), ("profile", 90.0))


def view_row(mesh: o3d.geometry.TriangleMesh, centre: np.ndarray, radius: float,
             size: int = 480, views=VIEWS) -> np.ndarray:
    """(size, size * len(views), 3) float RGB: `mesh` lit from each of `views` (name, yaw
    degrees), framing the sphere (`centre`, `radius`)."""
    K = intrinsics((size, size))
    distance = 1.15 * radius / np.sin(np.arctan(size / 2 / K[0, 0]))
    tiles = []
    for _, yaw in views:
        R, t = orbit_pose(centre, distance, yaw)
        tiles.append(raycast(mesh, K, R, t, RenderParams((size, size), lit=True)).color)
    return np.hstack(tiles)


def comparison_sheet(model: o3d.geometry.TriangleMesh, scan: o3d.geometry.TriangleMesh,
                     centre: np.ndarray, radius: float, path: Path, size: int = 480, protect=()) -> Path:
    """The model (top row) and the scan (bottom row) from the front, three-quarter and
    profile, framed alike and cut to the framing sphere (`centre`, `radius`), labelled;
    written as PNG."""
    rows = [captioned(view_row(_within(m, centre, radius), centre, radius, size), name)
            for m, name in ((model, "model"), (scan, "scan"))]
    return write_image(path, np.vstack(rows), protect)


def heat_map(mesh: o3d.geometry.TriangleMesh, errors: np.ndarray, vmax: float, centre: np.ndarray,
             radius: float, path: Path, size: int = 480, protect=()) -> Path:
    """`mesh` coloured by per-vertex `errors` (n,) from 0 (blue) to `vmax` (red) or more,
    from the front, three-quarter and profile, with a colour bar; written as PNG."""
    coloured = o3d.geometry.TriangleMesh(mesh.vertices, mesh.triangles)
    coloured.vertex_colors = o3d.utility.Vector3dVector(colour_map(errors / vmax))
    row = view_row(coloured, centre, radius, size)
    bar = colour_bar(row.shape[1], vmax)
    return write_image(path, np.vstack([row, bar]), protect)


def _within(mesh: o3d.geometry.TriangleMesh, centre: np.ndarray, radius: float) -> o3d.geometry.TriangleMesh:
    """A copy of `mesh` without the triangles that reach outside the sphere."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    outside = (np.linalg.norm(V[F] - centre, axis=2) > radius).any(axis=1)
    kept = o3d.geometry.TriangleMesh(mesh.vertices, o3d.utility.Vector3iVector(F[~outside]))
    if mesh.has_triangle_uvs() and mesh.has_textures():  # carry the UVs of the triangles kept
        uvs = np.asarray(mesh.triangle_uvs).reshape(-1, 3, 2)[~outside].reshape(-1, 2)
        kept.triangle_uvs = o3d.utility.Vector2dVector(uvs)
        kept.textures = [t for t in mesh.textures if not t.is_empty()][:1]
        kept.triangle_material_ids = o3d.utility.IntVector(np.zeros(int((~outside).sum()), np.int32))
    elif mesh.has_vertex_colors():
        kept.vertex_colors = mesh.vertex_colors
    return kept
