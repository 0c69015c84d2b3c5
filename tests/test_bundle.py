"""Euclidean bundle adjustment (o3dface/calib/bundle.py) and the calibration front
door `calibrate` (projective -> self-calibration -> bundle) on known cameras."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from o3dface.calib import BundleParams, CalibrationParams, Observations, calibrate
from o3dface.calib.bundle import bundle_adjust
from o3dface.calib.observations import ImageFrame
from o3dface.calib.selfcalib import to_reference_frame
from o3dface.calib.simulate import SceneParams, make_scene, rotation_error_deg


def test_bundle_recovers_the_truth_from_a_perturbed_start():
    scene = make_scene(SceneParams(), seed=7)
    frame = ImageFrame.of(scene.image_size)
    obs = scene.observations.with_xy(frame.normalise(scene.observations.xy))
    R, t, points = to_reference_frame(scene.R, scene.t, scene.points, 4)
    rng = np.random.default_rng(0)
    K0 = np.linalg.inv(frame.matrix) @ scene.K
    K0[0, 0] = K0[1, 1] = K0[0, 0] * 1.05
    R0 = Rotation.from_rotvec(rng.normal(scale=np.radians(1.0), size=(len(R), 3))).as_matrix() @ R
    R0[4] = R[4]
    t0 = t + rng.normal(scale=0.01, size=t.shape) * (np.arange(len(t)) != 4)[:, None]
    result = bundle_adjust(K0, R0, t0, points + rng.normal(scale=0.01, size=points.shape),
                           obs, 4, frame.scale)
    assert result.K[0, 0] * frame.scale == pytest.approx(scene.K[0, 0], rel=1e-3)
    assert rotation_error_deg(result.R, scene.R) < 0.05
    assert result.rmse < 1e-4
    assert np.isnan(result.intrinsic_std_px[1:]).all()


def test_noise_free_calibration_recovers_focal_and_rotations():
    scene = make_scene(SceneParams(), seed=8)
    calib = calibrate(scene.observations, scene.image_size)
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=1e-3)
    np.testing.assert_allclose(calib.K[:2, 2], scene.K[:2, 2])
    assert rotation_error_deg(calib.R, scene.R) < 0.05
    assert calib.rmse < 1e-3 and calib.report.n_points == len(scene.points)


@pytest.mark.parametrize("seed", [0, 1])
def test_half_pixel_noise_gives_focal_within_two_percent(seed):
    scene = make_scene(SceneParams(noise_px=0.5), seed=seed)
    calib = calibrate(scene.observations, scene.image_size)
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.02)
    assert rotation_error_deg(calib.R, scene.R) < 0.5
    assert 0.5 < calib.rmse < 0.5 * np.sqrt(2)
    assert calib.report.intrinsic_std_px[0] < 0.02 * scene.K[0, 0]
    assert calib.report.max_rotation_deg == pytest.approx(80.0, abs=1.0)


def test_gross_outliers_are_dropped_and_the_focal_stays_right():
    scene = make_scene(SceneParams(noise_px=0.5), seed=2)
    rng = np.random.default_rng(3)
    obs = scene.observations
    bad = rng.choice(len(obs.view), len(obs.view) // 30, replace=False)
    xy = obs.xy.copy()
    xy[bad] += rng.uniform(15, 40, (len(bad), 2)) * rng.choice([-1, 1], (len(bad), 2))
    calib = calibrate(obs.with_xy(xy), scene.image_size)
    assert not calib.inliers[bad].any()
    assert calib.inliers.sum() >= len(obs.view) - len(bad) - 10
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.02)
    assert calib.rmse < 0.75


def test_sightings_a_few_pixels_off_are_dropped_by_the_outlier_rounds():
    """Errors of 4-5 px pass the projective stage's 5 px threshold; the bundle's rounds
    (8 sigma of 0.3 px noise) must drop nearly all of them (about one in ten, shared with
    a short track's other sightings, can hide), leaving the residual at the noise level."""
    scene = make_scene(SceneParams(noise_px=0.3), seed=4)
    rng = np.random.default_rng(5)
    obs = scene.observations
    bad = rng.choice(len(obs.view), len(obs.view) // 20, replace=False)
    xy = obs.xy.copy()
    xy[bad, 0] += rng.uniform(4.0, 5.0, len(bad))
    calib = calibrate(obs.with_xy(xy), scene.image_size)
    plain = calibrate(obs.with_xy(xy), scene.image_size, params=CalibrationParams(outlier_rounds=0, trim_fraction=1.0))
    assert calib.inliers[bad].mean() < 0.15 and plain.inliers[bad].mean() > 0.9
    assert calib.inliers.sum() >= 0.98 * (len(obs.view) - len(bad))
    assert calib.rmse < 1.1 * 0.3 * np.sqrt(2) < 1.5 * 0.3 * np.sqrt(2) < plain.rmse
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.02)


def test_tracks_beyond_max_tracks_are_triangulated_with_the_calibrated_cameras():
    scene = make_scene(SceneParams(), seed=9)
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(max_tracks=60))
    assert calib.report.n_points == len(scene.points) and calib.inliers.all()
    assert np.nanmax(calib.point_errors) < 1e-3
    C = -np.einsum("nji,nj->ni", calib.R, calib.t)
    C_true = -np.einsum("nji,nj->ni", scene.R, scene.t)
    scale = np.linalg.norm(np.diff(C_true, axis=0), axis=1).sum() / np.linalg.norm(np.diff(C, axis=0), axis=1).sum()
    # the distance of every point to the first camera, in the truth's units: exact for the core and the rest
    depth = np.linalg.norm(calib.points - C[0], axis=1) * scale
    np.testing.assert_allclose(depth, np.linalg.norm(scene.points - C_true[0], axis=1), rtol=1e-6)


