"""Triangle-mesh helpers of scripts/build_generic_heads.py: boundaries, triangle quality
(radius-edge ratio), Delaunay edge flips and relaxation of a mesh on a source surface.

V is (n, 3) float64 vertices (cm), F is (m, 3) int64 triangles, as everywhere below.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import scipy.sparse as sparse
from scipy.spatial import cKDTree


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (n, 3)."""
    face_normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normals = np.zeros_like(V)
    for k in range(3):
        np.add.at(normals, F[:, k], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def raycasting_scene(V: np.ndarray, F: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    return scene


def radius_edge_ratio(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Circumradius / shortest edge of each triangle, (m,); 1/sqrt(3) when equilateral."""
    a, b, c = (np.linalg.norm(V[F[:, i]] - V[F[:, j]], axis=1) for i, j in ((1, 2), (2, 0), (0, 1)))
    double_area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return a * b * c / (2 * np.maximum(double_area, 1e-300)) / np.minimum(np.minimum(a, b), c)


def boundary_edges(F: np.ndarray, oriented: bool = False) -> np.ndarray:
    """(b, 2) edges used by one triangle only; `oriented` keeps each as its triangle runs it."""
    half = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, inverse, counts = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    single = half[counts[inverse.ravel()] == 1]
    return single if oriented else np.sort(single, axis=1)


def boundary_vertices(F: np.ndarray) -> np.ndarray:
    """Indices of the vertices on boundary edges."""
    return np.unique(boundary_edges(F))


def _face_of_half_edge(F: np.ndarray, half_edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The triangle running each oriented edge (a, b) of `half_edges` (h, 2), and the
    local index 0..2 of a in it."""
    n = int(F.max()) + 1
    key = (F * n + F[:, [1, 2, 0]]).reshape(-1)
    order = np.argsort(key)
    position = order[np.searchsorted(key[order], half_edges[:, 0] * n + half_edges[:, 1])]
    return position // 3, position % 3


class SourceSurface:
    """The front surface the generic mesh is laid on: closest points on it (RaycastingScene)
    and on its boundary curve (dense samples of its boundary edges, KD-tree)."""

    def __init__(self, V: np.ndarray, F: np.ndarray, samples_per_edge: int = 16):
        self.scene = raycasting_scene(V, F)
        ends = boundary_edges(F)
        weights = np.linspace(0.0, 1.0, samples_per_edge)[None, :, None]
        self.boundary = (V[ends[:, 0], None] * (1 - weights) + V[ends[:, 1], None] * weights).reshape(-1, 3)
        self.boundary_tree = cKDTree(self.boundary)

    def project(self, points: np.ndarray) -> np.ndarray:
        closest = self.scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        return closest["points"].numpy().astype(np.float64)

    def project_to_boundary(self, points: np.ndarray) -> np.ndarray:
        return self.boundary[self.boundary_tree.query(points)[1]]


def relax(V: np.ndarray, F: np.ndarray, fixed: np.ndarray, surface: SourceSurface,
          rounds: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Rounds of Delaunay edge flips and Laplacian smoothing: interior vertices move
    tangentially and back onto `surface`, boundary vertices along the boundary and back
    onto the boundary curve; each moves `step` of the way to its neighbours' mean. The
    `fixed` (k,) vertices stay where they are."""
    on_boundary = np.zeros(len(V), bool)
    on_boundary[boundary_vertices(F)] = True
    free = np.ones(len(V), bool)
    free[fixed] = False
    along_boundary = _neighbour_mean_operator(boundary_edges(F), len(V))
    for _ in range(rounds):
        F = flip_to_delaunay(V, F)
        edges = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
        move = _neighbour_mean_operator(edges, len(V)) @ V - V
        normals = vertex_normals(V, F)
        move -= np.sum(move * normals, axis=1, keepdims=True) * normals
        interior = surface.project(V + step * move)
        boundary = surface.project_to_boundary(V + step * (along_boundary @ V - V))
        moved = np.where(on_boundary[:, None], boundary, interior)
        V = np.where(free[:, None], moved, V)
    return V, flip_to_delaunay(V, F)


def _neighbour_mean_operator(edges: np.ndarray, n: int) -> sparse.csr_matrix:
    """(n, n) sparse matrix taking each vertex to the mean of its neighbours along `edges`
    (a vertex with none maps to itself)."""
    adjacency = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency = (adjacency + adjacency.T).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    lonely = degree == 0
    adjacency = adjacency + sparse.diags(lonely.astype(float))
    return sparse.diags(1.0 / np.where(lonely, 1.0, degree)) @ adjacency


def split_long_boundary_edges(V: np.ndarray, F: np.ndarray, max_length: float,
                              surface: SourceSurface) -> tuple[np.ndarray, np.ndarray]:
    """Split every boundary edge longer than `max_length` (cm) at its midpoint, put on the
    boundary curve, one edge a triangle per pass, until none is left."""
    while True:
        ends = boundary_edges(F, oriented=True)
        long = np.linalg.norm(V[ends[:, 0]] - V[ends[:, 1]], axis=1) > max_length
        face, local = _face_of_half_edge(F, ends[long])
        face, first = np.unique(face, return_index=True)
        if face.size == 0:
            return V, F
        local = local[first]
        a, b = F[face, local], F[face, (local + 1) % 3]
        c = F[face, (local + 2) % 3]
        middle = np.arange(len(V), len(V) + len(face))
        V = np.vstack([V, surface.project_to_boundary((V[a] + V[b]) / 2)])
        F = F.copy()
        F[face] = np.stack([a, middle, c], axis=1)
        F = np.vstack([F, np.stack([middle, b, c], axis=1)])


def flip_to_delaunay(V: np.ndarray, F: np.ndarray, passes: int = 10) -> np.ndarray:
    """Flip interior edges whose two opposite angles sum above pi (not locally Delaunay),
    a set of edges sharing no triangle at a time, while the flip keeps the surface: both
    new triangles' normals within 30 degrees of the old pair's, no edge made twice."""
    for _ in range(passes):
        a, b, c, f1, f2, o2 = _interior_edges(F)
        angle_sum = _angle(V, c, a, b) + _angle(V, o2, a, b)
        key = np.minimum(c, o2) * len(V) + np.maximum(c, o2)
        edges = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        exists = np.isin(key, edges[:, 0] * len(V) + edges[:, 1])
        old_normal = _unit(_normal(V, a, b, c)) + _unit(_normal(V, b, a, o2))
        new1, new2 = _normal(V, c, a, o2), _normal(V, o2, b, c)
        keeps = np.minimum(_cos(new1, old_normal), _cos(new2, old_normal)) > np.cos(np.radians(30))
        candidate = (angle_sum > np.pi + 1e-9) & ~exists & keeps
        rank = np.zeros(len(a), np.int64)
        rank[candidate] = np.argsort(np.argsort(angle_sum[candidate])) + 1
        best = np.zeros(len(F), np.int64)
        np.maximum.at(best, f1, rank)
        np.maximum.at(best, f2, rank)
        chosen = np.flatnonzero(candidate & (rank == best[f1]) & (rank == best[f2]))
        chosen = chosen[np.unique(key[chosen], return_index=True)[1]]
        if chosen.size == 0:
            break
        F = F.copy()
        F[f1[chosen]] = np.stack([c[chosen], a[chosen], o2[chosen]], axis=1)
        F[f2[chosen]] = np.stack([o2[chosen], b[chosen], c[chosen]], axis=1)
    return F


def _interior_edges(F: np.ndarray):
    """Each interior edge once: its ends a, b, the opposite vertex c of the triangle f1
    that runs a -> b, and the triangle f2 that runs b -> a with its opposite vertex o2."""
    n = int(F.max()) + 1
    tail = F.reshape(-1)
    head = F[:, [1, 2, 0]].reshape(-1)
    opposite = F[:, [2, 0, 1]].reshape(-1)
    face = np.repeat(np.arange(len(F)), 3)
    key = tail * n + head
    order = np.argsort(key)
    twin_key = head * n + tail
    position = np.clip(np.searchsorted(key[order], twin_key), 0, len(key) - 1)
    twin = order[position]
    first = (key[twin] == twin_key) & (tail < head)
    twin = twin[first]
    return tail[first], head[first], opposite[first], face[first], face[twin], opposite[twin]


def _normal(V, i, j, k):
    return np.cross(V[j] - V[i], V[k] - V[i])


def _unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)


def _cos(x, y):
    return np.sum(_unit(x) * _unit(y), axis=1)


def _angle(V, apex, i, j):
    """The angle at `apex` of the triangles (apex, i, j), radians."""
    return np.arccos(np.clip(_cos(V[i] - V[apex], V[j] - V[apex]), -1.0, 1.0))


def mean_edge_length(V: np.ndarray, F: np.ndarray) -> float:
    edges = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    return float(np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1).mean())
