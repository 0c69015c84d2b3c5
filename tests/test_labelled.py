"""calib/labelled.py: S1 from the calibrated cameras with the clicks' own threshold."""
import numpy as np
import pytest

from o3dface.calib.labelled import LabelledParams, triangulate_labelled
from o3dface.calib.observations import Observations
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.errors import InputError

N_LABELS = 9


def scene_with_clicks(click_noise_px: float, seed: int = 0):
    """The simulated head (exact cameras); its first N_LABELS tracks get `click_noise_px`
    of Gaussian noise (std per coordinate), the rest stay exact, as corners nearly are."""
    scene = make_scene(SceneParams(n_points=200), seed=seed)
    obs = scene.observations
    rng = np.random.default_rng(seed + 1)
    xy = obs.xy + np.where((obs.track < N_LABELS)[:, None], rng.normal(0, click_noise_px, obs.xy.shape), 0.0)
    return scene, Observations(obs.view, obs.track, xy)


@pytest.mark.parametrize("noise_px", [0.5, 2.0, 3.0])
def test_every_label_survives_click_noise_and_lands_near_its_point(noise_px):
    scene, obs = scene_with_clicks(noise_px)
    found = triangulate_labelled(scene.K, scene.R, scene.t, obs, N_LABELS, scene.image_size)
    assert np.isfinite(found.points).all()
    errors = np.linalg.norm(found.points - scene.points[:N_LABELS], axis=1)
    metres_per_px = 0.9 / scene.K[0, 0]  # at the head's distance
    assert np.median(errors) < 2.0 * noise_px * metres_per_px
    # the threshold follows the clicks' noise: the reprojection residuals are a bit below it
    assert 0.4 * noise_px < found.sigma_px < 1.2 * noise_px
    assert found.inliers[obs.track < N_LABELS].mean() > 0.9
    assert not found.inliers[obs.track >= N_LABELS].any()


def test_a_misclick_is_dropped_and_its_label_kept():
    scene, obs = scene_with_clicks(1.0)
    xy = obs.xy.copy()
    wrong = np.flatnonzero(obs.track == 4)[2]
    xy[wrong] += [22.0, -9.0]
    found = triangulate_labelled(scene.K, scene.R, scene.t, Observations(obs.view, obs.track, xy), N_LABELS,
                                 scene.image_size)
    assert not found.inliers[wrong]
    assert found.inliers[obs.track == 4].sum() == (obs.track == 4).sum() - 1
    assert np.linalg.norm(found.points[4] - scene.points[4]) < 3.0 * 0.9 / scene.K[0, 0]
    assert found.errors[4] < 2.5


def test_a_label_left_in_one_view_is_not_reconstructed():
    scene, obs = scene_with_clicks(0.5)
    keep = (obs.track != 2) | (obs.view == obs.view[obs.track == 2][0])
    found = triangulate_labelled(scene.K, scene.R, scene.t, obs.select(keep), N_LABELS, scene.image_size)
    assert np.isnan(found.points[2]).all() and np.isnan(found.errors[2])
    assert np.isfinite(np.delete(found.points, 2, axis=0)).all()


def test_parameters_validate_themselves():
    with pytest.raises(InputError, match="LabelledParams"):
        LabelledParams(outlier_sigmas=0.0)
