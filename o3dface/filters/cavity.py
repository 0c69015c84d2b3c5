"""Fine deformation: move or insert the unlabelled points S2 (Section 3.4 of the paper,
Algorithms 1 and 2, with the modified Delaunay cavity).

For every point t: k = its nearest vertex; if |t - k| < r, k moves to t with the springs;
else if distance(t, mesh) < tau, t is inserted: t is mapped onto the surface (closest
point p), the Delaunay cavity (the facets whose diametral ball holds p, grown from the
facet holding p over edge-neighbours) is removed and t is joined to the cavity's
boundary; else t is rejected. Insertions whose new facets would have a radius-edge
ratio above the threshold (a point far off a curved region) are rejected too.

The modified cavity keeps a boundary vertex c only if (a) the new edge t-c crosses no
boundary edge of the cavity, i.e. c is visible from t: seen in the tangent plane at p the
cavity stays star-shaped and no new facet folds against the normal at p; and (b) the
sight line t-c does not pierce the cavity's facets. Facets that would break (a) or (b)
are left out, so the cavity shrinks to the part that t sees; t is rejected when even
that folds. The plain cavity (`modified=False`) joins t to the whole Delaunay cavity.

Vertices named `fixed` (the labelled ones, already on S1) never move: a point that would
move one, or merge with one, is rejected (`rejected_fixed`).

Order *(our reading)*: all moves first, as one batched spring solve against the input
mesh, then the insertions in rounds (`_insert_all`): each round takes a window of pending
points in a fixed shuffled order and handles them all at once with array operations
(locating, growing the cavities a level a pass (`_cavities.Cavities`), testing,
joining), then applies the outcome of every point whose triangles no earlier point of
the window that is applied changes; the others wait for the next round. A round thus
equals inserting its applied points one by one; a point within r of a vertex inserted
before it moves that vertex instead. Each point's facet is found in one batched query on
the mesh after the moves; when an earlier insertion has replaced that facet, the nearest
live facet is searched from its replacement over edge-neighbours (`WorkingMesh.locate`),
so an insertion costs the same whatever the mesh's size or how many points came before.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..raycasting import raycasting_scene
from ._cavities import Cavities, positions_in_runs
from ._working import WorkingMesh
from .quality import QualityReport, make_mesh, measure, mesh_arrays
from .springs import SpringParams, move_locally, unique_edges


_MIN_WINDOW = 64
_WINDOW = 0.05


@dataclass(frozen=True)
class CavityParams:
    """move_radius (r) and max_distance (tau) are in units of the input mesh's mean edge
    length, so the defaults suit any mesh scale. max_radius_edge_ratio: new facets may not
    exceed max(this, the worst ratio among the removed facets). max_cavity: most facets a
    cavity may hold. min_sine: the fan's least allowed angle sine at p (tangent plane)."""
    move_radius: float = 0.25
    max_distance: float = 0.5
    max_radius_edge_ratio: float = 2.5
    modified: bool = True
    max_cavity: int = 32
    min_sine: float = 0.02
    springs: SpringParams = field(default_factory=SpringParams)

    def __post_init__(self):
        if not (self.move_radius > 0 and self.max_distance > 0 and self.max_cavity >= 1
                and self.max_radius_edge_ratio > 0 and 0 <= self.min_sine < 1):
            raise InputError("CavityParams", "radii, distances, ratio and cavity size must "
                             "be positive and min_sine in [0, 1)")


@dataclass(frozen=True)
class CavityReport:
    """Counts as in the paper's experiment: n_points = moved + inserted + rejected_*.
    face_splits: insertions whose cavity was the one facet holding p (1 -> 3 facets).
    quality_before / quality_after are measured when first read (on large meshes that
    costs as much as the fine deformation itself, and the fine step does not need it);
    `arrays` holds copies of the ((n, 3) vertices, (m, 3) triangles) of the input and
    the output mesh for that."""
    n_points: int
    moved: int
    inserted: int
    face_splits: int
    rejected_far: int            # distance(t, mesh) >= tau
    rejected_curvature: int      # radius-edge ratio threshold
    rejected_visibility: int     # modified cavity: a fan facet would still fold
    rejected_fixed: int          # would move a fixed vertex
    mean_cavity_size: float
    seconds: float
    points_per_second: float
    arrays: tuple = field(repr=False, compare=False)

    @cached_property
    def quality_before(self) -> QualityReport:
        return measure(make_mesh(*self.arrays[0]))

    @cached_property
    def quality_after(self) -> QualityReport:
        return measure(make_mesh(*self.arrays[1]))


