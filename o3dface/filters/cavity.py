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
mesh, then the insertions one by one in input order, each a local update of a working
copy; a point within r of a vertex inserted before it moves that vertex instead.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from ..errors import InputError
from ._geometry import cross, segment_pierces
from ._working import WorkingMesh
from .quality import QualityReport, make_mesh, measure, mesh_arrays, radius_edge_ratios
from .springs import SpringParams, move_locally, unique_edges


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
    face_splits: insertions whose cavity was the one facet holding p (1 -> 3 facets)."""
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
    quality_before: QualityReport
    quality_after: QualityReport


def insert_points(mesh: o3d.geometry.TriangleMesh, points: np.ndarray, *,
                  params: CavityParams = CavityParams(), fixed=()):
    """Move or insert the (n, 3) points S2 (mesh units) into `mesh`, never moving the
    vertex indices `fixed`. Returns (new mesh, CavityReport); the input mesh is not
    modified."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    points = _check_points(points)
    pinned = np.zeros(len(vertices) + len(points), bool)
    pinned[np.asarray(fixed, dtype=np.int64)] = True
    edge = unique_edges(triangles)
    scale = float(np.linalg.norm(vertices[edge[:, 0]] - vertices[edge[:, 1]], axis=1).mean())
    radius, tau = params.move_radius * scale, params.max_distance * scale
    nearest, distance = _nearest_vertices(vertices, points)
    near = distance < radius
    move = near & ~pinned[nearest]
    if move.any():
        vertices = _spring_moves(vertices, triangles, nearest[move], points[move],
                                 np.flatnonzero(pinned[:len(vertices)]), params)
    triangle_ids, surface_distance = _closest_triangles(vertices, triangles, points)
    candidates = np.flatnonzero(~near & (surface_distance < tau))
    work = WorkingMesh(vertices, triangles, spare=len(candidates))
    counts = {"moved": int(move.sum()), "inserted": 0, "face_splits": 0,
              "rejected_curvature": 0, "rejected_visibility": 0,
              "rejected_fixed": int((near & ~move).sum()), "cavity_total": 0}
    for i in candidates.tolist():
        _insert_one(work, points[i], int(triangle_ids[i]), radius, params, counts, pinned)
    new_mesh = make_mesh(*work.result())
    seconds = time.perf_counter() - start
    return new_mesh, CavityReport(
        n_points=len(points), moved=counts["moved"], inserted=counts["inserted"],
        face_splits=counts["face_splits"], rejected_far=int(len(points) - near.sum()
                                                            - len(candidates)),
        rejected_curvature=counts["rejected_curvature"],
        rejected_visibility=counts["rejected_visibility"], rejected_fixed=counts["rejected_fixed"],
        mean_cavity_size=counts["cavity_total"] / max(counts["inserted"], 1),
        seconds=seconds, points_per_second=len(points) / max(seconds, 1e-9),
        quality_before=measure(mesh), quality_after=measure(new_mesh))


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
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(triangles.astype(np.uint32)))
    query = o3d.core.Tensor(points.astype(np.float32))
    closest = scene.compute_closest_points(query)
    ids = closest["primitive_ids"].numpy().astype(np.int64)
    return ids, np.linalg.norm(closest["points"].numpy() - points, axis=1)


def _insert_one(work: WorkingMesh, t: np.ndarray, triangle: int, radius: float,
                params: CavityParams, counts: dict, pinned: np.ndarray) -> None:
    """Algorithm 2 for one point t (3,): merge, insert or reject, updating `counts`;
    vertices `pinned` ((n,) bool) never move."""
    f0, p = work.locate(t, triangle)
    corners = work.triangles[f0]
    gaps = np.linalg.norm(work.vertices[corners] - t, axis=1)
    if gaps.min() < radius:
        k = int(corners[np.argmin(gaps)])
        if pinned[k]:
            counts["rejected_fixed"] += 1
            return
        work.move_vertex(k, 0.5 * (work.vertices[k] + t), f0)
        counts["moved"] += 1
        return
    cavity, loop, blocked = _grow_cavity(work, t, p, f0, params)
    if blocked:
        counts["rejected_visibility"] += 1
        return
    fan = np.array([[a, b] for a, b in zip(loop, loop[1:] + loop[:1])])
    points = np.vstack([work.vertices[:work.n_vertices], t])
    apex = np.full((len(fan), 1), len(points) - 1)
    new_ratio = radius_edge_ratios(points, np.hstack([fan, apex])).max()
    old_ratio = radius_edge_ratios(work.vertices, work.triangles[cavity]).max()
    if new_ratio > max(params.max_radius_edge_ratio, old_ratio):
        counts["rejected_curvature"] += 1
        return
    work.replace(cavity, loop, work.add_vertex(t))
    counts["inserted"] += 1
    counts["face_splits"] += len(cavity) == 1
    counts["cavity_total"] += len(cavity)


