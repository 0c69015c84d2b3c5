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


def _long_border_edges_under_a_denser_interior(height=0.2, spacing=0.5, long=4.0):
    """A flat Delaunay triangulation (z = 0) whose bottom border has edges `long`, with a
    vertex `height` above the middle of each, under rows `spacing` apart: each of those
    vertices is the obtuse corner (163 deg at 0.2) of a cap whose long edge is the border,
    and its fan is too fine for a collapse onto a border vertex (as on the neck of a
    reconstructed head, where the generic mesh is coarse and the points inserted dense)."""
    from scipy.spatial import Delaunay
    rows = [(x, y) for y in spacing * np.arange(1, 5) for x in np.arange(0.0, 2 * long + 1e-9, spacing)]
    low = [(0, 0), (long, 0), (2 * long, 0), (long / 2, height), (1.5 * long, height)]
    xy = np.array(low + rows, dtype=float)
    return np.column_stack([xy, np.zeros(len(xy))]), Delaunay(xy).simplices.astype(np.int64)


def _border_vertices(triangles):
    """Indices of the vertices on an edge that only one triangle uses."""
    from o3dface.filters.quality import edge_faces
    edges, _, counts = edge_faces(triangles)
    return np.unique(edges[counts == 1])


def test_a_cap_on_a_long_border_edge_goes_by_splitting_the_edge_at_its_midpoint():
    """With the rounds the deformation uses (3), the caps on the border go: their border
    edges are split at the midpoint, no input vertex on the border moves and every new
    vertex lies on the border, so the outline is the same."""
    from o3dface.filters.improve import ImproveParams
    vertices, triangles = _long_border_edges_under_a_denser_interior()
    assert measure(make_mesh(vertices, triangles)).max_radius_edge_ratio > 2.0
    result, report = improve_mesh(make_mesh(vertices, triangles), params=ImproveParams(rounds=3))
    q = report.quality_after
    assert q.max_radius_edge_ratio <= 2.0 and q.fraction_above_sqrt2 <= 0.05
    assert q.edge_manifold and q.vertex_manifold and q.oriented
    assert report.splits >= 2
    out_v, out_t = mesh_arrays(result)
    border_in = _border_vertices(triangles)
    kept = report.vertex_map[border_in]
    assert np.all(kept >= 0) and np.allclose(out_v[kept], vertices[border_in])
    border_out = _border_vertices(out_t)
    x, y = out_v[border_out, 0], out_v[border_out, 1]
    top, right = vertices[:, 1].max(), vertices[:, 0].max()
    on_outline = np.isclose(y, 0) | np.isclose(y, top) | np.isclose(x, 0) | np.isclose(x, right)
    assert np.all(on_outline) and np.allclose(out_v[:, 2], 0)


def test_the_border_split_halves_only_encroached_edges_of_skinny_facets():
    """split_encroached_borders splits each border edge whose skinny facet has an obtuse
    corner opposite it, at the midpoint, keeps the orientation and moves no vertex."""
    from o3dface.filters.improve import split_encroached_borders
    from o3dface.filters.quality import is_oriented, triangle_normals
    vertices, triangles = _long_border_edges_under_a_denser_interior()
    out_v, out_t, count = split_encroached_borders(vertices, triangles, 2.0)
    assert count == 2 and len(out_v) == len(vertices) + 2 and len(out_t) == len(triangles) + 2
    assert np.allclose(out_v[:len(vertices)], vertices)
    assert np.allclose(np.sort(out_v[len(vertices):, 0]), [2.0, 6.0]) and np.allclose(out_v[len(vertices):, 1:], 0)
    assert is_oriented(out_t) and np.all(triangle_normals(out_v, out_t)[:, 2] > 0)
    _, _, none = split_encroached_borders(vertices, triangles, 20.0)
    assert none == 0


def _two_caps_on_a_long_edge(corner, far_corner):
    """Two facets on the edge (-1, 0, 0)-(1, 0, 0), with their obtuse corners at `corner`
    (in the plane z = 0) and `far_corner` (on the other side)."""
    vertices = np.array([(-1, 0, 0), (1, 0, 0), corner, far_corner], dtype=float)
    return vertices, np.array([[0, 1, 2], [1, 0, 3]])


