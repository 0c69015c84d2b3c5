"""Synthetic datasets: ground truth that reprojects exactly, hidden labels omitted,
click noise of the asked size, reproducible subjects, no overwriting."""
import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from o3dface.capture.synth import (SAMPLE_DIR, SynthParams, ict_subject, load_subject, make_dataset,
                                   range_scan_surface, visible_clicks)
from o3dface.errors import InputError, OutputError
from o3dface.io import read_cameras, read_features, read_image, read_landmarks, read_mesh
from o3dface.render import RenderParams, raycast

PROFILE = SynthParams(views=3, yaw_deg=90.0, size=(256, 256))


@pytest.fixture(scope="module")
def ict_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ict") / "ds"
    make_dataset(ict_subject(3), out, PROFILE)
    return out


def _reprojection_errors(out):
    cameras, features = read_cameras(out / "cameras.json"), read_features(out / "features.json")
    landmarks = read_landmarks(out / "landmarks.json")
    return np.array([np.linalg.norm(cameras.project(view, landmarks.points[label][None])[0] - xy)
                     for label, per_view in features.points.items() for view, xy in per_view.items()])


def test_images_exist_with_the_asked_size(ict_dataset):
    names = sorted(p.name for p in (ict_dataset / "images").iterdir())
    assert names == ["view_00.png", "view_01.png", "view_02.png"]
    assert all(read_image(ict_dataset / "images" / n).shape == (256, 256, 3) for n in names)


def test_noise_free_clicks_are_the_projected_landmarks(ict_dataset):
    errors = _reprojection_errors(ict_dataset)
    assert len(errors) >= 12 and errors.max() < 0.5


def test_cameras_project_the_scan_onto_the_head_in_the_images(ict_dataset):
    cameras = read_cameras(ict_dataset / "cameras.json")
    scan = read_mesh(ict_dataset / "scan.ply")
    for view in cameras.views:
        image = read_image(ict_dataset / "images" / view)
        pix = np.rint(cameras.project(view, np.asarray(scan.vertices)[::20])).astype(int)
        pix = pix[np.all((pix >= 0) & (pix < 256), axis=1)]
        assert len(pix) > 100
        background = (image.min(axis=2) >= 250).astype(np.uint8)
        to_head = cv2.distanceTransform(background, cv2.DIST_L2, 5)  # px from a head pixel
        assert to_head[pix[:, 1], pix[:, 0]].max() <= 1.0  # silhouette vertices may round outside


def _seen(dataset, subject) -> dict[str, set[str]]:
    """view -> the labels the depth test finds visible in it."""
    cameras = read_cameras(dataset / "cameras.json")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(subject.mesh))
    return {view: set(visible_clicks(subject.landmarks, cameras, view, scene)) for view in cameras.views}


def test_profile_views_omit_the_far_side_labels_and_keep_the_near_side(ict_dataset):
    seen = _seen(ict_dataset, ict_subject(3))
    assert {"left_eye_outer", "mouth_left"}.isdisjoint(seen["view_00.png"])  # camera on the subject's right
    assert {"right_eye_outer", "mouth_right"}.isdisjoint(seen["view_02.png"])
    assert {"right_eye_outer", "nose_bridge"} <= seen["view_00.png"]
    assert {"left_eye_outer", "nose_bridge"} <= seen["view_02.png"]
    assert len(seen["view_01.png"]) == 9


def test_omitted_labels_are_behind_the_rendered_surface(ict_dataset):
    subject = ict_subject(3)
    cameras = read_cameras(ict_dataset / "cameras.json")
    seen = _seen(ict_dataset, subject)
    for name, view in cameras.views.items():
        depth = raycast(subject.mesh, cameras.K, view.R, view.t, RenderParams(PROFILE.size)).depth
        for label, X in subject.landmarks.points.items():
            if label in seen[name]:
                continue
            col, row = np.rint(cameras.project(name, X[None])[0]).astype(int)
            nearest = depth[row - 1:row + 2, col - 1:col + 2].min()  # the occluder may cover part of the pixel
            assert nearest < X @ view.R[2] + view.t[2] - 0.3  # at least 3 mm in front of it


def test_labels_seen_in_one_view_only_are_left_out(ict_dataset):
    features = read_features(ict_dataset / "features.json")
    seen = _seen(ict_dataset, ict_subject(3))
    views_of = {label: {v for v, labels in seen.items() if label in labels} for label in set().union(*seen.values())}
    assert {label for label, views in views_of.items() if len(views) >= 2} == set(features.points)
    assert any(len(views) == 1 for views in views_of.values())


