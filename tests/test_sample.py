"""The bundled sample subject (assets/sample/lee_perry_smith/): a textured scan that
loads, a closed ground-truth surface in the head frame, and landmarks on their features."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from o3dface.io import read_landmarks, read_mesh
from o3dface.labels import LABELS, MIDLINE, MIRROR_PAIRS

SAMPLE = Path(__file__).resolve().parents[1] / "assets" / "sample" / "lee_perry_smith"
MIRROR = np.array([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def scan():
    return read_mesh(SAMPLE / "scan.ply")


@pytest.fixture(scope="module")
def scan_scene(scan):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(scan.vertices, np.float32), np.asarray(scan.triangles, np.uint32))
    return scene


@pytest.fixture(scope="module")
def landmarks():
    return read_landmarks(SAMPLE / "landmarks.json")


@pytest.fixture(scope="module")
def textured():
    return read_mesh(SAMPLE / "head.obj")


def test_landmarks_name_exactly_the_nine_labels(landmarks):
    assert set(landmarks.points) == set(LABELS)
    assert landmarks.units == "scan"


def test_head_height_is_top_of_scan_minus_chin(scan, landmarks):
    top = np.asarray(scan.vertices)[:, 1].max()
    assert landmarks.head_height == pytest.approx(top - landmarks.points["chin"][1], abs=1e-9)
    assert 4.0 < landmarks.head_height < 5.0  # the scan's units: head width about 3.6


def test_every_landmark_lies_on_the_scan_surface(scan_scene, landmarks):
    points = np.array([landmarks.points[k] for k in LABELS], np.float32)
    distance = scan_scene.compute_distance(o3d.core.Tensor(points)).numpy()
    assert distance.max() < 1e-3 * landmarks.head_height, dict(zip(LABELS, distance))


def test_left_right_pairs_are_mirror_images_through_the_mid_plane(landmarks):
    height = landmarks.head_height
    for right, left in MIRROR_PAIRS:
        r, l = landmarks.points[right], landmarks.points[left]
        assert r[0] < 0 < l[0], f"{right} must be on the subject's right (x < 0)"
        assert np.linalg.norm(r - l * MIRROR) < 0.03 * height, (right, left)


def test_midline_labels_lie_on_the_mid_plane(landmarks):
    for label in MIDLINE:
        assert abs(landmarks.points[label][0]) < 0.01 * landmarks.head_height, label


def test_labels_are_ordered_down_the_face_and_the_nose_points_forward(landmarks):
    p = landmarks.points
    eyes_y = np.mean([p[k][1] for k in ("right_eye_inner", "left_eye_inner")])
    assert p["nose_bridge"][1] > p["nose_tip"][1] > p["mouth_left"][1] > p["chin"][1]
    assert eyes_y > p["nose_tip"][1]
    assert p["nose_tip"][2] == max(q[2] for q in p.values())
    assert p["nose_bridge"][2] < p["nose_tip"][2] - 0.05 * landmarks.head_height


def test_scan_is_an_outward_oriented_manifold(scan):
    assert scan.is_edge_manifold(allow_boundary_edges=True)
    assert scan.is_vertex_manifold()
    assert scan.is_orientable()
    _, sizes, _ = scan.cluster_connected_triangles()
    assert len(sizes) == 1
    V, F = np.asarray(scan.vertices), np.asarray(scan.triangles)
    signed_volume = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert signed_volume > 0
    assert len(V) == len(np.unique(V, axis=0)), "UV-seam duplicates must be merged"


def test_scan_face_holds_no_surface_hidden_from_every_camera(scan, landmarks):
    """The ground truth is what a range scanner sees: inside the face region, under 1% of
    the front-facing surface lies behind other surface seen from the front (the closed
    scan's eye sockets and mouth made 12%)."""
    p = landmarks.points
    centre = (p["nose_tip"] + p["nose_bridge"]) / 2
    radius = 1.1 * np.linalg.norm(p["right_eye_outer"] - p["left_eye_outer"])
    o3d.utility.random.seed(0)
    cloud = scan.sample_points_uniformly(100_000, use_triangle_normal=True)
    P, N = np.asarray(cloud.points), np.asarray(cloud.normals)
    face = P[(np.linalg.norm(P - centre, axis=1) < radius) & (N[:, 2] > 0)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scan))
    top = P[:, 2].max() + 1.0
    rays = np.hstack([face[:, :2], np.full((len(face), 1), top), np.tile([0.0, 0.0, -1.0], (len(face), 1))])
    front_z = top - scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    assert np.mean(front_z - face[:, 2] > 1e-3 * landmarks.head_height) < 0.01


