"""Readers validate and name the file; writers are atomic and never overwrite inputs."""
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from o3dface import io
from o3dface.errors import ImageError, MeshError, OutputError, SchemaError
from o3dface.labels import LABELS


def png(path: Path, w=32, h=24, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    io.write_image(path, rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


def features_doc(**points):
    """A features.json document; each label also gets a valid click in b.png."""
    points = points or {"nose_tip": {"a.png": [10.0, 12.0]}}
    return {"image_size": [32, 24], "features": {k: {**v, "b.png": [5.0, 5.0]} for k, v in points.items()}}


def write_doc(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return path


def ascii_ply(path: Path, vertices, faces) -> Path:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}",
             "property float x", "property float y", "property float z",
             f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(str(c) for c in v) for v in vertices]
    lines += ["3 " + " ".join(str(i) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ images
def test_image_round_trip_keeps_pixels(tmp_path):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)
    io.write_image(tmp_path / "x.png", image)
    np.testing.assert_array_equal(io.read_image(tmp_path / "x.png"), image)


@pytest.mark.parametrize("content, problem", [
    (None, "not found"),
    (b"", "empty"),
    (b"this is not an image", "not a decodable image"),
    ("truncated", "truncated"),
])
def test_bad_image_names_the_file(tmp_path, content, problem):
    path = tmp_path / "view_03.png"
    if content == "truncated":
        content = png(path).read_bytes()[:-30]
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ImageError, match=problem) as err:
        io.read_image(path)
    assert "view_03.png" in str(err.value)


def test_images_of_different_sizes_name_the_odd_one(tmp_path):
    a, b = png(tmp_path / "a.png"), png(tmp_path / "b.png", w=40)
    with pytest.raises(ImageError, match="all views must have one size") as err:
        io.read_images([a, b])
    assert "b.png" in str(err.value)


def test_a_folder_s_hidden_files_and_webp_photographs(tmp_path):
    """A Mac copying photographs to another disk leaves "._NAME" beside each, with the
    photograph's suffix and no image: not read. WebP photographs are."""
    for name in ("IMG_1.jpg", "IMG_2.JPG", "IMG_3.webp"):
        io.write_image(tmp_path / name, np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8))
    (tmp_path / "._IMG_1.jpg").write_bytes(b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X")
    (tmp_path / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    assert [p.name for p in io.image_files(tmp_path)] == ["IMG_1.jpg", "IMG_2.JPG", "IMG_3.webp"]
    assert sorted(io.load_images(tmp_path)) == ["IMG_1.jpg", "IMG_2.JPG", "IMG_3.webp"]


def test_photographs_in_a_format_not_read_are_named_unless_a_jpeg_twin_is_there(tmp_path):
    for name in ("IMG_1.jpg", "IMG_2.jpg", "IMG_3.jpg"):
        png(tmp_path / name)
    (tmp_path / "IMG_1.CR2").write_bytes(b"II*\x00\x10\x00\x00\x00CR")
    assert sorted(io.load_images(tmp_path)) == ["IMG_1.jpg", "IMG_2.jpg", "IMG_3.jpg"]  # raw + JPEG: the JPEG
    (tmp_path / "IMG_4.HEIC").write_bytes(b"\x00\x00\x00\x18ftypheic")
    with pytest.raises(io.InputError, match=r"not read \(IMG_4.HEIC\): save them as JPEG or PNG") as err:
        io.load_images(tmp_path)
    assert str(tmp_path) in str(err.value)


# ------------------------------------------------------------------ features.json
def test_features_round_trip(tmp_path):
    feats = io.Features((32, 24), {"nose_tip": {"a.png": np.array([3.0, 4.5]), "b.png": np.array([1.0, 1.0])},
                                   "chin": {"b.png": np.array([0.0, 23.0]), "a.png": np.array([2.0, 2.0])}})
    io.write_features(tmp_path / "f.json", feats)
    back = io.read_features(tmp_path / "f.json")
    assert back.size == (32, 24) and back.views() == ["a.png", "b.png"]
    np.testing.assert_array_equal(back.points["nose_tip"]["a.png"], [3.0, 4.5])


@pytest.mark.parametrize("doc, problem", [
    ("{not json", "not valid JSON"),
    ([1, 2], "JSON object"),
    ({"features": {}}, "image_size"),
    (features_doc(nose_tipp={"a.png": [1, 2]}), "unknown label 'nose_tipp'"),
    (features_doc(nose_tip={"a.png": [40, 2]}), "outside the 32x24 image"),
    (features_doc(nose_tip={"a.png": [-3, 2]}), "outside"),
    ('{"image_size": [32, 24], "features": {"chin": {"a.png": [NaN, 2], "b.png": [1, 1]}}}', "NaN is not a number"),
    ({"image_size": [32, 24], "features": {"chin": {"a.png": [3, 2]}}}, "clicked in a.png only"),
    (features_doc(chin={"a.png": [1]}), "expected shape"),
    (features_doc(chin={"a.png": ["x", 1]}), "expected numbers"),
])
def test_bad_features_json_names_the_file(tmp_path, doc, problem):
    path = write_doc(tmp_path / "clicks.json", doc)
    with pytest.raises(SchemaError, match=problem) as err:
        io.read_features(path)
    assert "clicks.json" in str(err.value)


def test_features_check_views_and_image_size(tmp_path):
    path = write_doc(tmp_path / "f.json", features_doc())
    with pytest.raises(SchemaError, match="no such image"):
        io.read_features(path, views=["b.png", "c.png"])
    with pytest.raises(SchemaError, match="does not match the images"):
        io.read_features(path, image_size=(64, 48))


def test_missing_features_file_names_it(tmp_path):
    with pytest.raises(SchemaError, match="not found") as err:
        io.read_features(tmp_path / "absent.json")
    assert "absent.json" in str(err.value)


# ------------------------------------------------------------------ cameras.json
def cameras(n=3):
    angles = np.radians(np.linspace(-20, 20, n))
    views = {}
    for i, a in enumerate(angles):
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        views[f"view_{i:02d}.png"] = io.View(R, np.array([0.0, 0.0, 50.0]))
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    return io.Cameras((640, 480), K, views, {"method": "test"})


def test_cameras_round_trip_and_projection(tmp_path):
    cams = cameras()
    io.write_cameras(tmp_path / "c.json", cams)
    back = io.read_cameras(tmp_path / "c.json")
    assert back.extra == {"method": "test"} and list(back.views) == list(cams.views)
    X = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0]])
    np.testing.assert_allclose(back.project("view_00.png", X), cams.project("view_00.png", X))
    np.testing.assert_allclose(back.project("view_01.png", X[:1]), [[320.0, 240.0]])
    P = back.projection("view_02.png")
    h = P @ np.append(X[1], 1.0)
    np.testing.assert_allclose(h[:2] / h[2], back.project("view_02.png", X[1:])[0])


