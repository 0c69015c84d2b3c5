"""Degenerate acquisitions get a clear error, not a wrong camera."""
import numpy as np
import pytest

from o3dface.calib import calibrate
from o3dface.calib.observations import Observations
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.cli import main
from o3dface.errors import DegenerateInputError


@pytest.fixture(scope="module")
def sample():
    return load_subject("sample")


@pytest.mark.parametrize("views, yaw, problem", [
    (1, 0.0, "at least 3 views"),
    (4, 0.0, ""),      # all views identical
    (3, 1.0, ""),      # 3 views within 2 degrees
])
def test_degenerate_motion_is_refused_on_one_line(capsys, tmp_path, sample, views, yaw, problem):
    make_dataset(sample, tmp_path / "ds", SynthParams(views=views, yaw_deg=yaw, size=(384, 384)))
    assert main(["calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "out" / "cameras.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("o3dface: error: ") and "\n" not in err and problem in err
    assert not (tmp_path / "out").exists()


def test_collinear_points_are_refused():
    rng = np.random.default_rng(0)
    line = np.outer(np.linspace(-1, 1, 30), [0.3, 1.0, 0.2]) + [0.0, 0.0, 5.0]
    views, tracks, xy = [], [], []
    for v, yaw in enumerate(np.radians([-20, -10, 0, 10, 20])):
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        cam = (line - [0, 0, 5]) @ R.T + [0, 0, 5]
        pix = 800 * cam[:, :2] / cam[:, 2:] + 320 + rng.normal(0, 0.1, (30, 2))
        views += [v] * 30
        tracks += list(range(30))
        xy.append(pix)
    obs = Observations.from_arrays(views, tracks, np.vstack(xy))
    with pytest.raises(DegenerateInputError):
        calibrate(obs, (640, 640))


def test_seven_small_views_over_thirty_degrees_calibrate(capsys, tmp_path, sample):
    """7 views of 512² over ±30°: once refused (the bundle adjustment slid 47 % along the
    focal-depth valley); tracked on contrast-normalised images and adjusted over every
    track, the focal length is now found within 3 %."""
    from o3dface.io import read_cameras
    make_dataset(sample, tmp_path / "ds", SynthParams(views=7, yaw_deg=30, noise_px=0.5, size=(512, 512), seed=1))
    assert main(["calibrate", str(tmp_path / "ds"), "--out", str(tmp_path / "out" / "cameras.json")]) == 0
    cameras, truth = (read_cameras(p / "cameras.json") for p in (tmp_path / "out", tmp_path / "ds"))
    assert cameras.K[0, 0] == pytest.approx(truth.K[0, 0], rel=0.03)
    assert cameras.extra["focal_source"] == "self-calibration"


def test_a_focal_length_the_bundle_adjustment_moves_is_refused_or_swept():
    """The self-calibration and the bundle adjustment must agree on the focal length; when
    they do not (here: a tolerance no adjustment meets), the calibration is refused, or,
    with the sweep, the focal length comes from the fields of view the views fit best."""
    from o3dface.calib import CalibrationParams, calibrate
    from o3dface.calib.simulate import SceneParams, make_scene
    from o3dface.errors import DegenerateInputError
    scene = make_scene(SceneParams(noise_px=0.3), seed=2)
    strict = CalibrationParams(max_focal_move=1e-9, focal_sweep=False)
    with pytest.raises(DegenerateInputError, match="moved the focal length"):
        calibrate(scene.observations, scene.image_size, params=strict)
    swept = calibrate(scene.observations, scene.image_size, params=CalibrationParams(max_focal_move=1e-9, focal_sweep=True))
    assert swept.report.focal_source == "sweep"
    assert swept.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.03)


def test_a_view_that_few_points_reach_is_calibrated_or_refused_not_a_linalg_traceback():
    """A view seeing 7 of the 300 points once left its bundle adjustment singular
    (numpy.linalg.LinAlgError escaped calibrate); with the resection refined on the
    reprojection error it is calibrated, and with 5 points it is refused."""
    from o3dface.calib.simulate import SceneParams, make_scene, rotation_error_deg
    scene = make_scene(SceneParams(noise_px=0.3))
    obs = scene.observations

    def starved(n):
        keep = np.ones(len(obs.view), bool)
        keep[np.flatnonzero(obs.view == 8)[n:]] = False
        return Observations.from_arrays(obs.view[keep], obs.track[keep], obs.xy[keep])

    calibration = calibrate(starved(7), scene.image_size)
    assert calibration.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.01)
    assert rotation_error_deg(calibration.R, scene.R) < 1.0
    with pytest.raises(DegenerateInputError):
        calibrate(starved(5), scene.image_size)
