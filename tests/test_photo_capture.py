"""What photo-like captures add to the tracks and how the calibration copes: the still
room behind the head, the moving lips and jaw of a talking subject."""

from dataclasses import replace

import numpy as np
import pytest

from o3dface.calib.calibrate import calibrate
from o3dface.calib.observations import Observations
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.calib.stage import calibration_warnings
from o3dface.errors import InputError
from o3dface.features.points import Tracks
from o3dface.features.tracking import static_tracks

EYES_AND_MOUTH = {"right_eye_inner": (-20.0, 0.0), "left_eye_inner": (20.0, 0.0),
                  "mouth_right": (-30.0, 100.0), "mouth_left": (30.0, 100.0)}


def _clicks_moving(shift_per_view: float, n_views: int = 4) -> list[dict]:
    return [{label: np.array([x + shift_per_view * v, y + 200.0]) for label, (x, y) in EYES_AND_MOUTH.items()}
            for v in range(n_views)]


def test_a_track_that_stays_put_while_the_face_turns_is_the_background():
    positions = np.full((3, 4, 2), np.nan)
    positions[0] = [[500.0, 500.0]] * 4                              # the room: still
    positions[1] = [[300.0 + 30 * v, 250.0] for v in range(4)]       # the face: moves with the clicks
    positions[2, 1:3] = [[700.2, 40.0], [700.6, 40.3]]               # still, in two views only
    assert static_tracks(positions, _clicks_moving(30.0), 2.0).tolist() == [True, False, True]


def test_still_tracks_are_kept_when_the_face_hardly_moved_either():
    positions = np.full((1, 4, 2), 500.0)
    assert not static_tracks(positions, _clicks_moving(5.0), 2.0).any()  # views a step apart


def test_tracks_below_the_midpoint_from_eyes_to_mouth_are_the_expression_tracks():
    labels = list(EYES_AND_MOUTH) + [None, None, None]
    view, track, xy = [], [], []
    for v in range(2):
        for i, (x, y) in enumerate(EYES_AND_MOUTH.values()):
            view.append(v), track.append(i), xy.append((x + 10 * v, y))
        for i, y in ((4, -40.0), (5, 30.0), (6, 80.0)):              # forehead, nose, lip
            view.append(v), track.append(i), xy.append((10 * v, y))
    tracks = Tracks(np.array(view), np.array(track), np.array(xy, float), labels, ["a", "b"])
    below = tracks.expression_tracks()
    obs = tracks.observations()
    assert below.shape == (obs.n_tracks,)
    assert below.tolist() == [False] * 4 + [False, False, True]     # S1 first, then the lip only


def _talking_scene(seed: int = 0, jaw_mm: float = 4.0, views: int = 9, n_points: int = 400, below_m: float = -0.03):
    """A turning head (`views` over ±40°) whose points below y = `below_m` drop by a random
    0..jaw_mm per view (a jaw opening and closing): (scene, lower (n_points,) bool, sightings)."""
    scene = make_scene(SceneParams(n_points=n_points, yaw_deg=tuple(np.linspace(-40.0, 40.0, views).tolist())),
                       seed=seed)
    obs = scene.observations
    lower = scene.points[:, 1] < below_m
    drop = np.random.default_rng(seed).uniform(0, jaw_mm / 1000, len(scene.R))
    X = scene.points[obs.track] - np.outer(np.where(lower[obs.track], drop[obs.view], 0.0), [0, 1, 0])
    return scene, lower, _sightings(scene, X, np.random.default_rng(seed + 1))


def _sightings(scene, X, rng):
    """The scene's sightings of the points X (one per sighting, (k, 3)) as they moved,
    with 0.3 px of noise from `rng`."""
    obs = scene.observations
    cam = np.einsum("kij,kj->ki", scene.R[obs.view], X) + scene.t[obs.view]
    xy = cam[:, :2] / cam[:, 2:] * scene.K[0, 0] + scene.K[:2, 2]
    return Observations.from_arrays(obs.view, obs.track, xy + rng.normal(0, 0.3, xy.shape))


