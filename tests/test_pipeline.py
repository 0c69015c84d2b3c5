"""End to end, from images and clicks only: a small configuration (coarse generic, small texture,
snapshots) reconstructs the sample subject; every output exists, loads and agrees."""
import json

import numpy as np
import open3d as o3d
import pytest

from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.errors import InputError
from o3dface.evaluation.scan import EvaluationParams, evaluate
from o3dface.io import Features, read_cameras, read_features, read_image, read_landmarks, read_mesh
from o3dface.pipeline import ReconstructParams, reconstruct, write_outputs
from o3dface.texture import TextureParams
from o3dface.transforms import fit_similarity

PARAMS = ReconstructParams(generic="coarse", texture=TextureParams(size=256))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    make_dataset(load_subject("sample"), root / "ds", SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(1024, 1024)))
    messages = []
    result = reconstruct(root / "ds" / "images", root / "ds" / "features.json", params=PARAMS,
                         cache_dir=root / "out" / ".stages", progress=messages.append)
    written = write_outputs(result, root / "out", protect=(root / "ds",), snapshot_size=160)
    return root, result, written, messages


def test_every_output_exists_and_loads(run):
    root, result, written, _ = run
    out = root / "out"
    for name in ("head.obj", "head.mtl", "head_texture.png", "head.ply", "head.glb", "cameras.json",
                 "points_s1.ply", "points_s2.ply", "landmarks.json", "report.json"):
        assert (out / name).is_file(), name
    obj = read_mesh(out / "head.obj")
    assert obj.has_textures() and obj.has_triangle_uvs() and len(obj.triangles) == len(result.mesh.triangles)
    assert read_mesh(out / "head.ply").has_vertex_colors()
    assert len(o3d.io.read_triangle_mesh(str(out / "head.glb")).triangles) == len(result.mesh.triangles)
    assert len(o3d.io.read_point_cloud(str(out / "points_s2.ply")).points) == len(result.s2) > 100
    assert set(read_landmarks(out / "landmarks.json").points) == set(result.landmarks)
    report = json.loads((out / "report.json").read_text())
    assert set(report["stages"]) == {"features", "calibration", "deformation", "texture"}
    assert report["calibration_rmse_px"] < 1.0
    assert report["s1_on_surface"] == {}  # clicked labels stay as triangulated
    assert read_image(written["snapshot_textured"]).shape == (160, 480, 3)


def test_progress_is_shown_per_stage(run):
    messages = run[3]
    for i, stage in enumerate(("features", "calibration", "deformation", "texture"), 1):
        assert any(m.startswith(f"[{i}/4] {stage}:") for m in messages)


def test_calibration_matches_ground_truth(run):
    root, result, *_ = run
    truth = read_cameras(root / "ds" / "cameras.json")
    focal_error = abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1)
    assert focal_error < 0.03
    assert read_cameras(root / "out" / "cameras.json").extra["reprojection_rmse_px"] < 1.0


def test_model_projects_onto_the_face_and_matches_the_scan(run):
    """The written head is in the cameras' frame: aligned by camera centres only (no ICP),
    its face-region RMS against the scan is small (loose bound for this small setting)."""
    root, result, *_ = run
    assert _camera_aligned_rms(result, root / "ds") < 0.04


def test_views_renamed_in_shuffled_order_reconstruct_as_well(run, tmp_path):
    """The same images renamed IMG_1000... in shuffled order (and features.json with
    them): the turn is found from the clicks, so the head is as good as from the ordered
    names (face RMS within 10 %), and the outputs keep the user's names."""
    import shutil
    root, result, *_ = run
    names = sorted(p.name for p in (root / "ds" / "images").iterdir())
    renamed = {n: f"IMG_{1000 + int(k)}.png" for n, k in zip(names, np.random.default_rng(1).permutation(len(names)))}
    (tmp_path / "ds" / "images").mkdir(parents=True)
    for old, new in renamed.items():
        shutil.copy(root / "ds" / "images" / old, tmp_path / "ds" / "images" / new)
    features = json.loads((root / "ds" / "features.json").read_text())
    features["features"] = {label: {renamed[v]: xy for v, xy in per_view.items()}
                            for label, per_view in features["features"].items()}
    (tmp_path / "ds" / "features.json").write_text(json.dumps(features))
    shuffled = reconstruct(tmp_path / "ds" / "images", tmp_path / "ds" / "features.json", params=PARAMS,
                           progress=lambda message: None)
    assert set(shuffled.cameras.views) == set(renamed.values())
    turn = [renamed[n] for n in names]
    assert shuffled.report["features"].views in (turn, turn[::-1])
    back = {new: old for old, new in renamed.items()}
    shuffled.cameras = type(shuffled.cameras)(shuffled.cameras.size, shuffled.cameras.K,
                                              {back[v]: view for v, view in shuffled.cameras.views.items()})
    ordered, measured = _camera_aligned_rms(result, root / "ds"), _camera_aligned_rms(shuffled, root / "ds")
    assert measured <= 1.1 * ordered


