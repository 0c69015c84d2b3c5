"""Radial lens distortion: undistortion inverts the cameras' model, the bundle adjustment
estimates k1 and k2, the calibration does on request, and a reconstruction through a
barrel lens writes its lens where cameras.json and the COLMAP model carry it."""
import json

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from o3dface.calib import BundleParams, CalibrationParams, Observations, calibrate
from o3dface.calib.bundle import bundle_adjust
from o3dface.lens import distort, undistort
from o3dface.calib.observations import ImageFrame
from o3dface.calib.selfcalib import to_reference_frame
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.calib.stage import calibration_warnings
from o3dface.cli import main
from o3dface.errors import InputError
from o3dface.io import Cameras, View, read_cameras


def _through_lens(scene, k) -> Observations:
    """The scene's sightings as a lens with radial distortion k (k1, k2) bends them."""
    return scene.observations.with_xy(distort(scene.observations.xy, scene.K, k))


def test_distort_is_the_cameras_model_and_undistort_inverts_it():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    lens = Cameras((640, 480), K, {"a": View(R, np.array([0.0, 0, 2]))}, {"distortion": {"model": "radial", "k": [-0.2, 0.05]}})
    pinhole = Cameras((640, 480), K, lens.views)
    points = np.random.default_rng(0).uniform(-0.6, 0.6, (500, 3))
    bent, straight = lens.project("a", points), pinhole.project("a", points)
    assert np.abs(bent - straight).max() > 5  # the lens visibly bends the corners
    np.testing.assert_allclose(distort(straight, K, (-0.2, 0.05)), bent, atol=1e-9)
    np.testing.assert_allclose(undistort(bent, K, (-0.2, 0.05)), straight, atol=1e-6)


def test_the_bundle_adjustment_recovers_k1_k2_with_the_focal_length():
    scene = make_scene(SceneParams(), seed=7)
    frame = ImageFrame.of(scene.image_size)
    obs = _through_lens(scene, (-0.08, 0.02))
    obs = obs.with_xy(frame.normalise(obs.xy))
    R, t, points = to_reference_frame(scene.R, scene.t, scene.points, 4)
    K0 = np.linalg.inv(frame.matrix) @ scene.K
    K0[0, 0] = K0[1, 1] = K0[0, 0] * 1.03
    pinhole = bundle_adjust(K0, R, t, points, obs, 4, frame.scale)
    lens = bundle_adjust(K0, R, t, points, obs, 4, frame.scale, BundleParams(radial_terms=2))
    assert abs(pinhole.K[0, 0] * frame.scale / scene.K[0, 0] - 1) > 0.005  # a pinhole cannot fit the lens
    assert lens.K[0, 0] * frame.scale == pytest.approx(scene.K[0, 0], rel=1e-6)
    np.testing.assert_allclose(lens.distortion, (-0.08, 0.02), atol=1e-6)
    assert lens.rmse < 1e-6 and np.isfinite(lens.distortion_std).all()


def test_asked_for_the_distortion_the_calibration_finds_the_focal_length_a_pinhole_misses():
    scene = make_scene(SceneParams(noise_px=0.3, distance=0.6), seed=3)  # the head out to 0.19 of the focal length
    obs = _through_lens(scene, (-0.1, 0.0))
    pinhole = calibrate(obs, scene.image_size)
    lens = calibrate(obs, scene.image_size, params=CalibrationParams(radial_terms=1))
    assert abs(pinhole.K[0, 0] / scene.K[0, 0] - 1) > 0.01  # 1.97 %
    assert abs(lens.K[0, 0] / scene.K[0, 0] - 1) < 0.005    # 0.29 %
    assert pinhole.distortion is None and -0.2 < lens.distortion[0] < -0.05 and lens.distortion[1] == 0
    assert lens.report.distortion_std[0] > 0
    # its sightings, taken back through the lens, are where its pinhole K sees them
    back = lens.undistort(obs.xy)
    assert np.abs(back - obs.xy).max() > 0.1
    np.testing.assert_allclose(undistort(back, lens.K, (0.0, 0.0)), back)