def test_scan_frame_puts_the_head_mid_plane_at_x0(scan, landmarks):
    """The centre of the head's outline, row by row across the face, lies on x = 0."""
    V = np.asarray(scan.vertices)
    band = V[(V[:, 1] > -0.3) & (V[:, 1] < 2.5)]
    rows = np.digitize(band[:, 1], np.linspace(-0.3, 2.5, 29))
    centres = [(band[rows == k, 0].max() + band[rows == k, 0].min()) / 2 for k in np.unique(rows)]
    assert abs(np.mean(centres)) < 0.005 * landmarks.head_height


def test_textured_mesh_loads_with_its_texture_and_uvs(textured, scan):
    assert len(textured.textures) == 1
    assert np.asarray(textured.textures[0]).shape == (1024, 1024, 3)
    uvs = np.asarray(textured.triangle_uvs)
    assert len(uvs) == 3 * len(textured.triangles)
    assert uvs.min() >= 0.0 and uvs.max() <= 1.0
    # scan.ply is the visible part of the same surface: every vertex of it is a vertex of the OBJ
    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(textured.vertices))
    gaps = [tree.search_knn_vector_3d(v, 1)[2][0] for v in np.asarray(scan.vertices)[::25]]
    assert max(gaps) < 1e-10
    assert 0.6 * len(textured.triangles) < len(scan.triangles) < len(textured.triangles)


def surface_colour(mesh, xy) -> np.ndarray:
    """RGB of the textured mesh where a ray from the front (towards -z) at (x, y) hits it.
    Open3D keeps an OBJ's texture bottom row first: v indexes rows upwards from row 0."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32))
    rays = np.array([[x, y, 100.0, 0.0, 0.0, -1.0] for x, y in xy], np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    triangle, b = ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy()
    corners = np.asarray(mesh.triangle_uvs).reshape(-1, 3, 2)[triangle]
    weights = np.column_stack([1.0 - b.sum(axis=1), b])[:, :, None]
    uv = (weights * corners).sum(axis=1)
    texture = np.asarray(mesh.textures[0]).astype(float)
    rows = np.clip((uv[:, 1] * texture.shape[0]).astype(int), 0, texture.shape[0] - 1)
    cols = np.clip((uv[:, 0] * texture.shape[1]).astype(int), 0, texture.shape[1] - 1)
    return texture[rows, cols]


def test_texture_is_bound_the_right_way_up(textured, landmarks):
    """Brows above the eyes are dark and the lower lip is red, against the nose tip's skin."""
    p, height = landmarks.points, landmarks.head_height
    brows = [(p[o] + p[i]) / 2 + [0.0, 0.07 * height, 0.0]
             for o, i in (("right_eye_outer", "right_eye_inner"), ("left_eye_outer", "left_eye_inner"))]
    lip = (p["mouth_right"] + p["mouth_left"]) / 2 - [0.0, 0.015 * height, 0.0]
    brow_r, brow_l, lower_lip, nose = surface_colour(
        textured, [b[:2] for b in brows] + [lip[:2], p["nose_tip"][:2]])
    assert brow_r.mean() < 0.6 * nose.mean() and brow_l.mean() < 0.6 * nose.mean()
    assert lower_lip[0] - lower_lip[1] > (nose[0] - nose[1]) + 25


def test_front_clicks_cast_onto_the_scan_give_the_corner_landmarks(scan_scene, landmarks):
    doc = json.loads((SAMPLE / "front_clicks.json").read_text(encoding="utf-8"))
    K, R, t = (np.array(doc[k], float) for k in ("K", "R", "t"))
    corners = [label for pair in MIRROR_PAIRS for label in pair]
    pixels = np.array([doc["clicks"][k] + [1.0] for k in corners])
    directions = pixels @ np.linalg.inv(K).T @ R
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = -R.T @ t
    rays = np.hstack([np.tile(centre, (len(corners), 1)), directions])
    hit = scan_scene.cast_rays(o3d.core.Tensor(rays, dtype=o3d.core.float32))["t_hit"].numpy()
    cast = centre + hit[:, None] * directions
    expected = np.array([landmarks.points[k] for k in corners])
    assert np.abs(cast - expected).max() < 1e-4 * landmarks.head_height


def test_folder_carries_licence_and_attribution():
    licence = (SAMPLE / "LeePerrySmith_License.txt").read_text(encoding="utf-8")
    assert "Creative Commons Attribution 3.0" in licence
    readme = (SAMPLE / "README.md").read_text(encoding="utf-8")
    for words in ("Infinite, 3D Head Scan by Lee Perry-Smith", "Infinite-Realities, ir-ltd.net",
                  "triplegangers.com", "CC BY 3.0", "LeePerrySmith_License.txt"):
        assert words in readme
    assert (SAMPLE / "landmarks.png").stat().st_size > 0