def insert_points(mesh: o3d.geometry.TriangleMesh, points: np.ndarray, *,
                  params: CavityParams = CavityParams(), fixed=()):
    """Move or insert the (n, 3) points S2 (mesh units) into `mesh`, never moving the
    vertex indices `fixed`. Returns (new mesh, CavityReport); the input mesh is not
    modified."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    before = vertices.copy(), triangles.copy()
    points = _check_points(points)
    pinned = np.zeros(len(vertices) + len(points), bool)
    pinned[np.asarray(fixed, dtype=np.int64)] = True
    edge = unique_edges(triangles)
    scale = float(np.linalg.norm(vertices[edge[:, 0]] - vertices[edge[:, 1]], axis=1).mean())
    radius, tau = params.move_radius * scale, params.max_distance * scale
    nearest, vertex_gap = _nearest_vertices(vertices, points)
    near = vertex_gap < radius
    move = near & ~pinned[nearest]
    if move.any():
        vertices = _spring_moves(vertices, triangles, nearest[move], points[move],
                                 np.flatnonzero(pinned[:len(vertices)]), params)
    triangle_ids, surface_distance = _closest_triangles(vertices, triangles, points)
    candidates = np.flatnonzero(~near & (surface_distance < tau))
    work = WorkingMesh(vertices, triangles)
    counts = {"moved": int(move.sum()), "inserted": 0, "face_splits": 0,
              "rejected_curvature": 0, "rejected_visibility": 0,
              "rejected_fixed": int((near & ~move).sum()), "cavity_total": 0}
    _insert_all(work, points[candidates], triangle_ids[candidates], radius, params, counts, pinned)
    after = work.result()
    new_mesh = make_mesh(*after)
    seconds = time.perf_counter() - start
    return new_mesh, CavityReport(
        n_points=len(points), moved=counts["moved"], inserted=counts["inserted"],
        face_splits=counts["face_splits"], rejected_far=int(len(points) - near.sum()
                                                            - len(candidates)),
        rejected_curvature=counts["rejected_curvature"],
        rejected_visibility=counts["rejected_visibility"], rejected_fixed=counts["rejected_fixed"],
        mean_cavity_size=counts["cavity_total"] / max(counts["inserted"], 1),
        seconds=seconds, points_per_second=len(points) / max(seconds, 1e-9),
        arrays=(before, after))


def _check_points(points) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise InputError("points", f"need finite (n, 3) points, got shape {points.shape}")
    return points


def _nearest_vertices(vertices: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batch nearest vertex of each point (Open3D's KD-tree): indices (n,), distances (n,)."""
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(vertices))
    search.knn_index()
    index, d2 = search.knn_search(o3d.core.Tensor(points), 1)
    return index.numpy().ravel().astype(np.int64), np.sqrt(d2.numpy().ravel())


def _spring_moves(vertices, triangles, nearest, targets, fixed, params) -> np.ndarray:
    """Move each vertex to the mean of the points that chose it, the rest with springs;
    the `fixed` vertex indices stay where they are."""
    indices, inverse = np.unique(nearest, return_inverse=True)
    mean = np.zeros((len(indices), 3))
    np.add.at(mean, inverse, targets)
    mean /= np.bincount(inverse)[:, None]
    handles = np.concatenate([indices, fixed])
    return move_locally(vertices, triangles, handles, np.vstack([mean, vertices[fixed]]),
                        params.springs)


def _closest_triangles(vertices, triangles, points) -> tuple[np.ndarray, np.ndarray]:
    """Batch closest facet of each point and the distance to it (RaycastingScene)."""
    scene = raycasting_scene(vertices, triangles)
    query = o3d.core.Tensor(points.astype(np.float32))
    closest = scene.compute_closest_points(query)
    ids = closest["primitive_ids"].numpy().astype(np.int64)
    return ids, np.linalg.norm(closest["points"].numpy() - points, axis=1)


