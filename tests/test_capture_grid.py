"""A slice of the capture grid (`bench/bench_grid.py`) end to end: captures away from the
standard one reconstruct, every clicked label among the S1 points, the model close to the
scan. Small images (768x768) and the coarse generic head keep it quick; the bounds are
the grid's goals for the harder captures, with room for the smaller images. Also the
grid's split of the error between the surface the views see and the surface they do not,
small images tracked enlarged, large ones reduced and small faces at their own scale."""
import re
from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from bench.bench_conditions import camera_aligned_face_errors
from o3dface.capture.conditions import conditions_from
from o3dface.capture.synth import SynthParams, dataset_cameras, load_subject, make_dataset
from o3dface.errors import DegenerateInputError
from o3dface.features.tracking import FACE_SPAN_PX
from o3dface.io import read_cameras, read_features, read_landmarks, read_mesh
from o3dface.pipeline import ReconstructParams, reconstruct
from o3dface.raycasting import float_tensor, mesh_scene
from o3dface.texture import TextureParams
from o3dface.transforms import fit_similarity

PARAMS = ReconstructParams(generic="coarse", texture=TextureParams(size=128))
CAPTURES = {
    # 3 px of click noise (std per coordinate) and 3 misclicks 10-30 px off: main lost every label
    "noisy_clicks": SynthParams(views=9, yaw_deg=40.0, noise_px=3.0, size=(768, 768),
                                capture=conditions_from(click_outliers=3)),
    # the camera 20 degrees above eye level: the chin is hidden, the nose tip was lost
    "from_above": SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, pitch_deg=20.0, size=(768, 768)),
    # five views over +-30 degrees
    "five_views": SynthParams(views=5, yaw_deg=30.0, noise_px=0.5, size=(768, 768)),
}


@pytest.fixture(scope="module", params=list(CAPTURES))
def run(request, tmp_path_factory):
    folder = tmp_path_factory.mktemp(request.param)
    make_dataset(load_subject("sample"), folder, CAPTURES[request.param])
    return folder, reconstruct(folder / "images", folder / "features.json", params=PARAMS, progress=lambda m: None)


def test_every_clicked_label_is_reconstructed_near_its_landmark(run):
    folder, result = run
    clicked = read_features(folder / "features.json").points
    assert set(result.s1) == set(clicked)
    truth = read_cameras(folder / "cameras.json")
    views = sorted(truth.views)
    to_truth = fit_similarity(np.array([result.cameras.views[v].centre for v in views]),
                              np.array([truth.views[v].centre for v in views]))
    landmarks = read_landmarks(folder / "landmarks.json")
    error = [np.linalg.norm(to_truth.apply(p[None])[0] - landmarks.points[k]) for k, p in result.s1.items()]
    # normalised (head height 2): within 0.02, a few pixels of these images
    assert 2 * np.median(error) / landmarks.head_height < 0.02


def test_the_model_lies_on_the_scan_and_the_focal_length_is_found(run):
    folder, result = run
    truth = read_cameras(folder / "cameras.json")
    assert abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1) < 0.01
    rms = camera_aligned_face_errors(result.mesh, result.cameras, truth, read_mesh(folder / "scan.ply"),
                                     read_landmarks(folder / "landmarks.json"), samples=50_000)["rms"]
    assert rms < 0.02


def test_small_images_are_tracked_enlarged(tmp_path):
    """At 640x480 the tracker, its sizes scaled down with the image, lost the focal length
    by per cents on ICT heads (ict:101 3.2 %); tracked at twice the size (`min_side_px`),
    within 1 % (the grid's 21 heads at 640x480: median 0.57 -> 0.29 %, max 4.39 -> 1.78 %)."""
    make_dataset(load_subject("ict:101"), tmp_path, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(640, 480)))
    truth = read_cameras(tmp_path / "cameras.json")
    errors = {}
    for side in (0, 768):
        tracking = replace(PARAMS.features.tracking, min_side_px=side)
        params = replace(PARAMS, features=replace(PARAMS.features, tracking=tracking))
        result = reconstruct(tmp_path / "images", tmp_path / "features.json", params=params, progress=lambda m: None)
        errors[side] = abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1)
    assert errors[768] < 0.01 and errors[768] < errors[0] / 2  # measured 0.32 % against 3.18 %


