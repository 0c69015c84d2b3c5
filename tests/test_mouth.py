"""The inside of the mouth: placed by the nine labels, hidden behind the lips, of a
reconstruction's mesh quality, and what brings a parted mouth's scan closer."""
from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from scipy.spatial.transform import Rotation

from bench.bench_conditions import camera_aligned_face_errors
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.filters.mouth import add_mouth_interior, load_mouth_interior
from o3dface.filters.quality import measure
from o3dface.head import load_generic
from o3dface.io import read_cameras, read_landmarks, read_mesh
from o3dface.pipeline import ReconstructParams, reconstruct
from o3dface.texture import TextureParams
from o3dface.transforms import Similarity


def test_the_interior_follows_the_labels_by_their_similarity():
    generic, interior = load_generic("dense"), load_mouth_interior()
    moved = Similarity(0.37, Rotation.from_euler("xyz", [10, -25, 5], degrees=True).as_matrix(), np.array([3.0, -1.0, 40.0]))
    mesh = o3d.geometry.TriangleMesh(generic.mesh)
    mesh.vertices = o3d.utility.Vector3dVector(moved.apply(generic.vertices))
    landmarks = {label: moved.apply(p[None])[0] for label, p in interior.landmarks.items()}
    before = np.asarray(mesh.vertices).copy()
    out, report = add_mouth_interior(mesh, landmarks, interior)
    n = len(before)
    assert np.array_equal(np.asarray(mesh.vertices), before)  # the input is left as it was
    assert (report.vertices, report.triangles) == (len(interior.vertices), len(interior.triangles))
    assert np.allclose(np.asarray(out.vertices)[:n], before)
    assert np.allclose(np.asarray(out.vertices)[n:], moved.apply(interior.vertices), atol=1e-9)
    assert np.array_equal(np.asarray(out.triangles)[len(generic.mesh.triangles):], interior.triangles + n)
    assert report.label_rms < 1e-9 and report.labels == 9


def test_the_interior_is_hidden_behind_the_generic_lips():
    generic = load_generic("dense")
    labels = generic.landmark_positions()
    out, report = add_mouth_interior(generic.mesh, labels, load_mouth_interior())
    inside = np.asarray(out.vertices)[len(generic.mesh.vertices):]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(generic.mesh))
    front = 50.0
    rays = np.hstack([inside[:, :2], np.full((len(inside), 1), front), np.tile([0.0, 0.0, -1.0], (len(inside), 1))])
    lips = front - scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    assert np.isfinite(lips).all()  # every inner vertex lies behind the face seen from the front
    assert np.quantile(lips - inside[:, 2], 0.95) > 0.1 and np.mean(inside[:, 2] < lips + 0.02) > 0.97
    mouth = (labels["mouth_left"] + labels["mouth_right"]) / 2
    width = np.linalg.norm(labels["mouth_left"] - labels["mouth_right"])
    assert np.abs(inside[:, 0] - mouth[0]).max() < 0.6 * width and np.abs(inside[:, 1] - mouth[1]).max() < 0.25 * width


def test_the_interior_keeps_a_reconstructions_mesh_quality():
    interior = load_mouth_interior()
    sheet = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(interior.vertices),
                                      o3d.utility.Vector3iVector(interior.triangles))
    quality = measure(sheet)
    assert sheet.is_edge_manifold() and sheet.is_orientable()
    assert quality.max_radius_edge_ratio <= 1.9


def test_without_a_label_it_is_placed_by_the_others_and_without_a_mouth_corner_not_at_all():
    generic, interior = load_generic("coarse"), load_mouth_interior()
    landmarks = generic.landmark_positions()
    del landmarks["chin"]
    out, report = add_mouth_interior(generic.mesh, landmarks, interior)
    assert report.labels == 8 and len(out.vertices) == len(generic.mesh.vertices) + len(interior.vertices)
    del landmarks["mouth_left"]
    out, report = add_mouth_interior(generic.mesh, landmarks, interior)
    assert report is None and out is generic.mesh


@pytest.mark.parametrize("spec", ["ict:118"])
def test_a_parted_mouth_is_reconstructed_closer_to_its_scan(tmp_path, spec):
    """ict:118's lips part: its scan's inner lips lie up to a centimetre behind a closed
    mouth, 3 % of the face's samples and most of its squared error (640x480, 9 views)."""
    make_dataset(load_subject(spec), tmp_path / "ds", SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(640, 480)))
    params = ReconstructParams(texture=TextureParams(size=128))
    truth, scan = read_cameras(tmp_path / "ds" / "cameras.json"), read_mesh(tmp_path / "ds" / "scan.ply")
    rms = {}
    for inside in (True, False):  # the second run takes the features and calibration from the first's cache
        result = reconstruct(tmp_path / "ds" / "images", tmp_path / "ds" / "features.json",
                             params=replace(params, mouth_interior=inside), cache_dir=tmp_path / "stages",
                             resume=True, progress=lambda message: None)
        rms[inside] = camera_aligned_face_errors(result.mesh, result.cameras, truth, scan,
                                                 read_landmarks(tmp_path / "ds" / "landmarks.json"), samples=50_000)
        assert (result.report["mouth_interior"] is not None) == inside
    # measured 0.0149 -> 0.0113 (0.0116 -> 0.0057 at 1024²), the error where two views see the face unchanged
    assert rms[True]["rms"] < 0.85 * rms[False]["rms"]
    assert rms[True]["unseen_share"] < rms[False]["unseen_share"] - 0.15
    assert rms[True]["rms_seen"] < 1.05 * rms[False]["rms_seen"]


@pytest.mark.parametrize("flag, inside", [([], True), (["--no-mouth-interior"], False)])
def test_the_command_line_leaves_the_interior_out_on_request(monkeypatch, tmp_path, flag, inside):
    import o3dface.cli as cli
    asked = {}
    monkeypatch.setattr(cli, "_reconstruct", lambda folder, features, generic, out, resume, params: asked.update(params=params) or {})
    assert cli.main(["reconstruct", str(tmp_path), *flag, "--out", str(tmp_path / "out")]) == 0
    assert asked["params"].mouth_interior is inside
