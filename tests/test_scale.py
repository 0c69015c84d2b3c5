"""Global and local scaling (filters/scale.py) with known transforms."""
import numpy as np
import open3d as o3d
import pytest

from o3dface.errors import DegenerateInputError
from o3dface.filters.scale import scale_global, scale_local

# Feature positions on a unit-ish face: x to the subject's left, y up, z out.
FEATURES = {
    "right_eye_outer": (-0.45, 0.30, 0.55), "right_eye_inner": (-0.15, 0.28, 0.70),
    "left_eye_inner": (0.15, 0.29, 0.70), "left_eye_outer": (0.45, 0.31, 0.55),
    "nose_tip": (0.0, -0.05, 0.95), "mouth_right": (-0.25, -0.40, 0.70),
    "mouth_left": (0.25, -0.39, 0.70), "nose_bridge": (0.0, 0.35, 0.80),
    "chin": (0.0, -0.80, 0.60),
}


def _head():
    """A grid mesh with the features as vertices (labels -> vertex index)."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 24)
    v = np.asarray(mesh.vertices)
    labels = {}
    for name, p in FEATURES.items():
        k = int(np.argmin(np.linalg.norm(v - p, axis=1) + 1e9 * np.isin(np.arange(len(v)),
                                                                        list(labels.values()))))
        labels[name] = k
    return mesh, labels


def _rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_global_scaling_undoes_similarity_and_per_axis_stretch():
    mesh, labels = _head()
    v = np.asarray(mesh.vertices)
    rotation, scale, shift = _rotation(0.3), 7.0, np.array([2.0, 10.0, -4.0])
    stretch = np.array([1.1, 0.95, 1.0])
    labelled = v[list(labels.values())]
    centre = labelled.mean(axis=0)
    # the per-axis stretch acts in the target frame, about the features' centroid
    target_points = ((labelled - centre) * stretch + centre) @ rotation.T * scale + shift
    s1 = dict(zip(labels, target_points))
    result, report = scale_global(mesh, labels, s1)
    out = np.asarray(result.vertices)[list(labels.values())]
    assert report.rms_label_error_after < report.rms_label_error_before
    assert report.rms_label_error_after < 0.02 * scale
    assert np.all(np.ptp(out, axis=0) == pytest.approx(np.ptp(target_points, axis=0), rel=1e-9))


def test_global_scaling_is_exact_for_a_pure_similarity():
    mesh, labels = _head()
    v = np.asarray(mesh.vertices)
    rotation, scale, shift = _rotation(-0.6), 0.3, np.array([0.0, 1.0, 2.0])
    s1 = {k: scale * rotation @ v[i] + shift for k, i in labels.items()}
    result, report = scale_global(mesh, labels, s1)
    assert np.allclose(np.asarray(result.vertices), scale * v @ rotation.T + shift, atol=1e-10)
    assert np.allclose(report.axis_scales, 1.0) and np.isclose(report.similarity_scale, scale)


def test_local_scaling_moves_boundaries_exactly_and_blends_known_band_shifts():
    mesh, labels = _head()
    v = np.asarray(mesh.vertices)
    shift = {"eyes": np.array([0, 0.05, 0]), "nose": np.array([0, 0, 0.1]),
             "mouth": np.array([0, -0.08, 0])}
    groups = {"eyes": ["right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer"],
              "nose": ["nose_tip"], "mouth": ["mouth_right", "mouth_left"]}
    s1 = {n: v[labels[n]] + shift[g] for g, names in groups.items() for n in names}
    result, report = scale_local(mesh, labels, s1)
    out = np.asarray(result.vertices)
    for name, target in s1.items():
        assert np.allclose(out[labels[name]], target, atol=1e-12)
    assert report.rms_label_error_after < 1e-12
    displacement = out - v
    eye_y = np.mean([v[labels[n], 1] for n in groups["eyes"]])
    top = v[:, 1] > eye_y + 0.05
    assert np.allclose(displacement[top], shift["eyes"])
    bottom = v[:, 1] < v[labels["mouth_right"], 1] - 0.05
    assert np.allclose(displacement[bottom], shift["mouth"])
    nose_y = v[labels["nose_tip"], 1]
    between = (v[:, 1] < eye_y - 0.02) & (v[:, 1] > nose_y + 0.02)
    w = displacement[between, 1] / shift["eyes"][1]
    assert np.all((w > 0) & (w < 1))
    assert np.allclose(displacement[between, 2] / shift["nose"][2], 1 - w)


def test_local_scaling_rejects_crossed_bands():
    mesh, labels = _head()
    swapped = dict(labels, nose_tip=labels["chin"])
    v = np.asarray(mesh.vertices)
    with pytest.raises(DegenerateInputError):
        scale_local(mesh, swapped, {k: v[i] for k, i in swapped.items()})
