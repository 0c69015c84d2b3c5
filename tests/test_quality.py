"""Mesh quality measures (filters/quality.py) on meshes with known answers."""
import numpy as np
import open3d as o3d

from o3dface.filters.quality import make_mesh, measure, radius_edge_ratios, is_oriented


def test_equilateral_triangle_has_ratio_one_over_sqrt3_and_60_degrees():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    q = measure(make_mesh(v, np.array([[0, 1, 2]])))
    assert np.isclose(q.max_radius_edge_ratio, 1 / np.sqrt(3))
    assert np.isclose(q.min_angle_deg, 60.0)


def test_ratio_equals_one_over_twice_sine_of_smallest_angle():
    theta = np.radians(10.0)
    v = np.array([[0, 0, 0], [1, 0, 0], [np.cos(theta), np.sin(theta), 0]]) * 3.0
    ratio = radius_edge_ratios(v, np.array([[0, 1, 2]]))[0]
    assert np.isclose(ratio, 1 / (2 * np.sin(theta)))


def test_box_is_manifold_oriented_and_flipping_one_face_breaks_orientation():
    box = o3d.geometry.TriangleMesh.create_box()
    q = measure(box)
    assert q.edge_manifold and q.oriented and q.self_intersecting_pairs == 0
    tris = np.asarray(box.triangles).copy()
    tris[0] = tris[0, ::-1]
    assert not is_oriented(tris)


def test_self_intersection_and_non_manifold_edge_are_detected():
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, -1], [0.5, 0.5, 1], [1.5, 1.5, 0.2],
                  [1, 0, 1]], float)
    crossing = measure(make_mesh(v, np.array([[0, 1, 2], [3, 4, 5]])))
    assert crossing.self_intersecting_pairs >= 1
    fin = measure(make_mesh(v, np.array([[0, 1, 2], [1, 0, 6], [0, 1, 4]])))
    assert not fin.edge_manifold
