"""The capture conditions: each is really in the images, and the ground truth stays exact."""
import json

import cv2
import numpy as np
import pytest

from o3dface.capture.conditions import PRESETS, CaptureConditions, conditions_from
from o3dface.capture.lighting import srgb_to_linear
from o3dface.capture.person import expression_weights
from o3dface.capture.sensor import noise_std
from o3dface.capture.synth import SynthParams, _shaped, ict_subject, load_subject, make_dataset
from o3dface.errors import InputError
from o3dface.io import read_cameras, read_features, read_image, read_landmarks, read_mesh
from o3dface.render import RenderParams, raycast

SIZE = (256, 256)


@pytest.fixture(scope="module")
def sample():
    return load_subject("sample")


@pytest.fixture(scope="module")
def ict():
    return ict_subject(2)


def _dataset(subject, folder, views=3, **conditions):
    params = SynthParams(views=views, yaw_deg=40.0, size=SIZE, seed=3, capture=CaptureConditions(**conditions))
    make_dataset(subject, folder, params)
    record = json.loads((folder / "synth.json").read_text())
    names = sorted(record["views"], key=lambda n: record["views"][n]["turn_index"])
    return [read_image(folder / "images" / n).astype(float) for n in names], names, record


def _mask(folder, subject, name):
    cameras = read_cameras(folder / "cameras.json")
    view = cameras.views[name]
    return raycast(subject.mesh, cameras.K, view.R, view.t, RenderParams(SIZE), cameras.distortion).mask


def _reprojection_errors(folder):
    cameras, features = read_cameras(folder / "cameras.json"), read_features(folder / "features.json")
    landmarks = read_landmarks(folder / "landmarks.json")
    return {(label, view): float(np.linalg.norm(cameras.project(view, landmarks.points[label][None])[0] - xy))
            for label, per_view in features.points.items() for view, xy in per_view.items()}


def test_the_cluttered_room_is_static_and_not_plain(sample, tmp_path):
    images, names, _ = _dataset(sample, tmp_path, background="clutter")
    room = ~(_mask(tmp_path, sample, names[0]) | _mask(tmp_path, sample, names[-1]))
    assert images[0][room].std() > 20  # grey levels: shelves, books, frames
    assert len(cv2.goodFeaturesToTrack(images[0].mean(axis=2).astype(np.float32) * room, 200, 0.01, 5)) > 100
    assert np.abs(images[0][room] - images[-1][room]).max() == 0  # the camera does not move


def test_light_fixed_in_the_room_shades_the_turning_head_differently(sample, tmp_path):
    lit, names, _ = _dataset(sample, tmp_path / "lit", lighting=True)
    plain, _, _ = _dataset(sample, tmp_path / "plain")
    landmarks = read_landmarks(tmp_path / "lit" / "landmarks.json").points
    cameras = read_cameras(tmp_path / "lit" / "cameras.json")
    shading = []
    for k, name in ((0, names[0]), (2, names[2])):  # the same cheek point seen from either side
        x, y = np.rint(cameras.project(name, landmarks["nose_tip"][None])[0]).astype(int)
        patch = np.s_[y - 2:y + 3, x - 2:x + 3]
        shading.append(srgb_to_linear(lit[k][patch] / 255).mean() / srgb_to_linear(plain[k][patch] / 255).mean())
    assert abs(shading[0] / shading[1] - 1) > 0.15


def test_sensor_noise_has_the_asked_level(sample, tmp_path):
    noisy, names, _ = _dataset(sample, tmp_path / "noisy", lighting=True, sensor_noise=3.0)
    clean, _, _ = _dataset(sample, tmp_path / "clean", lighting=True)
    for a, b in zip(noisy, clean):
        usable = (b > 8) & (b < 247)  # away from clipping
        z = (a - b)[usable] / noise_std(b[usable], 3.0)
        assert np.std(z) == pytest.approx(1.0, abs=0.1)
        assert abs(np.mean(z)) < 0.05


def test_jpeg_and_camera_style_names_out_of_turning_order(sample, tmp_path):
    _, names, record = _dataset(sample, tmp_path, views=5, jpeg_quality=70, shuffle_names=True)
    files = sorted(p.name for p in (tmp_path / "images").iterdir())
    assert files == sorted(names) and all(n.startswith("IMG_") and n.endswith(".jpg") for n in files)
    assert files != names  # sorting the names does not give the turning order
    assert (tmp_path / "images" / files[0]).read_bytes()[:2] == b"\xff\xd8"
    assert set(read_cameras(tmp_path / "cameras.json").views) == set(files)
    assert max(_reprojection_errors(tmp_path).values()) < 0.5


