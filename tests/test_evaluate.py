"""Evaluation against a scan, on spheres whose errors are known in closed form."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import InputError
from o3dface.evaluation.scan import (EvaluationParams, evaluate, reference_distances,
                                     surface_distances)
from o3dface.labels import LABELS
from o3dface.transforms import Similarity

R_SCAN, R_MODEL = 10.0, 10.2
DIRECTIONS = {  # where each label sits on the sphere, seen from +z
    "right_eye_outer": (-0.45, 0.25), "right_eye_inner": (-0.15, 0.25),
    "left_eye_inner": (0.15, 0.25), "left_eye_outer": (0.45, 0.25),
    "nose_bridge": (0.0, 0.28), "nose_tip": (0.0, 0.0),
    "mouth_right": (-0.25, -0.3), "mouth_left": (0.25, -0.3), "chin": (0.0, -0.6),
}


def sphere(radius, resolution=80):
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    mesh.compute_triangle_normals()
    return mesh


def landmarks(radius):
    return {k: radius * np.array([x, y, np.sqrt(1 - x * x - y * y)]) for k, (x, y) in DIRECTIONS.items()}


def moved(mesh, sim):
    out = o3d.geometry.TriangleMesh(mesh)
    out.vertices = o3d.utility.Vector3dVector(sim.apply(np.asarray(mesh.vertices)))
    return out


@pytest.fixture(scope="module")
def result():
    angle = np.radians(30)
    sim = Similarity(2.5, np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                                    [-np.sin(angle), 0, np.cos(angle)]]), np.array([3.0, -1.0, 7.0]))
    scan_lm = landmarks(R_SCAN)
    model = moved(sphere(R_MODEL), sim)
    model_lm = {k: sim.apply(v[None])[0] for k, v in scan_lm.items()}
    return evaluate(model, model_lm, sphere(R_SCAN), scan_lm,
                    params=EvaluationParams(samples=50_000, refine=False))


def test_normalisation_makes_the_head_height_two(result):
    chin_y = R_SCAN * DIRECTIONS["chin"][1]
    assert result.normalisation == pytest.approx(2 / (R_SCAN - chin_y), rel=1e-3)


def test_alignment_undoes_the_similarity(result):
    assert result.alignment.scale == pytest.approx(1 / 2.5, rel=1e-3)


def test_surface_distances_match_the_radius_gap(result):
    gap = (R_MODEL - R_SCAN) * result.normalisation
    for stats in (result.scan_to_model, result.model_to_scan):
        assert stats.rms == pytest.approx(gap, rel=0.05)
        assert stats.p95 == pytest.approx(gap, rel=0.08)
    assert result.hausdorff == pytest.approx(gap, rel=0.15)


def test_table1_depth_errors_match_the_closed_form(result):
    lm = {k: v * result.normalisation for k, v in landmarks(R_SCAN).items()}
    r1, r2 = R_SCAN * result.normalisation, R_MODEL * result.normalisation
    for region in ("eyes", "mouth", "cheeks"):
        assert result.table_counts[region] >= 9
    eyes = [lm[k] for k in ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_bridge")]
    points = np.array([a + f * (b - a) for i, a in enumerate(eyes) for b in eyes[i + 1:] for f in (0.25, 0.5, 0.75)])
    rho2 = (points[:, :2] ** 2).sum(1)
    expected = np.mean(np.sqrt(r2 ** 2 - rho2) - np.sqrt(r1 ** 2 - rho2))
    assert result.table["eyes"] == pytest.approx(expected, rel=0.05)


def test_table1_skips_rays_that_pass_through_a_hole_in_the_scan(result):
    """A slot cut into the scan across the eye line (an opening a range scan does not see
    into): rays through it reach the inside of the back of the sphere, 2r deeper, and
    must be left out rather than counted as errors."""
    scan = sphere(R_SCAN)
    V, T = np.asarray(scan.vertices), np.asarray(scan.triangles)
    c = V[T].mean(axis=1) / R_SCAN
    scan.remove_triangles_by_mask((np.abs(c[:, 1] - 0.25) < 0.06) & (np.abs(c[:, 0]) < 0.35) & (c[:, 2] > 0))
    holed = evaluate(sphere(R_MODEL), landmarks(R_SCAN), scan, landmarks(R_SCAN),
                     params=EvaluationParams(samples=20_000, refine=False))
    assert 0 < holed.table_counts["eyes"] < result.table_counts["eyes"]
    assert holed.table["eyes"] == pytest.approx(result.table["eyes"], rel=0.1)


def test_icp_refinement_flatters_the_error():
    """A model that is the scan moved 0.2 forward of the labels they share: the rigid
    refinement slides it back and hides that error. (An ellipsoid, not a sphere: a sphere
    leaves the ICP free to turn, and its multithreaded sums turned it 15° in one run of
    many, which the alignment's label check then rightly refused.)"""
    axes = np.array([1.0, 1.25, 0.8])

    def ellipsoid(forward):
        mesh = sphere(R_SCAN, 60)
        mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * axes + [0.0, 0.0, forward])
        mesh.compute_triangle_normals()
        return mesh
    lm = {k: v * axes for k, v in landmarks(R_SCAN).items()}
    plain, refined = (evaluate(ellipsoid(R_MODEL - R_SCAN), lm, ellipsoid(0.0), lm,
                               params=EvaluationParams(samples=30_000, refine=refine)) for refine in (False, True))
    assert refined.alignment_check.used == "icp" and refined.alignment_check.icp_rotation_deg < 0.5
    assert refined.scan_to_model.rms < 0.1 * plain.scan_to_model.rms