def test_free_principal_point_is_reported_undetermined_vertically_under_yaw():
    scene = make_scene(SceneParams(n_points=150, noise_px=0.5), seed=1)
    params = CalibrationParams(bundle=BundleParams(free_principal_point=True))
    calib = calibrate(scene.observations, scene.image_size, params=params)
    f_std, x0_std, y0_std = calib.report.intrinsic_std_px
    assert y0_std > 10 * x0_std
    assert abs(calib.K[0, 2] - scene.K[0, 2]) < 4 * x0_std


def test_points_seen_once_are_left_unreconstructed():
    scene = make_scene(SceneParams(), seed=9)
    obs = scene.observations
    lone = Observations.from_arrays(np.append(obs.view, 0), np.append(obs.track, obs.n_tracks),
                                    np.vstack([obs.xy, [[500.0, 500.0]]]))
    calib = calibrate(lone, scene.image_size)
    assert np.isnan(calib.points[-1]).all() and np.isnan(calib.point_errors[-1])
    assert np.isfinite(calib.points[:-1]).all()
    assert calib.point_errors[:-1].max() < 1e-3


def test_a_point_no_sighting_reaches_is_left_out_not_a_crash():
    """After an outlier round a track can lose every sighting; the last one must not
    shrink the point blocks (they are indexed by track)."""
    scene = make_scene(SceneParams(noise_px=0.3), seed=7)
    frame = ImageFrame.of(scene.image_size)
    obs = scene.observations.with_xy(frame.normalise(scene.observations.xy))
    R, t, points = to_reference_frame(scene.R, scene.t, scene.points, 4)
    K = np.linalg.inv(frame.matrix) @ scene.K
    unseen = np.vstack([points, points.mean(axis=0)])
    result = bundle_adjust(K, R, t, unseen, obs, 4, frame.scale)
    assert np.isnan(result.points[-1]).all() and np.isfinite(result.points[:-1]).all()
    assert result.rmse < 0.5


def test_a_known_focal_length_is_held_and_named():
    scene = make_scene(SceneParams(noise_px=0.3), seed=3)
    given = 1.03 * scene.K[0, 0]
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(focal_px=given, focal_source="exif"))
    assert calib.K[0, 0] == pytest.approx(given, rel=1e-9)
    assert calib.report.focal_source == "exif" and np.isnan(calib.report.intrinsic_std_px[0])
    fov = 2 * np.degrees(np.arctan(scene.image_size[0] / 2 / scene.K[0, 0]))
    by_fov = calibrate(scene.observations, scene.image_size, params=CalibrationParams(fov_deg=fov))
    assert by_fov.K[0, 0] == pytest.approx(scene.K[0, 0], rel=1e-9)
    assert rotation_error_deg(by_fov.R, scene.R) < 0.2


