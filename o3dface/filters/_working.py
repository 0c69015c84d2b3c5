"""A mutable triangle mesh for local topology updates (the cavity insertion's working copy).

Vertices and triangles live in numpy arrays with spare capacity; a dictionary maps each
directed edge (a, b) to the triangle that traverses it, which gives every triangle's
edge-neighbours in O(1); removed triangles keep a list of the triangles that replaced
them, so a point located on the input mesh can be found again after later insertions.
Each insertion touches only the cavity's triangles: nothing is rebuilt.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshError
from ._geometry import closest_points_on_triangles
from .quality import circumcentres

_KEY = 1 << 32


class WorkingMesh:
    """Edge-manifold, consistently oriented triangles with O(1) adjacency."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, spare: int):
        n, m = len(vertices), len(triangles)
        self.vertices = np.zeros((n + spare, 3))
        self.vertices[:n] = vertices
        self.n_vertices = n
        self.triangles = np.zeros((m + 8 * spare, 3), np.int64)
        self.triangles[:m] = triangles
        self.n_triangles = m
        self.alive = np.zeros(len(self.triangles), bool)
        self.alive[:m] = True
        self.centres = np.zeros((len(self.triangles), 3))
        self.radii = np.zeros(len(self.triangles))
        self.centres[:m], self.radii[:m] = circumcentres(vertices, triangles)
        keys = (triangles * _KEY + np.roll(triangles, -1, axis=1)).ravel()
        if len(np.unique(keys)) != len(keys):
            raise MeshError("mesh", "not edge-manifold or not consistently oriented")
        self.edge_to_triangle = dict(zip(keys.tolist(), np.repeat(np.arange(m), 3).tolist()))
        self.children: dict[int, list[int]] = {}

    def neighbour(self, a: int, b: int) -> int:
        """The triangle across directed edge (a, b) (the one traversing (b, a)), or -1."""
        return self.edge_to_triangle.get(b * _KEY + a, -1)

    def opposite(self, triangle: int, a: int, b: int) -> int:
        """The vertex of `triangle` that is neither a nor b."""
        tri = self.triangles[triangle]
        return int(tri[(tri != a) & (tri != b)][0])

    def locate(self, point: np.ndarray, triangle: int) -> tuple[int, np.ndarray]:
        """The live triangle nearest `point` (3,) among `triangle` or the triangles that
        replaced it, and the closest point on it."""
        stack, live = [triangle], []
        while stack:
            f = stack.pop()
            if self.alive[f]:
                live.append(f)
            else:
                stack.extend(self.children.get(f, ()))
        ids = np.array(live)
        corners = self.vertices[self.triangles[ids]]
        closest = closest_points_on_triangles(point, corners[:, 0], corners[:, 1], corners[:, 2])
        best = int(np.argmin(np.linalg.norm(closest - point, axis=1)))
        return int(ids[best]), closest[best]

    def move_vertex(self, vertex: int, position: np.ndarray, triangle: int) -> None:
        """Move `vertex` (a corner of live `triangle`) and update its triangles' balls."""
        self.vertices[vertex] = position
        fan = self._vertex_fan(vertex, triangle)
        self.centres[fan], self.radii[fan] = circumcentres(self.vertices, self.triangles[fan])

    def _vertex_fan(self, vertex: int, triangle: int) -> np.ndarray:
        """The live triangles around `vertex`, found by walking across its edges both ways."""
        fan = {triangle}
        for step in (1, 2):
            f = triangle
            while True:
                tri = self.triangles[f].tolist()
                i = tri.index(vertex)
                other = tri[(i + step) % 3]
                f = self.neighbour(vertex, other) if step == 1 else self.neighbour(other, vertex)
                if f < 0 or f in fan:
                    break
                fan.add(f)
        return np.fromiter(fan, np.int64)

    def add_vertex(self, position: np.ndarray) -> int:
        self.vertices[self.n_vertices] = position
        self.n_vertices += 1
        return self.n_vertices - 1

    def replace(self, cavity: list[int], loop: list[int], apex: int) -> list[int]:
        """Remove the `cavity` triangles and fan `apex` to the boundary `loop` (vertex ids
        in the mesh's orientation). Returns the new triangle ids."""
        for f in cavity:
            tri = self.triangles[f].tolist()
            for i in range(3):
                del self.edge_to_triangle[tri[i] * _KEY + tri[(i + 1) % 3]]
            self.alive[f] = False
        fan = np.array([[a, b, apex] for a, b in zip(loop, loop[1:] + loop[:1])])
        ids = np.arange(self.n_triangles, self.n_triangles + len(fan))
        if ids[-1] >= len(self.triangles):
            raise MeshError("mesh", "working mesh capacity exceeded")
        self.triangles[ids] = fan
        self.alive[ids] = True
        self.centres[ids], self.radii[ids] = circumcentres(self.vertices, fan)
        self.n_triangles += len(fan)
        for f, tri in zip(ids.tolist(), fan.tolist()):
            for i in range(3):
                self.edge_to_triangle[tri[i] * _KEY + tri[(i + 1) % 3]] = f
        new = ids.tolist()
        for f in cavity:
            self.children[f] = new
        return new

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) vertices and (m, 3) live triangles, copies."""
        return (self.vertices[:self.n_vertices].copy(),
                self.triangles[:self.n_triangles][self.alive[:self.n_triangles]].copy())
