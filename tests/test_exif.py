"""The photographs' EXIF focal length: read as COLMAP reads it, held where the views refuse
to self-calibrate (before any sweep), named on the console, in the report and cameras.json,
and set beside a self-calibration that lands far from it."""
import numpy as np
import pytest

from o3dface.calib import CalibrationParams, calibrate
from o3dface.calib.simulate import SceneParams, make_scene
from o3dface.calib.stage import calibration_warnings
from o3dface.capture.conditions import CaptureConditions
from o3dface.capture.synth import focal_35mm
from o3dface.cli import main
from o3dface.errors import DegenerateInputError, InputError
from o3dface.io import exif_focal_px, image_files, read_cameras, read_image, write_image

IMAGE = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)


def test_the_35mm_equivalent_in_a_jpeg_s_exif_is_read_as_pixels(tmp_path):
    paths = [write_image(tmp_path / f"{i}.jpg", IMAGE, focal_35mm=28) for i in range(3)]
    # COLMAP's reading: the 35 mm equivalent over 35 mm film's 43.27 mm diagonal, times the image's
    assert exif_focal_px(paths) == pytest.approx(28 / 43.27 * np.hypot(640, 480), rel=1e-4)
    np.testing.assert_array_equal(read_image(paths[0]), read_image(write_image(tmp_path / "plain.jpg", IMAGE)))
    assert exif_focal_px([tmp_path / "plain.jpg"]) is None                      # no EXIF
    assert exif_focal_px([write_image(tmp_path / "a.png", IMAGE, focal_35mm=28)]) is None  # PNG: none written
    zoomed = write_image(tmp_path / "zoomed.jpg", IMAGE, focal_35mm=35)
    assert exif_focal_px([*paths, zoomed]) is None                              # a zoom moved: no one focal


def _refusing_scene():
    """Five views over ±12° from 3 m with a long lens: the focal length stays undetermined."""
    return make_scene(SceneParams(yaw_deg=tuple(np.linspace(-12, 12, 5)), noise_px=0.5, distance=3.0,
                                  focal_px=6000.0), seed=1)


def test_where_the_views_refuse_the_exif_focal_length_is_held_and_the_refusal_kept():
    scene = _refusing_scene()
    with pytest.raises(DegenerateInputError, match="undetermined"):
        calibrate(scene.observations, scene.image_size)
    exif = scene.K[0, 0] * 1.01
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(fallback_focal_px=exif))
    assert calib.K[0, 0] == pytest.approx(exif) and calib.report.focal_source == "EXIF"  # the views cannot move it
    assert "undetermined" in calib.report.refusal
    [warning] = calibration_warnings(calib, exif)
    assert "refused" in warning and "EXIF was held" in warning
    given = calibrate(scene.observations, scene.image_size,
                      params=CalibrationParams(focal_px=scene.K[0, 0], fallback_focal_px=exif))
    assert given.K[0, 0] == pytest.approx(scene.K[0, 0]) and given.report.focal_source == "user"


def test_where_the_views_pin_the_focal_length_down_an_exif_start_is_adjusted():
    """Views the self-calibration cannot use (a minimum focal length it may not go below)
    that pin the focal length down: the EXIF only starts the adjustment, 5 % off."""
    from o3dface.calib.selfcalib import SelfCalibParams
    scene = make_scene(SceneParams(noise_px=0.3), seed=5)
    params = CalibrationParams(selfcalib=SelfCalibParams(min_focal=1e3), fallback_focal_px=scene.K[0, 0] * 1.05)
    calib = calibrate(scene.observations, scene.image_size, params=params)
    assert calib.report.focal_source == "EXIF, adjusted" and calib.report.refusal
    assert calib.K[0, 0] == pytest.approx(scene.K[0, 0], rel=0.003)
    assert "pinned it down" in calibration_warnings(calib, params.fallback_focal_px)[0]


def test_a_self_calibration_far_from_the_exif_is_named_beside_it():
    scene = make_scene(SceneParams(noise_px=0.3), seed=2)
    calib = calibrate(scene.observations, scene.image_size, params=CalibrationParams(fallback_focal_px=1.0))
    assert calib.report.focal_source == "self-calibration" and calib.report.refusal is None
    assert calibration_warnings(calib, calib.K[0, 0] * 1.02) == []
    [warning] = calibration_warnings(calib, calib.K[0, 0] / 1.10)
    assert "+10.0 % from the EXIF" in warning and "--focal" in warning


def test_synth_writes_the_exif_a_camera_would_and_calibrate_reads_it(tmp_path, capsys):
    data = tmp_path / "exif"
    assert main(["synth", "--views", "5", "--yaw", "12", "--noise", "0.5", "--jpeg-quality", "95", "--exif",
                 "--out", str(data)]) == 0
    truth = read_cameras(data / "cameras.json")
    exif = exif_focal_px(image_files(data / "images"))
    assert exif == pytest.approx(focal_35mm(truth) / 43.27 * np.hypot(*truth.size), rel=1e-4)
    assert exif == pytest.approx(truth.K[0, 0], rel=0.01)  # whole millimetres of 35 mm equivalent
    assert main(["calibrate", str(data), "--out", str(tmp_path / "cal" / "cameras.json")]) == 0
    assert f"EXIF gives a focal length of {exif:.1f} px" in capsys.readouterr().err
    with pytest.raises(InputError, match="--exif"):
        CaptureConditions(exif=True).check()  # EXIF lives in JPEG files
