"""What photo-like captures add to the tracks and how the calibration copes: the still
room behind the head, the moving lips and jaw of a talking subject."""
from dataclasses import replace

import numpy as np
import pytest

from o3dface.calib.calibrate import calibrate
from o3dface.calib.observations import Observations
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.errors import InputError
from o3dface.features import Tracks
from o3dface.pipeline import calibration_warnings
from o3dface.tracking import static_tracks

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


def _talking_scene(seed: int = 0, jaw_mm: float = 4.0):
    """A turning head whose points below y = -0.03 m drop by a random 0..jaw_mm per view
    (a jaw opening and closing): (scene, lower (n_points,) bool, sightings)."""
    scene = make_scene(SceneParams(n_points=400, noise_px=0.3), seed=seed)
    obs = scene.observations
    lower = scene.points[:, 1] < -0.03
    drop = np.random.default_rng(seed).uniform(0, jaw_mm / 1000, len(scene.R))
    X = scene.points[obs.track] - np.outer(np.where(lower[obs.track], drop[obs.view], 0.0), [0, 1, 0])
    cam = np.einsum("kij,kj->ki", scene.R[obs.view], X) + scene.t[obs.view]
    xy = cam[:, :2] / cam[:, 2:] * scene.K[0, 0] + scene.K[:2, 2]
    rng = np.random.default_rng(seed + 1)
    return scene, lower, Observations.from_arrays(obs.view, obs.track, xy + rng.normal(0, 0.3, xy.shape))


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
    warnings = calibration_warnings(calibrate(sightings, scene.image_size, suspect=lower))
    assert len(warnings) == 1 and f"{lower.sum()} tracks" in warnings[0] and "--focal" in warnings[0]


def test_a_suspect_mask_of_the_wrong_length_is_an_input_error():
    scene = make_scene(SceneParams(n_points=100))
    with pytest.raises(InputError, match="suspect"):
        calibrate(scene.observations, scene.image_size, suspect=np.zeros(3, bool))
