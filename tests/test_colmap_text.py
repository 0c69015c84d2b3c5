"""The COLMAP text model beside cameras.json: pycolmap loads it and finds our focal,
principal point (shifted by COLMAP's +0.5 pixel convention), every pose and every
point; projecting with pycolmap lands on our sightings + 0.5; radial distortion becomes
COLMAP's RADIAL model with the same k1, k2."""
from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from o3dface.calib.observations import Observations
from o3dface.errors import InputError
from o3dface.io import Cameras, View
from o3dface.outputs.colmap_text import colmap_camera, write_colmap_text

from synthetic_result import synthetic_result


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return synthetic_result(tmp_path_factory.mktemp("colmap_text") / "ds")


def points_of(result) -> np.ndarray:
    return np.vstack([np.array(list(result.s1.values())), result.s2])


def test_pycolmap_reads_back_cameras_poses_points_and_tracks(result, tmp_path):
    points = points_of(result)
    write_colmap_text(tmp_path, result.cameras, points, result.sightings, labelled=len(result.s1))
    model = pycolmap.Reconstruction(str(tmp_path))
    K = result.cameras.K
    (camera,) = model.cameras.values()
    assert camera.model.name == "SIMPLE_PINHOLE"
    np.testing.assert_allclose(camera.params, [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5], rtol=1e-12)
    assert sorted(image.name for image in model.images.values()) == sorted(result.cameras.views)
    for image in model.images.values():
        view = result.cameras.views[image.name]
        M = image.cam_from_world().matrix()
        np.testing.assert_allclose(M[:, :3], view.R, atol=1e-12)
        np.testing.assert_allclose(M[:, 3], view.t, atol=1e-12)
    assert len(model.points3D) == len(points)
    for point_id, point in model.points3D.items():
        np.testing.assert_allclose(point.xyz, points[point_id - 1], atol=1e-12)
        assert point.track.length() == len(result.cameras.views)
        assert point.error < 1e-9
    names = list(result.cameras.views)
    for image in model.images.values():
        mine = result.sightings.view == names.index(image.name)
        stored = np.array([p.xy for p in image.points2D])
        ids = np.array([p.point3D_id for p in image.points2D])
        np.testing.assert_allclose(stored, result.sightings.xy[mine][np.argsort(result.sightings.track[mine])] + 0.5)
        projected = np.array([image.project_point(points[i - 1]) for i in ids])
        np.testing.assert_allclose(projected, stored, atol=1e-9)


def test_radial_distortion_is_colmap_radial(result, tmp_path):
    k1, k2 = -0.08, 0.02
    cameras = replace(result.cameras, extra={"distortion": {"model": "radial", "k": [k1, k2]}})
    points = points_of(result)
    names = list(cameras.views)
    s = result.sightings
    order = np.argsort(s.view, kind="stable")
    xy = np.vstack([cameras.project(n, points[s.track[order][s.view[order] == i]]) for i, n in enumerate(names)])
    sightings = Observations(s.view[order], s.track[order], xy)
    undistorted = np.vstack([result.cameras.project(n, points[s.track[order][s.view[order] == i]])
                             for i, n in enumerate(names)])
    assert np.abs(xy - undistorted).max() > 1.0  # the distortion is visible
    write_colmap_text(tmp_path, cameras, points, sightings)
    model = pycolmap.Reconstruction(str(tmp_path))
    (camera,) = model.cameras.values()
    assert camera.model.name == "RADIAL"
    np.testing.assert_allclose(camera.params[3:], [k1, k2])
    image = next(i for i in model.images.values() if i.name == names[0])
    projected = np.array([image.project_point(X) for X in points[sightings.track[sightings.view == 0]]])
    np.testing.assert_allclose(projected, xy[sightings.view == 0] + 0.5, atol=1e-9)
    assert max(p.error for p in model.points3D.values()) < 1e-9


def test_camera_models_follow_the_intrinsics():
    K = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])
    views = {"a.png": View(np.eye(3), np.zeros(3))}
    assert colmap_camera(Cameras((640, 480), K, views)) == ("PINHOLE", [500.0, 510.0, 320.0, 240.0])
    skewed = K.copy()
    skewed[0, 1] = 2.0
    with pytest.raises(InputError, match="skew"):
        colmap_camera(Cameras((640, 480), skewed, views))
