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
Each point's facet is found in one batched query on the mesh after the moves; when an
earlier insertion has replaced that facet, the nearest live facet is searched from its
replacement over edge-neighbours (`WorkingMesh.locate`), so an insertion costs the same
whatever the mesh's size or how many points came before. The per-point work is plain
float arithmetic on 3-tuples (`_geometry`): a cavity holds a handful of facets, too
few for numpy's per-call cost to pay off.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..raycasting import raycasting_scene
from ._geometry import Vec, cross3, distance, dot, norm, segment_pierces, sub, triangle_ball
from ._working import WorkingMesh
from .quality import QualityReport, make_mesh, measure, mesh_arrays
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
    pinned_list = pinned.tolist()
    for t, f in zip(map(tuple, points[candidates].tolist()), triangle_ids[candidates].tolist()):
        _insert_one(work, t, f, radius, params, counts, pinned_list)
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


def _insert_one(work: WorkingMesh, t: Vec, triangle: int, radius: float,
                params: CavityParams, counts: dict, pinned: list[bool]) -> None:
    """Algorithm 2 for one point t: merge, insert or reject, updating `counts`; vertices
    `pinned` never move."""
    f0, p = work.locate(t, triangle)
    corners = work.triangles[f0]
    gaps = [distance(work.vertices[v], t) for v in corners]
    nearest = min(range(3), key=gaps.__getitem__)
    if gaps[nearest] < radius:
        k = corners[nearest]
        if pinned[k]:
            counts["rejected_fixed"] += 1
            return
        v = work.vertices[k]
        work.move_vertex(k, (0.5 * (v[0] + t[0]), 0.5 * (v[1] + t[1]), 0.5 * (v[2] + t[2])), f0)
        counts["moved"] += 1
        return
    cavity, loop, blocked = _grow_cavity(work, t, p, f0, params)
    if blocked:
        counts["rejected_visibility"] += 1
        return
    vertices = work.vertices
    balls = [triangle_ball(vertices[a], vertices[b], t) for a, b in zip(loop, loop[1:] + loop[:1])]
    old_ratio = max(work.ratios[f] for f in cavity)
    if max(ball[2] for ball in balls) > max(params.max_radius_edge_ratio, old_ratio):
        counts["rejected_curvature"] += 1
        return
    work.replace(cavity, loop, work.add_vertex(t), balls)
    counts["inserted"] += 1
    counts["face_splits"] += len(cavity) == 1
    counts["cavity_total"] += len(cavity)


def _grow_cavity(work: WorkingMesh, t: Vec, p: Vec, f0: int,
                 params: CavityParams) -> tuple[list[int], list[int], bool]:
    """The (modified) Delaunay cavity of p, grown from facet f0 over edge-neighbours.

    A neighbour facet across boundary edge (a, b), with third vertex c, joins when its
    diametral ball holds p, when c is not yet in the cavity (the cavity stays a disk with
    every vertex on its boundary), and, modified, when c passes the visibility tests.
    Returns the facets, the boundary loop in the mesh's orientation, and (modified)
    whether a fan facet still folds against the normal at p or the fan winds more than
    once around p."""
    vertices, loop = work.vertices, list(work.triangles[f0])
    cavity, in_cavity = [f0], set(loop)
    a0, a1, a2 = (vertices[v] for v in loop)
    normal = cross3(sub(a1, a0), sub(a2, a0))
    length = max(norm(normal), 1e-300)
    normal = (normal[0] / length, normal[1] / length, normal[2] / length)
    flat = {v: _flatten(vertices[v], p, normal) for v in loop}
    queue = deque(zip(loop, loop[1:] + loop[:1]))
    while queue and len(cavity) < params.max_cavity:
        a, b = queue.popleft()
        g = work.neighbour(a, b)
        if g < 0 or not work.alive[g]:
            continue
        c = work.opposite(g, a, b)
        if c in in_cavity:
            continue
        centre, r = work.centres[g], work.radii[g]
        x, y, z = p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]
        if x * x + y * y + z * z >= r * r:
            continue
        if params.modified:
            flat[c] = _flatten(vertices[c], p, normal)
            if not _visible(work, t, normal, flat, a, b, c, cavity, params.min_sine):
                continue
        loop.insert(loop.index(a) + 1, c)
        cavity.append(g)
        in_cavity.add(c)
        queue.extend(((a, c), (c, b)))
    blocked = params.modified and (
        any(_folds(vertices[a], vertices[b], t, normal) for a, b in zip(loop, loop[1:] + loop[:1]))
        or _winding([flat[v] for v in loop], normal) != 1)
    return cavity, loop, blocked


def _flatten(q: Vec, p: Vec, normal: Vec) -> Vec:
    """q - p projected onto the tangent plane at p (unit `normal`)."""
    dx, dy, dz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
    h = dx * normal[0] + dy * normal[1] + dz * normal[2]
    return (dx - h * normal[0], dy - h * normal[1], dz - h * normal[2])


def _winding(flat: list[Vec], normal: Vec) -> int:
    """How many times the loop winds around p, from its vertices' tangent-plane offsets
    `flat` (see `_flatten`)."""
    total = sum(math.atan2(dot(cross3(d, e), normal), dot(d, e))
                for d, e in zip(flat, flat[1:] + flat[:1]))
    return int(round(total / (2 * math.pi)))


def _folds(va: Vec, vb: Vec, t: Vec, normal: Vec) -> bool:
    """The fan facet (a, b, t) faces against the normal at p."""
    ex, ey, ez = vb[0] - va[0], vb[1] - va[1], vb[2] - va[2]
    fx, fy, fz = t[0] - va[0], t[1] - va[1], t[2] - va[2]
    return ((ey * fz - ez * fy) * normal[0] + (ez * fx - ex * fz) * normal[1]
            + (ex * fy - ey * fx) * normal[2]) <= 0.0


def _visible(work: WorkingMesh, t, normal, flat, a, b, c, cavity, min_sine) -> bool:
    """Modified-cavity tests for a new boundary vertex c replacing edge (a, b): the new
    fan facets (a, c, t) and (c, b, t) do not fold (in the tangent plane at p, whose
    offsets `flat` holds, and in 3D against the normal) and the sight line t-c does not
    pierce the cavity's facets."""
    va, vb, vc = work.vertices[a], work.vertices[b], work.vertices[c]
    if _folds(va, vc, t, normal) or _folds(vc, vb, t, normal):
        return False
    for du, dw in ((flat[a], flat[c]), (flat[c], flat[b])):
        if dot(cross3(du, dw), normal) <= min_sine * norm(du) * norm(dw):
            return False
    return not segment_pierces(t, vc, [work.corners(f) for f in cavity])
