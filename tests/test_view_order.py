"""The views' turning order comes from the S1 clicks, whatever the files are called."""
import numpy as np
import pytest

from o3dface.capture.synth import SAMPLE_DIR
from o3dface.features.view_order import turning_order, view_dissimilarity
from o3dface.io import Cameras, Features, View, read_landmarks
from o3dface.render import intrinsics, orbit_pose


def _turn_clicks(yaws, names, noise_px=0.5, seed=0) -> Features:
    """The sample's landmarks seen from a camera orbiting the head at `yaws` (degrees),
    view i named names[i], Gaussian click noise; an eye's outer corner is hidden in the
    views turned more than 25 degrees away from it."""
    read = read_landmarks(SAMPLE_DIR / "landmarks.json")
    landmarks, centre = read.points, np.mean(list(read.points.values()), axis=0)
    K = intrinsics((1024, 1024))
    distance = K[1, 1] * read.head_height / (0.6 * 1024)    # the head fills 60 % of the height
    cameras = Cameras((1024, 1024), K, {n: View(*orbit_pose(centre, distance, y)) for n, y in zip(names, yaws)})
    rng = np.random.default_rng(seed)
    points = {}
    for label, X in landmarks.items():
        points[label] = {}
        for name, yaw in zip(names, yaws):
            hidden = (label == "right_eye_outer" and yaw > 25) or (label == "left_eye_outer" and yaw < -25)
            if not hidden:
                points[label][name] = cameras.project(name, X[None])[0] + rng.normal(0, noise_px, 2)
    return Features((1024, 1024), points)


@pytest.mark.parametrize("seed", range(5))
def test_shuffled_file_names_get_the_turning_order_back(seed):
    yaws = np.linspace(-40, 40, 9)
    shuffled = np.random.default_rng(seed).permutation(9)
    names = [f"IMG_{1000 + k}.png" for k in shuffled]       # view at yaws[i] is called names[i]
    order = turning_order(_turn_clicks(yaws, names, seed=seed), sorted(names))
    assert order in (names, names[::-1])
    assert order[0] < order[-1]                              # run from the end whose name sorts first


def test_views_named_in_turning_order_keep_their_order():
    names = [f"view_{i:02d}.png" for i in range(9)]
    assert turning_order(_turn_clicks(np.linspace(-40, 40, 9), names), names) == names


def test_dissimilarity_grows_with_the_angle_between_views():
    names = [f"v{i}" for i in range(9)]
    D = view_dissimilarity(_turn_clicks(np.linspace(-40, 40, 9), names, noise_px=0.0), names)
    np.testing.assert_allclose(D, D.T)
    assert np.all(np.diff(D[0]) > 0) and np.all(np.diff(D[8][::-1]) > 0)


@pytest.mark.parametrize("seed", range(3))
def test_two_wrong_clicks_in_one_view_leave_the_order(seed):
    """Two clicks 20-30 px off in one view (the photo preset's click outliers) would make
    every pair with that view look far apart; the trimmed affine residual ignores them."""
    yaws = np.linspace(-40, 40, 9)
    rng = np.random.default_rng(seed)
    names = [f"IMG_{1000 + k}.png" for k in rng.permutation(9)]
    clicks = _turn_clicks(yaws, names, seed=seed)
    view = names[int(rng.integers(1, 8))]
    for label in ("nose_tip", "mouth_left"):
        angle = rng.uniform(0, 2 * np.pi)
        clicks.points[label][view] = clicks.points[label][view] + rng.uniform(20, 30) * np.array([np.cos(angle), np.sin(angle)])
    assert turning_order(clicks, sorted(names)) in (names, names[::-1])
