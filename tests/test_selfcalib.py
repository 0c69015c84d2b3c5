"""Self-calibration with the absolute dual quadric (o3dface/calib/selfcalib.py) and
the degeneracy of rotation about one axis (Section 2 of the paper)."""
import numpy as np
import pytest

from o3dface.calib import BundleParams, CalibrationParams, ProjectiveParams, calibrate
from o3dface.calib.observations import ImageFrame
from o3dface.calib.projective import reconstruct_projective
from o3dface.calib.selfcalib import (constraint_matrix, euclidean_frame,
                                     linear_dual_quadric_candidates, metric_upgrade,
                                     self_calibrate)
from o3dface.calib.simulate import SceneParams, make_scene, rotation_error_deg
from o3dface.errors import DegenerateInputError

UPPER = np.triu_indices(4)


@pytest.fixture(scope="module")
def yaw_only():
    """Noise-free head turning about the vertical axis (the camera's y axis), ±40°."""
    scene = make_scene(SceneParams(), seed=5)
    frame = ImageFrame.of(scene.image_size)
    obs = scene.observations.with_xy(frame.normalise(scene.observations.xy))
    rec = reconstruct_projective(obs, frame.scale)
    P = rec.P / np.linalg.norm(rec.P, axis=(1, 2), keepdims=True)
    return scene, frame, obs, rec, P, _to_projective(rec.X, scene.points)


def _to_projective(X_proj, points):
    """4x4 T with X_proj ∝ T X_true (the ground-truth projective distortion)."""
    truth = np.hstack([points, np.ones((len(points), 1))])
    A = np.concatenate([np.hstack([np.zeros((len(truth), 4 * i)), X_proj[:, 3:] * truth,
                                   np.zeros((len(truth), 4 * (2 - i))), -X_proj[:, i:i + 1] * truth])
                        for i in range(3)])
    return np.linalg.svd(A)[2][-1].reshape(4, 4)


def _near_zero(A, tolerance=1e-9):
    s = np.linalg.svd(A, compute_uv=False)
    return int(np.sum(s < tolerance * s[0]))


def test_zero_skew_alone_leaves_one_more_free_direction_than_with_unit_aspect(yaw_only):
    _, _, _, _, P, _ = yaw_only
    skew_only = constraint_matrix(P, unit_aspect=False)
    with_aspect = constraint_matrix(P, unit_aspect=True)
    s_skew = np.linalg.svd(skew_only, compute_uv=False)
    s_both = np.linalg.svd(with_aspect, compute_uv=False)
    assert _near_zero(skew_only) == _near_zero(with_aspect) + 1
    first_nonzero = _near_zero(with_aspect)
    assert s_skew[-first_nonzero - 1] < 1e-9 * s_skew[0]
    assert s_both[-first_nonzero - 1] > 1e-3 * s_both[0]


def test_the_free_direction_is_the_rotation_axis_and_moves_only_the_22_entry(yaw_only):
    _, _, _, _, P, T = yaw_only
    Q_true = T @ np.diag([1.0, 1.0, 1.0, 0.0]) @ T.T
    axis = T @ np.array([0.0, 1.0, 0.0, 0.0])
    N = np.outer(axis, axis)
    skew_only = constraint_matrix(P, unit_aspect=False)
    with_aspect = constraint_matrix(P, unit_aspect=True)
    scale = np.linalg.norm(skew_only) * np.linalg.norm(N[UPPER])
    assert np.linalg.norm(skew_only @ Q_true[UPPER]) < 1e-10 * scale
    assert np.linalg.norm(skew_only @ N[UPPER]) < 1e-10 * scale
    assert np.linalg.norm(with_aspect @ N[UPPER]) > 1e-3 * scale
    image = np.einsum("nij,jk,nlk->nil", P, N, P)
    image /= image[:, 1:2, 1:2]
    np.testing.assert_allclose(image, np.broadcast_to(np.diag([0.0, 1.0, 0.0]), image.shape), atol=1e-8)
    for mu in (0.3, 1.0):
        family = Q_true + mu * np.linalg.norm(Q_true) / np.linalg.norm(N) * N
        assert abs(np.linalg.det(family)) < 1e-10 * np.linalg.norm(family) ** 4
        omega = np.einsum("nij,jk,nlk->nil", P, family, P)
        assert np.all(omega[:, 1, 1] / omega[:, 0, 0] > 1.01)


def test_zero_skew_and_unit_aspect_give_the_true_quadric_and_focal(yaw_only):
    scene, frame, obs, rec, P, T = yaw_only
    Q_true = T @ np.diag([1.0, 1.0, 1.0, 0.0]) @ T.T
    Q_true /= np.linalg.norm(Q_true)
    candidates = linear_dual_quadric_candidates(constraint_matrix(P))
    assert min(np.linalg.norm(Q - Q_true) for Q in candidates) < 1e-6
    metric = self_calibrate(rec.P, rec.X, obs, rec.reference_pair[0])
    assert metric.K[0, 0] * frame.scale == pytest.approx(scene.K[0, 0], rel=1e-3)
    assert rotation_error_deg(metric.R, scene.R) < 0.05
    assert min(np.linalg.norm(metric.Q - Q_true), np.linalg.norm(metric.Q + Q_true)) < 1e-6


def test_metric_upgrade_factorises_the_dual_quadric():
    H = np.random.default_rng(0).normal(size=(4, 4))
    Q = H @ np.diag([1.0, 1.0, 1.0, 0.0]) @ H.T
    H2 = metric_upgrade(Q)
    np.testing.assert_allclose(H2 @ np.diag([1.0, 1.0, 1.0, 0.0]) @ H2.T, Q, atol=1e-10)
    assert abs(np.linalg.det(H2)) > 1e-6


def test_cheirality_puts_points_in_front_whichever_sign_the_upgrade_has(yaw_only):
    _, _, obs, rec, P, _ = yaw_only
    metric = self_calibrate(rec.P, rec.X, obs, rec.reference_pair[0])
    reflected = metric.H @ np.diag([-1.0, -1.0, -1.0, 1.0])
    R1, _, _, front1 = euclidean_frame(P, rec.X, metric.H, obs)
    R2, _, _, front2 = euclidean_frame(P, rec.X, reflected, obs)
    assert front1 == front2 == 1.0
    np.testing.assert_allclose(np.linalg.det(R2), 1.0)
    assert rotation_error_deg(R1, R2) < 1e-4


def test_two_views_raise():
    scene = make_scene(SceneParams(yaw_deg=(-20.0, 20.0)), seed=0)
    with pytest.raises(DegenerateInputError, match="at least 3"):
        calibrate(scene.observations, scene.image_size)


def test_rotation_of_two_degrees_raises():
    scene = make_scene(SceneParams(yaw_deg=tuple(np.linspace(-1.0, 1.0, 9).tolist())), seed=0)
    with pytest.raises(DegenerateInputError, match="span only 2.0°"):
        calibrate(scene.observations, scene.image_size)


@pytest.mark.parametrize("seed", [0, 1])
def test_small_rotation_with_noise_raises_instead_of_a_wrong_camera(seed):
    scene = make_scene(SceneParams(n_points=60, noise_px=0.5,
                                   yaw_deg=tuple(np.linspace(-3.0, 3.0, 9).tolist())), seed=seed)
    quick = CalibrationParams(projective=ProjectiveParams(bundle_iterations=10),
                              bundle=BundleParams(max_evaluations=10))
    with pytest.raises(DegenerateInputError, match="rotation"):
        calibrate(scene.observations, scene.image_size, params=quick)