def test_bad_cameras_json_names_the_file(tmp_path):
    doc = json.loads(json.dumps({"image_size": [640, 480], "K": cameras().K.tolist(),
                                 "views": {"v.png": {"R": (2 * np.eye(3)).tolist(), "t": [0, 0, 1]}}}))
    with pytest.raises(SchemaError, match="not a rotation") as err:
        io.read_cameras(write_doc(tmp_path / "cams.json", doc))
    assert "cams.json" in str(err.value)
    doc["views"]["v.png"]["R"] = np.eye(3).tolist()
    doc["K"][0][0] = -5
    with pytest.raises(SchemaError, match="positive focal"):
        io.read_cameras(write_doc(tmp_path / "cams.json", doc))


# ------------------------------------------------------------------ landmarks.json
def test_landmarks_round_trip_and_unknown_label(tmp_path):
    lm = io.Landmarks({label: np.arange(3.0) + i for i, label in enumerate(LABELS)}, "cm", 24.0)
    io.write_landmarks(tmp_path / "lm.json", lm)
    back = io.read_landmarks(tmp_path / "lm.json")
    assert back.head_height == 24.0 and back.units == "cm"
    np.testing.assert_array_equal(back.points["chin"], lm.points["chin"])
    write_doc(tmp_path / "lm.json", {"landmarks": {"ear": [0, 0, 0]}})
    with pytest.raises(SchemaError, match="unknown label 'ear'") as err:
        io.read_landmarks(tmp_path / "lm.json")
    assert "lm.json" in str(err.value)