def test_a_moving_jaw_kept_out_of_the_adjustment_leaves_the_focal_length_right():
    scene, lower, sightings = _talking_scene()
    held = calibrate(sightings, scene.image_size, suspect=lower)
    assert held.report.n_held_out == lower.sum()
    assert abs(held.K[0, 0] / scene.K[0, 0] - 1) < 0.01
    assert np.isfinite(held.points[lower]).all(axis=1).mean() > 0.9  # still triangulated
    every = calibrate(sightings, scene.image_size)
    assert abs(every.K[0, 0] / scene.K[0, 0] - 1) > 2 * abs(held.K[0, 0] / scene.K[0, 0] - 1)


def test_suspect_tracks_that_turn_out_rigid_rejoin_the_adjustment():
    scene, lower, sightings = _talking_scene(jaw_mm=0.0)
    result = calibrate(sightings, scene.image_size, suspect=lower)
    assert result.report.n_held_out == 0
    assert abs(result.K[0, 0] / scene.K[0, 0] - 1) < 0.005
    assert calibration_warnings(result) == []


def test_a_moving_jaw_is_named_in_a_warning_with_the_remedy():
    scene, lower, sightings = _talking_scene()
    calibration = calibrate(sightings, scene.image_size, suspect=lower)
    warnings = calibration_warnings(calibration)
    assert len(warnings) == 1 and f"{lower.sum()} tracks" in warnings[0] and "--focal" in warnings[0]
    swept = replace(calibration, report=replace(calibration.report, focal_source="sweep"))
    assert "tens of per cent" in calibration_warnings(swept)[0] and "--focal" in calibration_warnings(swept)[0]
    given = replace(calibration, report=replace(calibration.report, focal_source="user"))
    assert "--focal" not in calibration_warnings(given)[0]


def test_a_suspect_mask_of_the_wrong_length_is_an_input_error():
    scene = make_scene(SceneParams(n_points=100))
    with pytest.raises(InputError, match="suspect"):
        calibrate(scene.observations, scene.image_size, suspect=np.zeros(3, bool))


def _nodding_scene(seed: int, nod_deg: float = 3.0):
    """A turning head whose lowest 30 % of points also nod by a random pitch within
    ±nod_deg about their centre in each view (a part that moves on its own, not named
    suspect): (scene, sightings)."""
    from scipy.spatial.transform import Rotation
    scene = make_scene(SceneParams(n_points=1500), seed=seed)
    obs, rng = scene.observations, np.random.default_rng(seed)
    loose = scene.points[:, 1] < np.quantile(scene.points[:, 1], 0.3)
    centre = scene.points[loose].mean(axis=0)
    nod = Rotation.from_euler("x", np.radians(nod_deg) * rng.uniform(-1, 1, (len(scene.R), 1))).as_matrix()
    X = scene.points[obs.track]
    X = np.where(loose[obs.track, None], centre + np.einsum("kij,kj->ki", nod[obs.view], X - centre), X)
    return scene, _sightings(scene, X, rng)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_cameras_fitted_to_the_best_half_of_the_tracks_resist_a_part_that_moves(seed):
    from o3dface.calib.calibrate import CalibrationParams
    scene, sightings = _nodding_scene(seed)
    every = calibrate(sightings, scene.image_size, params=CalibrationParams(trim_fraction=1.0))
    trimmed = calibrate(sightings, scene.image_size)
    error = lambda c: abs(c.K[0, 0] / scene.K[0, 0] - 1)
    assert error(trimmed) < 0.5 * error(every) and error(trimmed) < 0.015  # 1.28 / 0.94 / 4.94 -> 0.30 / 0.19 / 0.95 %
    assert every.report.n_trimmed == 0 and trimmed.report.n_trimmed == 750
    assert np.isfinite(trimmed.points).all(axis=1).mean() > 0.95  # every track keeps its point
    assert trimmed.rmse > np.median(trimmed.point_errors)  # the RMSE is over every sighting, not the best half