def _camera_aligned_rms(result, dataset) -> float:
    """Face-region RMS (scan to model, normalised) of `result` aligned to the dataset's
    scan by the camera centres only (no ICP), as the independent check measures it."""
    truth = read_cameras(dataset / "cameras.json")
    views = sorted(truth.views)
    to_truth = fit_similarity(np.array([result.cameras.views[v].centre for v in views]),
                              np.array([truth.views[v].centre for v in views]))
    model = o3d.geometry.TriangleMesh(result.mesh)
    model.vertices = o3d.utility.Vector3dVector(to_truth.apply(np.asarray(model.vertices)))
    scan, lm = read_mesh(dataset / "scan.ply"), read_landmarks(dataset / "landmarks.json")
    model_lm = {k: to_truth.apply(v[None])[0] for k, v in result.landmarks.items()}
    measured = evaluate(model, model_lm, scan, lm.points, lm.head_height, EvaluationParams(samples=50_000, refine=False))
    return measured.scan_to_model.rms


def test_colmap_model_holds_the_calibration_and_the_tracks(run):
    """OUT/colmap/ loads in pycolmap with cameras.json's focal and every S1 and S2 point, each
    with its inlying sightings; COLMAP's own re-projection error agrees with ours."""
    import pycolmap
    root, result, written, _ = run
    model = pycolmap.Reconstruction(str(root / "out" / "colmap"))
    (camera,) = model.cameras.values()
    assert camera.params[0] == pytest.approx(read_cameras(root / "out" / "cameras.json").K[0, 0], rel=1e-12)
    assert len(model.points3D) == len(result.s1) + len(result.s2)
    assert sum(p.track.length() for p in model.points3D.values()) == len(result.sightings.view)
    assert min(p.track.length() for p in model.points3D.values()) >= 2
    assert model.compute_mean_reprojection_error() < 1.0
    assert written["report_html"].stat().st_size > 100_000


def test_resume_reuses_finished_stages(run):
    root, result, *_ = run
    messages = []
    again = reconstruct(root / "ds" / "images", root / "ds" / "features.json", params=PARAMS,
                        cache_dir=root / "out" / ".stages", resume=True, progress=messages.append)
    assert sum("resumed" in m for m in messages) == 4
    np.testing.assert_array_equal(np.asarray(again.mesh.vertices), np.asarray(result.mesh.vertices))