def test_two_caps_folded_along_their_long_edge_are_flipped():
    """The caps meet at 45 deg, but the quad is flat (0.1 out of its plane over a length of
    2, the two facets of the flip meet at 5 deg): the flip replaces them by two facets far
    less skinny, facing the same way."""
    from o3dface.filters.improve import flip_to_delaunay
    from o3dface.filters.quality import radius_edge_ratios, triangle_normals
    vertices, triangles = _two_caps_on_a_long_edge((0, 0.1, 0), (0, -0.1, 0.1))
    before = triangle_normals(vertices, triangles)
    assert np.degrees(np.arccos(before[0] @ before[1])) > 25.0
    flipped, count = flip_to_delaunay(vertices, triangles, 25.0)
    assert count == 1 and {2, 3} <= set(flipped[0]) & set(flipped[1])
    assert radius_edge_ratios(vertices, flipped).max() < radius_edge_ratios(vertices, triangles).min()
    assert np.all(triangle_normals(vertices, flipped) @ before.sum(axis=0) > 0)


def test_a_quad_bent_along_both_diagonals_is_not_flipped():
    """Two caps (151 and 131 deg) whose corners sit apart along the edge and 0.3 out of
    plane: both they and the two facets of the flip meet at more than 25 deg (56 and
    31), so the flip would change the shape."""
    from o3dface.filters.improve import flip_to_delaunay
    vertices, triangles = _two_caps_on_a_long_edge((-0.5, 0.2, 0), (0.5, -0.2, 0.3))
    flipped, count = flip_to_delaunay(vertices, triangles, 25.0)
    assert count == 0 and np.array_equal(flipped, triangles)


def test_the_cleanup_smooths_the_corners_of_the_facets_the_rounds_leave_skinny():
    """A strongly jittered sphere after one round keeps a cap and a needle that no flip or
    collapse removes (ratios 4.1 and 3.3); the cleanup sweeps move their corners alone
    until none is left, and the surface stays on the sphere."""
    from o3dface.filters.improve import ImproveParams
    mesh = _jittered_sphere(seed=2, jitter=0.08)
    result, report = improve_mesh(mesh, params=ImproveParams(rounds=1))
    q = report.quality_after
    assert q.max_radius_edge_ratio <= 2.0 and q.fraction_above_sqrt2 <= 0.05
    assert q.edge_manifold and q.vertex_manifold and q.oriented
    assert np.abs(np.linalg.norm(np.asarray(result.vertices), axis=1) - 1).max() < 0.03


def test_a_needle_on_a_short_border_edge_collapses_along_the_border():
    """A needle whose short edge runs along the border between two vertices on one line
    (as border splits leave them) has both ends held; the one on its neighbours' line goes
    onto the other, and the border keeps its shape."""
    from o3dface.filters.improve import collapse_needles
    from o3dface.filters.quality import radius_edge_ratios
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1.05, 0, 0], [2, 0, 0], [0, 1, 0], [2, 1, 0]], float)
    triangles = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 5], [2, 5, 4]])
    assert radius_edge_ratios(vertices, triangles)[1] > 10
    moved, kept, count = collapse_needles(vertices, triangles, 2.0)
    assert count == 1 and len(kept) == 3
    assert radius_edge_ratios(moved, kept).max() < 2.0
    used = np.unique(kept)
    assert len(used) == 5 and np.allclose(moved[used][:, 1][moved[used][:, 1] < 0.5], 0.0)
    assert np.allclose(moved[used], vertices[used])  # nothing moved: the border kept its line


@pytest.mark.parametrize("seed", [0, 1])
def test_a_photo_like_capture_s_head_keeps_the_quality_bound(tmp_path, seed):
    """End to end on captures whose improvement once left a skinny facet by the border
    (ict:1, photo preset). Seed 1: radius-edge 4.15 when border splits came before the
    collapses, whose midpoint then made the needle's collapse flat. Seed 0: 2.62, a cap
    whose obtuse corner is a border vertex 0.10 x its chord off the border's line and
    whose long edge is folded 121 deg, kept until the cleanup let such a vertex go."""
    from o3dface.capture.conditions import conditions_from
    from o3dface.capture.synth import SynthParams, load_subject, make_dataset
    from o3dface.pipeline import reconstruct
    make_dataset(load_subject("ict:1"), tmp_path / "ds", SynthParams(
        views=9, yaw_deg=40, noise_px=0.5, size=(1024, 1024), seed=seed, capture=conditions_from("photo")))
    result = reconstruct(tmp_path / "ds" / "images", tmp_path / "ds" / "features.json", progress=lambda m: None)
    quality = measure(result.mesh)
    assert quality.edge_manifold and quality.max_radius_edge_ratio <= 2.0
