"""The browser report: `write_outputs` writes report.html, which headless Chromium opens
from file:// with no network and draws (no errors, the canvas shows the head); the photo
overlays put the model's outline on the head's silhouette and S1 on its sightings; the
evaluation page carries Table 1; the batch page links each subject's thumbnail to its page."""
import base64
import re
import shutil
import subprocess
from dataclasses import replace
from html.parser import HTMLParser

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.cli import main
from o3dface.errors import OutputError
from o3dface.evaluation.scan import EvaluationParams, evaluate
from o3dface.head import load_generic
from o3dface.io import Landmarks, View, read_image, write_image, write_landmarks, write_mesh
from o3dface.pipeline import write_outputs
from o3dface.raycasting import mesh_scene
from o3dface.report import BatchRow, batch_html, evaluation_page, subject_html
from o3dface.report.inline import link_module
from o3dface.report.overlay import overlay, silhouette_contours
from o3dface.report.scene import BACKGROUND, frustum_lines
from o3dface.transforms import Similarity

from synthetic_result import synthetic_result

CHROMIUM = shutil.which("chromium")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    result = synthetic_result(root / "ds")
    return root, result, write_outputs(result, root / "out", protect=(root / "ds",), snapshot_size=120)


class _Tags(HTMLParser):
    """Every start tag's (name, attributes)."""

    def __init__(self):
        super().__init__()
        self.tags = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def tags(text: str) -> list[tuple[str, dict]]:
    parser = _Tags()
    parser.feed(text)
    return parser.tags


