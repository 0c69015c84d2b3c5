"""Rendering with exact cameras: silhouettes and depth against projected geometry, and the
offscreen renderer against the ray caster."""
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import ConvexHull, Delaunay

from o3dface.io import read_image
from o3dface.render import (RenderParams, SnapshotParams, intrinsics, orbit_pose, raycast,
                            render_offscreen, snapshots)

SIZE = (160, 120)


def _sphere():
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0)
    return mesh.subdivide_loop(number_of_iterations=3)  # 642 vertices, convex


def _camera(yaw=20.0, pitch=10.0):
    K = intrinsics(SIZE)
    R, t = orbit_pose(np.array([0.1, -0.05, 0.0]), 5.0, yaw, pitch)
    return K, R, t


def _project(K, R, t, X):
    cam = X @ R.T + t
    pix = cam @ K.T
    return pix[:, :2] / pix[:, 2:3], cam[:, 2]


def _hull_boundary_error(mask, K, R, t, vertices):
    """Mean distance in pixels between the silhouette and the projected vertices' hull:
    area of their symmetric difference over the hull's perimeter."""
    pix, _ = _project(K, R, t, vertices)
    hull = ConvexHull(pix)
    h, w = mask.shape
    gx, gy = np.meshgrid(np.arange(w), np.arange(h))
    inside = Delaunay(pix[hull.vertices]).find_simplex(np.column_stack([gx.ravel(), gy.ravel()])) >= 0
    return np.count_nonzero(inside.reshape(h, w) != mask) / hull.area  # 2-D hull: .area is the perimeter


def test_raycast_silhouette_lies_on_the_projected_hull_within_half_a_pixel():
    mesh = _sphere()
    K, R, t = _camera()
    error = _hull_boundary_error(raycast(mesh, K, R, t, RenderParams(SIZE)).mask, K, R, t, np.asarray(mesh.vertices))
    assert error <= 0.5
    shifted = K.copy()
    shifted[0, 2] += 1.0  # a one-pixel principal point error must show
    assert _hull_boundary_error(raycast(mesh, shifted, R, t, RenderParams(SIZE)).mask, K, R, t,
                                np.asarray(mesh.vertices)) > error + 0.4


def test_raycast_depth_is_camera_z_at_projected_visible_vertices():
    mesh = _sphere()
    K, R, t = _camera()
    depth = raycast(mesh, K, R, t, RenderParams(SIZE)).depth
    V = np.asarray(mesh.vertices)
    pix, z = _project(K, R, t, V)
    centre = -R.T @ t
    normals = V / np.linalg.norm(V, axis=1, keepdims=True)  # a sphere about the origin
    facing = np.einsum("ij,ij->i", normals, centre - V) > 0.3 * np.linalg.norm(centre - V, axis=1)
    col, row = np.rint(pix[facing]).T.astype(int)
    slope_px = np.abs(depth[row, col] - z[facing])  # depth changes little within a pixel where facing
    assert facing.sum() > 50
    assert np.median(slope_px / z[facing]) < 2e-3
    assert np.isinf(depth[0, 0]) and np.isinf(depth[-1, -1])  # the background is inf


def _textured_quad():
    """A square in z = 0 with a 4x4 checker texture (Open3D UVs, origin top-left)."""
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]]))
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 1], [1, 0], [0, 0]], float)
    mesh.triangle_uvs = o3d.utility.Vector2dVector(uv)
    checker = (np.indices((64, 64)).sum(0) // 16 % 2).astype(np.uint8) * 200 + 30
    texture = np.dstack([checker, np.full_like(checker, 120), 255 - checker])
    mesh.textures = [o3d.geometry.Image(np.ascontiguousarray(texture))]
    mesh.triangle_material_ids = o3d.utility.IntVector([0, 0])
    return mesh, texture


def test_raycast_colour_is_the_texture_under_the_pixel():
    mesh, texture = _textured_quad()
    K = intrinsics(SIZE)
    R, t = orbit_pose(np.zeros(3), 6.0, 0.0)
    image = raycast(mesh, K, R, t, RenderParams(SIZE))
    # the image's top-left quarter of the quad is the texture's top-left corner (world +Y is up)
    pix, _ = _project(K, R, t, np.array([[-0.9, 0.9, 0.0], [0.9, -0.9, 0.0]]))
    (c0, r0), (c1, r1) = np.rint(pix).astype(int)
    assert np.allclose(image.color[r0, c0] * 255, texture[2, 2], atol=2)
    assert np.allclose(image.color[r1, c1] * 255, texture[-3, -3], atol=2)


def test_offscreen_renderer_agrees_with_raycast_on_silhouette_depth_and_colour():
    from o3dface.capture.synth import ict_subject
    mesh = ict_subject(0).mesh
    size = (96, 96)
    K = intrinsics(size)
    R, t = orbit_pose(np.array([0.0, 3.0, 0.0]), 70.0, 30.0, 5.0)
    ray = raycast(mesh, K, R, t, RenderParams(size))
    [off] = render_offscreen(mesh, K, [(R, t)], RenderParams(size, timeout_s=240.0))
    assert off.color.shape == (96, 96, 3)
    assert np.count_nonzero(off.mask != ray.mask) <= 0.01 * ray.mask.sum()
    both = off.mask & ray.mask
    assert np.median(np.abs(off.depth[both] - ray.depth[both])) < 1e-3
    assert np.mean(np.abs(off.color[both] - ray.color[both])) < 0.03


def test_snapshots_write_front_three_quarter_and_profile_pngs(tmp_path):
    mesh = _sphere()
    mesh.compute_vertex_normals()
    paths = snapshots(mesh, tmp_path, SnapshotParams(size=(64, 48), backend="raycast"))
    assert [p.name for p in paths] == ["front.png", "three_quarter.png", "profile.png"]
    for p in paths:
        image = read_image(p)
        assert image.shape == (48, 64, 3)
        assert (image.mean(axis=2) < 250).mean() > 0.1  # the head covers part of the frame


def test_intrinsics_are_a_50mm_lens_centred_on_the_image():
    K = intrinsics((640, 480))
    assert K[0, 0] == pytest.approx(50 / 43.27 * 800)
    assert (K[0, 2], K[1, 2]) == (319.5, 239.5)


def test_a_stalled_offscreen_render_times_out_and_snapshots_fall_back_to_ray_casting(tmp_path, capsys):
    from o3dface.render import RenderTimeout
    mesh = _sphere()
    K, R, t = _camera()
    with pytest.raises(RenderTimeout):
        render_offscreen(mesh, K, [(R, t)], RenderParams(SIZE, timeout_s=0.05))
    paths = snapshots(mesh, tmp_path, SnapshotParams(size=(32, 32), backend="auto", timeout_s=0.05))
    assert len(paths) == 3 and "ray casting instead" in capsys.readouterr().err