def _jaw_scene(seed: int, views: int):
    """A turning head (`views` over ±40°) whose points below y = -0.06 m drop by a random
    0..10 mm per view, named suspect with the rigid band above them down from y = -0.03:
    (scene, suspect, jaw, sightings)."""
    scene, jaw, sightings = _talking_scene(seed, jaw_mm=10.0, views=views, n_points=1500, below_m=-0.06)
    return scene, scene.points[:, 1] < -0.03, jaw, sightings


def _rigid_points_error_mm(scene, calibration, rigid) -> float:
    """RMS distance (mm) of the `rigid` points from the truth after the similarity that
    maps the calibrated camera centres onto the true ones (how the end-to-end check aligns)."""
    from o3dface.transforms import fit_similarity
    centres = lambda R, t: -np.einsum("vji,vj->vi", R, t)
    X = fit_similarity(centres(calibration.R, calibration.t), centres(scene.R, scene.t)).apply(calibration.points)
    ok = rigid & np.isfinite(X[:, 0])
    return float(np.sqrt(np.mean(np.sum((X[ok] - scene.points[ok]) ** 2, axis=1)))) * 1000


@pytest.mark.parametrize("seed", [1, 2])
def test_with_many_views_the_rigid_part_of_the_suspect_tracks_rejoins_the_trimmed_fit(seed):
    from o3dface.calib.calibrate import CalibrationParams
    scene, suspect, jaw, sightings = _jaw_scene(seed, views=25)
    rejoined = calibrate(sightings, scene.image_size, suspect=suspect)
    left_out = calibrate(sightings, scene.image_size, params=CalibrationParams(rejoin_min_views=100), suspect=suspect)
    assert left_out.report.n_held_out == suspect.sum()
    assert jaw.sum() * 0.9 < rejoined.report.n_held_out < suspect.sum()  # the moving jaw stays out, most of the band joins
    error = lambda c: _rigid_points_error_mm(scene, c, ~jaw)
    assert error(rejoined) < 0.8 * error(left_out)  # 0.78 -> 0.50, 0.61 -> 0.21 mm


def test_with_nine_views_the_suspect_tracks_stay_out():
    scene, suspect, jaw, sightings = _jaw_scene(0, views=9)
    assert calibrate(sightings, scene.image_size, suspect=suspect).report.n_held_out == suspect.sum()


def test_with_pure_noise_every_track_stays_in_the_fit():
    scene = make_scene(SceneParams(n_points=1500, noise_px=0.3))
    result = calibrate(scene.observations, scene.image_size)
    assert result.report.n_trimmed == 0 and abs(result.K[0, 0] / scene.K[0, 0] - 1) < 0.005


def test_a_photo_like_capture_is_calibrated_closer_with_the_best_half_of_its_tracks(tmp_path):
    """A light fixed in the room, clutter, sensor noise and JPEG (9 views of the sample,
    1024^2): the tracks that follow shading rather than skin pull the focal length (1.28 %
    off with every track, 0.64 % with the best half)."""
    from o3dface.calib.calibrate import CalibrationParams
    from o3dface.capture.conditions import CaptureConditions
    from o3dface.capture.synth import SynthParams, load_subject, make_dataset
    from o3dface.features.points import build_tracks
    from o3dface.io import read_cameras, read_features
    from o3dface.calib.stage import calibrate_tracks
    from o3dface.io import load_images
    capture = CaptureConditions(lighting=True, background="clutter", sensor_noise=2.0, jpeg_quality=90)
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=9, yaw_deg=40, noise_px=0.5,
                                                               size=(1024, 1024), capture=capture))
    photos = load_images(tmp_path / "images")
    tracks = build_tracks(photos, read_features(tmp_path / "features.json", image_size=(1024, 1024), views=list(photos)))
    truth = read_cameras(tmp_path / "cameras.json").K[0, 0]
    error = lambda trim: abs(calibrate_tracks(tracks, (1024, 1024), CalibrationParams(trim_fraction=trim)).K[0, 0]
                             / truth - 1)
    every, trimmed = error(1.0), error(0.5)
    assert trimmed < 0.01 and trimmed < 0.75 * every