def test_model_errors_are_per_vertex(result):
    gap = (R_MODEL - R_SCAN) * result.normalisation
    assert result.model_errors.shape == (len(sphere(R_MODEL).vertices),)
    assert np.median(result.model_errors) == pytest.approx(gap, rel=0.05)


def test_distances_agree_with_pymeshlab_within_five_percent():
    scan = sphere(R_SCAN, 40)
    model = o3d.geometry.TriangleMesh(scan)
    v = np.asarray(model.vertices)
    model.vertices = o3d.utility.Vector3dVector(v * [1.0, 1.0, 1.08] + [0.1, 0.0, 0.0])
    ours = surface_distances(model, scan, 100_000)
    theirs = reference_distances(model, scan, 100_000)
    assert ours.rms == pytest.approx(theirs.rms, rel=0.05)
    assert ours.mean == pytest.approx(theirs.mean, rel=0.05)
    assert ours.max == pytest.approx(theirs.max, rel=0.05)


def test_too_few_shared_labels_is_an_input_error():
    scan = sphere(R_SCAN, 20)
    lm = landmarks(R_SCAN)
    with pytest.raises(InputError, match="share only 2 labelled points"):
        evaluate(scan, {k: lm[k] for k in LABELS[:2]}, scan, lm)


def test_evaluation_is_written_with_its_pictures(tmp_path, result):
    from o3dface.evaluation.scan import table1, write_evaluation
    from o3dface.io import read_image
    scan_lm = landmarks(R_SCAN)
    model = sphere(R_MODEL)
    written = write_evaluation(result, model, sphere(R_SCAN), scan_lm, tmp_path)
    assert set(written) == {"evaluation", "heat_map", "histogram", "comparison"}
    doc = __import__("json").loads(written["evaluation"].read_text())
    assert doc["scan_to_model"]["rms"] == pytest.approx(result.scan_to_model.rms)
    heat = read_image(written["heat_map"])
    assert heat.shape == (480 + 48, 3 * 480, 3)
    sheet = read_image(written["comparison"])
    assert sheet.shape[0] == 2 * 480 and sheet.shape[1] == 3 * 480
    assert (sheet < 250).any(axis=2).mean() > 0.05, "the sheet shows the meshes"
    assert "Eyes" in table1(result) and f"{result.scan_to_model.rms:.4f}" in table1(result)


