"""Mesh improvement (filters/improve.py) on deliberately bad meshes, against pymeshlab."""
import numpy as np
import open3d as o3d
import pymeshlab
import pytest

from o3dface.filters.improve import improve_mesh
from o3dface.filters.quality import make_mesh, measure, mesh_arrays


def _uv_sphere():
    """Needles and caps at the poles (max radius-edge ratio 3.3, 21% above sqrt 2)."""
    return o3d.geometry.TriangleMesh.create_sphere(1.0, 20)


def _jittered_sphere(seed=0, jitter=0.02):
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(3)
    v = np.asarray(mesh.vertices)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    d = np.random.default_rng(seed).normal(0, jitter, v.shape)
    v += d - np.sum(d * v, axis=1, keepdims=True) * v
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return mesh


@pytest.mark.parametrize("make", [_uv_sphere, _jittered_sphere])
def test_improvement_bounds_radius_edge_ratios(make):
    mesh = make()
    assert measure(mesh).max_radius_edge_ratio > 2.0
    result, report = improve_mesh(mesh)
    q = report.quality_after
    assert q.max_radius_edge_ratio <= 2.0
    assert q.fraction_above_sqrt2 <= 0.05
    assert q.edge_manifold and q.vertex_manifold and q.oriented and q.self_intersecting_pairs == 0
    v = np.asarray(result.vertices)
    assert np.abs(np.linalg.norm(v, axis=1) - 1).max() < 0.03


def test_improvement_beats_pymeshlab_laplacian_on_quality_and_shape():
    """pymeshlab's coordinate Laplacian smoothing (same mesh, 3 steps) pulls the sphere
    inwards and leaves skinny facets; ours keeps the radius and the facets well shaped."""
    mesh = _uv_sphere()
    v, t = mesh_arrays(mesh)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, t.astype(np.int32)))
    ms.apply_coord_laplacian_smoothing(stepsmoothnum=3)
    reference = make_mesh(ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix())
    ours, _ = improve_mesh(mesh)
    radius_error = {name: np.abs(np.linalg.norm(np.asarray(m.vertices), axis=1) - 1).mean()
                    for name, m in (("ours", ours), ("pymeshlab", reference))}
    assert radius_error["ours"] < 0.5 * radius_error["pymeshlab"]
    assert measure(ours).max_radius_edge_ratio < measure(reference).max_radius_edge_ratio
    assert measure(reference).max_radius_edge_ratio > 2.0


def test_a_cap_on_the_border_collapses_onto_it():
    """A flat grid whose vertex next to the border sits 0.1 from a border edge (a cap,
    radius-edge ratio 2.55, both its short edges ending on the border): collapsed onto a
    border vertex, which keeps its place, and no facet is left above 2."""
    from o3dface.filters.improve import collapse_needles
    from o3dface.filters.quality import radius_edge_ratios
    n = 6
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, 1:].ravel(), index[1:, :-1].ravel()
    triangles = np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    vertices[index[1, 2]] = [1.5, 0.1, 0.0]
    assert radius_edge_ratios(vertices, triangles).max() > 2.5
    out_v, out_t, count = collapse_needles(vertices, triangles, 2.0)
    assert count == 1 and radius_edge_ratios(out_v, out_t).max() <= 2.0
    border = np.sort(np.r_[index[0], index[-1], index[:, 0], index[:, -1]])
    assert np.allclose(out_v[border], vertices[border])
