"""Projective reconstruction (o3dface/calib/projective.py) on synthetic views of a
head-sized point cloud with known cameras."""
import numpy as np
import pytest

from o3dface.calib import Observations, calibrate
from o3dface.calib.observations import ImageFrame
from o3dface.calib.projective import (ProjectiveParams, fundamental_8point, fundamental_ransac,
                                      reconstruct_projective, reprojection_errors, triangulate)
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.errors import DegenerateInputError, InputError


def _normalised(scene):
    frame = ImageFrame.of(scene.image_size)
    return frame, scene.observations.with_xy(frame.normalise(scene.observations.xy))


def _true_cameras(scene, frame):
    """(n,3,4) ground-truth projection matrices in normalised image coordinates."""
    Kn = np.linalg.inv(frame.matrix) @ scene.K
    return np.einsum("ij,njk->nik", Kn, np.concatenate([scene.R, scene.t[:, :, None]], axis=2))


def _pair(obs, a, b):
    in_a, in_b = obs.view == a, obs.view == b
    _, ia, ib = np.intersect1d(obs.track[in_a], obs.track[in_b], return_indices=True)
    return obs.xy[in_a][ia], obs.xy[in_b][ib]


def _true_fundamental(P1, P2):
    centre = np.linalg.svd(P1)[2][-1]
    e2 = P2 @ centre
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    F = ex @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


@pytest.fixture(scope="module")
def clean():
    return make_scene(SceneParams(), seed=3)


def test_eight_point_fundamental_equals_true_one_on_noise_free_points(clean):
    frame, obs = _normalised(clean)
    F = fundamental_8point(*_pair(obs, 2, 5))
    F_true = _true_fundamental(*_true_cameras(clean, frame)[[2, 5]])
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 1e-8
    assert np.linalg.svd(F, compute_uv=False)[2] < 1e-12


def test_ransac_fundamental_flags_gross_outliers(clean):
    frame, obs = _normalised(clean)
    x1, x2 = _pair(obs, 3, 4)
    rng = np.random.default_rng(0)
    bad = rng.choice(len(x1), len(x1) // 5, replace=False)
    x2 = x2.copy()
    x2[bad] += rng.uniform(30, 60, size=(len(bad), 2)) / frame.scale * rng.choice([-1, 1], (len(bad), 2))
    F, inliers = fundamental_ransac(x1, x2, 2.0 / frame.scale)
    assert not inliers[bad].any()
    assert inliers.sum() >= len(x1) - len(bad) - 3
    F_true = _true_fundamental(*_true_cameras(clean, frame)[[3, 4]])
    assert min(np.linalg.norm(F - F_true), np.linalg.norm(F + F_true)) < 1e-6


def test_triangulation_of_all_tracks_at_once_recovers_the_points(clean):
    frame, obs = _normalised(clean)
    keep = np.random.default_rng(1).random(len(obs.view)) < 0.6
    X = triangulate(_true_cameras(clean, frame), obs.select(keep), obs.n_tracks)
    counts = np.bincount(obs.track[keep], minlength=obs.n_tracks)
    known = counts >= 2
    assert np.isnan(X[~known]).all() and known.sum() > 250
    points = X[known, :3] / X[known, 3:]
    assert np.abs(points - clean.points[known]).max() < 1e-9


def test_noise_free_reconstruction_reprojects_exactly_and_is_a_homography_of_the_truth(clean):
    frame, obs = _normalised(clean)
    rec = reconstruct_projective(obs, frame.scale)
    assert rec.rmse * frame.scale < 1e-6 and rec.inliers.all()
    reference = rec.P[rec.reference_pair[0]]
    np.testing.assert_allclose(reference / np.linalg.norm(reference) * np.sqrt(3), np.eye(3, 4), atol=1e-12)
    truth = np.hstack([clean.points, np.ones((len(clean.points), 1))])
    # X_proj ∝ T X_true for one 4x4 T: X_proj[3] (T_i · X) - X_proj[i] (T_3 · X) = 0
    A = np.concatenate([np.hstack([np.zeros((len(truth), 4 * i)), rec.X[:, 3:] * truth,
                                   np.zeros((len(truth), 4 * (2 - i))), -rec.X[:, i:i + 1] * truth])
                        for i in range(3)])
    singular = np.linalg.svd(A, compute_uv=False)
    assert singular[-1] < 1e-9 * singular[0] and singular[-2] > 1e-4 * singular[0]


def test_projective_bundle_brings_the_error_down_to_the_noise():
    scene = make_scene(SceneParams(noise_px=0.5), seed=4)
    frame, obs = _normalised(scene)
    before = reconstruct_projective(obs, frame.scale)
    after = reconstruct_projective(obs, frame.scale, ProjectiveParams(bundle_iterations=30))
    errors = reprojection_errors(after.P, after.X, obs) * frame.scale
    assert after.rmse < before.rmse
    assert 0.55 < after.rmse * frame.scale < 0.5 * np.sqrt(2)
    assert np.sqrt(np.mean(errors**2)) == pytest.approx(after.rmse * frame.scale)


def test_fewer_than_eight_common_points_raise():
    scene = make_scene(SceneParams(n_points=7), seed=0)
    with pytest.raises(DegenerateInputError, match="fewer than 8 points"):
        calibrate(scene.observations, scene.image_size)


def test_collinear_points_raise(clean):
    line = np.linspace(-0.05, 0.05, 40)[:, None] * np.array([1.0, 0.5, 0.2]) + [0, 0, 0.05]
    P = _true_cameras(clean, ImageFrame.of(clean.image_size))
    obs = _project(P, line, clean.image_size)
    with pytest.raises(DegenerateInputError, match="collinear"):
        calibrate(obs, clean.image_size)


def test_coplanar_points_raise(clean):
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(-0.08, 0.08, 200), rng.uniform(-0.1, 0.1, 200),
                             np.full(200, 0.05)])
    obs = _project(_true_cameras(clean, ImageFrame.of(clean.image_size)), plane, clean.image_size)
    with pytest.raises(DegenerateInputError, match="homography"):
        calibrate(obs, clean.image_size)


def test_identical_views_raise():
    scene = make_scene(SceneParams(yaw_deg=(0.0, 0.0, 0.0, 0.0)), seed=0)
    with pytest.raises(DegenerateInputError, match="rotation too small"):
        calibrate(scene.observations, scene.image_size)


def test_malformed_observations_raise_input_errors():
    with pytest.raises(InputError, match="xy"):
        Observations.from_arrays([0, 1], [0, 0], [[1.0, 2.0]])
    with pytest.raises(InputError, match="more than once"):
        Observations.from_arrays([0, 0], [3, 3], [[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(InputError, match="NaN"):
        Observations.from_arrays([0], [0], [[np.nan, 2.0]])


def _project(P, points, image_size):
    """Pixel sightings of (m,3) points in every view of normalised cameras P."""
    frame = ImageFrame.of(image_size)
    homog = np.hstack([points, np.ones((len(points), 1))])
    proj = np.einsum("nij,mj->nmi", P, homog)
    uv = frame.to_pixels(proj[..., :2] / proj[..., 2:])
    view, track = np.meshgrid(np.arange(len(P)), np.arange(len(points)), indexing="ij")
    return Observations.from_arrays(view.ravel(), track.ravel(), uv.reshape(-1, 2))
