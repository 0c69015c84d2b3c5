"""S1 click refinement and S2 tracks, checked against the ground truth of synthetic
datasets: clicks against the projected landmarks, tracks triangulated with the true
cameras against their sightings and the scan surface."""
import cv2
import numpy as np
import open3d as o3d
import pytest

from o3dface.capture.conditions import CaptureConditions
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.errors import InputError
from o3dface.evaluation.scan import face_cloud, face_region
from o3dface.features.points import (ClickParams, TrackParams, Tracks, build_tracks, match_patch, match_points,
                                     refine_clicks)
from o3dface.features.tracking import TrackingReport, fundamental_magsac, track_points
from o3dface.io import (Features, image_files, read_cameras, read_features, read_image, read_images,
                        read_landmarks, read_mesh)


def _load(folder):
    images = {p.name: read_image(p) for p in sorted((folder / "images").glob("*.png"))}
    return (images, read_features(folder / "features.json"), read_cameras(folder / "cameras.json"),
            read_landmarks(folder / "landmarks.json"), folder)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("features") / "sample"
    make_dataset(load_subject("sample"), out, SynthParams(views=9, yaw_deg=40, noise_px=2.0, size=(512, 512), seed=1))
    return _load(out)


@pytest.fixture(scope="module", params=["track", "match"])
def sample_tracks(sample, request):
    images, features, *_ = sample
    return build_tracks(images, features, TrackParams(s2=request.param))


@pytest.fixture(scope="module")
def followed_and_matched(sample):
    images, features, *_ = sample
    return [build_tracks(images, features, TrackParams(s2=method)) for method in ("track", "match")]


def _click_errors(features: Features, cameras, landmarks) -> np.ndarray:
    return np.array([np.linalg.norm(cameras.project(view, landmarks.points[label][None])[0] - xy)
                     for label, per_view in features.points.items() for view, xy in per_view.items()])


def _triangulate(tracks: Tracks, cameras) -> tuple[np.ndarray, np.ndarray]:
    """DLT of every track with the true cameras: points (n, 3), reprojection error per sighting (k,)."""
    P = np.array([cameras.projection(v) for v in tracks.views])[tracks.view]
    rows = np.concatenate([tracks.xy[:, :1] * P[:, 2] - P[:, 0], tracks.xy[:, 1:] * P[:, 2] - P[:, 1]])
    owner = np.concatenate([tracks.track, tracks.track])
    X = np.array([np.linalg.svd(rows[owner == t])[2][-1] for t in range(len(tracks.labels))])
    X = X[:, :3] / X[:, 3:]
    projected = np.einsum("kij,kj->ki", P, np.hstack([X[tracks.track], np.ones((len(tracks.track), 1))]))
    return X, np.linalg.norm(projected[:, :2] / projected[:, 2:] - tracks.xy, axis=1)


def test_match_patch_recovers_a_known_subpixel_shift():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (120, 120)).astype(np.float32), (0, 0), 2.0)
    shift = np.array([1.3, -0.6])
    moved = cv2.warpAffine(image, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (120, 120),
                           flags=cv2.INTER_CUBIC)
    xy, ncc, interior = match_patch(image, (60.0, 60.0), moved, (60.0, 60.0), 17, 3)
    assert ncc > 0.95 and interior
    assert np.linalg.norm(xy - (60.0 + shift)) < 0.1


def test_refinement_reduces_the_click_error_at_2px_noise(sample):
    images, features, cameras, landmarks, _ = sample
    before = _click_errors(features, cameras, landmarks)
    after = _click_errors(refine_clicks(images, features), cameras, landmarks)
    assert before.mean() > 1.5
    assert after.mean() < 0.8 * before.mean()
    assert np.median(after) < np.median(before)


def test_refinement_mode_none_keeps_the_clicks(sample):
    images, features, *_ = sample
    kept = refine_clicks(images, features, params=ClickParams(mode="none"))
    assert all(np.array_equal(kept.points[l][v], xy) for l, pv in features.points.items() for v, xy in pv.items())


def test_s2_tracks_are_many_and_reproject_within_a_pixel(sample, sample_tracks):
    _, _, cameras, _, _ = sample
    s2 = np.array([label is None for label in sample_tracks.labels])
    assert s2.sum() >= 200
    _, errors = _triangulate(sample_tracks, cameras)
    on_s2 = s2[sample_tracks.track]
    assert np.median(errors[on_s2]) < 1.0
    worst = np.zeros(len(s2))
    np.maximum.at(worst, sample_tracks.track, errors)
    assert np.mean(worst[s2] > 3.0) < 0.03


def test_s2_points_lie_on_the_scan(sample, sample_tracks):
    _, _, cameras, landmarks, folder = sample
    X, _ = _triangulate(sample_tracks, cameras)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(read_mesh(folder / "scan.ply")))
    s2 = np.array([label is None for label in sample_tracks.labels])
    distance = scene.compute_distance(o3d.core.Tensor(X[s2].astype(np.float32))).numpy()
    assert np.median(distance) < 0.01 * landmarks.head_height