def test_exposure_and_white_balance_drift_as_recorded(sample, tmp_path):
    images, names, record = _dataset(sample, tmp_path, background="clutter", exposure_stops=0.3, white_balance=0.05)
    base, _, _ = _dataset(sample, tmp_path / "base", background="clutter")
    room = ~(_mask(tmp_path, sample, names[0]) | _mask(tmp_path, sample, names[-1]))
    for image, reference, name in zip(images, base, names):
        ok = room & np.all((reference > 30) & (reference < 200) & (image < 250), axis=2)
        ratio = np.median(srgb_to_linear(image[ok] / 255) / srgb_to_linear(reference[ok] / 255), axis=0)
        shot = record["views"][name]
        assert ratio == pytest.approx(shot["exposure_gain"] * np.array(shot["white_balance"]), rel=0.02)
    assert np.ptp([record["views"][n]["exposure_gain"] for n in names]) > 0.05


def test_motion_smears_the_head_and_leaves_the_room_sharp(sample, tmp_path):
    moving, names, _ = _dataset(sample, tmp_path / "moving", background="clutter", motion_px=6.0)
    still, _, _ = _dataset(sample, tmp_path / "still", background="clutter")
    head = _mask(tmp_path / "still", sample, names[1])
    room = cv2.erode((~head).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.abs(moving[1] - still[1])[room].max() == 0

    def sharpness(image):
        return np.abs(np.diff(image.mean(axis=2), axis=1))[head[:, 1:]].mean()
    assert sharpness(moving[1]) < 0.7 * sharpness(still[1])


def test_defocus_and_a_low_resolution_texture_blur_the_face(sample, tmp_path):
    sharp, names, _ = _dataset(sample, tmp_path / "sharp")
    head = _mask(tmp_path / "sharp", sample, names[1])
    energy = lambda image: np.abs(cv2.Laplacian(image.mean(axis=2), cv2.CV_64F))[cv2.erode(head.astype(np.uint8), np.ones((5, 5))) > 0].mean()
    for condition in ({"defocus_px": 1.5}, {"texture_scale": 0.1}):
        blurred, _, _ = _dataset(sample, tmp_path / next(iter(condition)), **condition)
        assert energy(blurred[1]) < 0.6 * energy(sharp[1]), condition


def test_radial_distortion_matches_opencvs_model(sample, tmp_path):
    k = (-0.6, 0.2)
    images, names, _ = _dataset(sample, tmp_path / "bent", distortion=k)
    _dataset(sample, tmp_path / "straight")
    cameras = read_cameras(tmp_path / "bent" / "cameras.json")
    assert cameras.distortion == k
    landmarks = read_landmarks(tmp_path / "bent" / "landmarks.json").points
    X = np.array(list(landmarks.values()))
    for name in names:  # the clicks: OpenCV's projection through the same coefficients
        view = cameras.views[name]
        expected, _ = cv2.projectPoints(X, cv2.Rodrigues(view.R)[0], view.t, cameras.K, np.array([*k, 0.0, 0.0]))
        assert np.abs(cameras.project(name, X) - expected[:, 0]).max() < 1e-6
    assert max(_reprojection_errors(tmp_path / "bent").values()) < 0.5
    # the images: undistorting the bent render with OpenCV gives the straight one
    maps = cv2.initUndistortRectifyMap(cameras.K, np.array([*k, 0.0, 0.0]), None, cameras.K, SIZE, cv2.CV_32FC1)
    bent = read_image(tmp_path / "bent" / "images" / names[1]).min(axis=2) < 250
    straight = read_image(tmp_path / "straight" / "images" / names[1]).min(axis=2) < 250
    undone = cv2.remap(bent.astype(np.float32), *maps, cv2.INTER_LINEAR) > 0.5
    outline = (straight ^ cv2.erode(straight.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).sum()
    assert (bent ^ straight).sum() > 1.0 * outline  # the outline moves by a pixel or more on average
    assert (undone ^ straight).sum() < 0.6 * outline  # and back by OpenCV's model, to half a pixel


def test_expressions_change_the_face_and_the_scan_is_the_frontal_shape(ict, tmp_path):
    _, names, record = _dataset(ict, tmp_path, views=5, expressions=("talk", "blink"))
    reference = record["reference_view"]
    errors = _reprojection_errors(tmp_path)
    assert max(e for (label, view), e in errors.items() if view == reference) < 0.5
    moved = [e for (label, view), e in errors.items() if label == "chin" and view != reference]
    assert max(moved) > 2.0  # the jaw opens and closes from view to view
    weights = np.array([record["views"][reference]["expression"].get(n, 0.0) for n in ict.blendshapes[0]])
    shape, _ = _shaped(ict, weights)
    scan = read_mesh(tmp_path / "scan.ply")
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(shape))
    distance = scene.compute_distance(o3d.core.Tensor(np.asarray(scan.vertices, np.float32))).numpy()
    assert distance.max() < 1e-3  # cm: every scan vertex on the reference view's shape


def test_expressions_change_nothing_else_in_the_capture(ict, tmp_path):
    turn = {"wobble_deg": 1.0, "sway": 0.01, "exposure_stops": 0.15}
    records = {kind: _dataset(ict, tmp_path / "+".join(kind) or "still", views=5, expressions=kind, **turn)[2]
               for kind in [(), ("blink",), ("talk", "blink")]}

    def drawn(record, key):
        return [v[key] for _, v in sorted(record["views"].items(), key=lambda item: item[1]["turn_index"])]

    still, blinking, talking = records.values()
    for key in ("pitch_roll_deg", "exposure_gain"):
        assert drawn(talking, key) == drawn(blinking, key) == drawn(still, key)
    assert any(e.get("jawOpen", 0) > 0 for e in drawn(talking, "expression"))


def test_the_blinks_are_the_same_with_or_without_talking():
    names = ["jawOpen", "eyeBlink_L", "eyeBlink_R"]
    for seed in range(3):
        talking, blinking = (expression_weights(CaptureConditions(expressions=kind), names, 40,
                                                np.random.default_rng(seed))
                             for kind in (("talk", "blink"), ("blink",)))
        assert (talking[:, 1:] > 0).any()
        np.testing.assert_array_equal(talking[:, 1:], blinking[:, 1:])
        assert (talking[:, 0] > 0).all() and not blinking[:, 0].any()


def test_an_imperfect_turn_keeps_the_ground_truth_exact(sample, tmp_path):
    _dataset(sample, tmp_path / "wobbly", views=5, wobble_deg=2.0, sway=0.02, axis_drift_deg=4.0)
    _dataset(sample, tmp_path / "exact", views=5)
    wobbly, exact = (read_cameras(tmp_path / d / "cameras.json") for d in ("wobbly", "exact"))
    centres = np.array([v.centre for v in wobbly.views.values()])
    assert np.ptp(centres[:, 1]) > 0.01 * np.ptp(centres[:, 0])  # not one horizontal circle
    rotation_change = [np.degrees(np.arccos(np.clip((np.trace(a.R.T @ b.R) - 1) / 2, -1, 1)))
                       for a, b in zip(wobbly.views.values(), exact.views.values())]
    assert max(rotation_change) > 1.0
    assert max(_reprojection_errors(tmp_path / "wobbly").values()) < 0.5


def test_gross_click_errors_are_where_the_record_says(sample, tmp_path):
    _, _, record = _dataset(sample, tmp_path, views=5, click_outliers=3)
    errors = _reprojection_errors(tmp_path)
    off = {(o["label"], o["view"]) for o in record["click_outliers"]}
    assert len(off) == 3
    assert all(10 - 0.5 <= errors[key] <= 30 + 0.5 for key in off)
    assert max(e for key, e in errors.items() if key not in off) < 0.5


def test_the_photo_preset_and_its_overrides():
    photo = conditions_from("photo", jpeg_quality=95)
    assert photo.jpeg_quality == 95 and photo.lighting and photo.background == "clutter"
    assert photo.photometric and not PRESETS["plain"].photometric
    with pytest.raises(InputError, match="--sensor-noise"):
        conditions_from("photo", sensor_noise=-1.0)
    with pytest.raises(InputError, match="--realism"):
        conditions_from("film")


def test_the_photo_preset_end_to_end_from_the_command_line(tmp_path):
    from o3dface.cli import main
    assert main(["synth", "--subject", "sample", "--views", "3", "--size", "192x192", "--realism", "photo",
                 "--jpeg-quality", "90", "--out", str(tmp_path / "ds")]) == 0
    record = json.loads((tmp_path / "ds" / "synth.json").read_text())
    assert record["conditions"]["lighting"] and record["conditions"]["jpeg_quality"] == 90
    assert not record["expressions_applied"]  # the scan has no blendshapes
    assert len(record["click_outliers"]) == 2
    assert all(n.startswith("IMG_") and n.endswith(".jpg") for n in record["views"])
