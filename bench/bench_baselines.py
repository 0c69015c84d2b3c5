"""Deformation baselines against ours on the same S1/S2 inputs (Section 4 of the paper).

Targets `O3DFACE_BENCH_BASELINE_TARGETS` (default sample, ict:0, ict:1, ict:2); per
target one input draw (`experiment.sample_inputs`, 9 S1 + `O3DFACE_BENCH_BASELINE_S2`
S2 points, default 300, seed 0: noisy, in a random similarity frame). The dense generic
head is deformed onto them by:
- `rigid_scale`: the similarity that maps its labelled vertices onto S1 (Umeyama), alone;
- `nricp_amberg`: trimesh's optimal-step non-rigid ICP (Amberg et al. 2007) from that
  similarity's result to the S2 point cloud, with the labelled vertices as landmarks at
  S1; trimesh's default steps, distance_threshold 0.1 of the source's bounding-box
  diagonal (its default), matches and normals (8 neighbours) from the points
  (`use_faces=False`: the target has no faces);
- `nricp_amberg_t015`: the same with distance_threshold 0.015, the best of 0.1, 0.05,
  0.03, 0.015, 0.01, 0.006 on the sample target (0.013 against 0.022 there);
- `arap_s1`: Open3D `deform_as_rigid_as_possible` from the similarity's result with
  the labelled vertices as handles at S1 (Smoothed energy);
- `arap_s1_s2`: the same with, as further handles, each vertex nearest to some S2
  point, placed at the mean of its S2 points (Open3D's handles are hard constraints,
  so these are hard too);
- `ours`: `deform.deform` with its defaults.
Each result is measured as `experiment.run_trial` measures it: mapped back into the
target's frame, aligned by its labelled vertices (no ICP) and compared with the target's
front surface; `face_rms` is the face region's scan-to-model RMS, normalised (head height
2). `vs_ours` is a method's RMS over ours; `ours_lower` whether ours is below it.
"""
from __future__ import annotations

import os
import time

import numpy as np
import open3d as o3d

from o3dface.capture.synth import load_subject
from o3dface.evaluation.experiment import front_surface, sample_inputs
from o3dface.evaluation.scan import EvaluationParams, evaluate
from o3dface.filters.deform import deform
from o3dface.head import GenericHead, load_generic
from o3dface.transforms import Similarity, fit_similarity

TARGETS = os.environ.get("O3DFACE_BENCH_BASELINE_TARGETS", "sample,ict:0,ict:1,ict:2").split(",")
N_S2 = int(os.environ.get("O3DFACE_BENCH_BASELINE_S2", "300"))
TITLE = f"Deformation baselines vs ours: dense generic, 9 S1 + {N_S2} S2 points, seed 0"


def run() -> list[dict]:
    generic = load_generic("dense")
    methods = {"rigid_scale": _rigid_scale, "nricp_amberg": _nricp,
               "nricp_amberg_t015": lambda g, s1, s2: _nricp(g, s1, s2, threshold=0.015),
               "arap_s1": _arap,
               "arap_s1_s2": lambda g, s1, s2: _arap(g, s1, s2, with_s2=True), "ours": _ours}
    rows = []
    for spec in TARGETS:
        subject = load_subject(spec)
        front = front_surface(subject.scan)
        s1, s2, frame = sample_inputs(subject, front, N_S2, 0)
        case = []
        for name, method in methods.items():
            start = time.perf_counter()
            vertices, triangles, labels = method(generic, s1, s2)
            seconds = time.perf_counter() - start
            result = _measure(vertices, triangles, labels, frame, subject, front)
            case.append({"target": spec, "method": name, "seconds": seconds,
                         "face_rms": result.scan_to_model.rms, "model_to_scan_rms": result.model_to_scan.rms,
                         "eyes": result.table["eyes"], "mouth": result.table["mouth"],
                         "cheeks": result.table["cheeks"]})
        ours = case[-1]["face_rms"]
        for row in case:
            row["vs_ours"] = row["face_rms"] / ours
            row["ours_lower"] = None if row["method"] == "ours" else ours < row["face_rms"]
        beaten = [row["method"] for row in case if row["ours_lower"] is False]
        print(f"{spec}: ours has the lowest face RMS: {not beaten}"
              + (f" (lower: {', '.join(beaten)})" if beaten else ""))
        rows += case
    return rows


def _similarity(generic: GenericHead, s1) -> tuple[Similarity, list[str]]:
    names = [name for name in generic.labels if name in s1]
    source = np.asarray(generic.mesh.vertices)[[generic.labels[n] for n in names]]
    return fit_similarity(source, np.array([s1[n] for n in names])), names


def _rigid_scale(generic, s1, s2):
    sim, _ = _similarity(generic, s1)
    return sim.apply(np.asarray(generic.mesh.vertices)), np.asarray(generic.mesh.triangles), generic.labels


def _nricp(generic, s1, s2, threshold: float = 0.1):
    import trimesh
    from trimesh.registration import nricp_amberg

    vertices, triangles, labels = _rigid_scale(generic, s1, s2)
    names = list(labels)
    source = trimesh.Trimesh(vertices, triangles, process=False)
    moved = nricp_amberg(source, np.asarray(s2), source_landmarks=np.array([labels[n] for n in names]),
                         target_positions=np.array([s1[n] for n in names]), use_faces=False,
                         distance_threshold=threshold)
    return np.asarray(moved, float), triangles, labels


def _arap(generic, s1, s2, with_s2: bool = False):
    vertices, triangles, labels = _rigid_scale(generic, s1, s2)
    names = list(labels)
    handles = np.array([labels[n] for n in names])
    targets = np.array([s1[n] for n in names])
    if with_s2:
        search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(vertices))
        search.knn_index()
        nearest = search.knn_search(o3d.core.Tensor(np.asarray(s2, float)), 1)[0].numpy().ravel()
        chosen, inverse = np.unique(nearest, return_inverse=True)
        mean = np.zeros((len(chosen), 3))
        np.add.at(mean, inverse, s2)
        mean /= np.bincount(inverse)[:, None]
        free = ~np.isin(chosen, handles)
        handles, targets = np.concatenate([handles, chosen[free]]), np.vstack([targets, mean[free]])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    out = mesh.deform_as_rigid_as_possible(o3d.utility.IntVector(handles.astype(np.int32).tolist()),
                                           o3d.utility.Vector3dVector(targets), 50,
                                           o3d.geometry.DeformAsRigidAsPossibleEnergy.Smoothed, 0.01)
    return np.asarray(out.vertices), triangles, labels


def _ours(generic, s1, s2):
    mesh, report = deform(generic, s1, s2)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles), report.labels


def _measure(vertices, triangles, labels, frame: Similarity, subject, front):
    """As `experiment.run_trial`: back into the target's frame, then `evaluate` against the
    front surface with refine=False."""
    V = frame.inverse().apply(vertices)
    model = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(triangles))
    model.compute_vertex_normals()
    truth = {k: np.asarray(v, float) for k, v in subject.landmarks.points.items()}
    return evaluate(model, {k: V[i] for k, i in labels.items()}, front, truth,
                    subject.landmarks.head_height, EvaluationParams(refine=False))