def _face_mask_in_metres(inwards: bool):
    """The sample's scan cut to a face mask (chin to above the brows, in front of the
    ears; about 2,400 vertices), scaled to metres, with its landmarks and head height."""
    from o3dface.capture.synth import SAMPLE_DIR
    from o3dface.filters.quality import make_mesh
    from o3dface.io import read_landmarks, read_mesh
    scan, lm = read_mesh(SAMPLE_DIR / "scan.ply"), read_landmarks(SAMPLE_DIR / "landmarks.json")
    V, T = np.asarray(scan.vertices), np.asarray(scan.triangles)
    p = lm.points
    top = p["right_eye_outer"][1] + 0.8
    keep = (V[:, 1] > p["chin"][1] - 0.05) & (V[:, 1] < top) & (V[:, 2] > 1.2) & (np.abs(V[:, 0]) < 1.5)
    T = T[keep[T].all(axis=1)]
    used = np.unique(T)
    index = np.full(len(V), -1)
    index[used] = np.arange(len(used))
    metres = 0.23 / lm.head_height
    mask = make_mesh(V[used] * metres, index[T][:, ::-1] if inwards else index[T])
    return scan, p, mask, {k: v * metres for k, v in p.items()}, lm.head_height * metres, metres


@pytest.mark.parametrize("inwards", [False, True])
def test_a_face_mask_in_metres_is_measured_whichever_way_it_is_wound(inwards):
    """The full scan (scan units) against a face mask cut from it (metres): the same
    surface, so the alignment is the unit change and the errors are nil. Wound inwards,
    the mask once sent the ICP 80 degrees off and left Table 1 without points."""
    model, model_lm, mask, mask_lm, height, metres = _face_mask_in_metres(inwards)
    result = evaluate(model, model_lm, mask, mask_lm, height, EvaluationParams(samples=30_000))
    assert result.alignment.scale == pytest.approx(metres, rel=1e-3)
    assert np.degrees(np.arccos((np.trace(result.alignment.R) - 1) / 2)) < 0.5
    assert min(result.table_counts.values()) >= 9 and max(result.table.values()) < 0.005  # the generic head: 0.02-0.03
    assert result.scan_to_model.rms < 0.005
    check = result.summary()["alignment_check"]
    assert check["used"] == "icp" and check["scan_rewound"] == inwards
    assert check["label_rms_similarity"] < 1e-6 and check["label_rms_icp"] < 0.01


def test_an_icp_that_pulls_the_labels_off_gives_way_to_the_similarity():
    """The model's surface lies 1.5 units to the side of its labels: the ICP slides (and
    turns) the surface onto the scan and the labels off theirs; the labels' fit wins."""
    lm = landmarks(R_SCAN)
    model = moved(sphere(R_SCAN, 60), Similarity(1.0, np.eye(3), np.array([1.5, 0.0, 0.0])))
    result = evaluate(model, lm, sphere(R_SCAN, 60), lm, params=EvaluationParams(samples=20_000))
    check = result.alignment_check
    assert check.used == "similarity" and check.icp_rotation_deg > 5
    assert check.label_rms_icp > check.label_rms_similarity + EvaluationParams().icp_label_slack
    np.testing.assert_allclose(result.alignment.matrix(), np.eye(4), atol=1e-9)


def test_labels_that_fit_no_similarity_are_refused_naming_the_files():
    lm = landmarks(R_SCAN)
    scrambled = dict(zip(lm, np.roll(np.array(list(lm.values())), 3, axis=0)))
    with pytest.raises(InputError, match=r"model\.ply against scan\.ply: the model's labels miss"):
        evaluate(sphere(R_SCAN, 20), scrambled, sphere(R_SCAN, 20), lm, source="model.ply against scan.ply")


def test_the_command_refuses_labels_that_fit_no_similarity_in_one_line(tmp_path, capsys):
    from o3dface.cli import main
    from o3dface.io import Landmarks, write_landmarks, write_mesh
    lm = landmarks(R_SCAN)
    write_mesh(tmp_path / "model.ply", sphere(R_SCAN, 20))
    write_mesh(tmp_path / "scan.ply", sphere(R_SCAN, 20))
    write_landmarks(tmp_path / "landmarks.json", Landmarks(dict(zip(lm, np.roll(np.array(list(lm.values())), 3, 0)))))
    write_landmarks(tmp_path / "scan_landmarks.json", Landmarks(lm))
    code = main(["evaluate", str(tmp_path / "model.ply"), "--scan", str(tmp_path / "scan.ply"),
                 "--landmarks", str(tmp_path / "scan_landmarks.json"), "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert err.startswith(f"o3dface: error: {tmp_path / 'model.ply'} against {tmp_path / 'scan.ply'}: ")
    assert not (tmp_path / "eval").exists()
