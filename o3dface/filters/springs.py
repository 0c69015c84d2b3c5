"""Coarse deformation: move labelled vertices to their targets, the rest follow as springs
(Section 3.4 of the paper).

The paper treats the edges as massless springs at rest and places the free vertices
where C = delta(zeta) + delta(xi) is least, zeta being the curvature measure (largest
angle between the normals of the facets around a vertex) and xi the spring force. We
minimise, over all vertex positions x at once, with the handles as hard constraints,

    E(x, R) = sum_edges |(x_i - x_j) - R_i (x0_i - x0_j)|^2        (xi: springs at rest length)
            + mu * sum_i |(L x)_i - R_i (L x0)_i|^2                 (zeta: curvature kept)

with one rotation R_i per vertex (so a rigid motion costs nothing and the rest shape is
kept) and L the uniform Laplacian, whose vector (L x)_i is the discrete mean-curvature
normal: keeping it, rotated, keeps the angles between neighbouring facet normals. E is
minimised by alternating the best rotations (a batched 3x3 SVD) with one sparse linear
solve for x whose matrix is factorised once (Sorkine & Alexa's as-rigid-as-possible
scheme with a bending term): a block-coordinate descent in which every step lowers E.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import InputError
from ._geometry import cross
from .quality import QualityReport, make_mesh, measure, mesh_arrays, triangle_normals


_POLAR_ITERATIONS = 20
_POLAR_STEP = 1e-7  # quadratic convergence: a step this small leaves an error near 1e-14


@dataclass(frozen=True)
class SpringParams:
    """iterations: rotation/position alternations; bending_weight: mu, the weight of the
    curvature term against the springs; rings: size of the neighbourhood (in edge rings
    around each moved vertex) that a local move lets follow."""
    iterations: int = 12
    bending_weight: float = 1.0
    rings: int = 2

    def __post_init__(self):
        if self.iterations < 1 or self.bending_weight < 0 or self.rings < 1:
            raise InputError("SpringParams", "iterations and rings must be >= 1, "
                             "bending_weight >= 0")


@dataclass(frozen=True)
class SpringReport:
    """What the spring deformation did (lengths in mesh units, angles in degrees)."""
    n_handles: int
    n_free: int
    max_handle_error: float
    spring_energy: float            # xi: sum of squared edge-vector changes after rotation
    max_curvature_change_deg: float  # largest |delta zeta| over the vertices
    seconds: float
    quality_before: QualityReport
    quality_after: QualityReport


def spring_deform(mesh: o3d.geometry.TriangleMesh, handle_indices, handle_targets, *,
                  params: SpringParams = SpringParams()):
    """Move vertices `handle_indices` (k,) exactly to `handle_targets` (k, 3) and let the
    other vertices settle (the energy above). Returns (new mesh, SpringReport)."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    indices, targets = _check_handles(handle_indices, handle_targets, len(vertices))
    edges = unique_edges(triangles)
    fixed = np.zeros(len(vertices), bool)
    fixed[indices] = True
    rest = vertices.copy()
    current = vertices.copy()
    current[indices] = targets
    moved, energy = solve_springs(rest, current, edges, fixed, params)
    new_mesh = make_mesh(moved, triangles)
    zeta_before = curvature_measure(rest, triangles)
    zeta_after = curvature_measure(moved, triangles)
    return new_mesh, SpringReport(
        n_handles=len(indices), n_free=int((~fixed).sum()),
        max_handle_error=float(np.abs(moved[indices] - targets).max()),
        spring_energy=energy,
        max_curvature_change_deg=float(np.degrees(np.abs(zeta_after - zeta_before).max())),
        seconds=time.perf_counter() - start,
        quality_before=measure(mesh), quality_after=measure(new_mesh))


def move_locally(vertices: np.ndarray, triangles: np.ndarray, indices: np.ndarray,
                 targets: np.ndarray, params: SpringParams = SpringParams()) -> np.ndarray:
    """The local spring move used by the fine deformation: vertices `indices` (k,) go to
    `targets` (k, 3); only the vertices within `params.rings` edge rings of them follow,
    the ring beyond stays put. One batched solve for all moves; returns new (n, 3)."""
    edges = unique_edges(triangles)
    n = len(vertices)
    adjacency = sp.coo_matrix((np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())),
                              shape=(n, n)).tocsr()
    region = np.zeros(n, bool)
    region[indices] = True
    for _ in range(params.rings):
        region |= (adjacency @ region.astype(float)) > 0
    rim = ((adjacency @ region.astype(float)) > 0) & ~region
    keep = region | rim
    local = np.flatnonzero(keep)
    renumber = np.full(n, -1)
    renumber[local] = np.arange(len(local))
    sub_edges = renumber[edges[keep[edges].all(axis=1)]]
    fixed = rim[local].copy()
    fixed[renumber[indices]] = True
    current = vertices[local].copy()
    current[renumber[indices]] = targets
    moved, _ = solve_springs(vertices[local], current, sub_edges, fixed, params)
    result = vertices.copy()
    result[local] = moved
    return result


