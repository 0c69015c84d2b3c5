"""A slice of the capture grid (`bench/bench_grid.py`) end to end: captures away from the
standard one reconstruct, every clicked label among the S1 points, the model close to the
scan. Small images (768x768) and the coarse generic head keep it quick; the bounds are
the grid's goals for the harder captures, with room for the smaller images."""
import numpy as np
import pytest

from bench.bench_conditions import camera_aligned_face_rms
from o3dface.capture.conditions import conditions_from
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.io import read_cameras, read_features, read_landmarks, read_mesh
from o3dface.pipeline import ReconstructParams, reconstruct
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
    rms = camera_aligned_face_rms(result.mesh, result.cameras, truth, read_mesh(folder / "scan.ply"),
                                  read_landmarks(folder / "landmarks.json"), samples=50_000)
    assert rms < 0.02
