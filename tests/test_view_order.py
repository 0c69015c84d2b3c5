"""The views' turning order comes from the S1 clicks and the images, whatever the files
are called."""
import json
from itertools import permutations

import cv2
import numpy as np
import pytest

from o3dface.capture.synth import SAMPLE_DIR, SynthParams, load_subject, make_dataset
from o3dface.features.view_order import EXACT_VIEWS, shortest_chain, turning_order, view_dissimilarity
from o3dface.io import Cameras, Features, View, read_features, read_image, read_landmarks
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


@pytest.fixture(scope="module")
def looked_down_on(tmp_path_factory):
    """ict:104 turning ±40° under a camera 20° above its eyes, 9 views of 512²: the far
    eye's corners and the mouth's far corner hidden in the outer views, which leaves the
    clicks' affine residuals alone ambiguous about where the outer views on one side go."""
    out = tmp_path_factory.mktemp("order") / "ict104"
    make_dataset(load_subject("ict:104"), out, SynthParams(views=9, yaw_deg=40, pitch_deg=20, noise_px=0.5,
                                                           size=(512, 512), seed=0))
    record = json.loads((out / "synth.json").read_text())
    names = sorted(record["views"], key=lambda n: record["views"][n]["turn_index"])
    grey = {n: cv2.cvtColor(read_image(out / "images" / n), cv2.COLOR_RGB2GRAY) for n in names}
    return read_features(out / "features.json"), names, grey


def test_the_images_matches_put_the_views_in_turning_order(looked_down_on):
    features, names, grey = looked_down_on
    shuffled = [names[i] for i in np.random.default_rng(0).permutation(len(names))]
    clicks_only = turning_order(features, shuffled)
    assert clicks_only not in (names, names[::-1])          # (the order the clicks alone give)
    assert turning_order(features, shuffled, grey) in (names, names[::-1])


@pytest.mark.parametrize("seed", range(3))
def test_the_shortest_chain_is_exact_for_few_views(seed):
    D = np.random.default_rng(seed).uniform(0.1, 1.0, (7, 7))
    D = (D + D.T) / 2
    np.fill_diagonal(D, 0.0)
    best = min(sum(D[p[k], p[k + 1]] for k in range(6)) for p in permutations(range(7)))
    path = shortest_chain(D)
    assert sorted(path.tolist()) == list(range(7))
    assert D[path[:-1], path[1:]].sum() == pytest.approx(best)


def test_a_view_left_at_the_end_of_a_long_chain_is_moved_inside():
    """Beyond EXACT_VIEWS: a view whose neighbours the greedy chain passed goes back
    between them (a segment move; reversing segments alone cannot put it there)."""
    n = EXACT_VIEWS + 8
    yaw = np.linspace(-40.0, 40.0, n)
    D = np.abs(yaw[:, None] - yaw[None, :])
    D[10, [9, 11]] = D[[9, 11], 10] = 9.0     # view 10 looks less like 9 and 11 than they do each other
    path = shortest_chain(D)
    assert path.tolist() in (list(range(n)), list(range(n))[::-1])


def test_a_view_whose_clicks_lie_on_one_point_is_ordered_by_the_clicks_alone(looked_down_on):
    features, names, grey = looked_down_on
    points = {label: dict(per_view) for label, per_view in features.points.items()}
    for label in points:
        if names[0] in points[label]:
            points[label][names[0]] = np.array([100.0, 100.0])     # a wrong click file: no face to crop
    order = turning_order(Features(features.size, points), names, grey)
    assert sorted(order) == sorted(names)
