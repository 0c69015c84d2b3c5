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
(locating, growing the cavities one queue step a pass, testing, joining), then applies
the outcome of every point whose triangles no earlier point of the window changes; the
others wait for the next round. A round thus equals inserting its resolved points one
by one; a point within r of a vertex inserted before it moves that vertex instead.
Each point's facet is found in one batched query on the mesh after the moves; when an
earlier insertion has replaced that facet, the nearest live facet is searched from its
replacement over edge-neighbours (`WorkingMesh.locate`), so an insertion costs the same
whatever the mesh's size or how many points came before.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..raycasting import raycasting_scene
from ._geometry import cross, segments_pierce
from ._working import NEXT, WorkingMesh, balls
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
    resolves in its round unless a point before it in the window changes a triangle it
    reads, the rest wait for the next round, in the same order."""
    pending = np.random.default_rng(0).permutation(len(points))
    while len(pending):
        size = max(_MIN_WINDOW, int(_WINDOW * work.alive[:work.n_triangles].sum()))
        window = pending[:size]
        resolved, triangles[window] = _insert_batch(work, points[window], triangles[window],
                                                    radius, params, counts, pinned)
        pending = np.concatenate([window[~resolved], pending[size:]])


def _insert_batch(work: WorkingMesh, t: np.ndarray, triangles: np.ndarray, radius: float,
                  params: CavityParams, counts: dict, pinned: np.ndarray):
    """One round for the (w, 3) points t: merge each with the nearest corner of its facet
    if within `radius`, else insert it or reject it, updating `counts`, for the points
    whose outcome no earlier point of the round changes. Returns which points resolved
    (w,) and the facets they were located on (w,)."""
    f0, p = work.locate(t, triangles)
    corners = work.corners(f0)
    gaps = np.linalg.norm(corners - t[:, None], axis=2)
    nearest = work.triangles[f0, np.argmin(gaps, axis=1)]
    close = gaps.min(axis=1) < radius
    merge = np.flatnonzero(close & ~pinned[nearest])
    grow = np.flatnonzero(~close)
    cavities = _Cavities(work, t[grow], p[grow], f0[grow], params)
    fans = cavities.fans()
    ratio_bound = np.maximum(params.max_radius_edge_ratio, cavities.max_ratio())
    curved = ~cavities.blocked & (cavities.max_fan(fans[2]) > ratio_bound)
    inserts = ~cavities.blocked & ~curved
    merged, first = np.unique(nearest[merge], return_index=True)
    fan_owner, fan = work.vertex_fans(merged)
    writer = np.concatenate([merge[first][fan_owner], grow[cavities.rows[inserts[cavities.rows]]]])
    written = np.concatenate([fan, cavities.facets[inserts[cavities.rows]]])
    first_writer = np.full(work.n_triangles, len(t))
    np.minimum.at(first_writer, written, writer)
    reader = np.concatenate([np.arange(len(t)), writer, grow[cavities.rows], grow[cavities.rows_across]])
    read = np.concatenate([f0, written, cavities.facets, cavities.across])
    read_ok = read >= 0
    stale = np.zeros(len(t), bool)
    stale[reader[read_ok][first_writer[read[read_ok]] < reader[read_ok]]] = True
    resolved = ~stale
    counts["rejected_fixed"] += int(np.count_nonzero(resolved & close & pinned[nearest]))
    counts["rejected_visibility"] += int(np.count_nonzero(resolved[grow] & cavities.blocked))
    counts["rejected_curvature"] += int(np.count_nonzero(resolved[grow] & curved))
    move = merge[resolved[merge]]
    if len(move):
        work.move_vertices(nearest[move], 0.5 * (work.vertices[nearest[move]] + t[move]))
        counts["moved"] += len(move)
    chosen = inserts & resolved[grow]
    if chosen.any():
        cavities.insert(chosen, fans)
        counts["inserted"] += int(chosen.sum())
        counts["face_splits"] += int(np.count_nonzero(cavities.size[chosen] == 1))
        counts["cavity_total"] += int(cavities.size[chosen].sum())
    return resolved, f0


class _Cavities:
    """The (modified) Delaunay cavities of the mapped points p, (g, 3) each, grown from
    their facets f0 (g,) over edge-neighbours, all at once, one queue step a pass.

    A neighbour facet across boundary edge (a, b), with third vertex c, joins when its
    diametral ball holds p, when c is not yet in the cavity (the cavity stays a disk with
    every vertex on its boundary), and, modified, when c passes the visibility tests.
    The boundary loop is a linked list of slots per cavity: `loop` (g, L) vertex ids,
    `after` (g, L) the next slot in the mesh's orientation, `edge_facet` / `edge_corner`
    (g, L) the cavity facet and corner whose edge leaves the slot. `blocked` (g,):
    (modified) a fan facet still folds against the normal at p or the fan winds more
    than once around p. `rows` / `facets` / `across`: each cavity facet's cavity row, id
    and edge-neighbours (three entries a facet)."""

    def __init__(self, work: WorkingMesh, t: np.ndarray, p: np.ndarray, f0: np.ndarray,
                 params: CavityParams):
        g, most = len(t), params.max_cavity
        self.work, self.t, self.params = work, t, params
        corners = work.corners(f0)
        normal = cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        self.normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        self.members = np.full((g, most), -1, np.int64)
        self.members[:, 0] = f0
        self.size = np.ones(g, np.int64)
        slots = most + 2
        self.loop = np.full((g, slots), -1, np.int64)
        self.loop[:, :3] = work.triangles[f0]
        self.after = np.zeros((g, slots), np.int64)
        self.after[:, :3] = NEXT
        self.edge_facet = np.zeros((g, slots), np.int64)
        self.edge_facet[:, :3] = f0[:, None]
        self.edge_corner = np.zeros((g, slots), np.int64)
        self.edge_corner[:, :3] = np.arange(3)
        self.flat = np.zeros((g, slots, 3))
        self.flat[:, :3] = _flatten(corners, p[:, None], self.normal[:, None])
        self.queue = np.zeros((g, 2 * most + 1), np.int64)
        self.queue[:, :3] = np.arange(3)
        self.head, self.tail = np.zeros(g, np.int64), np.full(g, 3)
        self._grow(p)
        self._finish()

    def _grow(self, p: np.ndarray) -> None:
        """Pop one queued boundary slot per cavity and pass until every queue is empty."""
        work, params = self.work, self.params
        while True:
            act = np.flatnonzero((self.head < self.tail) & (self.size < params.max_cavity))
            if not len(act):
                return
            slot = self.queue[act, self.head[act]]
            self.head[act] += 1
            f, k = self.edge_facet[act, slot], self.edge_corner[act, slot]
            g = work.neighbours[f, k]
            b = work.triangles[f, NEXT[k]]
            ok = g >= 0
            act, slot, g, b = act[ok], slot[ok], g[ok], b[ok]
            j = np.argmax(work.triangles[g] == b[:, None], axis=1)
            c = work.triangles[g, (j + 2) % 3]
            gap = p[act] - work.centres[g]
            ok = ~(self.loop[act] == c[:, None]).any(axis=1) & (
                np.einsum("ij,ij->i", gap, gap) < work.radii[g] ** 2)
            act, slot, g, j, c = act[ok], slot[ok], g[ok], j[ok], c[ok]
            flat_c = _flatten(work.vertices[c], p[act], self.normal[act])
            if params.modified:
                ok = self._visible(act, slot, c, flat_c)
                act, slot, g, j, c, flat_c = act[ok], slot[ok], g[ok], j[ok], c[ok], flat_c[ok]
            self._join(act, slot, g, j, c, flat_c)

    def _join(self, act, slot, g, j, c, flat_c) -> None:
        """Facets g join across the edges leaving `slot`; their third vertices c (tangent
        offsets `flat_c`) enter the loop after it; their two other edges are queued."""
        new = self.size[act] + 2
        self.loop[act, new], self.flat[act, new] = c, flat_c
        self.after[act, new] = self.after[act, slot]
        self.after[act, slot] = new
        self.edge_facet[act, slot] = self.edge_facet[act, new] = g
        self.edge_corner[act, slot], self.edge_corner[act, new] = (j + 1) % 3, (j + 2) % 3
        self.members[act, self.size[act]] = g
        self.size[act] += 1
        self.queue[act, self.tail[act]] = slot
        self.queue[act, self.tail[act] + 1] = new
        self.tail[act] += 2

    def _visible(self, act, slot, c, flat_c) -> np.ndarray:
        """Modified-cavity tests for new boundary vertices c replacing the edges (a, b)
        leaving `slot`: the new fan facets (a, c, t) and (c, b, t) do not fold (in the
        tangent plane at p and in 3D against the normal) and the sight line t-c does not
        pierce the cavity's facets."""
        work, t, normal = self.work, self.t[act], self.normal[act]
        then = self.after[act, slot]
        va, vb = work.vertices[self.loop[act, slot]], work.vertices[self.loop[act, then]]
        vc = work.vertices[c]
        ok = ~_folds(va, vc, t, normal) & ~_folds(vc, vb, t, normal)
        for du, dw in ((self.flat[act, slot], flat_c), (flat_c, self.flat[act, then])):
            sine = np.einsum("ij,ij->i", cross(du, dw), normal)
            ok &= sine > self.params.min_sine * np.sqrt(
                np.einsum("ij,ij->i", du, du) * np.einsum("ij,ij->i", dw, dw))
        ok_rows = np.flatnonzero(ok)
        sizes = self.size[act[ok_rows]]
        pair_row = np.repeat(ok_rows, sizes)
        member = np.arange(len(pair_row)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        corners = work.corners(self.members[act[pair_row], member])[:, None]
        pierced = segments_pierce(t[pair_row], vc[pair_row], corners[..., 0, :],
                                  corners[..., 1, :], corners[..., 2, :])[:, 0]
        ok[pair_row[pierced]] = False
        return ok

    def _finish(self) -> None:
        """The facets' rows and neighbours, and (modified) which fans still fold."""
        self.rows, column = np.nonzero(self.members >= 0)
        self.facets = self.members[self.rows, column]
        self.across = self.work.neighbours[self.facets].ravel()
        self.rows_across = np.repeat(self.rows, 3)
        self.fan_rows, self.fan_slots = np.nonzero(self.loop >= 0)
        if not self.params.modified:
            self.blocked = np.zeros(len(self.t), bool)
            return
        rows, slots, work = self.fan_rows, self.fan_slots, self.work
        a = work.vertices[self.loop[rows, slots]]
        b = work.vertices[self.loop[rows, self.after[rows, slots]]]
        folds = _folds(a, b, self.t[rows], self.normal[rows])
        d, e = self.flat[rows, slots], self.flat[rows, self.after[rows, slots]]
        angle = np.arctan2(np.einsum("ij,ij->i", cross(d, e), self.normal[rows]),
                           np.einsum("ij,ij->i", d, e))
        winding = np.rint(np.bincount(rows, angle, len(self.t)) / (2 * np.pi))
        self.blocked = (np.bincount(rows, folds, len(self.t)) > 0) | (winding != 1)

    def fans(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`balls` of every cavity's fan facets (a, b, t), one a loop slot (fan_rows, fan_slots)."""
        rows, slots, vertices = self.fan_rows, self.fan_slots, self.work.vertices
        return balls(vertices[self.loop[rows, slots]],
                     vertices[self.loop[rows, self.after[rows, slots]]], self.t[rows])

    def max_ratio(self) -> np.ndarray:
        """(g,) the worst radius-edge ratio among each cavity's facets."""
        return _row_max(self.work.ratios[self.facets], self.rows, len(self.t))

    def max_fan(self, ratios: np.ndarray) -> np.ndarray:
        """(g,) the worst of the fan facets' `ratios` (one a loop slot) of each cavity."""
        return _row_max(ratios, self.fan_rows, len(self.t))

    def insert(self, chosen: np.ndarray, fans: tuple) -> None:
        """Replace the `chosen` (g,) cavities, which share no facet, by their points' fans
        (`fans`: the balls from `fans()`)."""
        work = self.work
        apex = np.full(len(self.t), -1)
        apex[chosen] = work.add_vertices(self.t[chosen])
        keep = chosen[self.fan_rows]
        rows, slots = self.fan_rows[keep], self.fan_slots[keep]
        first_rows, first = np.unique(rows, return_index=True)
        base = np.zeros(len(self.t), np.int64)
        base[first_rows] = first
        after = self.after[rows, slots]
        triangles = np.stack([self.loop[rows, slots], self.loop[rows, after], apex[rows]], axis=1)
        outer = work.neighbours[self.edge_facet[rows, slots], self.edge_corner[rows, slots]]
        removed = chosen[self.rows]
        facets, rows_removed = self.facets[removed], self.rows[removed]
        first_corner = self.loop[rows_removed] == work.triangles[facets, 0, None]
        work.replace(facets, base[rows_removed] + np.argmax(first_corner, axis=1), triangles, outer,
                     base[rows] + after, tuple(x[keep] for x in fans))


def _row_max(values: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """(n,) the largest of `values` in each row (-inf for none)."""
    out = np.full(n, -np.inf)
    np.maximum.at(out, rows, values)
    return out


def _flatten(q: np.ndarray, p: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """q - p projected onto the tangent plane at p (unit `normal`), (..., 3) each."""
    d = q - p
    return d - np.sum(d * normal, axis=-1, keepdims=True) * normal


def _folds(a: np.ndarray, b: np.ndarray, t: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(m,) the fan facets (a, b, t), (m, 3) each, face against the normal at p."""
    return np.einsum("ij,ij->i", cross(b - a, t - a), normal) <= 0.0
