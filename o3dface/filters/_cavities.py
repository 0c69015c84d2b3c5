"""The (modified) Delaunay cavities of a batch of points on a `WorkingMesh` (Section 3.4
of the paper, the modified Delaunay cavity), grown all at once.

A cavity starts as the facet f0 holding the mapped point p and grows over edge-neighbours:
a neighbour facet across boundary edge (a, b), with third vertex c, joins when its
diametral ball holds p, when c is not yet in the cavity (the cavity stays a disk with
every vertex on its boundary), and, modified, when c passes the visibility tests. The
growth is breadth-first and level by level: each pass tries every queued boundary edge
of every cavity at once, so a round of insertions costs as many passes as its deepest
cavity has levels. Edges of one cavity tried in the same pass are independent (each
changes only its own edge), except that two of them may bring the same c (the first in
queue order joins) and that a sight line is also tested against the facets tried before
it in the pass.
"""
from __future__ import annotations

import numpy as np

from ._geometry import cross, segments_pierce
from ._working import NEXT, WorkingMesh, balls


class Cavities:
    """The cavities of the points t, (g, 3), mapped to p (g, 3) on their facets f0 (g,).

    The boundary loop is a linked list of slots per cavity: `loop` (g, L) vertex ids,
    `after` (g, L) the next slot in the mesh's orientation, `edge_facet` / `edge_corner`
    (g, L) the cavity facet and corner whose edge leaves the slot, `flat` (g, L, 2) the
    vertex's offset from p in the tangent plane, on the axes `frame` (g, 2, 3). `blocked`
    (g,): (modified) a fan facet still folds against the normal at p or the fan winds
    more than once around p.
    `rows` / `facets`: each cavity facet's cavity row and id; `fan_rows` / `fan_slots` /
    `fan_after` / `fan_edges` / `outer`: each boundary edge's cavity row, loop slot, next
    slot, two vertex ids and the facet beyond it (-1 at a border). A cavity's outcome
    depends on its facets and the facets beyond its boundary only (a tried facet that
    did not join lies beyond the boundary)."""

    def __init__(self, work: WorkingMesh, t: np.ndarray, p: np.ndarray, f0: np.ndarray, params):
        g, most = len(t), params.max_cavity
        self.work, self.t, self.params = work, t, params
        corners = work.corners(f0)
        normal = cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        self.normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        first = corners[:, 1] - corners[:, 0]
        first /= np.maximum(np.linalg.norm(first, axis=1, keepdims=True), 1e-300)
        self.frame = np.stack([first, cross(self.normal, first)], axis=1)
        self.members = np.full((g, 2 * most + 2), -1, np.int64)  # room for a pass's tries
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
        self.flat = np.zeros((g, slots, 2))
        self.flat[:, :3] = _flatten(corners, p[:, None], self.frame[:, None])
        self.queue = np.zeros((g, 2 * most + 1), np.int64)
        self.queue[:, :3] = np.arange(3)
        self.head, self.tail = np.zeros(g, np.int64), np.full(g, 3)
        self._grow(p)
        self._finish()

    def _grow(self, p: np.ndarray) -> None:
        """Try every queued boundary slot of every cavity, a level a pass, until no cavity
        has one left or room for another facet. A try is a column (cavity, slot, facet g,
        corner j of g where the edge starts, third vertex c)."""
        most = self.params.max_cavity
        while True:
            live = np.flatnonzero((self.head < self.tail) & (self.size < most))
            if not len(live):
                return
            counts = (self.tail - self.head)[live]
            act = np.repeat(live, counts)
            slot = self.queue[act, self.head[act] + positions_in_runs(counts)]
            self.head[live] = self.tail[live]
            tries = self._across(act, slot, p)
            flat_c = _flatten(self.work.vertices[tries[4]], p[tries[0]], self.frame[tries[0]])
            if self.params.modified:
                ok = self._visible(tries, flat_c)
                tries, flat_c = tries[:, ok], flat_c[ok]
            keys = tries[0] * self.work.n_vertices + tries[4]
            order = np.argsort(keys, kind="stable")
            first = np.ones(len(keys), bool)
            first[order[1:][keys[order][1:] == keys[order][:-1]]] = False
            tries, flat_c = tries[:, first], flat_c[first]
            rank = _positions_among_equal(tries[0])
            ok = rank < most - self.size[tries[0]]
            self._join(tries[:, ok], flat_c[ok], rank[ok])

    def _across(self, act: np.ndarray, slot: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The tries (5, k) over the edges leaving `slot` of cavities `act` whose facet g
        across has a diametral ball holding p and a third vertex c not in the loop."""
        work = self.work
        f, k = self.edge_facet[act, slot], self.edge_corner[act, slot]
        g = work.neighbours[f, k]
        corners = work.triangles[g]
        j = np.argmax(corners == work.triangles[f, NEXT[k]][:, None], axis=1)
        c = corners[np.arange(len(g)), (j + 2) % 3]
        gap = p[act] - work.centres[g]
        ok = (g >= 0) & (np.einsum("ij,ij->i", gap, gap) < work.radii[g] ** 2)
        ok &= ~(self.loop[act] == c[:, None]).any(axis=1)
        return np.array([act, slot, g, j, c])[:, ok]

    def _join(self, tries: np.ndarray, flat_c: np.ndarray, rank: np.ndarray) -> None:
        """The tries' facets g join across the edges leaving their slots (distinct slots;
        `rank` numbers a cavity's joins of the pass); their third vertices c (tangent
        offsets `flat_c`) enter the loop after the slot; their two other edges are queued."""
        act, slot, g, j, c = tries
        base = self.size[act] + rank
        new = base + 2
        self.loop[act, new], self.flat[act, new] = c, flat_c
        self.after[act, new] = self.after[act, slot]
        self.after[act, slot] = new
        self.edge_facet[act, slot] = self.edge_facet[act, new] = g
        self.edge_corner[act, slot], self.edge_corner[act, new] = (j + 1) % 3, (j + 2) % 3
        self.members[act, base] = g
        at = self.tail[act] + 2 * rank
        self.queue[act, at], self.queue[act, at + 1] = slot, new
        joined = np.bincount(act, minlength=len(self.t))
        self.size += joined
        self.tail += 2 * joined

    def _visible(self, tries: np.ndarray, flat_c: np.ndarray) -> np.ndarray:
        """Modified-cavity tests of the tries, whose c replace the edges (a, b) leaving
        their slots: the new fan facets (a, c, t) and (c, b, t) do not fold (in the
        tangent plane at p and in 3D against the normal) and the sight line t-c does not
        pierce the cavity's facets nor the facets g tried before it in the pass."""
        act, slot, g, _, c = tries
        work, t, normal = self.work, self.t[act], self.normal[act]
        then = self.after[act, slot]
        abc = work.vertices[np.stack([self.loop[act, slot], c, self.loop[act, then]])]  # (3, k, 3)
        ok = ~_folds(abc[:2], abc[1:], t, normal).any(axis=0)
        flat = np.stack([self.flat[act, slot], flat_c, self.flat[act, then]])
        du, dw = flat[:2], flat[1:]
        ok &= (_cross2(du, dw) > self.params.min_sine * np.sqrt(_dots(du, du) * _dots(dw, dw))).all(axis=0)
        vc = abc[1]
        tried = np.flatnonzero(ok)
        rows = act[tried]
        column = self.size[rows] + _positions_among_equal(rows)
        self.members[rows, column] = g[tried]
        pair = np.repeat(tried, column)
        corners = work.corners(self.members[act[pair], positions_in_runs(column)])
        self.members[rows, column] = -1
        pierced = segments_pierce(t[pair], vc[pair], corners[:, 0], corners[:, 1], corners[:, 2])
        ok[pair[pierced]] = False
        return ok

    def _finish(self) -> None:
        """The facets' rows and neighbours, and (modified) which fans still fold."""
        self.rows, column = np.nonzero(self.members >= 0)
        self.facets = self.members[self.rows, column]
        rows, slots = self.fan_rows, self.fan_slots = np.nonzero(self.loop >= 0)
        self.fan_after = self.after[rows, slots]
        self.outer = self.work.neighbours[self.edge_facet[rows, slots], self.edge_corner[rows, slots]]
        self.fan_edges = self.loop[rows, slots], self.loop[rows, self.fan_after]
        if not self.params.modified:
            self.blocked = np.zeros(len(self.t), bool)
            return
        a, b = (self.work.vertices[end] for end in self.fan_edges)
        folds = _folds(a, b, self.t[rows], self.normal[rows])
        d, e = self.flat[rows, slots], self.flat[rows, self.fan_after]
        angle = np.arctan2(_cross2(d, e), _dots(d, e))
        winding = np.rint(np.bincount(rows, angle, len(self.t)) / (2 * np.pi))
        self.blocked = (np.bincount(rows, folds, len(self.t)) > 0) | (winding != 1)

    def fans(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`balls` of every cavity's fan facets (a, b, t), one a loop slot (fan_rows, fan_slots)."""
        a, b = (self.work.vertices[end] for end in self.fan_edges)
        return balls(a, b, self.t[self.fan_rows])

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
        triangles = np.stack([self.fan_edges[0][keep], self.fan_edges[1][keep], apex[rows]], axis=1)
        removed = chosen[self.rows]
        facets, rows_removed = self.facets[removed], self.rows[removed]
        successor = base[rows_removed]  # a new facet of the cavity; where the removed facet
        order = np.argsort(facets)      # has a boundary edge, the new facet on that edge
        successor[order[np.searchsorted(facets[order], self.edge_facet[rows, slots])]] = base[rows] + slots
        work.replace(facets, successor, triangles, self.outer[keep], base[rows] + self.fan_after[keep],
                     tuple(x[keep] for x in fans))


def positions_in_runs(counts: np.ndarray) -> np.ndarray:
    """0, 1, .., counts[0] - 1, 0, 1, .., counts[1] - 1, ...: positions within runs."""
    return np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)


def _positions_among_equal(rows: np.ndarray) -> np.ndarray:
    """(m,) each entry's position among the equal entries before it in sorted `rows`."""
    index = np.arange(len(rows))
    first = np.ones(len(rows), bool)
    first[1:] = rows[1:] != rows[:-1]
    return index - np.maximum.accumulate(np.where(first, index, 0))


def _row_max(values: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """(n,) the largest of `values` in each row (-inf for none)."""
    out = np.full(n, -np.inf)
    np.maximum.at(out, rows, values)
    return out


def _flatten(q: np.ndarray, p: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(..., 2) coordinates of q - p in the tangent plane at p, (..., 3) each, with the
    orthonormal `frame` (..., 2, 3) of that plane."""
    return np.einsum("...k,...jk->...j", q - p, frame)


def _cross2(d: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(...,) d x e of tangent-plane vectors (..., 2): the sine of the turn from d to e
    times their lengths, positive counter-clockwise about the normal."""
    return d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]


def _dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", x, y)


def _folds(a: np.ndarray, b: np.ndarray, t: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(...,) the fan facets (a, b, t), (..., 3) each, face against the normal at p."""
    return _dots(cross(b - a, t - a), normal) <= 0.0
