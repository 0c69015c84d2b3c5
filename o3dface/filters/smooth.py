"""Smooth large-scale fit: bend the whole mesh towards the unlabelled points S2 before the
local moves and insertions, so that the regions between sparse points follow the broad
shape of the data rather than the generic head's (the spring stage of Section 3.4 of the
paper generalised from the labelled handles to every point, as soft constraints).

Each point t_j is attached to its closest surface point p_j = sum_k b_jk x_k (barycentric
weights b_j on one facet). The displacement field d (n, 3) of the vertices minimises

    E(d) = |L d|^2 + epsilon |d|^2 + lambda sum_j w_j |sum_k b_jk d_k - (t_j - p_j)|^2

with L the uniform Laplacian (|L d|^2, the thin-plate energy of the displacement on the
mesh, keeps the fit smooth and lets it reach between the points), epsilon a pull to the
rest shape, weak near the points and strong far from them (the displacement fades away
from the data instead of running off across the head), and the
`fixed` vertices (the labelled ones, already on S1) held at d = 0. One sparse solve per
round; the attachments (facet and barycentric weights) are re-found on the moved mesh
after each round and d solved again from the rest shape (non-rigid ICP), so a point
dropped as an outlier leaves no trace.

Robustness: from the second round on, a point whose distance to the surface exceeds
`outlier_mad` times the robust spread (1.4826 x the median absolute deviation about the
median) gets weight 0, and after the last round it is reported as an outlier, so the fine
deformation does not chase reconstruction errors.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import InputError
from ..raycasting import raycasting_scene
from .quality import QualityReport, edge_lengths, make_mesh, measure, mesh_arrays


@dataclass(frozen=True)
class SmoothFitParams:
    """data_weight: lambda, each point's pull against the thin-plate energy (larger follows
    the points more closely); rest_weight: epsilon; rounds: attachment/solve rounds;
    outlier_mad: the rejection threshold in robust spreads; min_outlier_distance: the
    threshold's floor, in mean edge lengths (noise-free points have no spread);
    untangle_attempts: re-solves of a round that folds the mesh (see `_untangled`)."""
    data_weight: float = 1.0
    rest_weight: float = 1e-4
    anchor_weight: float = 1.0
    fade: float = 3.0
    rounds: int = 3
    outlier_mad: float = 4.0
    min_outlier_distance: float = 0.15
    untangle_attempts: int = 4

    def __post_init__(self):
        if not (self.data_weight > 0 and self.rest_weight >= 0 and self.rounds >= 1
                and self.anchor_weight >= 0 and self.fade > 0
                and self.outlier_mad > 0 and self.min_outlier_distance >= 0
                and self.untangle_attempts >= 0):
            raise InputError("SmoothFitParams", "data_weight, rounds and outlier_mad must be "
                             "positive, rest_weight, anchor_weight and min_outlier_distance >= 0, fade > 0")


@dataclass(frozen=True)
class SmoothFitReport:
    """inliers: (n,) bool, the points kept for the fine deformation. Distances are the
    points' distances to the surface, mesh units."""
    n_points: int
    n_outliers: int
    inliers: np.ndarray
    rms_distance_before: float
    rms_distance_after: float     # over the inliers
    outlier_threshold: float
    max_displacement: float
    seconds: float
    quality_before: QualityReport
    quality_after: QualityReport


def smooth_fit(mesh: o3d.geometry.TriangleMesh, points: np.ndarray, *, fixed=(),
               params: SmoothFitParams = SmoothFitParams()):
    """Bend `mesh` towards the (n, 3) `points` (mesh units) by the energy above, the
    vertex indices `fixed` kept in place. Returns (new mesh, SmoothFitReport); the
    input mesh is not modified."""
    start = time.perf_counter()
    rest, triangles = mesh_arrays(mesh)
    points = _check_points(points)
    free = np.ones(len(rest), bool)
    free[np.asarray(fixed, dtype=np.int64)] = False
    scale = float(edge_lengths(rest, triangles).mean())
    smoothness = _smoothness(triangles, _rest_weights(rest, points, params))
    vertices, weights = rest.copy(), np.ones(len(points))
    residual = _attach(vertices, triangles, points)[1]
    before = _rms(np.linalg.norm(residual, axis=1))
    allowed = _crossings(rest, triangles).shape[0]
    for round_ in range(params.rounds):
        attachment, residual = _attach(vertices, triangles, points)
        if round_ > 0:
            weights = _inlier_weights(np.linalg.norm(residual, axis=1), scale, params)[0]
        offset = points - attachment @ rest
        step = lambda movable: rest + _solve(smoothness, attachment, offset, weights,
                                             movable, params.data_weight)
        moved = _untangled(step, free, triangles, allowed, params.untangle_attempts)
        if moved is None:
            break
        vertices = moved
    distance = np.linalg.norm(_attach(vertices, triangles, points)[1], axis=1)
    kept, threshold = _inlier_weights(distance, scale, params)
    inliers = kept > 0
    new_mesh = make_mesh(vertices, triangles)
    return new_mesh, SmoothFitReport(
        n_points=len(points), n_outliers=int((~inliers).sum()), inliers=inliers,
        rms_distance_before=before, rms_distance_after=_rms(distance[inliers]),
        outlier_threshold=float(threshold),
        max_displacement=float(np.linalg.norm(vertices - rest, axis=1).max(initial=0.0)),
        seconds=time.perf_counter() - start,
        quality_before=measure(mesh), quality_after=measure(new_mesh))