def test_s2_tracks_reach_the_upper_forehead(sample, followed_and_matched):
    """The S2 region is more than the S1 hull grown: tracks reach the eyes-to-mouth
    distance above the eyes, where the generic head's forehead would otherwise stay."""
    _, _, cameras, landmarks, _ = sample
    X, _ = _triangulate(followed_and_matched[0], cameras)
    s2 = np.array([label is None for label in followed_and_matched[0].labels])
    p = landmarks.points
    eyes = np.mean([p[k] for k in ("right_eye_outer", "left_eye_outer")], axis=0)
    mouth = np.mean([p[k] for k in ("mouth_right", "mouth_left")], axis=0)
    up = (eyes - mouth) / np.linalg.norm(eyes - mouth)
    height = (X[s2] - eyes) @ up / np.linalg.norm(eyes - mouth)
    assert np.sum(height > 1.0) >= 50  # 150 here; none above 0.75 with the hull alone


def test_tracks_hold_one_sighting_per_view_and_report_their_stages(sample_tracks):
    pairs = np.stack([sample_tracks.view, sample_tracks.track], axis=1)
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    report = sample_tracks.report.s2
    if isinstance(report, TrackingReport):
        assert len(report.seeded) == 9 and all(k <= f for f, k in zip(report.followed, report.kept))
    else:
        assert len(report.corners) == 9 and len(report.mutual) == 8
        assert all(c <= m <= n for c, m, n in zip(report.consistent, report.mutual, report.candidates))
    s2 = np.array([label is None for label in sample_tracks.labels])
    lengths, counts = np.unique(np.bincount(sample_tracks.track)[s2], return_counts=True)
    assert dict(zip(lengths.tolist(), counts.tolist())) == report.tracks_by_length


def test_followed_tracks_span_more_views_and_reproject_closer_than_matched_ones(sample, followed_and_matched):
    _, _, cameras, _, _ = sample
    long_tracks, medians = [], []
    for tracks in followed_and_matched:
        s2 = np.array([label is None for label in tracks.labels])
        long_tracks.append(np.sum(np.bincount(tracks.track)[s2] >= 5))
        medians.append(np.median(_triangulate(tracks, cameras)[1][s2[tracks.track]]))
    assert long_tracks[0] >= 200 and long_tracks[0] > 4 * long_tracks[1]
    assert medians[0] < 0.3 and medians[0] < medians[1]


def test_the_turning_order_is_found_once_for_both_stages(sample, monkeypatch):
    import o3dface.features.points as points
    images, features, *_ = sample
    orders, found = [], points.turning_order
    monkeypatch.setattr(points, "turning_order", lambda *args: orders.append(found(*args)) or orders[-1])
    tracks = build_tracks(images, features, TrackParams(s2="match"))
    assert len(orders) == 1 and tracks.views == orders[0] == sorted(images)


def test_tracking_recovers_a_known_affine_motion():
    """View b is view a under a known affine map (a foreshortening and a sub-pixel shift):
    every followed corner must land on its image under that map."""
    rng = np.random.default_rng(3)
    a = cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)).astype(np.float32), (0, 0), 2.5)
    a = 255 * (a - a.min()) / np.ptp(a)
    affine = np.array([[0.94, 0.03, 9.3], [-0.02, 1.01, -4.6]])
    b = cv2.warpAffine(a, affine, (400, 400), flags=cv2.INTER_CUBIC)
    clicks = np.array([[120, 120], [200, 110], [280, 120], [130, 200], [200, 200], [270, 200],
                       [140, 280], [200, 290], [260, 280]], float)
    s1 = [{f"l{i}": xy for i, xy in enumerate(clicks)},
          {f"l{i}": xy for i, xy in enumerate(clicks @ affine[:, :2].T + affine[:, 2])}]
    positions, report = track_points([a, b], s1)
    assert len(positions) >= 100 and report.tracks_by_length == {2: len(positions)}
    expected = positions[:, 0] @ affine[:, :2].T + affine[:, 2]
    assert np.median(np.linalg.norm(positions[:, 1] - expected, axis=1)) < 0.05


def test_observations_number_the_s1_tracks_first():
    tracks = Tracks(np.array([0, 1, 0, 1, 0, 2]), np.array([0, 0, 1, 1, 2, 2]),
                    np.arange(12.0).reshape(6, 2), [None, "nose_tip", None], ["a", "b", "c"])
    obs = tracks.observations()
    assert obs.track.tolist() == [1, 1, 0, 0, 2, 2]
    assert np.array_equal(obs.xy, tracks.xy) and obs.view.tolist() == [0, 1, 0, 1, 0, 2]


def _two_views(size=(64, 64)):
    image = np.full((size[1], size[0], 3), 128, np.uint8)
    return {"view_00.png": image, "view_01.png": image.copy()}


def _clicks(points, size=(64, 64)):
    return Features(size, {label: {v: np.array(xy, float) for v, xy in pv.items()} for label, pv in points.items()})


