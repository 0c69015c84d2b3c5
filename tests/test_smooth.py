"""Smooth large-scale fit (filters/smooth.py): the surface between sparse points follows
them, fixed vertices stay, outliers are set aside, and no round folds the mesh."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import InputError
from o3dface.filters.quality import measure
from o3dface.filters.smooth import SmoothFitParams, _crossings, _untangled, smooth_fit


def _sphere():
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_loop(3)
    v = np.asarray(mesh.vertices)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return mesh


def _cap_points(n, radius, rng, z_min=0.3):
    """(n, 3) points on the sphere of `radius` with z > z_min (a cap, as a face is)."""
    p = rng.normal(size=(4 * n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return radius * p[p[:, 2] > z_min][:n]


def _cap_error(mesh, radius, z_min=0.4):
    """RMS of |x| - radius over the vertices of the cap (z > z_min)."""
    v = np.asarray(mesh.vertices)
    cap = v[:, 2] > z_min * np.linalg.norm(v, axis=1)
    return float(np.sqrt(np.mean((np.linalg.norm(v[cap], axis=1) - radius) ** 2)))


def test_surface_between_sparse_points_follows_them_and_the_far_side_stays():
    """40 points on a cap 6% outside the unit sphere: the whole cap moves out (its vertices
    outnumber the points 10 to 1), the far side does not."""
    mesh, rng = _sphere(), np.random.default_rng(0)
    points = _cap_points(40, 1.06, rng)
    result, report = smooth_fit(mesh, points, params=SmoothFitParams(fade=1.0))
    assert _cap_error(mesh, 1.06) == pytest.approx(0.06, rel=1e-3)
    assert _cap_error(result, 1.06) < 0.15 * 0.06
    v0, v1 = np.asarray(mesh.vertices), np.asarray(result.vertices)
    far = v0[:, 2] < -0.5
    assert np.abs(np.linalg.norm(v1[far], axis=1) - 1.0).max() < 0.01
    assert report.rms_distance_after < 0.2 * report.rms_distance_before
    assert report.n_outliers == 0 and report.inliers.all()


def test_fixed_vertices_stay_and_input_is_untouched():
    mesh, rng = _sphere(), np.random.default_rng(1)
    before = np.asarray(mesh.vertices).copy()
    fixed = np.flatnonzero(before[:, 2] > 0.9)
    result, _ = smooth_fit(mesh, _cap_points(60, 1.05, rng), fixed=fixed)
    after = np.asarray(result.vertices)
    assert np.array_equal(after[fixed], before[fixed])
    assert np.array_equal(np.asarray(mesh.vertices), before)
    assert np.abs(after - before).max() > 0.03


def test_outliers_are_set_aside_and_do_not_pull_the_surface():
    """100 points 0.5% noisy on the 1.05 sphere, 6 of them 0.3 off: those 6 are reported
    (with at most 3 good points), and the surface fits the others as well as without them."""
    mesh, rng = _sphere(), np.random.default_rng(2)
    points = _cap_points(100, 1.05, rng) + rng.normal(0, 0.005, (100, 3))
    bad = rng.choice(100, 6, replace=False)
    points[bad] *= 1.3
    result, report = smooth_fit(mesh, points)
    flagged = set(np.flatnonzero(~report.inliers).tolist())
    assert set(bad.tolist()) <= flagged and len(flagged) <= len(bad) + 3
    clean, _ = smooth_fit(mesh, np.delete(points, bad, axis=0))
    assert _cap_error(result, 1.05) < 1.2 * _cap_error(clean, 1.05) + 1e-3


def test_a_round_that_folds_the_mesh_is_resolved_by_holding_the_crossing_facets_back():
    """A step that pushes one vertex through the opposite side of a thin box would make
    facets cross; the untangled step holds that region back, the rest keeps its move."""
    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.05).subdivide_midpoint(3)
    box.remove_duplicated_vertices()
    rest = np.asarray(box.vertices).copy()
    triangles = np.asarray(box.triangles).astype(np.int64)
    top = np.flatnonzero((rest[:, 2] > 0.04) & (np.abs(rest[:, :2] - 0.5).max(axis=1) < 0.2))
    push = np.zeros_like(rest)
    push[:, 0] = 0.01
    push[top[0], 2] = -0.2

    def step(movable):
        return rest + push * movable[:, None]

    assert len(_crossings(step(np.ones(len(rest), bool)), triangles)) > 0
    moved = _untangled(step, np.ones(len(rest), bool), triangles, 0, attempts=4)
    assert moved is not None and len(_crossings(moved, triangles)) == 0
    assert np.mean(np.isclose(moved[:, 0] - rest[:, 0], 0.01)) > 0.8


def test_fitted_mesh_keeps_its_quality():
    mesh, rng = _sphere(), np.random.default_rng(3)
    result, report = smooth_fit(mesh, _cap_points(80, 1.04, rng) + rng.normal(0, 0.003, (80, 3)))
    quality = measure(result)
    assert quality.edge_manifold and quality.oriented and quality.self_intersecting_pairs == 0
    assert quality.max_radius_edge_ratio < 1.2 * report.quality_before.max_radius_edge_ratio


@pytest.mark.parametrize("points", [np.zeros((5, 2)), np.full((3, 3), np.nan)])
def test_bad_points_raise_input_error(points):
    with pytest.raises(InputError):
        smooth_fit(_sphere(), points)


def test_bad_parameters_raise_input_error():
    with pytest.raises(InputError):
        SmoothFitParams(data_weight=0.0)