def _check_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError("points", f"need finite (n, 3) points, got shape {points.shape}")
    return points


def _rest_weights(vertices: np.ndarray, points: np.ndarray, params: SmoothFitParams) -> np.ndarray:
    """epsilon per vertex (n,): rest_weight near the points, rising (smoothstep) by
    anchor_weight between `fade` and 2 x `fade` point-cloud radii (RMS distance of the
    points from their centroid) away from the nearest point: the far side of the head
    stays put instead of following the face's displacement."""
    if len(points) == 0:
        return np.full(len(vertices), params.rest_weight + params.anchor_weight)
    radius = max(float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))), 1e-12)
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
    search.knn_index()
    _, d2 = search.knn_search(o3d.core.Tensor(vertices), 1)
    t = np.clip(np.sqrt(d2.numpy().ravel()) / (params.fade * radius) - 1.0, 0.0, 1.0)
    return params.rest_weight + params.anchor_weight * t * t * (3 - 2 * t)


def _smoothness(triangles: np.ndarray, rest_weights: np.ndarray) -> sp.csr_matrix:
    """L^T L + diag(epsilon), L = I - D^-1 A the uniform Laplacian of the mesh's edges."""
    n = len(rest_weights)
    pairs = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = np.unique(np.sort(pairs, axis=1), axis=0)
    i, j = edges[:, 0], edges[:, 1]
    adjacency = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[i, j], np.r_[j, i])),
                              shape=(n, n)).tocsr()
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1)
    laplacian = sp.identity(n) - sp.diags(1.0 / degree) @ adjacency
    return (laplacian.T @ laplacian + sp.diags(rest_weights)).tocsr()


def _attach(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray):
    """Each point's closest surface point as a sparse (m, n) barycentric row, and the
    residuals t - p (m, 3)."""
    scene = raycasting_scene(vertices, triangles)
    answer = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    facet = answer["primitive_ids"].numpy().astype(np.int64)
    uv = answer["primitive_uvs"].numpy().astype(np.float64)
    bary = np.column_stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]])
    corners = triangles[facet]
    rows = np.repeat(np.arange(len(points)), 3)
    attachment = sp.csr_matrix((bary.ravel(), (rows, corners.ravel())),
                               shape=(len(points), len(vertices)))
    return attachment, points - attachment @ vertices


def _inlier_weights(distance: np.ndarray, scale: float, params: SmoothFitParams):
    """Weights (m,) 1 for inliers, 0 for points beyond the robust threshold, and that
    threshold (mesh units)."""
    median = np.median(distance) if len(distance) else 0.0
    spread = 1.4826 * np.median(np.abs(distance - median)) if len(distance) else 0.0
    threshold = max(median + params.outlier_mad * spread, params.min_outlier_distance * scale)
    return (distance <= threshold).astype(float), threshold


def _solve(smoothness, attachment, residual, weights, free, data_weight) -> np.ndarray:
    """The displacement (n, 3) from the rest shape minimising E, attachment d = residual
    (m, 3) in the data term, with d = 0 on the non-free vertices."""
    weighted = attachment.T @ sp.diags(data_weight * weights)
    system = (smoothness + weighted @ attachment).tocsr()[free][:, free]
    rhs = (weighted @ residual)[free]
    solve = spla.factorized(system.tocsc())
    displacement = np.zeros((len(free), 3))
    displacement[free] = np.column_stack([solve(np.ascontiguousarray(rhs[:, k])) for k in range(3)])
    return displacement


def _untangled(step, free: np.ndarray, triangles: np.ndarray, allowed: int, attempts: int):
    """The (n, 3) vertices `step(movable)` gives with the fewest vertices held back such
    that no more facets cross than `allowed` (the input's count): the corners of crossing
    facets, grown by one edge ring per attempt, are held at d = 0 and the round re-solved.
    None if the round still folds the mesh after `attempts` re-solves (the round is
    dropped). Thin folds of the generic head (eyelids, lips) come apart under a smooth
    displacement that their two sides receive from different points."""
    movable = free.copy()
    for attempt in range(attempts + 1):
        vertices = step(movable)
        crossing = _crossings(vertices, triangles)
        if len(crossing) <= allowed:
            return vertices
        held = np.zeros(len(free), bool)
        held[triangles[crossing.ravel()].ravel()] = True
        movable &= ~_grow(held, triangles, attempt)
    return None


def _crossings(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(k, 2) pairs of facets that intersect (Open3D's test; facets sharing a vertex skip)."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    return np.asarray(mesh.get_self_intersecting_triangles(), dtype=np.int64).reshape(-1, 2)


def _grow(selected: np.ndarray, triangles: np.ndarray, rings: int) -> np.ndarray:
    """(n,) bool: `selected` vertices and those within `rings` edge rings of them."""
    for _ in range(rings):
        touched = selected[triangles].any(axis=1)
        selected = selected.copy()
        selected[triangles[touched].ravel()] = True
    return selected


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else 0.0
