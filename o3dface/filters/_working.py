"""A mutable triangle mesh for batched local updates (the cavity insertion's working copy).

Numpy arrays with spare capacity: vertices, triangles, each triangle's three
edge-neighbours (`neighbours[f, k]` lies across the edge from corner k to corner k+1),
its diametral ball and radius-edge ratio, and whether it is live. Every update takes a
batch of independent local changes (cavities that share no triangle, vertex moves) and
applies them with a few array operations, since a single change touches a handful of
triangles and numpy's per-call cost would dominate it. A removed triangle remembers one
triangle of the fan that replaced it (the one on its edge, where it had a boundary edge),
so a point located on the input mesh can be found again after later insertions: a
descent over edge-neighbours from there finds the nearest live triangle in a few steps,
whatever the mesh's size and history. Each vertex remembers one of its triangles, from
which its fan is walked; nothing in an update scans the whole mesh.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshError
from ._geometry import cross, closest_points_on_triangles, squared_distances_to_triangles

NEXT = np.array([1, 2, 0])  # the corner after corner k
_SETTLED = 0.5  # a located point's height over its triangle, in circumradii
_TINY = 1e-300


def balls(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Diametral balls of the triangles with (m, 3) corners a, b, c: (m, 3) centres (in
    the triangles' planes), (m,) radii and (m,) radius-edge ratios (inf when degenerate).
    The measures of `quality.circumcentres` and `quality.radius_edge_ratios`, in one pass
    over corner arrays, since every round takes them for all its new facets."""
    u, v = b - a, c - a
    w = cross(u, v)
    uu, vv, ww = _dots(u, u), _dots(v, v), _dots(w, w)
    offset = (uu[:, None] * cross(v, w) + vv[:, None] * cross(w, u)) / (2.0 * np.maximum(ww, _TINY))[:, None]
    radii = np.sqrt(_dots(offset, offset))
    third = c - b
    bc = _dots(third, third)
    shortest, longest = np.minimum(np.minimum(uu, vv), bc), np.maximum(np.maximum(uu, vv), bc)
    ratios = np.where(np.sqrt(ww) > 1e-14 * longest,
                      radii / np.maximum(np.sqrt(shortest), _TINY), np.inf)
    return a + offset, radii, ratios


def _dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