def _insert_all(work: WorkingMesh, points: np.ndarray, triangles: np.ndarray, radius: float,
                params: CavityParams, counts: dict, pinned: np.ndarray) -> None:
    """Algorithm 2 for the (n, 3) points in rounds: each round takes a window of the first
    pending points in a fixed shuffled order (so that a window spreads over the surface
    whatever the input's order) as large as a fraction of the mesh's triangles; a point
    resolves in its round unless a point before it in the window that resolves changes a
    triangle it reads (`_first_independent`), the rest wait for the next round, in the
    same order."""
    pending = np.random.default_rng(0).permutation(len(points))
    while len(pending):
        size = max(_MIN_WINDOW, int(_WINDOW * work.n_live))
        window = pending[:size]
        resolved, triangles[window] = _insert_batch(work, points[window], triangles[window],
                                                    radius, params, counts, pinned)
        pending = np.concatenate([window[~resolved], pending[size:]])


def _insert_batch(work: WorkingMesh, t: np.ndarray, triangles: np.ndarray, radius: float,
                  params: CavityParams, counts: dict, pinned: np.ndarray):
    """One round for the (w, 3) points t: merge each with the nearest corner of its facet
    if within `radius`, else insert it or reject it, updating `counts`, for the points
    whose outcome no earlier resolved point of the round changes. Returns which points
    resolved (w,) and the facets they were located on (w,)."""
    f0, p = work.locate(t, triangles)
    corners = work.corners(f0)
    gaps = np.linalg.norm(corners - t[:, None], axis=2)
    nearest = work.triangles[f0, np.argmin(gaps, axis=1)]
    close = gaps.min(axis=1) < radius
    merge = np.flatnonzero(close & ~pinned[nearest])
    grow = np.flatnonzero(~close)
    cavities = Cavities(work, t[grow], p[grow], f0[grow], params)
    fans = cavities.fans()
    ratio_bound = np.maximum(params.max_radius_edge_ratio, cavities.max_ratio())
    curved = ~cavities.blocked & (cavities.max_fan(fans[2]) > ratio_bound)
    inserts = ~cavities.blocked & ~curved
    fan_owner, fan = work.vertex_fans(nearest[merge])  # a merge writes its vertex's fan
    writer = np.concatenate([merge[fan_owner], grow[cavities.rows[inserts[cavities.rows]]]])
    written = np.concatenate([fan, cavities.facets[inserts[cavities.rows]]])
    reader = np.concatenate([np.arange(len(t)), merge[fan_owner], grow[cavities.rows],
                             grow[cavities.fan_rows]])
    read = np.concatenate([f0, fan, cavities.facets, cavities.outer])
    resolved = _first_independent(reader, read, writer, written, len(t))
    counts["rejected_fixed"] += int(np.count_nonzero(resolved & close & pinned[nearest]))
    counts["rejected_visibility"] += int(np.count_nonzero(resolved[grow] & cavities.blocked))
    counts["rejected_curvature"] += int(np.count_nonzero(resolved[grow] & curved))
    move = merge[resolved[merge]]  # distinct vertices: a later merge reads the fan
    if len(move):
        work.move_vertices(nearest[move], 0.5 * (work.vertices[nearest[move]] + t[move]),
                           fan[resolved[merge][fan_owner]])
        counts["moved"] += len(move)
    chosen = inserts & resolved[grow]
    if chosen.any():
        cavities.insert(chosen, fans)
        counts["inserted"] += int(chosen.sum())
        counts["face_splits"] += int(np.count_nonzero(cavities.size[chosen] == 1))
        counts["cavity_total"] += int(cavities.size[chosen].sum())
    return resolved, f0


def _first_independent(reader, read, writer, written, n: int) -> np.ndarray:
    """(n,) which points resolve in the round: those that read no triangle that a point
    before them writes and resolves (the outcome of inserting the resolved points one by
    one in window order). Reads and writes are pairs (point, triangle id, -1 for none).
    Decided a wave at a time: a point whose earlier writers are all decided resolves
    unless one of them resolved; the first undecided point is decided every wave."""
    order = np.argsort(written, kind="stable")
    triangles, writers = written[order], writer[order]
    low, high = np.searchsorted(triangles, read), np.searchsorted(triangles, read, "right")
    count = high - low
    later, earlier = np.repeat(reader, count), writers[np.repeat(low, count) + positions_in_runs(count)]
    keep = earlier < later
    later, earlier = later[keep], earlier[keep]
    state = np.zeros(n, np.int8)  # 0 undecided, 1 resolves, 2 waits
    while (state == 0).any():
        before = state[earlier]
        blocked = np.bincount(later[before == 1], minlength=n) > 0
        waiting = np.bincount(later[before == 0], minlength=n) > 0
        undecided = state == 0
        state[undecided & blocked] = 2
        state[undecided & ~blocked & ~waiting] = 1
    return state == 1
