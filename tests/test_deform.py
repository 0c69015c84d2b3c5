"""The five deformation steps chained (o3dface/filters/deform.py): frame independence, accuracy on
known targets (points sampled from them with noise), mesh quality and input checks."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.capture.synth import load_subject
from o3dface.errors import InputError
from o3dface.filters.deform import DeformParams, deform
from o3dface.filters.quality import measure
from o3dface.head import load_generic
from o3dface.transforms import Similarity

from o3dface.evaluation import experiment as demo


@pytest.fixture(scope="module")
def dense():
    return load_generic("dense")


@pytest.fixture(scope="module")
def sample():
    return load_subject("sample")


@pytest.fixture(scope="module")
def sample_trial(dense, sample):
    return demo.run_trial(dense, sample, 300, seed=0)


def _inputs(subject, n, seed):
    return demo.sample_inputs(subject, demo.front_surface(subject.scan), n, seed)


def test_result_does_not_depend_on_the_frame_of_the_points(sample):
    """The same points in two frames give the same mesh, mapped by the frames' similarity."""
    generic = load_generic("coarse")
    s1, s2, _ = _inputs(sample, 150, seed=1)
    frame = Similarity(7.0, demo.random_similarity(np.random.default_rng(2)).R, np.array([5.0, -40.0, 9.0]))
    mesh_a, report_a = deform(generic, s1, s2)
    mesh_b, _ = deform(generic, {k: frame.apply(v[None])[0] for k, v in s1.items()}, frame.apply(s2))
    assert np.array_equal(np.asarray(mesh_a.triangles), np.asarray(mesh_b.triangles))
    size = np.ptp(np.asarray(mesh_a.vertices), axis=0).max()
    gap = np.abs(frame.apply(np.asarray(mesh_a.vertices)) - np.asarray(mesh_b.vertices)).max()
    assert gap < 1e-5 * size * frame.scale
    assert report_a.cavity.moved + report_a.cavity.inserted > 100


def test_labelled_vertices_land_on_s1_in_its_frame(sample):
    generic = load_generic("coarse")
    s1, s2, _ = _inputs(sample, 100, seed=3)
    mesh, report = deform(generic, s1, s2)
    vertices = np.asarray(mesh.vertices)
    scale = np.ptp(np.array(list(s1.values())), axis=0).max()
    for label, index in report.labels.items():
        assert np.linalg.norm(vertices[index] - s1[label]) < 1e-9 * scale
    head = report.head_frame.inverse().apply(np.array([s1["nose_tip"], s1["chin"]]))
    assert head[0, 2] > head[1, 2] and head[0, 1] > head[1, 1]   # head frame: nose ahead of, above the chin


def test_a_free_label_s_vertex_is_drawn_onto_s2_where_a_held_one_stays_on_its_point(sample):
    """Chin and mouth corners put in front of the face, as a face detector's points can
    be: held, their vertices stay on those points; freed, S2 (sampled on the scan) draws
    them back onto the face."""
    generic = load_generic("coarse")
    front = demo.front_surface(sample.scan)
    s1, s2, frame = demo.sample_inputs(sample, front, 1500, seed=4)
    moved = ("chin", "mouth_left", "mouth_right")
    centre = np.asarray(sample.scan.vertices).mean(axis=0)
    offset = 0.02 * np.ptp(np.asarray(sample.scan.vertices), axis=0).max()
    for label in moved:
        at = frame.inverse().apply(s1[label][None])[0]
        s1[label] = frame.apply((at + offset * (at - centre) / np.linalg.norm(at - centre))[None])[0]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(front))

    def off_the_face(free_labels):
        mesh, report = deform(generic, s1, s2, free_labels=free_labels)
        at = frame.inverse().apply(np.asarray(mesh.vertices)[[report.labels[label] for label in moved]])
        return scene.compute_distance(o3d.core.Tensor(at, o3d.core.float32)).numpy() / offset

    held, free = off_the_face(()), off_the_face(moved)
    assert (free < 0.6 * held).all() and free.mean() < 0.4 * held.mean()


def test_sample_scan_face_rms_meets_the_bound_and_beats_rigid_scaling(dense, sample, sample_trial):
    """Measured 0.007 (seed 0); the bound is 0.015. With S1 alone (scaling and springs, no
    S2) the face RMS is 0.027: S2 must at least halve it."""
    assert sample_trial.front.scan_to_model.rms <= 0.015
    coarse = demo.run_trial(dense, sample, 0, seed=0, params=DeformParams(local_scale=False))
    assert coarse.front.scan_to_model.rms > 2 * sample_trial.front.scan_to_model.rms
    assert set(sample_trial.front.table) == {"eyes", "mouth", "cheeks"}
    assert max(sample_trial.front.table.values()) < 0.03


def test_deformed_mesh_is_manifold_oriented_unfolded_and_well_shaped(sample_trial):
    quality = measure(sample_trial.mesh)
    assert quality.edge_manifold and quality.vertex_manifold and quality.oriented
    assert quality.self_intersecting_pairs == 0 and quality.degenerate_triangles == 0
    assert quality.max_radius_edge_ratio <= 2.0
    assert quality.fraction_above_sqrt2 <= 0.05


def test_report_counts_every_s2_point_once(sample_trial):
    c = sample_trial.report.cavity
    rejected = c.rejected_far + c.rejected_curvature + c.rejected_visibility + c.rejected_fixed
    assert c.moved + c.inserted + rejected == c.n_points == 300
    assert set(sample_trial.report.seconds) >= {"global_scale", "local_scale", "springs",
                                                "cavity", "improve", "total"}


def test_ict_heads_face_rms_meets_the_bound(dense):
    """Two ICT identities (of the five the demo measures), 300 S2 points: bound 0.010."""
    for seed in (0, 1):
        trial = demo.run_trial(dense, load_subject(f"ict:{seed}"), 300, seed=seed)
        assert trial.front.scan_to_model.rms <= 0.010


@pytest.mark.parametrize("s1,s2,what", [
    ({"nose_tip": [0, 0, 0], "chin": [0, -1, 0]}, np.zeros((5, 3)), "s1"),
    ({"nose_tip": [0, 0, 0], "chin": [0, -1, 0], "ear": [1, 0, 0]}, np.zeros((5, 3)), "s1"),
    (None, np.zeros((5, 2)), "s2"),
    (None, np.full((5, 3), np.nan), "s1/s2"),
])
def test_bad_inputs_raise_input_error_naming_them(sample, s1, s2, what):
    generic = load_generic("coarse")
    if s1 is None:
        s1 = {k: np.asarray(v) for k, v in sample.landmarks.points.items()}
    with pytest.raises(InputError, match=what.replace("/", ".")):
        deform(generic, s1, s2)