class WorkingMesh:
    """Edge- and vertex-manifold, consistently oriented triangles with array adjacency;
    `vertex_triangle` (n,) names one live triangle of each vertex, `n_live` counts them."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        n = len(triangles)
        keys = (triangles * (len(vertices) + 1) + triangles[:, NEXT]).ravel()
        order = np.argsort(keys)
        if np.any(keys[order][1:] == keys[order][:-1]):
            raise MeshError("mesh", "not edge-manifold or not consistently oriented")
        reverse = (triangles[:, NEXT] * (len(vertices) + 1) + triangles).ravel()
        at = np.minimum(np.searchsorted(keys[order], reverse), len(keys) - 1)
        across = np.where(keys[order][at] == reverse, order[at] // 3, -1)
        self.n_vertices, self.n_triangles = len(vertices), n
        self.vertices = vertices.astype(np.float64)
        self.triangles = triangles.astype(np.int64)
        self.neighbours = across.reshape(n, 3)
        self.alive = np.ones(n, bool)
        self.n_live = n
        self.vertex_triangle = np.full(len(vertices), -1, np.int64)
        self.vertex_triangle[self.triangles.ravel()] = np.repeat(np.arange(n), 3)
        self.successor = np.full(n, -1, np.int64)
        corners = self.vertices[self.triangles]
        self.centres, self.radii, self.ratios = balls(corners[:, 0], corners[:, 1], corners[:, 2])

    def live_triangles(self) -> np.ndarray:
        """(m,) ids of the live triangles."""
        return np.flatnonzero(self.alive[:self.n_triangles])

    def corners(self, triangles: np.ndarray) -> np.ndarray:
        """(..., 3, 3) corner positions of the triangle ids `triangles` (...)."""
        return self.vertices[self.triangles[triangles]]

    def locate(self, points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For (n, 3) points and their (n,) triangles on an earlier state of the mesh: each
        triangle while it is live, else the live triangle nearest the point, reached from a
        triangle that replaced it by steps to the nearest of the triangles within two
        edge-neighbours (two, so that a step can pass a vertex all of whose triangles are
        equally near) while that brings it nearer and until the point settles on the
        triangle (`_distances`); and the (n, 3) closest points on them."""
        found = triangles.copy()
        moved = np.flatnonzero(~self.alive[found])
        while True:
            dead = ~self.alive[found]
            if not dead.any():
                break
            found[dead] = self.successor[found[dead]]
        gap2, settled = self._distances(points[moved], found[moved])
        moved, gap2 = moved[~settled], gap2[~settled]
        while len(moved):
            start = found[moved, None]
            ring = self.neighbours[found[moved]]
            second = np.where(np.repeat(ring < 0, 3, axis=1), -1, self.neighbours[ring].reshape(-1, 9))
            options = np.concatenate([ring, second], axis=1)
            row, column = np.nonzero((options >= 0) & (options != start))
            near2, settles = np.full(options.shape, np.inf), np.zeros(options.shape, bool)
            near2[row, column], settles[row, column] = self._distances(points[moved[row]],
                                                                       options[row, column])
            best = np.argmin(near2, axis=1)
            rows = np.arange(len(moved))
            best2 = near2[rows, best]
            closer = best2 < gap2
            found[moved[closer]] = options[closer, best[closer]]
            going = closer & ~settles[rows, best]
            moved, gap2 = moved[going], best2[going]
        corners = self.corners(found)
        return found, closest_points_on_triangles(points, corners[:, 0], corners[:, 1], corners[:, 2])

    def _distances(self, points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(m,) squared distances from the points to the triangles, and whether each point
        has settled there: it projects into the triangle from nearer than `_SETTLED` times
        its circumradius, so that only a steeply folded neighbour could be nearer."""
        corners = self.corners(triangles)
        gap2, inside = squared_distances_to_triangles(points, corners[:, 0], corners[:, 1], corners[:, 2])
        return gap2, inside & (gap2 < (_SETTLED * self.radii[triangles]) ** 2)

    def vertex_fans(self, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The live triangles around each of the vertex ids `vertices` (k,): pairs of
        (index into `vertices`, triangle id), walked over edge-neighbours from the
        vertex's `vertex_triangle` one way round, and the other way where a border stops
        the walk, so the cost follows the fans' sizes, not the mesh's."""
        start = self.vertex_triangle[vertices]
        owners, fans, border = [np.arange(len(vertices))], [start], [start[:0]]
        rows = owners[0]
        for turn in (0, 2):  # across the edge leaving the vertex, then the edge entering it
            current = start[rows]
            while len(rows):
                corner = np.argmax(self.triangles[current] == vertices[rows, None], axis=1)
                current = self.neighbours[current, (corner + turn) % 3]
                if turn == 0:
                    border.append(rows[current < 0])
                step = (current >= 0) & (current != start[rows])
                rows, current = rows[step], current[step]
                owners.append(rows)
                fans.append(current)
            rows = np.concatenate(border)
        return np.concatenate(owners), np.concatenate(fans)

    def move_vertices(self, vertices: np.ndarray, positions: np.ndarray, fan: np.ndarray) -> None:
        """Move the distinct vertex ids `vertices` (k,) to (k, 3) `positions` and update
        the balls of their triangles `fan` (from `vertex_fans`)."""
        self.vertices[vertices] = positions
        corners = self.corners(fan)
        self.centres[fan], self.radii[fan], self.ratios[fan] = balls(
            corners[:, 0], corners[:, 1], corners[:, 2])

    def add_vertices(self, positions: np.ndarray) -> np.ndarray:
        """Append (k, 3) positions; returns their ids."""
        first = self.n_vertices
        self.n_vertices += len(positions)
        self.vertices = _fit(self.vertices, self.n_vertices)
        self.vertices[first:self.n_vertices] = positions
        self.vertex_triangle = _fit(self.vertex_triangle, self.n_vertices)
        return np.arange(first, self.n_vertices)

    def replace(self, removed: np.ndarray, removed_fan: np.ndarray, fans: np.ndarray,
                outer: np.ndarray, ring_next: np.ndarray, fan_balls: tuple) -> None:
        """Remove triangles and join each cavity's apex to its boundary, for cavities that
        share no triangle. `fans` (m, 3): the new triangles (a, b, apex), each boundary edge
        (a, b) in the mesh's orientation; `outer` (m,): the triangle across (a, b) or -1;
        `ring_next` (m,): the row of the fan triangle on (b, apex) (the next edge of the same
        boundary loop). `removed` (d,): the triangle ids removed, `removed_fan` (d,): the row
        in `fans` of a triangle that replaced each. `fan_balls`: `balls` of the new triangles."""
        first, m = self.n_triangles, len(fans)
        self.n_triangles += m
        for name in ("triangles", "neighbours", "centres", "alive", "successor", "radii", "ratios"):
            setattr(self, name, _fit(getattr(self, name), self.n_triangles))
        ids = np.arange(first, first + m)
        ring_previous = np.empty(m, np.int64)
        ring_previous[ring_next] = np.arange(m)
        self.alive[removed] = False
        self.n_live += m - len(removed)
        self.successor[removed] = first + removed_fan
        self.triangles[ids] = fans
        self.vertex_triangle[fans.ravel()] = np.repeat(ids, 3)
        self.neighbours[ids] = np.stack([outer, first + ring_next, first + ring_previous], axis=1)
        self.alive[ids] = True
        self.centres[ids], self.radii[ids], self.ratios[ids] = fan_balls
        inside = outer >= 0
        across = self.triangles[outer[inside]] == fans[inside, 1, None]
        self.neighbours[outer[inside], np.argmax(across, axis=1)] = ids[inside]

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) vertices and (m, 3) live triangles, new arrays."""
        return self.vertices[:self.n_vertices].copy(), self.triangles[self.live_triangles()]


def _fit(array: np.ndarray, size: int) -> np.ndarray:
    """`array` itself if it holds `size` rows, else a copy with room for twice as many."""
    if len(array) >= size:
        return array
    grown = np.zeros((2 * size,) + array.shape[1:], array.dtype)
    grown[:len(array)] = array
    return grown