def test_a_run_killed_while_writing_leaves_no_half_written_output(run):
    """Kill `o3dface reconstruct` as soon as its first output appears: every output file
    that exists is whole (writes are atomic), and a resumed run finishes the job."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root = run[0]
    out = root / "killed"
    command = [sys.executable, "-m", "o3dface", "reconstruct", str(root / "ds"), "--generic", "coarse", "--out", str(out)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while process.poll() is None and not (out / "head.obj").exists() and time.time() < deadline:
        time.sleep(0.005)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    for path in out.glob("[!.]*"):  # names starting with "." are atomic_path's temporaries
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix in (".ply", ".obj", ".glb") and not path.name.startswith("points"):
            assert len(o3d.io.read_triangle_mesh(str(path)).triangles) > 0, path
        elif path.suffix == ".png":
            assert read_image(path).size > 0
    resumed = subprocess.run(command + ["--resume"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert resumed.stderr.count("resumed from") == 4
    assert read_mesh(out / "head.obj").has_textures()
    assert not [p.name for p in out.glob(".*") if p.is_file()], "a re-run clears the killed run's temporaries"


def test_triangulation_angle_is_the_angle_between_the_first_and_last_rays():
    from o3dface.calib.observations import Observations
    from o3dface.pipeline import triangulation_angles
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("y", [[-10.0], [0.0], [10.0]], degrees=True).as_matrix()
    t = np.tile([0.0, 0.0, 2.0], (3, 1))  # each camera 2 units from the origin, looking at it
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    sightings = Observations.from_arrays(np.array([0, 1, 2, 1, 0, 2]), np.array([0, 0, 0, 1, 2, 2]),
                                         np.zeros((6, 2)))
    angles = triangulation_angles(points, R, t, sightings)
    assert angles[0] == pytest.approx(20.0)
    assert angles[1] == 0.0 and angles[2] == 0.0  # seen once; not reconstructed


def test_a_view_without_any_labelled_point_is_left_out_and_said(run):
    """A photo where no label was clicked or found cannot be placed: it is left out,
    with a line naming it, and the other views reconstruct."""
    from dataclasses import replace as with_fields
    from o3dface.io import read_features
    root, *_ = run
    clicks = read_features(root / "ds" / "features.json")
    dropped = max(clicks.views())
    kept = with_fields(clicks, points={label: {v: xy for v, xy in per_view.items() if v != dropped}
                                       for label, per_view in clicks.points.items()})
    messages = []
    result = reconstruct(root / "ds" / "images", kept, params=PARAMS, progress=messages.append)
    assert sorted(result.cameras.views) == sorted(v for v in clicks.views() if v != dropped)
    assert any(dropped in m and "left out" in m for m in messages)


def test_a_nose_tip_whose_clicks_disagree_is_found_on_the_face_s_points(run):
    """Nose-tip clicks scattered 25-40 px in every view: the tip is not reconstructed
    from them (the deformation, which needs it, failed on that); it is placed on the S2
    points, with a warning, near where the good clicks put it."""
    root, good, *_ = run
    clicks = read_features(root / "ds" / "features.json")
    rng = np.random.default_rng(3)
    angle = rng.uniform(0, 2 * np.pi, len(clicks.points["nose_tip"]))
    offsets = rng.uniform(25, 40, len(angle))[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    scattered = {view: xy + offset for (view, xy), offset in zip(clicks.points["nose_tip"].items(), offsets)}
    messages = []
    result = reconstruct(root / "ds" / "images", Features(clicks.size, {**clicks.points, "nose_tip": scattered}),
                         params=PARAMS, progress=messages.append)
    assert any("nose tip's sightings lay too far apart" in w for w in result.report["warnings"])
    assert any(m.startswith("warning: the nose tip") for m in messages)
    others = [label for label in good.s1 if label != "nose_tip"]
    to_good = fit_similarity(np.array([result.s1[k] for k in others]), np.array([good.s1[k] for k in others]))
    eyes = np.linalg.norm(good.s1["left_eye_outer"] - good.s1["right_eye_outer"])
    assert np.linalg.norm(to_good.apply(result.s1["nose_tip"][None])[0] - good.s1["nose_tip"]) < 0.1 * eyes


def test_a_view_whose_camera_the_calibration_does_not_determine_is_left_out(run, monkeypatch):
    """The calibration's verdict (`calib.stage.unfitted_views`, tested on its own) made to
    name view_08.png once: `reconstruct` says so, leaves it out and calibrates the
    other eight again."""
    import o3dface.calib.stage as stage
    root = run[0]
    seen, real = [], stage.unfitted_views

    def view_08_once(calibration, tracks):
        seen.append(list(tracks.views))
        return {"view_08.png": "3 of its 900 sightings fit the calibration"} if len(seen) == 1 else \
            real(calibration, tracks)
    monkeypatch.setattr(stage, "unfitted_views", view_08_once)
    messages = []
    result = reconstruct(root / "ds" / "images", root / "ds" / "features.json", params=PARAMS,
                         progress=messages.append)
    assert "view_08.png" in seen[0] and len(seen) == 2 and "view_08.png" not in seen[1]
    assert sorted(result.cameras.views) == sorted(v for v in seen[0] if v != "view_08.png")
    assert any(m.startswith("warning: view_08.png left out: 3 of its 900 sightings") for m in messages)
    assert result.report["warnings"][0].startswith("view_08.png left out")


@pytest.mark.parametrize("source, named, advice", [
    (None, "features", False),
    ({"detector": "mediapipe.face_mesh", "version": "0.10.14"}, "the landmarks found in the photographs", True)])
def test_labels_the_deformation_needs_and_lacks_are_named_with_where_they_came_from(source, named, advice):
    photos = {f"v{i}.png": np.zeros((64, 64, 3), np.uint8) for i in range(3)}
    points = {label: {name: np.array([10.0 + i, 20.0]) for name in photos}
              for i, label in enumerate(("right_eye_outer", "left_eye_inner", "left_eye_outer", "nose_tip",
                                         "mouth_left"))}
    with pytest.raises(InputError) as refused:
        reconstruct(photos, Features((64, 64), points, source), progress=lambda message: None)
    assert refused.value.source == named
    assert "right_eye_inner, mouth_right missing" in refused.value.problem
    assert ("add a photograph facing the camera" in refused.value.problem) == advice