def test_where_self_calibration_finds_no_camera_a_sweep_finds_the_focal():
    """A self-calibration that can find no camera (its smallest plausible focal length set
    above every real one): the sweep over fields of view, scored by the held bundle
    adjustment, lands within its 1° step of the true field of view; refused without it."""
    from o3dface.calib.selfcalib import SelfCalibParams
    from o3dface.errors import DegenerateInputError
    scene = make_scene(SceneParams(noise_px=0.3), seed=5)
    blind = SelfCalibParams(min_focal=1e3)
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(selfcalib=blind, focal_sweep=True))
    assert calib.report.focal_source == "sweep"
    true_fov = 2 * np.degrees(np.arctan(scene.image_size[0] / 2 / scene.K[0, 0]))
    found_fov = 2 * np.degrees(np.arctan(scene.image_size[0] / 2 / calib.K[0, 0]))
    assert abs(found_fov - true_fov) <= 0.5 + 1e-9
    assert rotation_error_deg(calib.R, scene.R) < 0.5
    with pytest.raises(DegenerateInputError, match="no real camera"):
        calibrate(scene.observations, scene.image_size,
                  params=CalibrationParams(selfcalib=blind, focal_sweep=False, sweep_start=False))


def test_where_self_calibration_finds_no_camera_the_sweep_starts_a_free_focal_adjustment():
    """By default (sweep_start) the sweep's best field of view only starts a bundle
    adjustment with the focal length free: views that pin the focal length down give it
    far inside the sweep's 1° step."""
    from o3dface.calib.selfcalib import SelfCalibParams
    scene = make_scene(SceneParams(noise_px=0.3), seed=5)
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(selfcalib=SelfCalibParams(min_focal=1e3)))
    assert calib.report.focal_source == "sweep"
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.003)
    assert np.isfinite(calib.report.intrinsic_std_px[0])


def test_the_schur_complement_by_groups_of_points_equals_the_dense_one():
    """The reduced camera system summed by groups of points (first and last view alike,
    zeros where a point skips a view) against U - W V⁻¹ Wᵀ built whole, on tracks with
    gaps."""
    from o3dface.calib import bundle
    scene = make_scene(SceneParams(noise_px=0.3), seed=7)
    frame = ImageFrame.of(scene.image_size)
    obs = scene.observations.with_xy(frame.normalise(scene.observations.xy))
    rng = np.random.default_rng(5)
    first_of_track = np.r_[True, np.diff(np.sort(obs.track)) != 0]
    keep = rng.random(len(obs.view)) > 0.25  # a quarter of the sightings gone: gaps in the tracks
    keep[np.argsort(obs.track, kind="stable")[np.flatnonzero(first_of_track)]] = True
    obs = obs.select(keep & (np.bincount(obs.track[keep], minlength=obs.n_tracks) >= 2)[obs.track])
    R, t, points = to_reference_frame(scene.R, scene.t, scene.points, 4)
    state = bundle._State(np.linalg.inv(frame.matrix) @ scene.K, R, t, points, np.array([-0.05, 0.01]))
    free = bundle._free_columns(len(R), 4, t, bundle._Intrinsics(False, 2), False)
    sightings = bundle._Sightings(obs, len(R), len(points))
    system = bundle._NormalEquations(state, obs, state.residuals(obs), free, sightings)
    gaps = [group for group in sightings.groups if len(group.offset) < len(group.points) * group.views]
    assert gaps, "some points must skip a view between their first and last"
    V_inv = bundle._block_inverse(system.V + 0.1 * system.V * np.eye(3))
    S, VB = system._schur(system.U, V_inv)
    W = np.zeros((free.n_total, 3 * len(points)))
    for i, (v, p) in enumerate(zip(obs.view, obs.track)):
        W[system.columns[v], 3 * p:3 * p + 3] += system.B[i].T
    dense_v_inv = np.zeros((3 * len(points),) * 2)
    for p in range(len(points)):
        dense_v_inv[3 * p:3 * p + 3, 3 * p:3 * p + 3] = V_inv[p]
    W = W[free.index]
    np.testing.assert_allclose(S, system.U - W @ dense_v_inv @ W.T, rtol=1e-9, atol=1e-9 * np.abs(S).max())
    np.testing.assert_allclose(VB, V_inv[obs.track] @ system.B)