# ------------------------------------------------------------------ meshes
TETRA_V = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
TETRA_F = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]


def test_mesh_round_trip(tmp_path):
    mesh = io.read_mesh(ascii_ply(tmp_path / "t.ply", TETRA_V, TETRA_F))
    io.write_mesh(tmp_path / "out.ply", mesh)
    back = io.read_mesh(tmp_path / "out.ply")
    np.testing.assert_allclose(np.asarray(back.vertices), TETRA_V)
    np.testing.assert_array_equal(np.asarray(back.triangles), TETRA_F)


@pytest.mark.parametrize("vertices, faces, problem", [
    (TETRA_V, [], "no triangles"),
    ([(0, 0, 0), (1, "nan", 0), (0, 1, 0), (0, 0, 1)], TETRA_F, "non-finite"),
    (TETRA_V, TETRA_F[:3] + [(1, 2, 7)], "out of range"),
])
def test_bad_mesh_names_the_file(tmp_path, vertices, faces, problem):
    path = ascii_ply(tmp_path / "scan.ply", vertices, faces)
    with pytest.raises(MeshError, match=problem) as err:
        io.read_mesh(path)
    assert "scan.ply" in str(err.value)


@pytest.mark.parametrize("name, content, problem", [
    ("absent.ply", None, "not found"),
    ("empty.ply", b"", "empty"),
    ("garbage.ply", b"ply\nthis is not a mesh\n", "no vertices"),
    ("mesh.xyz", b"0 0 0\n", "unsupported mesh format"),
])
def test_unreadable_mesh_names_the_file(tmp_path, name, content, problem):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(MeshError, match=problem) as err:
        io.read_mesh(path)
    assert name in str(err.value)


def test_texture_is_bound_through_uvs(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    io.write_mesh(tmp_path / "box.ply", mesh)
    with pytest.raises(MeshError, match="has no UVs"):
        io.read_mesh(tmp_path / "box.ply", texture=png(tmp_path / "tex.png"))
    io.write_mesh(tmp_path / "box.obj", mesh)
    textured = io.read_mesh(tmp_path / "box.obj", texture=tmp_path / "tex.png")
    assert textured.has_triangle_uvs()
    held = np.asarray(textured.textures[0])
    np.testing.assert_array_equal(held[0], io.read_image(tmp_path / "tex.png")[-1])  # bottom row first


def test_obj_round_trip_keeps_the_texture_layout(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[0] = 255
    mesh.textures = [o3d.geometry.Image(texture)]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    io.write_mesh(tmp_path / "box.obj", mesh)
    np.testing.assert_array_equal(np.asarray(io.read_mesh(tmp_path / "box.obj").textures[0]), texture)


def test_obj_writes_its_material_and_texture(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    mesh.textures = [o3d.geometry.Image(np.full((8, 8, 3), 200, np.uint8))]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    io.write_mesh(tmp_path / "head.obj", mesh)
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"head.obj", "head.mtl", "head_texture.png"}
    assert "map_Kd head_texture.png" in (tmp_path / "head.mtl").read_text()
    assert not [n for n in names if n.startswith(".")], "temporary files left behind"
    back = io.read_mesh(tmp_path / "head.obj")
    assert len(back.triangles) == 12 and back.has_textures()


def test_the_obj_texture_is_the_image_open3d_itself_writes(tmp_path):
    """The OBJ's single texture is encoded by OpenCV, not by Open3D: its pixels must be
    what Open3D's own writer saves (upright, RGB), and the OBJ and MTL Open3D's."""
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    texture = np.random.default_rng(0).integers(0, 256, (16, 8, 3), dtype=np.uint8)
    mesh.textures = [o3d.geometry.Image(texture)]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    io.write_mesh(tmp_path / "ours" / "head.obj", mesh)
    (tmp_path / "open3d").mkdir()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "open3d" / "head.obj"), mesh, write_ascii=True)
    theirs = np.asarray(o3d.io.read_image(str(tmp_path / "open3d" / "head_0.png")))
    np.testing.assert_array_equal(np.asarray(o3d.io.read_image(str(tmp_path / "ours" / "head_texture.png"))), theirs)
    assert (tmp_path / "ours" / "head.obj").read_bytes() == (tmp_path / "open3d" / "head.obj").read_bytes()
    mtl = (tmp_path / "open3d" / "head.mtl").read_text().replace("head_0.png", "head_texture.png")
    assert (tmp_path / "ours" / "head.mtl").read_text() == mtl