def test_enlarged_images_keep_the_original_spacing_of_corners(tmp_path):
    """Enlarged, 640x480 had kept its corners as far apart as the enlarged pixels say: half
    the tracks of 1024², the cameras tilted against the head. ict:108, the grid's worst
    head there: spaced as the original (the rule) against as the enlargement (twice the
    distance), 7,412 tracks against 3,641 and the face RMS aligned by the cameras 0.0119
    against 0.0173 with the coarse generic head (the grid, dense head: 0.0072 / 0.0138)."""
    make_dataset(load_subject("ict:108"), tmp_path, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(640, 480)))
    truth, scan = read_cameras(tmp_path / "cameras.json"), read_mesh(tmp_path / "scan.ply")
    landmarks = read_landmarks(tmp_path / "landmarks.json")
    rms, tracks = {}, {}
    for factor in (1, 2):
        tracking = replace(PARAMS.features.tracking, min_distance_px=factor * PARAMS.features.tracking.min_distance_px)
        params = replace(PARAMS, features=replace(PARAMS.features, tracking=tracking))
        result = reconstruct(tmp_path / "images", tmp_path / "features.json", params=params, progress=lambda m: None)
        rms[factor] = camera_aligned_face_errors(result.mesh, result.cameras, truth, scan, landmarks, samples=50_000)["rms"]
        tracks[factor] = result.report["s2_points"]
    assert tracks[1] > 1.6 * tracks[2], tracks
    assert rms[1] < 0.8 * rms[2], rms


def test_large_images_are_tracked_at_the_face_s_scale_reduced_and_lose_nothing(tmp_path):
    """Above `max_side_px` the tracking's cost grows with the pixels and its accuracy, in
    angle, no longer does: tracked reduced until the face spans as in a standard capture
    of that size (here 1536x1152 with the cap at 1024, as a phone's 4000x3000 under 2048),
    the positions mapped back into the images' pixels, the cameras and the head about as
    good as from the whole images, and the console says so."""
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=5, yaw_deg=30.0, noise_px=0.5, size=(1536, 1152)))
    truth, scan = read_cameras(tmp_path / "cameras.json"), read_mesh(tmp_path / "scan.ply")
    landmarks = read_landmarks(tmp_path / "landmarks.json")
    focal, rms, said = {}, {}, {}
    for side in (0, 1024):
        tracking = replace(PARAMS.features.tracking, max_side_px=side)
        params = replace(PARAMS, features=replace(PARAMS.features, tracking=tracking))
        messages = []
        result = reconstruct(tmp_path / "images", tmp_path / "features.json", params=params, progress=messages.append)
        focal[side] = abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1)
        rms[side] = camera_aligned_face_errors(result.mesh, result.cameras, truth, scan, landmarks, samples=50_000)["rms"]
        said[side] = [m for m in messages if "tracked reduced to" in m]
    clicks = read_features(tmp_path / "features.json")
    span = np.median([np.ptp([per_view[v] for per_view in clicks.points.values() if v in per_view], axis=0).max()
                      for v in clicks.views()])
    assert not said[0] and len(said[1024]) == 1
    w, h = map(int, re.search(r"tracked reduced to (\d+)x(\d+)", said[1024][0]).groups())
    assert abs(w / 1536 - FACE_SPAN_PX / span) < 0.01 and abs(h / w - 0.75) < 0.01  # the labels as clicked, not refined
    # measured: focal error 0.43 % against 0.07 %, face RMS 0.0071 against 0.0081 (5 views)
    assert focal[1024] < 0.01 and rms[1024] < 1.2 * rms[0], (focal, rms)


