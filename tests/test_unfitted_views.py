"""Views whose cameras the calibration does not determine (too few of their sightings
among its inliers) are left out and the others calibrated again, in `reconstruct` and
`o3dface calibrate`, instead of a camera being written that the points do not hold."""
from types import SimpleNamespace

import numpy as np
import pytest

from o3dface.calib.calibrate import CalibrationParams
from o3dface.calib.observations import Observations
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.calib.stage import (MIN_VIEW_INLIERS, calibrate_every_view, calibrate_tracks, describe_unfitted,
                                 unfitted_views, without_views)
from o3dface.errors import DegenerateInputError
from o3dface.features.points import Tracks
from o3dface.io import Features


def _tracks_and_calibration(kept_per_view):
    """Tracks of three views, 40 sightings each, and a calibration keeping the first
    `kept_per_view[v]` of view v's sightings."""
    view = np.repeat(np.arange(3), 40)
    observations = Observations.from_arrays(view, np.tile(np.arange(40), 3), np.zeros((120, 2)), source="test")
    tracks = SimpleNamespace(views=["a.png", "b.png", "c.png"], view=view, observations=lambda: observations)
    inliers = np.concatenate([np.arange(40) < k for k in kept_per_view])
    return tracks, SimpleNamespace(inliers=inliers)


def test_a_view_with_fewer_inlying_sightings_than_the_minimum_is_named_with_its_counts():
    tracks, calibration = _tracks_and_calibration([40, MIN_VIEW_INLIERS - 1, MIN_VIEW_INLIERS])
    unfitted = unfitted_views(calibration, tracks)
    assert list(unfitted) == ["b.png"]
    assert f"{MIN_VIEW_INLIERS - 1} of its 40 sightings" in unfitted["b.png"]
    assert unfitted_views(*reversed(_tracks_and_calibration([40, 40, 40]))) == {}


def test_leaving_views_out_drops_their_clicks_and_labels_seen_once_and_refuses_under_three_views():
    photos = {name: np.zeros((4, 4, 3), np.uint8) for name in ("a.png", "b.png", "c.png", "d.png")}
    xy = np.array([1.0, 2.0])
    clicks = Features((4, 4), {"nose_tip": {name: xy for name in photos}, "chin": {"a.png": xy, "d.png": xy}})
    unfitted = {"d.png": "1 of its 50 sightings fit the calibration"}
    kept, kept_clicks = without_views(photos, clicks, unfitted)
    assert sorted(kept) == ["a.png", "b.png", "c.png"] and sorted(kept_clicks.points) == ["nose_tip"]
    assert describe_unfitted(unfitted) == ["d.png left out: 1 of its 50 sightings fit the calibration, its camera "
                                           "not determined; the other views calibrated again"]
    with pytest.raises(DegenerateInputError, match="c.png, d.png.*2 view"):
        without_views(photos, clicks, {"c.png": "", "d.png": ""})


def test_a_view_the_projective_reconstruction_cannot_place_is_left_out_and_the_rest_calibrated():
    scene = make_scene(SceneParams(noise_px=0.2), seed=1)
    obs, size = scene.observations, SceneParams().image_size
    names = [f"v{i}.png" for i in range(len(scene.R))]
    in_last = np.flatnonzero(obs.view == len(names) - 1)
    kept = np.ones(len(obs.view), bool)
    kept[in_last[5:]] = False  # the last view keeps 5 sightings: too few to resect it

    def track(photos, clicks):
        index = [names.index(name) for name in photos]
        mine = kept & np.isin(obs.view, index)
        view = np.searchsorted(index, obs.view[mine])
        return Tracks(view, obs.track[mine], obs.xy[mine], [None] * obs.n_tracks, list(photos))

    def calibrate(photos, clicks, tracks):
        return calibrate_tracks(tracks, size, CalibrationParams())

    photos = {name: np.zeros((2, 2, 3), np.uint8) for name in names}
    clicks = Features(size, {"nose_tip": {name: np.zeros(2) for name in names}})
    said = []
    photos, _, tracks, calibration, left_out = calibrate_every_view(photos, clicks, track, calibrate, said.append)
    assert sorted(photos) == names[:-1] and tracks.views == names[:-1]
    assert left_out == [line.removeprefix("warning: ") for line in said]
    assert left_out[0].startswith(f"{names[-1]} left out: it shares fewer than 6 reconstructed points")
    assert abs(calibration.K[0, 0] / scene.K[0, 0] - 1) < 0.01