def test_writing_a_textured_mesh_with_normals_prints_no_warning(tmp_path, capfd):
    """PLY cannot hold the texture nor OBJ the triangle normals: written knowingly, so
    Open3D's warnings about it would only clutter the console of every run."""
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    mesh.textures = [o3d.geometry.Image(np.full((8, 8, 3), 200, np.uint8))]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    mesh.compute_triangle_normals()
    level = o3d.utility.get_verbosity_level()
    capfd.readouterr()
    io.write_mesh(tmp_path / "head.ply", mesh)
    io.write_mesh(tmp_path / "head.obj", mesh)
    printed = capfd.readouterr()
    assert "WARNING" not in printed.out + printed.err, printed
    assert (tmp_path / "head.ply").is_file() and (tmp_path / "head.obj").is_file()
    assert o3d.utility.get_verbosity_level() == level  # restored


# ------------------------------------------------------------------ atomic writes
def test_writer_refuses_to_overwrite_an_input(tmp_path):
    inputs = tmp_path / "photos"
    original = png(inputs / "view_00.png")
    before = original.read_bytes()
    with pytest.raises(OutputError, match="refusing to write over the input"):
        io.write_image(original, np.zeros((4, 4, 3), np.uint8), protect=(original,))
    with pytest.raises(OutputError, match="refusing"):
        io.write_json(inputs / "report.json", {"a": 1}, protect=(inputs,))
    assert original.read_bytes() == before and not (inputs / "report.json").exists()


def test_failed_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "cameras.json"
    target.write_text("previous result")
    with pytest.raises(ValueError):
        io.write_json(target, {"bad": float("nan")})
    assert target.read_text() == "previous result"
    assert [p.name for p in tmp_path.iterdir()] == ["cameras.json"]


def test_glb_carries_geometry_uvs_and_texture(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(create_uv_map=True)
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[0] = 255  # Open3D's bottom row
    mesh.textures = [o3d.geometry.Image(texture)]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(mesh.triangles), np.int32))
    io.write_mesh(tmp_path / "head.glb", mesh)
    back = o3d.io.read_triangle_mesh(str(tmp_path / "head.glb"))
    assert len(back.triangles) == 12 and back.has_triangle_uvs()
    np.testing.assert_allclose(np.unique(np.asarray(back.vertices), axis=0),
                               np.unique(np.asarray(mesh.vertices), axis=0), atol=1e-6)
    held = [np.asarray(t) for t in back.textures if not t.is_empty()][0]
    assert held[0].min() == 255 and held[-1].max() == 0  # same layout after the round trip
    corner_uv = {tuple(np.round(uv, 5)) for uv in np.asarray(back.triangle_uvs)}
    assert corner_uv == {tuple(np.round(uv, 5)) for uv in np.asarray(mesh.triangle_uvs)}


def test_point_cloud_is_written_atomically(tmp_path):
    points = np.arange(12.0).reshape(4, 3)
    io.write_point_cloud(tmp_path / "s2.ply", points)
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "s2.ply")).points), points)


def test_reports_become_json(tmp_path):
    feats = io.Features((4, 4), {"chin": {"a.png": np.array([1.0, 2.0])}})
    doc = io.jsonable({"f": feats, "n": np.int64(3), "x": float("nan"), "a": np.eye(2), "p": tmp_path})
    io.write_json(tmp_path / "r.json", doc)
    back = json.loads((tmp_path / "r.json").read_text())
    assert back == {"f": {"size": [4, 4], "points": {"chin": {"a.png": [1.0, 2.0]}}, "source": None}, "n": 3, "x": None,
                    "a": [[1.0, 0.0], [0.0, 1.0]], "p": str(tmp_path)}
