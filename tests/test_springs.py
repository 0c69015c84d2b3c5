"""Coarse deformation (filters/springs.py): handles exact, rigid motions kept, no flips."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import InputError
from o3dface.filters.quality import mesh_arrays, triangle_normals
from o3dface.filters.springs import move_locally, spring_deform


def _ellipsoid():
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(3)
    v = np.asarray(mesh.vertices)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v *= [1.0, 1.3, 0.8]
    return mesh


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


HANDLES = np.array([3, 40, 77, 150, 222, 301, 404, 500, 610])


def test_handles_land_exactly_and_input_is_untouched():
    mesh = _ellipsoid()
    v = np.asarray(mesh.vertices).copy()
    targets = v[HANDLES] + np.random.default_rng(0).normal(0, 0.03, (len(HANDLES), 3))
    result, report = spring_deform(mesh, HANDLES, targets)
    assert np.allclose(np.asarray(result.vertices)[HANDLES], targets, atol=1e-12)
    assert report.max_handle_error < 1e-12
    assert np.array_equal(np.asarray(mesh.vertices), v)


def test_rigid_motion_of_handles_moves_whole_mesh_rigidly():
    mesh = _ellipsoid()
    v = np.asarray(mesh.vertices)
    rotation, shift = _rotation([1, 2, -0.5], 0.7), np.array([0.3, -2.0, 5.0])
    result, report = spring_deform(mesh, HANDLES, v[HANDLES] @ rotation.T + shift)
    assert np.allclose(np.asarray(result.vertices), v @ rotation.T + shift, atol=1e-9)
    assert report.spring_energy < 1e-16


def test_curvature_change_shrinks_with_handle_displacement_and_nothing_flips():
    mesh = _ellipsoid()
    v, t = mesh_arrays(mesh)
    direction = np.random.default_rng(1).normal(size=(len(HANDLES), 3))
    changes = []
    for size in (0.004, 0.04):
        result, report = spring_deform(mesh, HANDLES, v[HANDLES] + size * direction)
        changes.append(report.max_curvature_change_deg)
        v1, _ = mesh_arrays(result)
        assert np.all(np.einsum("ij,ij->i", triangle_normals(v, t), triangle_normals(v1, t)) > 0)
        assert report.quality_after.self_intersecting_pairs == 0
    assert changes[0] < 5.0
    assert changes[1] > 5 * changes[0]


def test_free_vertices_follow_the_springs_between_pulled_and_anchored_handles():
    """Top vertices pulled up, bottom ones held: the band between stretches, its
    displacement falling from the top to the bottom."""
    mesh = _ellipsoid()
    v, _ = mesh_arrays(mesh)
    top, bottom = np.flatnonzero(v[:, 1] > 1.2), np.flatnonzero(v[:, 1] < -1.2)
    handles = np.r_[top, bottom]
    targets = np.r_[v[top] + [0, 0.2, 0], v[bottom]]
    result, _ = spring_deform(mesh, handles, targets)
    moved = np.asarray(result.vertices)[:, 1] - v[:, 1]
    upper = (v[:, 1] > 0.6) & (v[:, 1] <= 1.2)
    lower = (v[:, 1] < -0.6) & (v[:, 1] >= -1.2)
    assert 0.02 < moved[upper].mean() < 0.2
    assert moved[upper].mean() > 1.5 * moved[lower].mean() > 0


def test_local_move_changes_only_the_neighbourhood():
    mesh = _ellipsoid()
    v, t = mesh_arrays(mesh)
    moved = move_locally(v, t, np.array([10]), v[[10]] * 1.05)
    assert np.allclose(moved[10], v[10] * 1.05)
    changed = np.linalg.norm(moved - v, axis=1) > 1e-12
    assert 1 < changed.sum() < 40


def test_bad_handles_raise_input_error():
    with pytest.raises(InputError):
        spring_deform(_ellipsoid(), [1, 1], np.zeros((2, 3)))
    with pytest.raises(InputError):
        spring_deform(_ellipsoid(), [1, 2], np.zeros((3, 3)))