def solve_springs(rest: np.ndarray, current: np.ndarray, edges: np.ndarray, fixed: np.ndarray,
                  params: SpringParams) -> tuple[np.ndarray, float]:
    """Minimise E over the free vertices (~fixed); `current` (n, 3) holds the fixed
    vertices' positions. Returns the (n, 3) positions and the final spring energy."""
    n = len(rest)
    laplacian, uniform = _laplacians(edges, n)
    system = (laplacian + params.bending_weight * (uniform.T @ uniform)).tocsr()
    free = np.flatnonzero(~fixed)
    x = _rigid_initial_guess(rest, current, fixed)
    springs = _Springs.build(rest, edges, uniform, params.bending_weight)
    if len(free) == 0:
        return x, springs.energy(x, springs.rotations(x))
    solve = _factorize_spd(system[free][:, free].tocsc())
    coupling = system[free][:, np.flatnonzero(fixed)]
    for _ in range(params.iterations):
        rhs = springs.right_hand_side(springs.rotations(x))
        x[free] = solve(rhs[free] - coupling @ x[fixed])
    return x, springs.energy(x, springs.rotations(x))


def unique_edges(triangles: np.ndarray) -> np.ndarray:
    """(e, 2) undirected edges of (m, 3) triangles, each once."""
    pairs = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]],
                                    triangles[:, [2, 0]]]), axis=1)
    base = int(pairs.max(initial=0)) + 1
    keys = np.unique(pairs[:, 0] * base + pairs[:, 1])
    return np.column_stack([keys // base, keys % base])


def curvature_measure(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """zeta: (n,) largest angle in radians between the normals of two facets around each
    vertex (0 where the vertex's facets are coplanar)."""
    normals = triangle_normals(vertices, triangles)
    corner_vertex = triangles.ravel()
    order = np.argsort(corner_vertex, kind="stable")
    counts = np.bincount(corner_vertex, minlength=len(vertices))
    slot = np.arange(len(order)) - np.repeat(np.cumsum(counts) - counts, counts)
    padded = np.full((len(vertices), max(counts.max(), 1), 3), np.nan)
    padded[corner_vertex[order], slot] = normals[order // 3]
    dots = np.einsum("nid,njd->nij", padded, padded)
    min_dot = np.nanmin(np.where(np.isnan(dots), np.inf, dots).reshape(len(vertices), -1), axis=1)
    return np.arccos(np.clip(np.where(np.isfinite(min_dot), min_dot, 1.0), -1.0, 1.0))


def _check_handles(indices, targets, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    indices = np.asarray(indices, dtype=np.int64).ravel()
    targets = np.asarray(targets, dtype=np.float64)
    if targets.shape != (len(indices), 3) or not np.all(np.isfinite(targets)):
        raise InputError("handle_targets", f"need finite ({len(indices)}, 3) positions, "
                         f"got shape {targets.shape}")
    if len(indices) == 0 or indices.min() < 0 or indices.max() >= n_vertices:
        raise InputError("handle_indices", f"need vertex indices in [0, {n_vertices})")
    if len(np.unique(indices)) != len(indices):
        raise InputError("handle_indices", "a vertex is given twice")
    return indices, targets


def _factorize_spd(matrix: sp.csc_matrix):
    """Solver for a sparse symmetric positive definite matrix: LU with a minimum-degree
    ordering of A + A^T and diagonal pivots (half the fill and time of the default
    column ordering on mesh Laplacians)."""
    return spla.splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True}).solve


def _laplacians(edges: np.ndarray, n: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """The combinatorial Laplacian D - A (the springs' stiffness, unit spring constants)
    and the uniform Laplacian I - D^-1 A (mean-curvature normal)."""
    i, j = edges[:, 0], edges[:, 1]
    adjacency = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[i, j], np.r_[j, i])),
                              shape=(n, n)).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    combinatorial = sp.diags(degree) - adjacency
    uniform = sp.identity(n) - sp.diags(1.0 / np.maximum(degree, 1)) @ adjacency
    return combinatorial.tocsr(), uniform.tocsr()


def _rigid_initial_guess(rest: np.ndarray, current: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """All vertices moved by the best rigid motion of the fixed ones (Kabsch), the fixed
    ones at their given positions: exact when the fixed vertices move rigidly."""
    source, target = rest[fixed], current[fixed]
    rotation = np.eye(3)
    if len(source) >= 3:
        cov = (target - target.mean(0)).T @ (source - source.mean(0))
        u, _, vt = np.linalg.svd(cov)
        rotation = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    x = (rest - source.mean(0)) @ rotation.T + target.mean(0)
    x[fixed] = current[fixed]
    return x


@dataclass(frozen=True)
class _Springs:
    """What every local and global step of one solve reuses (the precompute of
    `solve_springs`): the edges (i, j), (e,) each, their rest vectors x0_i - x0_j (e, 3),
    the (n, e) sums over each vertex's edges (`both`) and with the sign of its end
    (`incidence`: +1 at i, -1 at j), the uniform Laplacian, its rest vectors (L x0)
    (n, 3) and the bending weight mu."""
    i: np.ndarray
    j: np.ndarray
    rest_vectors: np.ndarray
    both: sp.csr_matrix
    incidence: sp.csr_matrix
    uniform: sp.csr_matrix
    delta_rest: np.ndarray
    bending_weight: float

    @staticmethod
    def build(rest, edges, uniform, bending_weight) -> "_Springs":
        i, j = edges[:, 0], edges[:, 1]
        ends, edge = np.r_[i, j], np.tile(np.arange(len(edges)), 2)
        shape = (len(rest), len(edges))
        both = sp.csr_matrix((np.ones(len(ends)), (ends, edge)), shape=shape)
        incidence = sp.csr_matrix((np.repeat([1.0, -1.0], len(edges)), (ends, edge)), shape=shape)
        return _Springs(i, j, rest[i] - rest[j], both, incidence, uniform, uniform @ rest,
                        bending_weight)

    def rotations(self, x: np.ndarray) -> np.ndarray:
        """(n, 3, 3) best rotation per vertex for positions x (the local step)."""
        outer = np.einsum("ea,eb->eab", self.rest_vectors, x[self.i] - x[self.j]).reshape(-1, 9)
        cov = (self.both @ outer).reshape(-1, 3, 3)
        cov += self.bending_weight * np.einsum("na,nb->nab", self.delta_rest, self.uniform @ x)
        return closest_rotations(cov)

    def right_hand_side(self, rotations: np.ndarray) -> np.ndarray:
        """b = sum_j (R_i + R_j)/2 (x0_i - x0_j) + mu L^T (R_i (L x0)_i), (n, 3): the
        springs' rest vectors and the curvature normals, rotated (the global step)."""
        rhs = self.incidence @ self._rotated(rotations)
        return rhs + self.bending_weight * (
            self.uniform.T @ np.einsum("nij,nj->ni", rotations, self.delta_rest))

    def energy(self, x: np.ndarray, rotations: np.ndarray) -> float:
        """xi: the sum over the edges of |(x_i - x_j) - (R_i + R_j)/2 (x0_i - x0_j)|^2."""
        d = (x[self.i] - x[self.j]) - self._rotated(rotations)
        return float(np.einsum("ea,ea->", d, d))

    def _rotated(self, rotations: np.ndarray) -> np.ndarray:
        return 0.5 * np.einsum("eab,eb->ea", rotations[self.i] + rotations[self.j], self.rest_vectors)


def closest_rotations(cov: np.ndarray) -> np.ndarray:
    """(n, 3, 3) the rotations R maximising trace(R cov) for (n, 3, 3) `cov` (Kabsch:
    R = V U^T for cov = U S V^T). R is the orthogonal polar factor of cov^T, found by
    scaled Newton iterations X <- (g X + (g X)^-T) / 2 (Higham) on the rows not yet
    converged, several times faster than a batched SVD; rows that are near singular,
    reflect (det <= 0) or do not converge take the SVD."""
    x = np.swapaxes(cov, 1, 2).copy()
    size = np.linalg.norm(x.reshape(-1, 9), axis=1)
    use_svd = _determinants(x) <= 1e-9 * size ** 3
    rows = np.flatnonzero(~use_svd)
    for _ in range(_POLAR_ITERATIONS):
        if not len(rows):
            break
        y = x[rows]
        cofactor = cross(y[:, [1, 2, 0]], y[:, [2, 0, 1]])  # rows: det(y) y^-T
        det = np.einsum("ni,ni->n", y[:, 0], cofactor[:, 0])
        gain = (np.einsum("nij,nij->n", cofactor, cofactor)
                / (det * det * np.einsum("nij,nij->n", y, y))) ** 0.25
        step = 0.5 * (gain[:, None, None] * y + cofactor / (gain * det)[:, None, None])
        x[rows] = step
        rows = rows[np.abs(step - y).reshape(-1, 9).max(axis=1) >= _POLAR_STEP]
    use_svd[rows] = True
    if use_svd.any():
        u, _, vt = np.linalg.svd(cov[use_svd])
        flip = np.sign(np.linalg.det(np.einsum("nab,nbc->nac", u, vt)))
        u[:, :, 2] *= flip[:, None]
        x[use_svd] = np.einsum("nab,nbc->nca", u, vt)
    return x


def _determinants(x: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", x[:, 0], cross(x[:, 1], x[:, 2]))