def test_a_label_clicked_in_one_view_is_an_input_error():
    features = _clicks({"nose_tip": {"view_00.png": (10, 10)}})
    with pytest.raises(InputError, match=r"features\.nose_tip.*one view|features\.nose_tip.*1 view"):
        refine_clicks(_two_views(), features)


def test_a_click_outside_the_image_is_an_input_error():
    features = _clicks({"chin": {"view_00.png": (10, 10), "view_01.png": (70, 10)}})
    with pytest.raises(InputError, match=r"features\.chin\.view_01\.png.*outside the 64x64"):
        match_points(_two_views(), features)


def test_views_of_different_sizes_are_an_input_error():
    images = _two_views()
    images["view_01.png"] = np.zeros((32, 64, 3), np.uint8)
    features = _clicks({"chin": {"view_00.png": (10, 10), "view_01.png": (10, 10)}})
    with pytest.raises(InputError, match=r"images\[view_01\.png\].*64x32.*view_00\.png is 64x64"):
        build_tracks(images, features)


def test_a_click_in_a_missing_view_is_an_input_error():
    features = _clicks({"chin": {"view_00.png": (10, 10), "view_07.png": (10, 10)}})
    with pytest.raises(InputError, match=r"features\.chin\.view_07\.png.*no such image"):
        refine_clicks(_two_views(), features)


def test_a_point_set_with_no_fundamental_matrix_gives_none_not_an_opencv_error():
    assert fundamental_magsac(np.zeros((10, 2)), np.zeros((10, 2)), 1.0) is None


def test_contrast_normalisation_removes_smooth_shading_and_keeps_texture():
    """Skin-like texture (3 % contrast) under a light that falls off across the face: after
    normalisation the lit and the unlit image agree, though the shading halves the signal."""
    from o3dface.features.tracking import normalised_contrast
    rng = np.random.default_rng(0)
    texture = 150 * (1 + 0.03 * cv2.GaussianBlur(rng.standard_normal((256, 256)).astype(np.float32), (0, 0), 1.5) / 0.19)
    shading = np.linspace(1.0, 0.5, 256, dtype=np.float32)[None, :]
    flat, lit = normalised_contrast([texture, texture * shading], 8.0)
    inner = np.s_[20:-20, 20:-20]
    assert np.corrcoef(flat[inner].ravel(), lit[inner].ravel())[0, 1] > 0.97
    assert flat[inner].std() > 20  # the texture is there, at a usable contrast


def test_sensor_noise_under_jpeg_keeps_most_of_the_clean_capture_s_tracks(tmp_path):
    """JPEG turns sensor noise into blocks that fail weak skin texture in the NCC test
    unless the images are smoothed first."""
    subject, counts = load_subject("sample"), {}
    for name, capture in {"clean": CaptureConditions(),
                          "noisy": CaptureConditions(sensor_noise=2.5, jpeg_quality=85)}.items():
        folder = tmp_path / name
        make_dataset(subject, folder, SynthParams(views=5, yaw_deg=30, noise_px=0.5, size=(768, 768), seed=2,
                                                  capture=capture))
        images = read_images(image_files(folder / "images"))
        tracks = build_tracks(images, read_features(folder / "features.json"))
        s2 = np.array([label is None for label in tracks.labels])
        counts[name] = s2.sum()
        _, errors = _triangulate(tracks, read_cameras(folder / "cameras.json"))
        assert np.median(errors[s2[tracks.track]]) < 1.0
    assert counts["noisy"] >= 0.5 * counts["clean"]  # measured: 0.58; without the smoothing 0.27


def test_s2_tracks_cover_the_face_more_closely_at_2048_than_at_1024(tmp_path):
    """Every pixel size of the tracking is for a 1024-pixel image and scales with it: a
    Harris window and a forward-backward distance held in pixels found finer texture at
    2048² and lost the tracks of the eyelids' creases and the nose's sides."""
    from scipy.spatial import cKDTree
    subject, gaps = load_subject("ict:2"), {}
    capture = CaptureConditions(lighting=True, background="clutter", sensor_noise=2.0, jpeg_quality=90)
    for size in (1024, 2048):
        folder = tmp_path / str(size)
        make_dataset(subject, folder, SynthParams(views=5, yaw_deg=30, noise_px=0.5, size=(size, size), seed=0,
                                                  capture=capture))
        images = read_images(image_files(folder / "images"))
        cameras, landmarks = read_cameras(folder / "cameras.json"), read_landmarks(folder / "landmarks.json")
        tracks = build_tracks(images, read_features(folder / "features.json"))
        points, _ = _triangulate(tracks, cameras)
        points = points[[label is None for label in tracks.labels]]
        centre, radius = face_region(landmarks.points, 1.1)
        face = np.asarray(face_cloud(read_mesh(folder / "scan.ply"), centre, radius, 50_000, seed=0).points)
        gaps[size] = np.percentile(cKDTree(points).query(face)[0], 95)  # scan units
    assert gaps[2048] < 0.95 * gaps[1024]  # measured 0.83; 1.00 with both held at their 1024² pixels