def test_click_noise_has_the_asked_standard_deviation(tmp_path):
    subject = ict_subject(4)
    params = SynthParams(views=40, yaw_deg=30.0, size=(96, 96))
    make_dataset(subject, tmp_path / "clean", params)
    make_dataset(subject, tmp_path / "noisy", SynthParams(**{**params.__dict__, "noise_px": 1.5, "seed": 7}))
    clean, noisy = (read_features(tmp_path / d / "features.json").points for d in ("clean", "noisy"))
    diffs = np.array([noisy[label][view] - xy for label, per_view in clean.items() for view, xy in per_view.items()])
    assert len(diffs) > 300
    assert np.std(diffs) == pytest.approx(1.5, rel=0.1)
    assert np.abs(diffs.mean(axis=0)).max() < 0.3


def test_same_seed_same_head_distinct_seeds_distinct_heads():
    a, b, c = ict_subject(11), ict_subject(11), ict_subject(12)
    Va, Vb, Vc = (np.asarray(s.mesh.vertices) for s in (a, b, c))
    assert np.array_equal(Va, Vb)
    assert np.array_equal(np.asarray(a.mesh.textures[0]), np.asarray(b.mesh.textures[0]))
    assert np.sqrt(np.mean(np.sum((Va - Vc) ** 2, axis=1))) > 0.3  # cm
    assert np.abs(np.asarray(a.mesh.textures[0]).astype(int) - np.asarray(c.mesh.textures[0])).mean() > 5


def test_ict_landmarks_are_on_the_right_sides():
    points = ict_subject(5).landmarks.points
    assert points["right_eye_outer"][0] < points["right_eye_inner"][0] < 0 < points["left_eye_inner"][0]
    assert points["mouth_right"][0] < 0 < points["mouth_left"][0]
    assert points["chin"][1] < points["mouth_left"][1] < points["nose_tip"][1] < points["nose_bridge"][1]


def test_refuses_a_non_empty_folder_that_is_not_a_synth_output(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a synth output"):
        make_dataset(ict_subject(1), tmp_path, SynthParams(views=1, size=(32, 32)))
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_rewrites_a_previous_output_and_drops_stale_views(tmp_path):
    subject = ict_subject(1)
    make_dataset(subject, tmp_path, SynthParams(views=3, size=(32, 32)))
    make_dataset(subject, tmp_path, SynthParams(views=2, size=(32, 32)))
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["view_00.png", "view_01.png"]
    assert sorted(json.loads((tmp_path / "cameras.json").read_text())["views"]) == ["view_00.png", "view_01.png"]


def test_never_writes_into_the_subject_folder(tmp_path):
    subject = load_subject(str(SAMPLE_DIR))
    with pytest.raises(OutputError):
        make_dataset(subject, SAMPLE_DIR, SynthParams(views=1, size=(32, 32)))


def test_sample_dataset_reprojects_exactly(tmp_path):
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=3, yaw_deg=40.0, size=(256, 256)))
    errors = _reprojection_errors(tmp_path)
    assert len(errors) >= 20 and errors.max() < 0.5


@pytest.mark.parametrize("spec", ["ict:x", "/no/such/subject"])
def test_bad_subjects_are_input_errors_naming_them(spec):
    with pytest.raises(InputError, match=spec.split(":")[-1]):
        load_subject(spec)


@pytest.mark.parametrize("change, option", [({"views": 0}, "--views"), ({"yaw_deg": 120.0}, "--yaw"),
                                            ({"size": (8, 8)}, "--size"), ({"noise_px": -1.0}, "--noise")])
def test_out_of_range_parameters_name_their_option(change, option):
    with pytest.raises(InputError, match=option):
        SynthParams(**change).check()


def test_an_ict_scan_is_the_part_of_the_head_a_range_scanner_sees():
    """The ICT scan keeps the outer surface and drops what no near-horizontal ray from
    outside reaches (the inside of the mouth slit and the nostrils): a subset of the head's
    facets, one manifold piece, and nothing more to drop when cut again."""
    subject = ict_subject(3)
    head_faces = {tuple(f) for f in np.sort(np.asarray(subject.mesh.vertices)[np.asarray(subject.mesh.triangles)].round(6).reshape(-1, 9), axis=1)}
    scan_V, scan_T = np.asarray(subject.scan.vertices), np.asarray(subject.scan.triangles)
    scan_faces = {tuple(f) for f in np.sort(scan_V[scan_T].round(6).reshape(-1, 9), axis=1)}
    assert scan_faces <= head_faces and 0.8 * len(head_faces) < len(scan_faces) < len(head_faces)
    assert subject.scan.is_edge_manifold() and subject.scan.is_vertex_manifold()
    assert len(range_scan_surface(subject.scan).triangles) >= 0.995 * len(scan_T)
