"""Property tests of the geometric kernels on random input (hypothesis)."""
import numpy as np
import open3d as o3d
from hypothesis import HealthCheck, given, settings, strategies as st

from o3dface.calib import calibrate
from o3dface.calib.observations import Observations
from o3dface.calib.projective import triangulate
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.filters.cavity import insert_points
from o3dface.filters.quality import measure, radius_edge_ratios

SLOW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
coordinates = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(coordinates, min_size=9, max_size=9), st.floats(0.1, 100), st.integers(0, 2 ** 31 - 1))
def test_radius_edge_ratio_is_at_least_its_equilateral_value_and_similarity_invariant(xyz, scale, seed):
    V = np.array(xyz).reshape(3, 3)
    area = np.linalg.norm(np.cross(V[1] - V[0], V[2] - V[0]))
    if area < 1e-3 * max(np.ptp(V, axis=0).max(), 1e-9) ** 2:
        return  # nearly degenerate: the ratio is unbounded, nothing to check
    ratio = radius_edge_ratios(V, np.array([[0, 1, 2]]))[0]
    assert ratio >= 1 / np.sqrt(3) - 1e-9
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    moved = scale * V @ Q.T + 5.0
    assert np.isclose(radius_edge_ratios(moved, np.array([[0, 1, 2]]))[0], ratio, rtol=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(2, 6))
def test_triangulation_recovers_points_seen_by_random_cameras(seed, n_views):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(20, 3))
    P = []
    for _ in range(n_views):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = Q * np.sign(np.linalg.det(Q))
        t = np.array([0.0, 0.0, 10.0]) - R @ rng.normal(scale=0.3, size=3)
        P.append(np.diag([2.0, 2.0, 1.0]) @ np.hstack([R, t[:, None]]))
    P = np.array(P)
    homogeneous = np.hstack([X, np.ones((20, 1))])
    x = np.einsum("vij,nj->vni", P, homogeneous)
    view, track = np.meshgrid(np.arange(n_views), np.arange(20), indexing="ij")
    xy = (x[..., :2] / x[..., 2:]).reshape(-1, 2)
    obs = Observations.from_arrays(view.ravel(), track.ravel(), xy)
    Xh = triangulate(P, obs, 20)
    Xe = Xh[:, :3] / Xh[:, 3:]
    np.testing.assert_allclose(Xe, X, atol=1e-6)


@SLOW
@given(st.integers(0, 2 ** 31 - 1), st.integers(5, 80))
def test_cavity_insertion_keeps_a_sphere_manifold_and_oriented(seed, n):
    sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, 16)
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    points = directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(0.99, 1.01, (n, 1))
    mesh, report = insert_points(sphere, points)
    quality = measure(mesh)
    assert quality.edge_manifold and quality.vertex_manifold and quality.oriented
    assert quality.self_intersecting_pairs == 0
    rejected = report.rejected_far + report.rejected_curvature + report.rejected_visibility + report.rejected_fixed
    assert report.moved + report.inserted + rejected == report.n_points == n


@SLOW
@given(st.integers(0, 2 ** 31 - 1), st.floats(900, 3000), st.floats(25, 45), st.integers(5, 11))
def test_self_calibration_recovers_random_noise_free_cameras(seed, focal, yaw, views):
    scene = make_scene(SceneParams(focal_px=focal, yaw_deg=tuple(np.linspace(-yaw, yaw, views))), seed=seed)
    result = calibrate(scene.observations, scene.image_size)
    assert abs(result.K[0, 0] / focal - 1) < 1e-3