def _grow_cavity(work: WorkingMesh, t, p, f0, params) -> tuple[list[int], list[int], bool]:
    """The (modified) Delaunay cavity of p, grown from facet f0 over edge-neighbours.

    A neighbour facet across boundary edge (a, b), with third vertex c, joins when its
    diametral ball holds p, when c is not
    yet in the cavity (the cavity stays a disk with every vertex on its boundary), and,
    modified, when c passes the visibility tests. Returns the facets, the boundary loop
    in the mesh's orientation, and (modified) whether a fan facet still folds against the
    normal at p or the fan winds more than once around p."""
    loop = work.triangles[f0].tolist()
    cavity, in_cavity = [f0], set(loop)
    normal = cross(*(work.vertices[loop[1:]] - work.vertices[loop[0]]))
    normal /= max(np.linalg.norm(normal), 1e-300)
    queue = list(zip(loop, loop[1:] + loop[:1]))
    while queue and len(cavity) < params.max_cavity:
        a, b = queue.pop(0)
        g = work.neighbour(a, b)
        if g < 0 or not work.alive[g]:
            continue
        c = work.opposite(g, a, b)
        if c in in_cavity:
            continue
        if np.sum((p - work.centres[g]) ** 2) >= work.radii[g] ** 2:
            continue
        if params.modified and not _visible(work, t, p, normal, a, b, c, cavity, params):
            continue
        i = loop.index(a)
        loop.insert(i + 1, c)
        cavity.append(g)
        in_cavity.add(c)
        queue += [(a, c), (c, b)]
    edges = list(zip(loop, loop[1:] + loop[:1]))
    blocked = params.modified and (any(_folds(work, t, normal, a, b) for a, b in edges)
                                   or _winding(work, p, normal, loop) != 1)
    return cavity, loop, blocked


def _winding(work: WorkingMesh, p, normal, loop) -> int:
    """How many times the boundary loop winds around p in the tangent plane at p."""
    d = work.vertices[loop] - p
    d -= np.outer(d @ normal, normal)
    e = np.roll(d, -1, axis=0)
    angles = np.arctan2(cross(d, e) @ normal, np.einsum("ij,ij->i", d, e))
    return int(round(angles.sum() / (2 * np.pi)))


def _folds(work: WorkingMesh, t, normal, a: int, b: int) -> bool:
    """The fan facet (a, b, t) faces against the normal at p."""
    va, vb = work.vertices[a], work.vertices[b]
    return float(np.dot(cross(vb - va, t - va), normal)) <= 0.0


def _visible(work: WorkingMesh, t, p, normal, a, b, c, cavity, params) -> bool:
    """Modified-cavity tests for a new boundary vertex c replacing edge (a, b): the new
    fan facets (a, c, t) and (c, b, t) do not fold (in the tangent plane at p and in 3D
    against the normal) and the sight line t-c does not pierce the cavity's facets."""
    va, vb, vc = work.vertices[a], work.vertices[b], work.vertices[c]
    if _folds(work, t, normal, a, c) or _folds(work, t, normal, c, b):
        return False
    for u, w in ((va, vc), (vc, vb)):
        du, dw = u - p, w - p
        du -= np.dot(du, normal) * normal
        dw -= np.dot(dw, normal) * normal
        sine = np.dot(cross(du, dw), normal)
        if sine <= params.min_sine * np.linalg.norm(du) * np.linalg.norm(dw):
            return False
    facets = work.vertices[work.triangles[cavity]]
    return not segment_pierces(t, vc, facets[:, 0], facets[:, 1], facets[:, 2])
