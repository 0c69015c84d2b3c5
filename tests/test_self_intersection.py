"""The split self-intersection count (filters/quality.py) equals Open3D's all-pairs test."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.filters.quality import self_intersecting_pairs


def _open3d_count(vertices, triangles):
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                     o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    return len(np.asarray(mesh.get_self_intersecting_triangles()))


@pytest.mark.parametrize("noise", [0.0, 0.02, 0.08])
def test_split_count_equals_all_pairs_count_on_a_crumpled_sphere(noise):
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 24)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    v = v + np.random.default_rng(0).normal(0, noise, v.shape)
    expected = _open3d_count(v, t)
    assert (expected > 0) == (noise > 0)
    for leaf in (16, 64, 4096):
        assert self_intersecting_pairs(v, t, leaf) == expected


def test_split_count_equals_all_pairs_count_on_two_crossing_spheres():
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 16)
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    vertices, triangles = np.vstack([v, v + [0.8, 0.1, 0.0]]), np.vstack([t, t + len(v)])
    expected = _open3d_count(vertices, triangles)
    assert expected > 10
    assert self_intersecting_pairs(vertices, triangles, 32) == expected