def test_a_face_small_in_its_frame_is_tracked_at_its_own_scale(tmp_path, monkeypatch):
    """A webcam's 1920x1080 with the head a third of the frame (the labels spanning 180 px):
    sized for the image, the tracker's windows and spacing left a few hundred tracks and
    no camera (9 views over ±40°: face RMS 0.1154, focal error 5.44 %, accepted); at the
    face's scale (`FACE_LIMIT`) the capture reconstructs."""
    import o3dface.features.tracking as tracking
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=5, yaw_deg=30.0, noise_px=0.5, size=(1920, 1080),
                                                               fill=0.3))
    truth = read_cameras(tmp_path / "cameras.json")
    result = reconstruct(tmp_path / "images", tmp_path / "features.json", params=PARAMS, progress=lambda m: None)
    rms = camera_aligned_face_errors(result.mesh, result.cameras, truth, read_mesh(tmp_path / "scan.ply"),
                                     read_landmarks(tmp_path / "landmarks.json"), samples=50_000)["rms"]
    assert abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1) < 0.02 and rms < 0.03  # measured 1.02 %, 0.0237
    monkeypatch.setattr(tracking, "FACE_LIMIT", np.inf)  # sized for the image, as before
    with pytest.raises(DegenerateInputError, match="no real camera"):
        reconstruct(tmp_path / "images", tmp_path / "features.json", params=PARAMS, progress=lambda m: None)


@pytest.fixture(scope="module")
def parted_lips():
    """ict:118, whose lips part (its scan holds surface inside the mouth), and its true cameras."""
    subject = load_subject("ict:118")
    return subject, dataset_cameras(subject.landmarks, subject.scan, SynthParams(views=9, yaw_deg=40.0, size=(512, 512)))


def _moved(mesh, where, distance):
    """A copy of `mesh` whose vertices `where` moved `distance` along their normals."""
    out = o3d.geometry.TriangleMesh(mesh)
    out.compute_vertex_normals()
    vertices = np.asarray(out.vertices) + distance * where[:, None] * np.asarray(out.vertex_normals)
    out.vertices = o3d.utility.Vector3dVector(vertices)
    return out


def test_the_error_on_surface_no_two_views_see_is_told_apart(parted_lips):
    subject, cameras = parted_lips
    scan, step = subject.scan, 0.01 * subject.landmarks.head_height
    scan.compute_vertex_normals()
    V, N = np.asarray(scan.vertices), np.asarray(scan.vertex_normals)
    # pockets: vertices whose normal meets the scan again within 1 cm (inside the lips, the nostrils)
    hits = mesh_scene(scan).cast_rays(float_tensor(np.hstack([V + 1e-3 * N, N])))["t_hit"].numpy()
    pocket = (hits < 1.0).astype(float)
    hidden = camera_aligned_face_errors(_moved(scan, pocket, -step), cameras, cameras, scan, subject.landmarks,
                                        samples=60_000)
    assert hidden["unseen_fraction"] < 0.1  # the pockets are a small part of the face...
    assert hidden["unseen_share"] > 0.5  # ...that holds most of the error
    everywhere = camera_aligned_face_errors(_moved(scan, np.ones(len(V)), step), cameras, cameras, scan,
                                            subject.landmarks, samples=60_000)
    assert everywhere["unseen_share"] == pytest.approx(everywhere["unseen_fraction"], abs=0.03)
    assert everywhere["rms_seen"] == pytest.approx(everywhere["rms"], rel=0.05)


def test_five_views_of_the_sample_give_a_mesh_without_skinny_facets(tmp_path):
    """The grid's second seed of 5 views over ±30° left two caps by a labelled eye corner
    (radius-edge 2.94): their quad folded by 25-35°, too much for the rounds' flips; the
    cleanup's flips reach it (`ImproveParams.cleanup_flip_dihedral_deg`)."""
    from o3dface.filters.quality import measure
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=5, yaw_deg=30.0, noise_px=0.5, size=(1024, 1024),
                                                               seed=1))
    result = reconstruct(tmp_path / "images", tmp_path / "features.json", progress=lambda m: None)
    assert measure(result.mesh).max_radius_edge_ratio <= 2.0
