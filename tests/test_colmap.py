"""The pycolmap reference: its own run on rendered views recovers the true focal, its
mapper fed with exact correspondences recovers it almost exactly, the comparison
measures known differences, and input it cannot use is refused with a clear error."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from o3dface.calib.colmap import ColmapParams, colmap_calibrate, colmap_from_matches, compare
from o3dface.calib.observations import Observations
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.errors import DegenerateInputError, ImageError, InputError, OutputError
from o3dface.io import Cameras, View, read_cameras, read_mesh, write_image
from o3dface.transforms import Similarity

# At 512x512 the sample's skin gives SIFT too few keypoints (focal off by 14 %); at
# 640x640 pycolmap's focal is +1.0 % and its worst view rotation 0.32 degree (measured).
DATASET = SynthParams(views=7, yaw_deg=35.0, size=(640, 640))
FOCAL_TOLERANCE_PCT = 3.0
ROTATION_TOLERANCE_DEG = 1.0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("colmap") / "ds"
    make_dataset(load_subject("sample"), out, DATASET)
    return out


@pytest.fixture(scope="module")
def truth(dataset) -> Cameras:
    return read_cameras(dataset / "cameras.json")


@pytest.fixture(scope="module")
def sift_run(dataset, truth, tmp_path_factory):
    work = tmp_path_factory.mktemp("work")
    before = sorted(p.name for p in (dataset / "images").iterdir())
    result = colmap_calibrate(dataset / "images", sorted(truth.views), work_dir=work)
    return result, before, sorted(p.name for p in (dataset / "images").iterdir()), work


def projected_observations(dataset, truth, n_points=400, drop=0.2, seed=0) -> tuple[Observations, np.ndarray]:
    """Exact sightings of scan vertices in the true cameras, a random `drop` of them removed."""
    rng = np.random.default_rng(seed)
    scan = np.asarray(read_mesh(dataset / "scan.ply").vertices)
    X = scan[rng.choice(len(scan), n_points, replace=False)]
    views = sorted(truth.views)
    xy = np.stack([truth.project(v, X) for v in views])
    view, track = np.meshgrid(np.arange(len(views)), np.arange(n_points), indexing="ij")
    keep = rng.random(view.size) >= drop
    return Observations.from_arrays(view.ravel()[keep], track.ravel()[keep], xy.reshape(-1, 2)[keep]), X


def moved(cameras: Cameras, S: Similarity) -> Cameras:
    """The same cameras in a world moved by X' = S(X): R' = R Rsᵀ, t' = s t - R' ts."""
    views = {}
    for name, v in cameras.views.items():
        R = v.R @ S.R.T
        views[name] = View(R, S.scale * v.t - R @ S.t)
    return Cameras(cameras.size, cameras.K, views)


def test_pycolmap_registers_every_view_with_the_true_focal(sift_run, truth):
    result, *_ = sift_run
    assert result.registered == len(truth.views) == len(result.cameras.views)
    errors = compare(truth, result.cameras)
    assert abs(errors.focal_diff_pct) < FOCAL_TOLERANCE_PCT
    assert errors.rotation_diff_deg.max() < ROTATION_TOLERANCE_DEG
    assert set(result.timings) == {"features", "matching", "mapping"} and len(result.points) > 50


def test_pycolmap_principal_point_is_the_image_centre_in_our_pixels(sift_run):
    result, *_ = sift_run
    w, h = DATASET.size
    assert result.cameras.K[0, 2] == (w - 1) / 2 and result.cameras.K[1, 2] == (h - 1) / 2
    assert result.cameras.extra["colmap"]["params"][1:] == [w / 2, h / 2]


def test_pycolmap_run_leaves_no_files_behind(sift_run):
    _, before, after, work = sift_run
    assert before == after and list(work.iterdir()) == []


def test_mapper_on_exact_matches_recovers_focal_poses_and_points(dataset, truth):
    observations, X = projected_observations(dataset, truth)
    result = colmap_from_matches(observations, truth.size, sorted(truth.views))
    assert result.registered == len(truth.views)
    errors = compare(truth, result.cameras, reference_points=X, ours_points=result.points)
    assert abs(errors.focal_diff_pct) < 1.0
    assert errors.rotation_diff_deg.max() < 0.05
    assert np.isfinite(result.points).all(axis=1).mean() > 0.95
    assert errors.point_rms_rel < 1e-3  # row by row: each track is its own 3D point


def test_compare_sees_no_difference_in_a_moved_copy(truth):
    S = Similarity(2.5, Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix(),
                   np.array([1.0, -2.0, 0.5]))
    points = np.random.default_rng(1).normal(size=(30, 3))
    result = compare(moved(truth, S), truth, reference_points=S.apply(points), ours_points=points)
    assert abs(result.focal_diff_pct) < 1e-9
    assert result.rotation_diff_deg.max() < 1e-5 and result.relative_rotation_diff_deg.max() < 1e-5
    assert result.centre_rms_rel < 1e-9 and result.point_rms_rel < 1e-9
    assert result.similarity.scale == pytest.approx(1 / 2.5)


def test_compare_measures_a_known_perturbation(truth):
    names = sorted(truth.views)
    turn = Rotation.from_rotvec([0.0, 0.0, np.radians(1.0)]).as_matrix()  # about the optical axis
    views = dict(truth.views)
    v = views[names[2]]
    views[names[2]] = View(turn @ v.R, turn @ v.t)  # same centre, rolled by 1 degree
    perturbed = Cameras(truth.size, truth.K * np.array([[1.02], [1.02], [1.0]]), views)
    result = compare(truth, perturbed)
    assert result.focal_diff_pct == pytest.approx(2.0, abs=1e-9)
    assert result.rotation_diff_deg[2] == pytest.approx(1.0, abs=1e-6)
    assert np.delete(result.rotation_diff_deg, 2).max() < 1e-6
    assert result.relative_rotation_diff_deg.max() == pytest.approx(1.0, abs=1e-6)
    assert result.centre_rms_rel < 1e-9


def test_compare_point_rms_row_by_row_and_to_the_nearest_point(truth):
    points = np.random.default_rng(2).normal(size=(50, 3))
    shifted = points + [0.0, 0.03, 0.04]  # 0.05 away
    row_by_row = compare(truth, truth, reference_points=points, ours_points=shifted)
    assert row_by_row.point_rms == pytest.approx(0.05)
    dense = np.vstack([points, points + 5.0])  # a denser reference holding every point
    nearest = compare(truth, truth, reference_points=dense, ours_points=points[:20])
    assert nearest.point_rms == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kind", ["blank", "noise"])
def test_images_without_common_structure_are_degenerate(tmp_path, kind):
    rng = np.random.default_rng(0)
    names = [f"v{i}.png" for i in range(4)]
    for name in names:
        image = (np.full((200, 200, 3), 128, np.uint8) if kind == "blank"
                 else rng.integers(0, 256, (200, 200, 3)).astype(np.uint8))
        write_image(tmp_path / name, image)
    with pytest.raises(DegenerateInputError, match=str(tmp_path)):
        colmap_calibrate(tmp_path, names)
    assert sorted(p.name for p in tmp_path.iterdir()) == names


def test_tracks_shared_by_no_two_views_are_degenerate():
    view = np.repeat(np.arange(4), 30)
    observations = Observations.from_arrays(view, np.arange(120), np.random.default_rng(3).random((120, 2)) * 500)
    with pytest.raises(DegenerateInputError, match="observations"):
        colmap_from_matches(observations, (640, 640), [f"v{i}.png" for i in range(4)])


def test_bad_arguments_are_refused(tmp_path, dataset, truth):
    with pytest.raises(ImageError, match="not found"):
        colmap_calibrate(tmp_path / "missing", ["a.png", "b.png"])
    with pytest.raises(InputError, match="camera_model"):
        colmap_calibrate(dataset / "images", sorted(truth.views), params=ColmapParams(camera_model="OPENCV"))
    with pytest.raises(OutputError):
        colmap_calibrate(dataset / "images", sorted(truth.views), work_dir=dataset / "images")