def test_where_the_views_do_not_determine_k1_the_pinhole_stays_and_says_why():
    scene = make_scene(SceneParams(noise_px=0.5), seed=4)  # a pinhole, noisy sightings of a small head
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(radial_terms=1))
    assert calib.distortion is None and "do not determine" in calib.report.lens_refusal
    [warning] = calibration_warnings(calib)
    assert warning.startswith("calibrated as a pinhole")


def test_a_face_that_moves_between_the_views_keeps_the_pinhole():
    """A jaw opening and closing (the points below y = -0.03 m drop by up to 4 mm a view),
    through a barrel lens: held out as moving, its motion would pass for a lens."""
    scene = make_scene(SceneParams(n_points=400, noise_px=0.3), seed=0)
    obs = scene.observations
    lower = scene.points[:, 1] < -0.03
    drop = np.random.default_rng(0).uniform(0, 0.004, len(scene.R))
    X = scene.points[obs.track] - np.outer(np.where(lower[obs.track], drop[obs.view], 0.0), [0, 1, 0])
    cam = np.einsum("kij,kj->ki", scene.R[obs.view], X) + scene.t[obs.view]
    xy = distort(cam[:, :2] / cam[:, 2:] * scene.K[0, 0] + scene.K[:2, 2], scene.K, (-0.1, 0.0))
    moving = Observations(obs.view, obs.track, xy + np.random.default_rng(1).normal(0, 0.3, xy.shape))
    calib = calibrate(moving, scene.image_size, params=CalibrationParams(radial_terms=1), suspect=lower)
    assert calib.report.n_held_out and calib.distortion is None
    assert "moved with the face" in calib.report.lens_refusal


@pytest.mark.parametrize("params", [CalibrationParams(radial_terms=3),
                                    CalibrationParams(radial_terms=1, bundle=BundleParams(free_principal_point=True))])
def test_radial_terms_out_of_range_or_with_a_free_principal_point_are_refused(params):
    scene = make_scene(SceneParams(), seed=1)
    with pytest.raises(InputError, match="radial_terms"):
        calibrate(scene.observations, scene.image_size, params=params)


def test_a_reconstruction_through_a_barrel_lens_writes_the_lens_it_found(tmp_path, capsys):
    """The sample through k1 = -0.05 (9 views, 1024²): 1.36 % focal error as a pinhole,
    0.21 % with --radial 1; the lens in cameras.json, report.json and COLMAP's RADIAL."""
    data, out = tmp_path / "bent", tmp_path / "out"
    assert main(["synth", "--views", "9", "--size", "1024x1024", "--noise", "0.5", "--distortion=-0.05,0",
                 "--out", str(data)]) == 0
    assert main(["reconstruct", str(data), "--radial", "1", "--out", str(out)]) == 0
    assert "radial distortion k1 -0.0" in capsys.readouterr().err
    truth, ours = read_cameras(data / "cameras.json"), read_cameras(out / "cameras.json")
    assert abs(ours.K[0, 0] / truth.K[0, 0] - 1) < 0.006
    assert -0.08 < ours.distortion[0] < -0.02
    report = json.loads((out / "report.json").read_text())
    assert report["lens_distortion"] == list(ours.distortion)
    model = pycolmap.Reconstruction(str(out / "colmap"))
    (camera,) = model.cameras.values()
    assert camera.model.name == "RADIAL"
    # the sightings as the photographs hold them, where the lens puts the points: 0.17 px
    # at the 95th percentile (0.60 with the sightings left where the pinhole sees them)
    errors = np.concatenate([np.linalg.norm([image.project_point(model.points3D[p.point3D_id].xyz) - p.xy
                                             for p in image.points2D], axis=1) for image in model.images.values()])
    assert np.percentile(errors, 95) < 0.35


def test_calibrate_with_the_lens_compares_with_pycolmap_s_camera_with_one(tmp_path):
    data, out = tmp_path / "bent", tmp_path / "cal" / "cameras.json"
    assert main(["synth", "--views", "9", "--size", "768x768", "--noise", "0.5", "--distortion=-0.1,0", "--out", str(data)]) == 0
    assert main(["calibrate", str(data), "--radial", "1", "--colmap", "--out", str(out)]) == 0
    colmap = json.loads(out.read_text())["colmap"]
    assert colmap["sift"]["camera_model"] == "SIMPLE_RADIAL" and np.isfinite(colmap["sift"]["focal_diff_pct"])
