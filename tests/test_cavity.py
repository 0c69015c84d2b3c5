"""Fine deformation (filters/cavity.py): moves, insertions and the modified cavity."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import InputError
from o3dface.filters.cavity import CavityParams, _first_independent, insert_points
from o3dface.filters.quality import mesh_arrays, triangle_normals
from o3dface.filters.springs import SpringParams
from o3dface.head import load_generic
from o3dface.raycasting import float_tensor, raycasting_scene


def _sphere(subdivisions=2):
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(subdivisions)
    v = np.asarray(mesh.vertices)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return mesh


def _on_sphere(n, seed, noise=0.0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p * (1 + rng.normal(0, noise, (n, 1)))


def _facets_against(mesh, normal):
    """Number of facets around the newest vertex whose normal opposes `normal`."""
    v, t = mesh_arrays(mesh)
    fan = t[(t == len(v) - 1).any(axis=1)]
    return int(np.count_nonzero(triangle_normals(v, fan) @ normal < 0))


def test_random_insertions_keep_sphere_manifold_oriented_and_unfolded():
    mesh = _sphere()
    result, report = insert_points(mesh, _on_sphere(300, 0), params=CavityParams())
    q = report.quality_after
    assert q.edge_manifold and q.vertex_manifold and q.oriented
    assert q.self_intersecting_pairs == 0
    assert report.inserted > 100
    assert len(result.vertices) == len(mesh.vertices) + report.inserted
    v, t = mesh_arrays(result)
    outward = np.einsum("ij,ij->i", triangle_normals(v, t), v[t].mean(axis=1))
    assert np.all(outward > 0)


def test_counts_add_up_and_far_points_are_rejected():
    points = np.vstack([_on_sphere(200, 1), _on_sphere(50, 2) * 1.5])
    _, report = insert_points(_sphere(), points, params=CavityParams())
    rejected = report.rejected_far + report.rejected_curvature + report.rejected_visibility
    assert report.moved + report.inserted + rejected == report.n_points == 250
    assert report.rejected_far == 50
    assert report.face_splits <= report.inserted


def test_points_near_vertices_move_them_without_new_vertices():
    mesh = _sphere()
    v = np.asarray(mesh.vertices)
    targets = v[[0, 5, 9]] * 1.01
    result, report = insert_points(mesh, targets, params=CavityParams())
    assert report.moved == 3 and report.inserted == 0
    assert len(result.vertices) == len(v)
    assert np.allclose(np.asarray(result.vertices)[[0, 5, 9]], targets)


def test_input_mesh_is_not_modified():
    mesh = _sphere()
    before = np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()
    insert_points(mesh, _on_sphere(100, 3))
    assert np.array_equal(np.asarray(mesh.vertices), before[0])
    assert np.array_equal(np.asarray(mesh.triangles), before[1])


@pytest.mark.parametrize("frac,height", [(0.1, 0.05), (0.05, 0.02), (0.2, 0.0)])
def test_modified_cavity_avoids_the_fold_the_plain_cavity_makes_at_a_spike(frac, height):
    """A sphere with one vertex pulled out into a sharp spike; t lies beside the tip on
    one side. Every facet around the tip has a diametral ball holding t's mapping, so the
    plain cavity spans the tip and joins t to vertices it sees only through the spike:
    new facets fold over, facing away from the side t was inserted on."""
    mesh = _sphere()
    v = np.asarray(mesh.vertices)
    v[0] *= 1.8
    vertices, triangles = mesh_arrays(mesh)
    face = int(np.flatnonzero((triangles == 0).any(axis=1))[0])
    normal = triangle_normals(vertices, triangles)[face]
    point = vertices[0] + frac * (vertices[triangles[face]].mean(axis=0) - vertices[0])
    point = point + height * normal
    params = dict(max_distance=5.0, max_radius_edge_ratio=1e9, move_radius=0.01)
    plain, plain_report = insert_points(mesh, point[None], params=CavityParams(modified=False, **params))
    modified, modified_report = insert_points(mesh, point[None], params=CavityParams(**params))
    assert plain_report.inserted == modified_report.inserted == 1
    assert modified_report.mean_cavity_size < plain_report.mean_cavity_size
    assert _facets_against(plain, normal) >= 1
    assert _facets_against(modified, normal) == 0


def _depth_of_new_facets(original, result):
    """How far inside the closed `original` each facet of `result` around a new vertex has
    its centroid (mesh units; negative outside)."""
    v0, t0 = mesh_arrays(original)
    v, t = mesh_arrays(result)
    centroids = v[t[(t >= len(v0)).any(axis=1)]].mean(axis=1)
    return -raycasting_scene(v0, t0).compute_signed_distance(float_tensor(centroids)).numpy()


def test_modified_cavity_avoids_the_dent_the_plain_cavity_cuts_into_a_ridge():
    """A unit box cut in squares of side s, each halved along a diagonal; t lies 0.02 s
    above the top face, 0.4 s in from a ridge, midway along a ridge segment. The diametral
    ball of a side facet with a leg on that segment (centre at its hypotenuse's midpoint,
    radius s / sqrt(2)) holds t's mapping, so the plain cavity spans the ridge and joins t
    to a side vertex s below it: the new facets cut a chamfer through the box. The
    modified cavity sees that vertex edge-on from t and keeps the ridge."""
    box = o3d.geometry.TriangleMesh.create_box().subdivide_midpoint(2)
    s, height = 0.25, 0.02 * 0.25
    middle = (np.arange(4) + 0.5) * s
    near, far = np.full(4, 0.4 * s), np.full(4, 1 - 0.4 * s)
    points = np.vstack([np.stack([x, y, np.full(4, 1 + height)], axis=1)
                        for x, y in ((middle, near), (middle, far), (near, middle), (far, middle))])
    params = dict(max_distance=5.0, max_radius_edge_ratio=1e9, move_radius=0.01)
    plain, plain_report = insert_points(box, points, params=CavityParams(modified=False, **params))
    modified, modified_report = insert_points(box, points, params=CavityParams(**params))
    assert plain_report.inserted == modified_report.inserted == 16
    plain_depth, modified_depth = _depth_of_new_facets(box, plain), _depth_of_new_facets(box, modified)
    assert np.count_nonzero(plain_depth > 0.1 * s) >= 16
    assert plain_depth.max() > 5 * height
    assert modified_depth.max() <= 0


def test_bad_points_raise_input_error():
    with pytest.raises(InputError):
        insert_points(_sphere(), np.zeros((4, 2)))


def _near_surface(mesh, n, seed, noise):
    """n points on `mesh`, area-weighted, plus isotropic normal noise (sd `noise`)."""
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    rng = np.random.default_rng(seed)
    area = np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
    f = rng.choice(len(t), n, p=area / area.sum())
    w = rng.dirichlet(np.ones(3), n)
    return np.einsum("nk,nkd->nd", w, v[t[f]]) + rng.normal(0, noise, (n, 3))


# Computed with the earlier implementation that inserted the points one by one in input
# order: (moved, inserted, face_splits, rejected_far, rejected_curvature,
# rejected_visibility, rejected_fixed), vertex count, triangle count.
_REFERENCE = {
    "dense_default": ((263, 662, 17, 0, 74, 1, 0), 2064, 4040),
    "dense_fine": ((995, 0, 0, 0, 0, 0, 5), 1402, 2716),
    "sphere_plain": ((106, 194, 0, 0, 0, 0, 0), 356, 708),
    "sphere_modified": ((104, 182, 19, 0, 14, 0, 0), 344, 684),
}


def _reference_case(name):
    if name.startswith("sphere"):
        mesh = _sphere()
        return mesh, _near_surface(mesh, 300, 2, 0.01), CavityParams(modified=name.endswith("modified")), ()
    head = load_generic("dense")
    fixed = sorted(head.labels.values())
    if name == "dense_default":
        return head.mesh, _near_surface(head.mesh, 1000, 0, 0.05), CavityParams(), fixed
    params = CavityParams(move_radius=1.0, max_distance=2.0, springs=SpringParams(rings=10))
    return head.mesh, _near_surface(head.mesh, 1000, 1, 0.05), params, fixed


@pytest.mark.parametrize("name", sorted(_REFERENCE))
def test_counts_stay_within_two_percent_of_the_one_by_one_insertion(name):
    """The rounds of independent insertions change the order in which the points meet
    each other, not what the algorithm does with each."""
    mesh, points, params, fixed = _reference_case(name)
    result, r = insert_points(mesh, points, params=params, fixed=fixed)
    counts, n_vertices, n_triangles = _REFERENCE[name]
    slack = max(2, 0.02 * len(points))
    got = (r.moved, r.inserted, r.face_splits, r.rejected_far, r.rejected_curvature,
           r.rejected_visibility, r.rejected_fixed)
    assert np.all(np.abs(np.subtract(got, counts)) <= slack), (got, counts)
    assert abs(len(result.vertices) - n_vertices) <= slack
    assert abs(len(result.triangles) - n_triangles) <= 2 * slack
    assert r.quality_after.edge_manifold and r.quality_after.oriented


def test_a_point_waits_only_for_an_earlier_point_of_the_round_that_resolves():
    """Point 0 writes facet 5; point 1 reads 5 and writes 6; point 2 reads 6; point 3 reads
    facet 5 and 7, which nobody writes. Inserted one by one in this order: 1 must wait for
    0, so 2 sees 6 unchanged and resolves; 3 waits for 0."""
    reader, read = np.array([0, 1, 1, 2, 3, 3]), np.array([5, 5, 6, 6, 5, 7])
    writer, written = np.array([0, 1]), np.array([5, 6])
    resolved = _first_independent(reader, read, writer, written, 4)
    assert resolved.tolist() == [True, False, True, False]
