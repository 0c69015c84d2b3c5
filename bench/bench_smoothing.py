"""Our constrained Laplacian against pymeshlab's Laplacian on the same noisy meshes.

Meshes: the dense generic head (open, 1,402 vertices) and an icosphere (Loop x5, 10,242
vertices, radius 10), each with isotropic Gaussian noise of 0.2 mean edge on its
vertices (seed 0). For `O3DFACE_BENCH_SMOOTH_SWEEPS` sweeps (default 3, the pipeline's
improvement rounds, and 12):
- `ours_smooth`: `improve.smooth_on_one_rings` (step 0.8) alone, border vertices fixed:
  each vertex goes to its neighbours' centroid mapped onto its own one-ring;
- `ours_improve`: `improve.improve_mesh` (flips to Delaunay, needle collapses, the same
  smoothing) with that many rounds;
- `meshlab_cot` / `meshlab_uniform`: pymeshlab `apply_coord_laplacian_smoothing`
  (cotangent / uniform weights, boundary smoothed), that many steps.
Quality from `quality.measure`: largest radius-edge ratio, share above sqrt 2, smallest
angle, self-intersecting facet pairs (`self_x`). `vertex_rms` / `surface_rms`: the
result's vertices / 1e5 uniform surface samples against the noise-free mesh, `offset`:
the vertices' mean signed offset along its normals (negative: shrinkage), all in mean
edges; `area` and the enclosed `volume` (closed meshes) relative to the noise-free mesh.
`seconds`: the least of `O3DFACE_BENCH_SMOOTH_REPEATS` (default 3) runs, so that load
from other processes on the machine weighs little; `time_vs_meshlab`: seconds over
`meshlab_cot`'s at the same sweeps.
"""
from __future__ import annotations

import os
import time

import numpy as np
import open3d as o3d
import pymeshlab

from o3dface.evaluation.scan import surface_distances
from o3dface.filters.improve import ImproveParams, improve_mesh, smooth_on_one_rings
from o3dface.filters.quality import edge_faces, make_mesh, measure, mesh_arrays, triangle_normals
from o3dface.head import load_generic

SWEEPS = [int(s) for s in os.environ.get("O3DFACE_BENCH_SMOOTH_SWEEPS", "3,12").split(",")]
REPEATS = int(os.environ.get("O3DFACE_BENCH_SMOOTH_REPEATS", "3"))
NOISE_EDGES = 0.2
TITLE = f"Smoothing vs pymeshlab Laplacian: noise {NOISE_EDGES} mean edge, sweeps {SWEEPS}"


def run() -> list[dict]:
    sphere = o3d.geometry.TriangleMesh.create_icosahedron(10.0).subdivide_loop(5)
    sphere.vertices = o3d.utility.Vector3dVector(
        10.0 * np.asarray(sphere.vertices) / np.linalg.norm(np.asarray(sphere.vertices), axis=1)[:, None])
    _meshlab(*mesh_arrays(sphere), 1, True)
    rows = []
    for name, clean in (("generic_dense", load_generic("dense").mesh), ("icosphere", sphere)):
        vertices, triangles = mesh_arrays(clean)
        edge = _mean_edge(vertices, triangles)
        noisy = vertices + np.random.default_rng(0).normal(0, NOISE_EDGES * edge, vertices.shape)
        rows.append(_row(name, "noisy_input", 0, 0.0, make_mesh(noisy, triangles), clean, edge))
        for sweeps in SWEEPS:
            case = [_row(name, method, sweeps, *_timed(function, noisy, triangles, sweeps), clean, edge)
                    for method, function in METHODS.items()]
            reference = next(r["seconds"] for r in case if r["method"] == "meshlab_cot")
            for row in case:
                row["time_vs_meshlab"] = row["seconds"] / reference
            rows += case
    return rows


def _ours_smooth(vertices, triangles, sweeps):
    for _ in range(sweeps):
        vertices = smooth_on_one_rings(vertices, triangles, 0.8)
    return make_mesh(vertices, triangles)


def _ours_improve(vertices, triangles, sweeps):
    return improve_mesh(make_mesh(vertices, triangles), params=ImproveParams(rounds=sweeps))[0]


def _meshlab(vertices, triangles, sweeps, cotangent: bool):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertices, triangles.astype(np.int32)))
    ms.apply_coord_laplacian_smoothing(stepsmoothnum=sweeps, boundary=True, cotangentweight=cotangent)
    out = ms.current_mesh()
    return make_mesh(out.vertex_matrix(), out.face_matrix())


METHODS = {"ours_smooth": _ours_smooth, "ours_improve": _ours_improve,
           "meshlab_cot": lambda v, t, k: _meshlab(v, t, k, True),
           "meshlab_uniform": lambda v, t, k: _meshlab(v, t, k, False)}


def _timed(function, vertices, triangles, sweeps):
    seconds = float("inf")
    for _ in range(REPEATS):
        start = time.perf_counter()
        mesh = function(vertices.copy(), triangles.copy(), sweeps)
        seconds = min(seconds, time.perf_counter() - start)
    return seconds, mesh


def _row(name, method, sweeps, seconds, mesh, clean, edge) -> dict:
    quality = measure(mesh)
    vertices, _ = mesh_arrays(mesh)
    offset = _signed_offsets(vertices, clean)
    closed = clean.is_watertight() and not (edge_faces(mesh_arrays(mesh)[1])[2] == 1).any()
    return {"mesh": name, "method": method, "sweeps": sweeps, "seconds": seconds,
            "vertices": quality.n_vertices, "max_rer": quality.max_radius_edge_ratio,
            "above_sqrt2": quality.fraction_above_sqrt2, "min_angle_deg": quality.min_angle_deg,
            "self_x": quality.self_intersecting_pairs,
            "vertex_rms": float(np.sqrt(np.mean(offset ** 2))) / edge,
            "surface_rms": surface_distances(mesh, clean, 100_000).rms / edge,
            "offset": float(offset.mean()) / edge,
            "area": mesh.get_surface_area() / clean.get_surface_area(),
            "volume": _volume(mesh) / _volume(clean) if closed else None,
            "time_vs_meshlab": None}


def _signed_offsets(points: np.ndarray, clean: o3d.geometry.TriangleMesh) -> np.ndarray:
    """(n,) signed distances of `points` to `clean`: positive along its facet normals."""
    V, T = mesh_arrays(clean)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(V.astype(np.float32), T.astype(np.uint32))
    found = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    normals = triangle_normals(V, T)[found["primitive_ids"].numpy().astype(np.int64)]
    delta = points - found["points"].numpy()
    return np.sign(np.einsum("ij,ij->i", delta, normals)) * np.linalg.norm(delta, axis=1)


def _volume(mesh: o3d.geometry.TriangleMesh) -> float:
    """Signed enclosed volume of a closed, consistently oriented mesh (divergence theorem;
    defined with self-intersections too, unlike TriangleMesh.get_volume)."""
    V, T = mesh_arrays(mesh)
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _mean_edge(vertices: np.ndarray, triangles: np.ndarray) -> float:
    edges = edge_faces(triangles)[0]
    return float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
