"""Mesh improvement: remove small and skinny facets, then a Laplacian smoothing that keeps
the triangulation Delaunay (Section 3.5 of the paper).

Skinny facets (radius-edge ratio above `max_radius_edge_ratio`) go by three operations.
Edge flips: an edge whose two opposite angles sum to more than pi is flipped (the
Delaunay criterion) when the quad of its two facets is nearly flat, so the shape is
kept; flat means that either the two facets or the two a flip makes meet at less than
`flip_max_dihedral_deg` (a cap's normal is ill-conditioned, so two caps on one long
edge can meet at a large angle although the four points lie almost in one plane).
Border splits: a cap whose long edge is on the border cannot be flipped; its obtuse
corner encroaches upon that edge, which is split at its midpoint (Ruppert's rule for
encroached segments), so the border keeps its shape. Collapses: the shortest edge of
what is left (needles, and the two needles of a split cap) collapses, onto its held end
if it has one; a pass collapses before it splits and again after. The smoothing moves each interior vertex towards the centroid of its
neighbours but keeps it on its one-ring: the target is mapped to its closest point on
the vertex's own facets, i.e. expressed in barycentric coordinates of one of them, so the
surface does not shrink; flips after each sweep keep the triangulation Delaunay.

After the rounds, a last resort: while a facet is above the ratio (at most
`cleanup_sweeps` times), the corners of those facets alone take one smoothing sweep and
flips, splits and collapses repeat. The smoothing of the rounds can leave a needle
behind, and a cap whose corner sits near a long edge (typically on the border, where the
interior is denser) is pulled away from it over more sweeps than the rounds give; the
other vertices stay where they are. These sweeps also let a border vertex go along the
border when it lies near the line through its border neighbours (`cleanup_border_line`,
looser than in the rounds): a cap whose obtuse corner is such a vertex and whose long
edge is folded over its other facet (ict:1, photo preset, seed 0: 121 deg) can neither
be flipped nor split, and its removal moves the border by at most that fraction of a
chord. This bounds the ratio on every capture measured, but it is no proof. Vertices named
`fixed` (the labelled ones) neither move nor go away; the report's `vertex_map` follows
every input vertex to its output index (the vertices the splits add have none).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import scipy.sparse as sp

from ..errors import InputError
from ._geometry import closest_points_on_triangles
from .quality import (QualityReport, corner_angles, edge_faces, make_mesh, measure, mesh_arrays,
                      radius_edge_ratios, triangle_normals)


@dataclass(frozen=True)
class ImproveParams:
    """max_radius_edge_ratio: facets above it are removed (2.0: min angle ~14.5 deg);
    rounds: sweeps of flips, splits, collapses and smoothing; cleanup_sweeps: at most this
    many sweeps after them while a facet is above the ratio (flips, splits, collapses and
    the smoothing of those facets' corners alone); flip_max_dihedral_deg: flips only
    where the quad is this close to flat; smoothing_step: fraction of the way to the
    target per sweep; border_line / cleanup_border_line: how far off the line through its
    two border neighbours (x their chord) a border vertex may lie and still be collapsed
    along the border, in the rounds / in the cleanup sweeps (0.12: a bend
    of about 27 deg, the border moving by at most 0.12 x the chord);
    cleanup_flip_dihedral_deg: the flips' flatness limit in the cleanup sweeps after the
    first (a cap whose obtuse corner sits by a labelled vertex, which neither moves nor
    goes, on a quad folded by 25-35°: the sample, 5 views over ±30°, seed 1, radius-edge
    2.94 left with 25°; with 35° the mesh's largest 1.80, the mouth's sheet's own)."""
    max_radius_edge_ratio: float = 2.0
    rounds: int = 12
    cleanup_sweeps: int = 6
    flip_max_dihedral_deg: float = 25.0
    smoothing_step: float = 0.8
    border_line: float = 0.01
    cleanup_border_line: float = 0.12
    cleanup_flip_dihedral_deg: float = 35.0

    def __post_init__(self):
        if (self.max_radius_edge_ratio <= 0.5 or self.rounds < 1 or self.cleanup_sweeps < 1
                or not 0 < self.smoothing_step <= 1 or not 0 <= self.border_line <= self.cleanup_border_line < 0.5
                or not 0 <= self.flip_max_dihedral_deg <= self.cleanup_flip_dihedral_deg < 90):
            raise InputError("ImproveParams", "ratio must exceed 0.5, rounds >= 1, cleanup_sweeps >= 1, "
                             "smoothing_step in (0, 1], 0 <= border_line <= cleanup_border_line < 0.5, "
                             "0 <= flip_max_dihedral_deg <= cleanup_flip_dihedral_deg < 90")


@dataclass(frozen=True)
class ImproveReport:
    """vertex_map: (n_in,) int64 output index of each input vertex, -1 if collapsed away;
    splits: border edges split at their midpoint (each adds a vertex)."""
    flips: int
    splits: int
    collapses: int
    vertex_map: np.ndarray = field(repr=False)
    seconds: float
    quality_before: QualityReport
    quality_after: QualityReport


def improve_mesh(mesh: o3d.geometry.TriangleMesh, *, params: ImproveParams = ImproveParams(),
                 fixed=()):
    """Remove skinny facets and smooth (module docstring), never moving or removing the
    vertex indices `fixed`. Returns (mesh, ImproveReport)."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    pinned = np.zeros(len(vertices), bool)
    pinned[np.asarray(fixed, dtype=np.int64)] = True
    counts = np.zeros(3, np.int64)  # flips, splits, collapses
    for _ in range(params.rounds):
        vertices, triangles, pinned, done = _flip_split_and_collapse(vertices, triangles, pinned, params,
                                                                     params.border_line, params.flip_max_dihedral_deg)
        counts += done
        vertices = smooth_on_one_rings(vertices, triangles, params.smoothing_step, pinned)
    for sweep in range(params.cleanup_sweeps):  # the last smoothing may leave skinny facets
        if sweep:
            vertices = _smooth_skinny_corners(vertices, triangles, skinny, pinned, params.smoothing_step)
        dihedral = params.flip_max_dihedral_deg if sweep == 0 else params.cleanup_flip_dihedral_deg
        vertices, triangles, pinned, done = _flip_split_and_collapse(vertices, triangles, pinned, params,
                                                                     params.cleanup_border_line, dihedral)
        counts += done
        skinny = radius_edge_ratios(vertices, triangles) > params.max_radius_edge_ratio
        if not skinny.any():
            break
    used = np.unique(triangles)
    renumber = np.full(len(vertices), -1)
    renumber[used] = np.arange(len(used))
    new_mesh = make_mesh(vertices[used], renumber[triangles])
    flips, splits, collapses = (int(c) for c in counts)
    return new_mesh, ImproveReport(flips=flips, splits=splits, collapses=collapses,
                                   vertex_map=renumber[:len(mesh.vertices)],
                                   seconds=time.perf_counter() - start,
                                   quality_before=measure(mesh), quality_after=measure(new_mesh))


def _flip_split_and_collapse(vertices, triangles, pinned, params, border_line: float, max_dihedral_deg: float):
    """One pass of Delaunay flips, needle collapses, encroached border splits, then
    collapses again: (vertices, triangles, pinned grown by the split vertices, (3,) counts
    of flips, splits and collapses). A needle beside the border collapses before its
    neighbour's border edge is split: the midpoint would lie on the line the collapse
    needs, and the facet it makes would be flat (ict:1, photo preset, seed 1: radius-edge
    4.15 left with the split first, 1.79 with the collapse first)."""
    triangles, flips = flip_to_delaunay(vertices, triangles, max_dihedral_deg)
    vertices, triangles, before = collapse_needles(vertices, triangles, params.max_radius_edge_ratio, pinned,
                                                   border_line)
    vertices, triangles, splits = split_encroached_borders(vertices, triangles, params.max_radius_edge_ratio)
    pinned = np.r_[pinned, np.zeros(splits, bool)]
    vertices, triangles, after = collapse_needles(vertices, triangles, params.max_radius_edge_ratio, pinned,
                                                  border_line)
    return vertices, triangles, pinned, np.array([flips, splits, before + after])


def _smooth_skinny_corners(vertices, triangles, skinny, pinned, step: float) -> np.ndarray:
    """One smoothing sweep of the corners of the `skinny` ((m,) bool) facets only: a cap
    or needle that no flip or collapse removes usually has a corner its neighbours' centroid
    pulls away from the offending edge, and the other vertices stay where they are."""
    held = np.ones(len(vertices), bool)
    held[triangles[skinny]] = False
    return smooth_on_one_rings(vertices, triangles, step, pinned | held)


def flip_to_delaunay(vertices, triangles, max_dihedral_deg: float, sweeps: int = 50):
    """Flip non-Delaunay interior edges whose quad is nearly flat and convex
    (`_flip_keeps_shape`), in sweeps of facet-disjoint flips. Returns (new (m, 3)
    triangles, number of flips)."""
    triangles = triangles.copy()
    total = 0
    cos_max = np.cos(np.radians(max_dihedral_deg))
    for _ in range(sweeps):
        edges, edge_of, counts = edge_faces(triangles)
        order = np.argsort(edge_of, kind="stable")
        interior = np.flatnonzero(counts == 2)
        rows = order.reshape(-1)[np.searchsorted(edge_of[order], interior)[:, None] + [0, 1]]
        f1, i1, f2, i2 = rows[:, 0] // 3, rows[:, 0] % 3, rows[:, 1] // 3, rows[:, 1] % 3
        angles = corner_angles(vertices, triangles)
        excess = angles[f1, (i1 + 2) % 3] + angles[f2, (i2 + 2) % 3] - np.pi
        normals = triangle_normals(vertices, triangles)
        u, v = triangles[f1, i1], triangles[f1, (i1 + 1) % 3]
        a, b = triangles[f1, (i1 + 2) % 3], triangles[f2, (i2 + 2) % 3]
        new_key = np.sort(np.column_stack([a, b]), axis=1)
        exists = _rows_in(new_key, edges)
        flipped = [triangle_normals(vertices, np.column_stack(t)) for t in ((u, b, a), (b, v, a))]
        ok = (excess > 1e-9) & ~exists & _flip_keeps_shape(normals[f1], normals[f2], *flipped, cos_max)
        chosen = _facet_disjoint(np.flatnonzero(ok), excess, f1, f2, len(triangles))
        if len(chosen) == 0:
            break
        triangles[f1[chosen]] = np.column_stack([u[chosen], b[chosen], a[chosen]])
        triangles[f2[chosen]] = np.column_stack([b[chosen], v[chosen], a[chosen]])
        total += len(chosen)
    return triangles, total


def split_encroached_borders(vertices, triangles, max_ratio: float):
    """Split at its midpoint the border edge of each facet above `max_ratio` whose corner
    opposite that edge is obtuse: the corner lies inside the edge's diametral circle, it
    encroaches upon the border (Ruppert 1995, "A Delaunay refinement algorithm for quality
    2-dimensional mesh generation", J. Algorithms 18: encroached segments are split).
    Such a cap cannot be flipped (the edge has one facet), and collapsing one of its short
    edges drags the corner's fan onto a border vertex, which skins the fan when it is finer
    than the border edge; after the split the corner is joined to the midpoint, and that
    short edge collapses onto the border or the smoothing pulls the corner away. The
    midpoint lies on the edge, so the border keeps its shape and no vertex moves. Returns
    ((n + s, 3) vertices, (m + s, 3) triangles, s), the new vertices appended in order."""
    _, edge_of, counts = edge_faces(triangles)
    on_border = (counts[edge_of] == 1).reshape(-1, 3)  # edge k runs from corner k to k + 1
    opposite = np.roll(corner_angles(vertices, triangles), -2, axis=1)  # the angle facing edge k
    skinny = radius_edge_ratios(vertices, triangles) > max_ratio
    facet, k = np.nonzero(on_border & (opposite > np.pi / 2) & skinny[:, None])  # one obtuse corner a facet
    a, b, c = (triangles[facet, (k + i) % 3] for i in range(3))
    midpoint = len(vertices) + np.arange(len(facet))
    triangles = triangles.copy()
    triangles[facet] = np.column_stack([a, midpoint, c])
    triangles = np.vstack([triangles, np.column_stack([midpoint, b, c])])
    return np.vstack([vertices, 0.5 * (vertices[a] + vertices[b])]), triangles, len(facet)


def collapse_needles(vertices, triangles, max_ratio: float, fixed: np.ndarray | None = None,
                     border_line: float = ImproveParams.border_line):
    """Collapse a short edge of each facet above `max_ratio` (its shortest, else its
    second shortest: a cap, whose obtuse corner sits near its longest edge, has two short
    ones) when the link condition holds, at most one end is `fixed` ((n,) bool) or on the
    border (the edge then collapses onto that end, so the border keeps its shape), and no
    neighbouring facet folds. A border edge between two border vertices collapses onto
    one end when the other lies on the border's line (`_on_border_line`, within
    `border_line` x the chord), as the midpoints of border splits do. Returns (vertices,
    triangles, count)."""
    ratio = radius_edge_ratios(vertices, triangles)
    fixed = np.zeros(len(vertices), bool) if fixed is None else fixed
    adjacency, border_edges = _adjacency(triangles, len(vertices))
    border = border_edges.getnnz(axis=1) > 0
    held = fixed | border
    vertices, triangles = vertices.copy(), triangles.copy()
    touched = np.zeros(len(vertices), bool)
    alive = np.ones(len(triangles), bool)
    count = 0
    on_line = lambda w, u: _on_border_line(vertices, border_edges, fixed, w, u, border_line)
    for f in np.argsort(-ratio)[: int(np.count_nonzero(ratio > max_ratio))]:
        if not alive[f]:
            continue
        corners = vertices[triangles[f]]
        lengths = np.linalg.norm(corners[[1, 2, 0]] - corners, axis=1)
        for k in np.argsort(lengths)[:2]:
            u, w = int(triangles[f, k]), int(triangles[f, (k + 1) % 3])
            if touched[u] or touched[w]:  # untouched, their facets are the pass's first ones
                continue
            if held[w]:
                u, w = w, u  # w is the end that goes
            if border[u] and border[w] and not on_line(w, u):
                u, w = w, u  # along the border, the end on its line goes
            along = bool(border[u] and border[w]) and on_line(w, u)
            common = 1 if along else 2  # a border edge has one facet, so one common neighbour
            if (held[w] and not along) or adjacency[u].multiply(adjacency[w]).nnz != common:
                continue
            merged = vertices[u].copy() if held[u] else 0.5 * (vertices[u] + vertices[w])
            if not _collapse_keeps_normals(vertices, triangles, alive, u, w, merged, ratio[f]):
                continue
            touched[adjacency[u].indices] = touched[adjacency[w].indices] = True
            alive[alive & (triangles == u).any(axis=1) & (triangles == w).any(axis=1)] = False
            triangles[triangles == w] = u
            vertices[u] = merged
            touched[[u, w]] = True
            count += 1
            break
    return vertices, triangles[alive], count


def smooth_on_one_rings(vertices, triangles, step: float, fixed: np.ndarray | None = None) -> np.ndarray:
    """Move each interior vertex not `fixed` ((n,) bool) `step` of the way to its
    neighbours' centroid, mapped to the closest point on its own facets; moves that would
    flip a facet are undone."""
    n = len(vertices)
    adjacency, border_edges = _adjacency(triangles, n)
    border = border_edges.getnnz(axis=1) > 0
    if fixed is not None:
        border |= fixed
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1)
    target = vertices + step * ((adjacency @ vertices) / degree[:, None] - vertices)
    owner = triangles.ravel()
    facet = np.repeat(np.arange(len(triangles)), 3)
    corners = vertices[triangles[facet]]
    closest = closest_points_on_triangles(target[owner], corners[:, 0], corners[:, 1], corners[:, 2])
    distance = np.linalg.norm(closest - target[owner], axis=1)
    least = np.full(n, np.inf)
    np.minimum.at(least, owner, distance)
    nearest = np.flatnonzero(distance == least[owner])
    vertex, first = np.unique(owner[nearest], return_index=True)  # the first facet at the least distance
    moved = vertices.copy()
    moved[vertex] = closest[nearest[first]]
    moved[border] = vertices[border]
    before = triangle_normals(vertices, triangles)
    after = triangle_normals(moved, triangles)
    bad_facet = np.einsum("ij,ij->i", before, after) < 0.5
    bad = np.zeros(n, bool)
    bad[triangles[bad_facet].ravel()] = True
    moved[bad] = vertices[bad]
    return moved


def _adjacency(triangles, n) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(n, n) vertex adjacency (1 per edge) and (n, n) border edges (1 per edge of one
    facet; a vertex is on the border where its row has any)."""
    directed = sp.csr_matrix((np.ones(triangles.size), (triangles.ravel(), np.roll(triangles, -1, axis=1).ravel())),
                             shape=(n, n))
    use = (directed + directed.T).tocoo()  # facets on each edge, both ways round
    one = use.data == 1
    return (sp.csr_matrix((np.ones(use.nnz), (use.row, use.col)), shape=(n, n)),
            sp.csr_matrix((np.ones(int(one.sum())), (use.row[one], use.col[one])), shape=(n, n)))


def _rows_in(rows: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(k,) whether each sorted vertex pair of `rows` is an edge of sorted `table`."""
    big = np.int64(table.max() + 1) if len(table) else 1
    keys = table[:, 0] * big + table[:, 1]
    return np.isin(rows[:, 0] * big + rows[:, 1], keys)


def _flip_keeps_shape(before1, before2, after1, after2, cos_max: float) -> np.ndarray:
    """(k,) whether flipping the diagonal of each quad keeps its shape, from the (k, 3) unit
    normals of its two facets before and after: the quad is flat (the tetrahedron the flip
    sweeps is thin), i.e. the dihedral angle of one of the two pairs is below the bound
    (cos > `cos_max`), and convex (both new facets face along the old ones' mean normal).
    Either pair may show the flatness: a cap's normal is ill-conditioned (it swings with
    a small move of its obtuse corner), so two caps that share their long edge can meet
    at a large dihedral angle while the well-shaped facets of the flip lie in one plane."""
    flat = np.maximum(_dots(before1, before2), _dots(after1, after2)) > cos_max
    mean = before1 + before2
    return flat & (_dots(after1, mean) > 0) & (_dots(after2, mean) > 0)


def _dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(k,) row-wise dot products of two (k, 3) arrays."""
    return np.einsum("ij,ij->i", x, y)


def _facet_disjoint(candidates, score, f1, f2, n_facets) -> np.ndarray:
    """Candidates whose score is the highest on both their facets (no facet flips twice)."""
    best = np.full(n_facets, -np.inf)
    np.maximum.at(best, f1[candidates], score[candidates])
    np.maximum.at(best, f2[candidates], score[candidates])
    keep = (score[candidates] >= best[f1[candidates]]) & (score[candidates] >= best[f2[candidates]])
    chosen = candidates[keep]
    _, first = np.unique(np.r_[f1[chosen], f2[chosen]], return_index=True)
    once = np.zeros(2 * len(chosen), bool)
    once[first] = True
    return chosen[once[:len(chosen)] & once[len(chosen):]]


def _on_border_line(vertices, border_edges, fixed, w, u, tolerance: float) -> bool:
    """True if w, not fixed, has two border edges (`border_edges`, the (n, n) matrix of
    `_adjacency`), one of them to u, and lies on the line from u to its other border
    neighbour (within `tolerance` x that chord): a border split's midpoint, or any vertex
    whose removal leaves the border's shape. Needles whose short edge runs along the
    border between two such vertices otherwise stay, both ends being held."""
    ends = border_edges[w].indices
    if fixed[w] or len(ends) != 2 or u not in ends:
        return False
    chord = vertices[ends[ends != u][0]] - vertices[u]
    length = np.linalg.norm(chord)
    return bool(length > 0 and np.linalg.norm(np.cross(chord, vertices[w] - vertices[u])) <= tolerance * length ** 2)


def _collapse_keeps_normals(vertices, triangles, alive, u, w, merged, worst: float) -> bool:
    """No facet around u or w (other than the two removed) turns by more than 60 deg or
    ends above the radius-edge ratio `worst` (that of the facet the collapse removes)."""
    around = alive & ((triangles == u) | (triangles == w)).any(axis=1)
    around &= ~((triangles == u).any(axis=1) & (triangles == w).any(axis=1))
    tris = triangles[around]
    before = triangle_normals(vertices, tris)
    moved = vertices.copy()
    moved[[u, w]] = merged
    tris = np.where(tris == w, u, tris)
    after = triangle_normals(moved, tris)
    return bool(np.all(np.einsum("ij,ij->i", before, after) > 0.5) and np.all(radius_edge_ratios(moved, tris) < worst))
