"""Mesh quality measures shared by every filter (Section 3.4-3.5 of the paper).

The radius-edge ratio of a triangle is its circumradius over its shortest edge: 1/sqrt(3)
(about 0.577) for an equilateral triangle, 1 / (2 sin(theta_min)) in general, so a bound
of 2.0 means a smallest angle of about 14.5 degrees and sqrt(2) about 20.7 degrees.
Every filter's report carries a `QualityReport` of its input and of its output.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..errors import MeshError
from ._geometry import cross

_TINY = 1e-300


@dataclass(frozen=True)
class QualityReport:
    """Quality of one triangle mesh (angles in degrees, ratios unitless)."""
    n_vertices: int
    n_triangles: int
    edge_manifold: bool          # every edge has one or two triangles
    vertex_manifold: bool        # every vertex's triangles form one fan
    oriented: bool               # every interior edge is used once in each direction
    self_intersecting_pairs: int
    degenerate_triangles: int    # zero area
    max_radius_edge_ratio: float
    mean_radius_edge_ratio: float
    fraction_above_sqrt2: float  # share of triangles with ratio > sqrt(2)
    fraction_above_2: float      # share of triangles with ratio > 2
    min_angle_deg: float


def mesh_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 vertices and (m, 3) int64 triangles of `mesh` (copies)."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64).copy()
    triangles = np.asarray(mesh.triangles, dtype=np.int64).copy()
    if len(vertices) == 0 or len(triangles) == 0:
        raise MeshError("mesh", "the mesh has no vertices or no triangles")
    return vertices, triangles


def make_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    """A new TriangleMesh from (n, 3) vertices and (m, 3) triangles, with normals."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.ascontiguousarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.ascontiguousarray(triangles, dtype=np.int32)))
    mesh.compute_vertex_normals()
    return mesh


def edge_lengths(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m, 3) lengths of the edges opposite each triangle corner."""
    p = vertices[triangles]
    return np.linalg.norm(p[:, [2, 0, 1]] - p[:, [1, 2, 0]], axis=2)


def circumcentres(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3) circumcentres (in the triangles' planes) and (m,) circumradii.

    The diametral ball of a facet is the ball with this centre and radius (Section 3.4).
    """
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    u, v = b - a, c - a
    w = cross(u, v)
    w2 = np.maximum(np.einsum("ij,ij->i", w, w), _TINY)
    offset = (np.einsum("ij,ij->i", u, u)[:, None] * cross(v, w)
              + np.einsum("ij,ij->i", v, v)[:, None] * cross(w, u)) / (2.0 * w2[:, None])
    return a + offset, np.linalg.norm(offset, axis=1)


def radius_edge_ratios(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m,) circumradius / shortest edge of each triangle (inf for degenerate ones)."""
    lengths = edge_lengths(vertices, triangles)
    _, radius = circumcentres(vertices, triangles)
    shortest = lengths.min(axis=1)
    area2 = np.linalg.norm(triangle_normals(vertices, triangles, unit=False), axis=1)
    ratio = radius / np.maximum(shortest, _TINY)
    return np.where(area2 > 1e-14 * np.maximum(lengths.max(axis=1), _TINY) ** 2, ratio, np.inf)


def corner_angles(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m, 3) interior angles in radians at each triangle corner."""
    p = vertices[triangles]
    e1 = p[:, [1, 2, 0]] - p
    e2 = p[:, [2, 0, 1]] - p
    cos = np.einsum("ijk,ijk->ij", e1, e2)
    sin = np.linalg.norm(cross(e1, e2), axis=2)
    return np.arctan2(sin, cos)


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray, unit: bool = True) -> np.ndarray:
    """(m, 3) triangle normals (right-hand rule); unit length unless `unit` is False."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    n = cross(b - a, c - a)
    if not unit:
        return n
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), _TINY)


def edge_faces(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges and their use: (e, 2) sorted vertex pairs, (3m,) edge index of
    each directed triangle edge (edge i of triangle f at row 3f + i, from corner i to
    corner i+1), and (e,) number of triangles on each edge."""
    directed = np.stack([triangles, np.roll(triangles, -1, axis=1)], axis=2).reshape(-1, 2).astype(np.int64)
    low, high = directed.min(axis=1), directed.max(axis=1)
    base = int(high.max(initial=0)) + 1
    # one integer a pair orders as the pairs do, and np.unique on integers is ~10x its axis=0 form
    keys, inverse, counts = np.unique(low * base + high, return_inverse=True, return_counts=True)
    return np.stack(np.divmod(keys, base), axis=1).astype(triangles.dtype), inverse.ravel(), counts


