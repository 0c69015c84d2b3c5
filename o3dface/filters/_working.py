"""A mutable triangle mesh for local topology updates (the cavity insertion's working copy).

Vertices are 3-tuples of floats and triangles 3-tuples of ids in Python lists, since each
insertion reads and writes a handful of them (numpy indexing of single rows costs more
than the arithmetic). A dictionary maps each directed edge (a, b) to the triangle that
traverses it, which gives every triangle's edge-neighbours in O(1); each triangle keeps
its diametral ball and radius-edge ratio. A removed triangle remembers one triangle of
the fan that replaced it, so a point located on the input mesh can be found again after
later insertions: a best-first walk over edge-neighbours from there finds the nearest
live triangle, in time independent of the mesh's size and history.
Each insertion touches only the cavity's triangles: nothing is rebuilt.
"""
from __future__ import annotations

import heapq
import math

import numpy as np

from ..errors import MeshError
from ._geometry import Vec, closest_on_triangle, triangle_ball
from .quality import circumcentres, radius_edge_ratios

_KEY = 1 << 32


class WorkingMesh:
    """Edge-manifold, consistently oriented triangles with O(1) adjacency."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        keys = (triangles * _KEY + np.roll(triangles, -1, axis=1)).ravel()
        if len(np.unique(keys)) != len(keys):
            raise MeshError("mesh", "not edge-manifold or not consistently oriented")
        self.vertices: list[Vec] = list(map(tuple, vertices.tolist()))
        self.triangles: list[tuple[int, int, int]] = list(map(tuple, triangles.tolist()))
        self.alive = [True] * len(triangles)
        centres, radii = circumcentres(vertices, triangles)
        self.centres: list[Vec] = list(map(tuple, centres.tolist()))
        self.radii: list[float] = radii.tolist()
        self.ratios: list[float] = radius_edge_ratios(vertices, triangles).tolist()
        self.edge_to_triangle = dict(zip(keys.tolist(),
                                         np.repeat(np.arange(len(triangles)), 3).tolist()))
        self.successor: dict[int, int] = {}

    def neighbour(self, a: int, b: int) -> int:
        """The triangle across directed edge (a, b) (the one traversing (b, a)), or -1."""
        return self.edge_to_triangle.get(b * _KEY + a, -1)

    def opposite(self, triangle: int, a: int, b: int) -> int:
        """The vertex of `triangle` that is neither a nor b."""
        for v in self.triangles[triangle]:
            if v != a and v != b:
                return v
        raise MeshError("mesh", f"triangle {triangle} is degenerate")

    def corners(self, triangle: int) -> tuple[Vec, Vec, Vec]:
        v, (i, j, k) = self.vertices, self.triangles[triangle]
        return v[i], v[j], v[k]

    def locate(self, point: Vec, triangle: int) -> tuple[int, Vec]:
        """`triangle` and the closest point on it while it is live; once replaced, the
        live triangle nearest `point` and the closest point on it, searched from a
        triangle that replaced it over edge-neighbours, nearest lower bound first
        (|point - centre| - radius of the diametral ball), until no unseen triangle can
        be nearer."""
        if self.alive[triangle]:
            return triangle, closest_on_triangle(point, *self.corners(triangle))[0]
        while not self.alive[triangle]:
            triangle = self.successor[triangle]
        return self._nearest_from(point, triangle)

    def _nearest_from(self, point: Vec, triangle: int) -> tuple[int, Vec]:
        """Best-first search over edge-neighbours from live `triangle` (see `locate`)."""
        px, py, pz = point
        centres, radii, edges = self.centres, self.radii, self.edge_to_triangle
        vertices = self.vertices
        heap, seen = [(0.0, triangle)], {triangle}
        best, best_triangle, best_point = math.inf, -1, point
        while heap:
            bound, f = heapq.heappop(heap)
            if bound >= best:
                break
            i, j, k = self.triangles[f]
            closest, d = closest_on_triangle(point, vertices[i], vertices[j], vertices[k])
            if d < best:
                best, best_triangle, best_point = d, f, closest
            for g in (edges.get(j * _KEY + i, -1), edges.get(k * _KEY + j, -1),
                      edges.get(i * _KEY + k, -1)):
                if g >= 0 and g not in seen:
                    seen.add(g)
                    cx, cy, cz = centres[g]
                    x, y, z = px - cx, py - cy, pz - cz
                    gap = math.sqrt(x * x + y * y + z * z) - radii[g]
                    if gap < best:
                        heapq.heappush(heap, (gap, g))
        return best_triangle, best_point

    def move_vertex(self, vertex: int, position: Vec, triangle: int) -> None:
        """Move `vertex` (a corner of live `triangle`) and update its triangles' balls."""
        self.vertices[vertex] = position
        for f in self._vertex_fan(vertex, triangle):
            self.centres[f], self.radii[f], self.ratios[f] = triangle_ball(*self.corners(f))

    def _vertex_fan(self, vertex: int, triangle: int) -> list[int]:
        """The live triangles around `vertex`, found by walking across its edges both ways
        (the walk's order: `triangle`, then forwards, then backwards)."""
        fan, seen = [triangle], {triangle}
        for step in (1, 2):
            f = triangle
            while True:
                tri = self.triangles[f]
                other = tri[(tri.index(vertex) + step) % 3]
                f = self.neighbour(vertex, other) if step == 1 else self.neighbour(other, vertex)
                if f < 0 or f in seen:
                    break
                seen.add(f)
                fan.append(f)
        return fan

    def add_vertex(self, position: Vec) -> int:
        self.vertices.append(position)
        return len(self.vertices) - 1

    def replace(self, cavity: list[int], loop: list[int], apex: int, balls: list) -> list[int]:
        """Remove the `cavity` triangles and fan `apex` to the boundary `loop` (vertex ids
        in the mesh's orientation); `balls` holds each fan triangle's `triangle_ball`.
        Returns the new triangle ids."""
        edges = self.edge_to_triangle
        for f in cavity:
            i, j, k = self.triangles[f]
            del edges[i * _KEY + j], edges[j * _KEY + k], edges[k * _KEY + i]
            self.alive[f] = False
        first = len(self.triangles)
        for a, b, (centre, radius, ratio) in zip(loop, loop[1:] + loop[:1], balls):
            f = len(self.triangles)
            self.triangles.append((a, b, apex))
            self.alive.append(True)
            self.centres.append(centre)
            self.radii.append(radius)
            self.ratios.append(ratio)
            edges[a * _KEY + b] = edges[b * _KEY + apex] = edges[apex * _KEY + a] = f
        for f in cavity:
            self.successor[f] = first
        return list(range(first, len(self.triangles)))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) vertices and (m, 3) live triangles, new arrays."""
        live = [t for t, alive in zip(self.triangles, self.alive) if alive]
        return np.array(self.vertices, dtype=np.float64), np.array(live, dtype=np.int64)
