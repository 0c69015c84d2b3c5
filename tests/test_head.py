"""The bundled generic heads (assets/generic) and their loader, o3dface/head.py."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from o3dface.errors import InputError
from o3dface.head import ASSETS, load_generic
from o3dface.labels import LABELS, MIDLINE, MIRROR_PAIRS

COUNT_RANGE = {"coarse": (140, 200), "dense": (1200, 1600)}
# Two vertices of the ICT Face Model OBJ (0-based 4857: Multi-PIE 30, the nose tip;
# 1507: Multi-PIE 36, the subject's right outer eye corner), copied from the file.
ICT_NOSE_TIP = (0.0, 0.405942, 13.0691)
ICT_RIGHT_EYE_OUTER = (-4.45898, 3.4321, 8.60292)


@pytest.fixture(scope="module", params=["coarse", "dense"])
def head(request):
    return request.param, load_generic(request.param)


def _triangles(head):
    return np.asarray(head.mesh.triangles)


def _boundary_edges(triangles):
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return unique[counts == 1]


def _radius_edge_ratio(vertices, triangles):
    p = vertices[triangles]
    a, b, c = (np.linalg.norm(p[:, i] - p[:, j], axis=1) for i, j in ((1, 2), (2, 0), (0, 1)))
    double_area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    return a * b * c / (2 * double_area) / np.minimum(np.minimum(a, b), c)


def test_vertex_count_is_near_the_papers(head):
    name, generic = head
    low, high = COUNT_RANGE[name]
    assert low <= len(generic.mesh.vertices) <= high


def test_mesh_is_an_edge_manifold_single_piece(head):
    _, generic = head
    assert generic.mesh.is_edge_manifold(allow_boundary_edges=True)
    assert generic.mesh.is_vertex_manifold()
    assert len(set(np.asarray(generic.mesh.cluster_connected_triangles()[0]).tolist())) == 1


def test_triangles_are_consistently_oriented_with_normals_out_of_the_face(head):
    _, generic = head
    triangles = _triangles(generic)
    directed = triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed), "an edge is run twice the same way"
    mesh = generic.mesh.__copy__()
    mesh.compute_vertex_normals()
    assert np.asarray(mesh.vertex_normals)[generic.labels["nose_tip"], 2] > 0.8


def test_eyes_and_mouth_are_closed_one_outer_boundary_left(head):
    _, generic = head
    boundary = _boundary_edges(_triangles(generic))
    n = len(generic.mesh.vertices)
    graph = coo_matrix((np.ones(len(boundary)), (boundary[:, 0], boundary[:, 1])), shape=(n, n))
    loops = connected_components(graph, directed=False)[1][np.unique(boundary)]
    assert len(np.unique(loops)) == 1
    on_boundary = generic.vertices[np.unique(boundary)]
    for label in ("right_eye_inner", "left_eye_inner", "mouth_right", "mouth_left", "nose_tip"):
        assert np.linalg.norm(on_boundary - generic.landmark_positions()[label], axis=1).min() > 3.0


def test_triangle_quality_radius_edge_ratio(head):
    _, generic = head
    ratio = _radius_edge_ratio(generic.vertices, _triangles(generic))
    assert ratio.max() <= 2.0
    assert np.mean(ratio > np.sqrt(2)) <= 0.05


def test_labelled_vertices_sit_exactly_on_the_ict_landmarks(head):
    name, generic = head
    recorded = json.loads((ASSETS / "generic" / f"{name}.json").read_text())["landmarks_cm"]
    positions = generic.landmark_positions()
    assert set(positions) == set(LABELS)
    assert len(set(generic.labels.values())) == len(LABELS)
    for label in LABELS:
        np.testing.assert_array_equal(positions[label], recorded[label])
    np.testing.assert_allclose(positions["nose_tip"], ICT_NOSE_TIP, atol=1e-9)
    np.testing.assert_allclose(positions["right_eye_outer"], ICT_RIGHT_EYE_OUTER, atol=1e-9)


def test_left_and_right_labels_mirror_through_x_zero(head):
    _, generic = head
    positions = generic.landmark_positions()
    for right, left in MIRROR_PAIRS:
        assert positions[right][0] < 0 < positions[left][0], "the subject's right is x < 0"
        np.testing.assert_allclose(positions[right] * [-1, 1, 1], positions[left], atol=0.01)
    for label in MIDLINE:
        assert abs(positions[label][0]) < 0.01


def test_bands_are_ordered_top_to_bottom_by_height(head):
    _, generic = head
    bands = generic.band_index()
    y = generic.vertices[:, 1]
    order = np.argsort(-y)
    assert np.all(np.diff(bands[order]) >= 0), "a band index decreases going down"
    assert set(bands.tolist()) == {0, 1, 2, 3}
    levels = generic.band_levels()
    assert levels[0] > levels[1] > levels[2]
    assert bands[generic.labels["nose_bridge"]] == 0
    assert bands[generic.labels["chin"]] == 3


def test_unknown_name_lists_the_valid_names():
    with pytest.raises(InputError, match="coarse, dense"):
        load_generic("medium")


def test_user_mesh_with_labels_loads(tmp_path):
    shutil.copyfile(ASSETS / "generic" / "coarse.ply", tmp_path / "mine.ply")
    shutil.copyfile(ASSETS / "generic" / "coarse.json", tmp_path / "mine.json")
    mine = load_generic(tmp_path / "mine.ply")
    assert mine.labels == load_generic("coarse").labels


@pytest.mark.parametrize("break_labels, message", [
    (lambda doc: doc["labels"].pop("chin"), "labels missing: chin"),
    (lambda doc: doc["labels"].update(chin=10_000), "'chin': vertex index 10000"),
    (lambda doc: doc["bands"].update(nose=["ear"]), "band 'nose'"),
])
def test_bad_user_labels_name_the_file(tmp_path, break_labels, message):
    shutil.copyfile(ASSETS / "generic" / "coarse.ply", tmp_path / "mine.ply")
    doc = json.loads((ASSETS / "generic" / "coarse.json").read_text())
    break_labels(doc)
    labels = tmp_path / "mine_labels.json"
    labels.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="mine_labels.json") as error:
        load_generic(tmp_path / "mine.ply", labels)
    assert message in str(error.value)


def test_missing_user_files_are_named(tmp_path):
    with pytest.raises(InputError, match="nothere.ply"):
        load_generic(tmp_path / "nothere.ply")
    shutil.copyfile(ASSETS / "generic" / "coarse.ply", tmp_path / "mine.ply")
    with pytest.raises(InputError, match="mine.json"):
        load_generic(tmp_path / "mine.ply")