def is_oriented(triangles: np.ndarray) -> bool:
    """True if no directed edge appears twice (neighbours traverse shared edges oppositely)."""
    base = int(triangles.max(initial=0)) + 1
    keys = (triangles * base + np.roll(triangles, -1, axis=1)).ravel()
    return len(np.unique(keys)) == len(keys)


def measure(mesh: o3d.geometry.TriangleMesh) -> QualityReport:
    """Measure the quality of `mesh` (not modified)."""
    vertices, triangles = mesh_arrays(mesh)
    ratio = radius_edge_ratios(vertices, triangles)
    finite = ratio[np.isfinite(ratio)]
    return QualityReport(
        n_vertices=len(vertices), n_triangles=len(triangles),
        edge_manifold=bool(mesh.is_edge_manifold(allow_boundary_edges=True)),
        vertex_manifold=bool(mesh.is_vertex_manifold()),
        oriented=is_oriented(triangles),
        self_intersecting_pairs=self_intersecting_pairs(vertices, triangles),
        degenerate_triangles=int(np.count_nonzero(~np.isfinite(ratio))),
        max_radius_edge_ratio=float(ratio.max()),
        mean_radius_edge_ratio=float(finite.mean()) if len(finite) else float("inf"),
        fraction_above_sqrt2=float(np.mean(ratio > np.sqrt(2.0))),
        fraction_above_2=float(np.mean(ratio > 2.0)),
        min_angle_deg=float(np.degrees(corner_angles(vertices, triangles).min())))


def self_intersecting_pairs(vertices: np.ndarray, triangles: np.ndarray, leaf: int = 256) -> int:
    """Number of pairs of triangles that share no vertex and intersect (Open3D's test).

    Open3D tests all m^2 pairs; here the triangles are first split in halves at the
    median of their bounding boxes' centres along the longest axis (a triangle whose box
    straddles the split goes to both halves, so every pair whose boxes touch meets in
    some part) and Open3D tests the pairs within each part of at most `leaf` triangles:
    the same pairs, found in about m log m time."""
    corners = vertices[triangles]
    low, high = corners.min(axis=1), corners.max(axis=1)
    stack, found = [np.arange(len(triangles))], [np.zeros((0, 2), np.int64)]
    while stack:
        ids = stack.pop()
        if len(ids) > leaf:
            extent = high[ids].max(axis=0) - low[ids].min(axis=0)
            axis = int(np.argmax(extent))
            middle = np.median(low[ids, axis] + high[ids, axis]) / 2
            left, right = ids[low[ids, axis] <= middle], ids[high[ids, axis] >= middle]
            if max(len(left), len(right)) < 0.75 * len(ids):
                stack += [left, right]
                continue
        found.append(_intersecting_pairs(vertices, triangles[ids], ids))
    pairs = np.concatenate(found)
    return int(len(np.unique(pairs[:, 0] * len(triangles) + pairs[:, 1])))


def _intersecting_pairs(vertices: np.ndarray, triangles: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(k, 2) sorted ids of the intersecting pairs among `triangles` (their ids `ids`)."""
    used, local = np.unique(triangles, return_inverse=True)
    local = local.reshape(-1, 3).astype(np.int32)
    sub = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices[used]),
                                    o3d.utility.Vector3iVector(local))
    pairs = np.asarray(sub.get_self_intersecting_triangles(), dtype=np.int64).reshape(-1, 2)
    return np.sort(ids[pairs], axis=1)