def test_page_needs_nothing_outside_itself(written):
    _, result, files = written
    page = files["report_html"].read_text()
    found = tags(page)
    assert [a for t, a in found if t == "script" and "src" in a] == []
    assert all(a["src"].startswith("data:image/jpeg;base64,") for t, a in found if t == "img")
    assert [a for t, a in found if t == "link"] == []
    assert len([t for t, a in found if t == "img"]) == len(result.cameras.views)
    assert "Copyright" in page and "three 0.171.0" in page  # the library's licence travels with it


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (make system-deps installs it)")
def test_chromium_opens_the_page_from_file_and_draws_the_head(written, tmp_path):
    root, _, files = written
    shot = tmp_path / "report.png"
    done = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                           "--hide-scrollbars", "--window-size=1200,900", "--virtual-time-budget=5000", "--no-first-run",
                           f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0",
                           "--dump-dom", f"--screenshot={shot}", files["report_html"].resolve().as_uri()],
                          capture_output=True, text=True, timeout=180)
    root_tag = dict(tags(done.stdout)[0][1]) if done.stdout else {}
    assert root_tag.get("data-viewer") == "ready", (root_tag, done.stderr[-2000:])
    assert "data-errors" not in root_tag
    console = [line for line in done.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
    assert console == [], console
    x, y, w, h = (int(v) for v in root_tag["data-canvas"].split(","))
    canvas = read_image(shot)[y + 2:y + h - 2, x + 2:x + w - 2].astype(int)
    background = np.array([int(BACKGROUND[i:i + 2], 16) for i in (1, 3, 5)])
    differs = np.abs(canvas - background).max(axis=2) > 30
    skin = (canvas.max(axis=2) - canvas.min(axis=2)) > 40  # the texture's colour, not grey lines
    assert differs.mean() > 0.01 and skin.mean() > 0.01, (differs.mean(), skin.mean())


def test_outline_lies_on_the_heads_silhouette(written):
    _, result, _ = written
    name = list(result.cameras.views)[1]
    photo = result.photos[name]
    head = np.any(photo < 250, axis=2)  # synth renders the head on white

    def overlap(cameras) -> float:
        drawn = np.zeros(photo.shape[:2], np.uint8)
        contours = silhouette_contours(mesh_scene(result.mesh), cameras, name, cameras.size)
        cv2.fillPoly(drawn, [np.rint(c).astype(np.int32) for c in contours], 1)
        return (head & (drawn > 0)).sum() / (head | (drawn > 0)).sum()

    K = result.cameras.K.copy()
    K[0, 0] *= 1.05
    K[1, 1] *= 1.05
    assert overlap(result.cameras) > 0.97
    assert overlap(replace(result.cameras, K=K)) < overlap(result.cameras) - 0.03


def test_outline_follows_the_lens_distortion(tmp_path):
    """Photos rendered through a barrel lens (synth's radial distortion): the outline drawn
    through the calibrated lens covers the head; drawn as a pinhole, less so."""
    from o3dface.capture.conditions import CaptureConditions
    from o3dface.io import read_cameras
    subject = load_subject("sample")
    make_dataset(subject, tmp_path, SynthParams(views=3, yaw_deg=20.0, size=(320, 240),
                                                capture=CaptureConditions(distortion=(-0.4, 0.0))))
    cameras = read_cameras(tmp_path / "cameras.json")
    assert cameras.distortion == (-0.4, 0.0)
    name = sorted(cameras.views)[1]
    head = np.any(read_image(tmp_path / "images" / name) < 250, axis=2)
    scene = mesh_scene(subject.mesh)

    def overlap(cameras) -> float:
        drawn = np.zeros(head.shape, np.uint8)
        cv2.fillPoly(drawn, [np.rint(c).astype(np.int32) for c in silhouette_contours(scene, cameras, name, cameras.size)], 1)
        return (head & (drawn > 0)).sum() / (head | (drawn > 0)).sum()

    pinhole = replace(cameras, extra={k: v for k, v in cameras.extra.items() if k != "distortion"})
    assert overlap(cameras) > 0.99
    assert overlap(pinhole) < overlap(cameras) - 0.02


def test_the_calibration_table_carries_the_focal_source_the_lens_and_the_warnings(written):
    from o3dface.report.pages import calibration_table
    _, result, _ = written
    cameras = replace(result.cameras, extra={**result.cameras.extra, "focal_source": "EXIF",
                                             "distortion": {"model": "radial", "k": [-0.04, 0.0]}})
    warnings = ["self-calibration refused (the focal length is undetermined); the focal length of the "
                "photographs' EXIF was held instead: 1673.4 px"]
    rows = dict(calibration_table(cameras, {"warnings": warnings}).rows)
    assert rows["focal source"] == "EXIF" and "-0.04" in rows["distortion"] and rows["warning"] == warnings[0]


def test_overlay_measures_the_s1_reprojection_error(written):
    _, result, _ = written
    name = list(result.cameras.views)[0]
    scene = mesh_scene(result.mesh)
    s1 = np.array(list(result.s1.values()))
    index = np.arange(len(s1))
    exact = result.cameras.project(name, s1)
    shifted = exact + [3.0, 4.0]
    assert overlay(scene, result.cameras, name, result.photos[name], s1, index, exact).rms_px < 1e-9
    drawn = overlay(scene, result.cameras, name, result.photos[name], s1, index, shifted)
    assert drawn.rms_px == pytest.approx(5.0)
    image = cv2.imdecode(np.frombuffer(drawn.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert max(image.shape[:2]) <= 480 and image.shape[1::-1] == drawn.size
    moved = replace(result.cameras, views={**result.cameras.views, name: View(result.cameras.views[name].R,
                                                                                 result.cameras.views[name].t + [0.3, 0, 0])})
    assert overlay(scene, moved, name, result.photos[name], s1, index, exact).rms_px > 5.0


def test_evaluation_page_shows_the_aligned_model_table1_and_the_heat_map(tmp_path):
    """The scan is the coarse generic head moved by a known similarity: the page shows the
    model and its landmarks where that similarity puts them, and Table 1's (zero) errors."""
    generic = load_generic("coarse")
    V = np.asarray(generic.mesh.vertices)
    labels = {k: V[i] for k, i in generic.labels.items()}
    moved = Similarity(1.7, Rotation.from_euler("y", 20, degrees=True).as_matrix(), np.array([0.3, -0.2, 5.0]))
    scan = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(moved.apply(V)), generic.mesh.triangles)
    scan_labels = {k: moved.apply(v[None])[0] for k, v in labels.items()}
    measured = evaluate(generic.mesh, labels, scan, scan_labels, params=EvaluationParams(samples=5000, refine=False))
    heat = tmp_path / "heat.png"
    write_image(heat, np.full((40, 60, 3), 0.5))
    page = evaluation_page(measured, generic.mesh, labels, {"heat_map": heat})
    shown = np.frombuffer(base64.b64decode(page.scene["s1"]), "<f4").reshape(-1, 3)
    np.testing.assert_allclose(shown, np.array(list(scan_labels.values())), atol=1e-4)
    text = subject_html(page)
    assert "Table 1" in text and "Error heat map" in text
    for region, value in measured.table.items():
        assert re.search(rf"<td>{region}</td><td class=\"num\">[^<]*</td>", text)
        assert value < 1e-6  # the model is the scan, moved
    assert len([t for t, a in tags(text) if t == "img"]) == 1


def test_batch_page_links_each_thumbnail_to_its_subject(written):
    _, _, files = written
    snapshot = read_image(files["snapshot_textured"])
    rows = [BatchRow("alice", "alice/report.html", snapshot, {"face RMS": 0.0061, "focal px": 1430.0}),
            BatchRow("bob & co", "bob/report.html", snapshot[::2, ::2], {"face RMS": 0.0073})]
    page = batch_html(rows)
    found = tags(page)
    links = [a["href"] for t, a in found if t == "a"]
    assert links == ["alice/report.html", "alice/report.html", "bob/report.html", "bob/report.html"]
    images = [a["src"] for t, a in found if t == "img"]
    for src in images:
        thumb = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert max(thumb.shape[:2]) <= 200
    assert "bob &amp; co" in page and "0.0061" in page and "<td>1430</td>" in page


def test_evaluate_command_writes_its_report(tmp_path):
    generic = load_generic("coarse")
    V = np.asarray(generic.mesh.vertices)
    write_mesh(tmp_path / "model.ply", generic.mesh)
    write_landmarks(tmp_path / "landmarks.json", Landmarks({k: V[i] for k, i in generic.labels.items()}))
    assert main(["evaluate", str(tmp_path / "model.ply"), "--scan", str(tmp_path / "model.ply"),
                 "--landmarks", str(tmp_path / "landmarks.json"), "--out", str(tmp_path / "eval")]) == 0
    page = (tmp_path / "eval" / "report.html").read_text()
    assert "Table 1" in page and "Error heat map" in page and 'id="o3dface-scene"' in page


def test_linker_turns_module_imports_and_exports_into_objects():
    source = '/* licence */ import{a as b,c}from"./x.js";export{e,f as g}from"./x.js";const h=b+c;export{h as i};'
    linked = link_module(source, {"./x.js": "X"}, "m.js")
    assert "const {a: b, c: c} = X;" in linked and "return {e: X.e, g: X.f, i: h};" in linked
    with pytest.raises(OutputError, match="not vendored"):
        link_module('import{a}from"./y.js";export{a};', {"./x.js": "X"}, "m.js")
    with pytest.raises(OutputError, match="module syntax"):
        link_module('const a=1;export{a};import{b}from"./x.js";export{b as c};', {"./x.js": "X"}, "m.js")


def test_frusta_start_at_the_camera_centres_and_end_on_the_image_corners(written):
    _, result, _ = written
    cameras = result.cameras
    target = np.asarray(result.mesh.vertices).mean(axis=0)
    lines = frustum_lines(cameras, target, 0.2).reshape(len(cameras.views), 8, 2, 3)
    w, h = cameras.size
    for (name, view), segments in zip(cameras.views.items(), lines):
        np.testing.assert_allclose(segments[:4, 0], np.repeat(view.centre[None], 4, 0), atol=1e-9)
        corners = cameras.project(name, segments[:4, 1])
        np.testing.assert_allclose(corners, [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], atol=1e-6)
        depth = (segments[:4, 1] @ view.R.T + view.t)[:, 2]
        np.testing.assert_allclose(depth, 0.2 * np.linalg.norm(target - view.centre))
