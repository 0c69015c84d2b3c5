"""Deformation experiments on known targets: S1 and S2 sampled from a head whose surface
is known, with noise, in a random frame; the generic head deformed onto them and the
result measured against the target (Section 4 of the paper, without the photographs).

S1 is the target's nine landmarks and S2 points drawn uniformly on its face region, both
with Gaussian noise (0.05 cm for an ICT head, scaled by the head height for other units),
then moved by a random similarity so the deformation cannot lean on the target's frame.
S2 is drawn from the part of the face region seen from the front (+z), as photographs
would give it, and the distances are measured against that front surface (`full` also
against the whole target). No ICP refinement: the frame error counts.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..capture.synth import Subject
from ..filters.deform import DeformParams, DeformReport, deform
from ..head import GenericHead
from ..raycasting import raycasting_scene
from ..transforms import Similarity
from .scan import Evaluation, EvaluationParams, evaluate, face_region

NOISE_CM = 0.05
ICT_HEAD_HEIGHT_CM = 24.0


@dataclass(frozen=True)
class Trial:
    """One deformation run: the inputs' frame, the result in the target's frame (its
    labelled vertices as landmarks), the deformation report and the measurements."""
    target: str
    n_s2: int
    seed: int
    frame: Similarity
    mesh: o3d.geometry.TriangleMesh
    landmarks: dict[str, np.ndarray]
    report: DeformReport
    front: Evaluation
    full: Evaluation | None


def noise_sigma(subject: Subject) -> float:
    """0.05 cm for a head in cm, else the same fraction of the head height."""
    if subject.landmarks.units == "cm":
        return NOISE_CM
    return NOISE_CM * subject.landmarks.head_height / ICT_HEAD_HEIGHT_CM


def random_similarity(rng: np.random.Generator, scale_range=(0.2, 5.0)) -> Similarity:
    """A random rotation (uniform), log-uniform scale and a translation of ~100 units."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    scale = float(np.exp(rng.uniform(*np.log(scale_range))))
    return Similarity(scale, R, rng.normal(0, 100, 3))


def front_surface(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """The triangles of `mesh` with a corner or centroid seen from +z (a ray towards
    +z from it, started a hair off the surface, leaves the mesh without a hit)."""
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    probes = np.concatenate([V[T].transpose(1, 0, 2), V[T].mean(axis=1)[None]])  # (4, m, 3)
    eps = 1e-5 * float(np.ptp(V, axis=0).max())
    origins = probes.reshape(-1, 3) + [0.0, 0.0, eps]
    rays = np.hstack([origins, np.tile([0.0, 0.0, 1.0], (len(origins), 1))]).astype(np.float32)
    seen = ~np.isfinite(raycasting_scene(V, T).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    keep = seen.reshape(4, -1).any(axis=0)
    front = o3d.geometry.TriangleMesh(mesh.vertices, o3d.utility.Vector3iVector(T[keep]))
    front.remove_unreferenced_vertices()
    return front


def sample_face_points(surface: o3d.geometry.TriangleMesh, landmarks: dict[str, np.ndarray],
                       n: int, rng: np.random.Generator, factor: float = 1.1) -> np.ndarray:
    """(n, 3) points uniform on the face region of `surface` (within factor x the
    outer-eye distance of the point between nose tip and nose bridge, facing +z)."""
    centre, radius = face_region(landmarks, factor)
    o3d.utility.random.seed(int(rng.integers(2 ** 31)))
    cloud = surface.sample_points_uniformly(max(50 * n, 50_000), use_triangle_normal=True)
    P, N = np.asarray(cloud.points), np.asarray(cloud.normals)
    inside = np.flatnonzero((np.linalg.norm(P - centre, axis=1) < radius) & (N[:, 2] > 0))
    return P[rng.choice(inside, n, replace=False)]


def sample_inputs(subject: Subject, front: o3d.geometry.TriangleMesh, n_s2: int, seed: int):
    """S1 (label -> (3,)), S2 (n_s2, 3), both noisy and moved by a random similarity,
    and that similarity (target frame -> input frame)."""
    rng = np.random.default_rng(seed)
    sigma = noise_sigma(subject)
    landmarks = {k: np.asarray(v, float) for k, v in subject.landmarks.points.items()}
    s1 = {k: v + rng.normal(0, sigma, 3) for k, v in landmarks.items()}
    s2 = sample_face_points(front, landmarks, n_s2, rng) + rng.normal(0, sigma, (n_s2, 3))
    frame = random_similarity(rng)
    return {k: frame.apply(v[None])[0] for k, v in s1.items()}, frame.apply(s2), frame


def run_trial(generic: GenericHead, subject: Subject, n_s2: int, seed: int = 0,
              params: DeformParams = DeformParams(), full: bool = False,
              front: o3d.geometry.TriangleMesh | None = None) -> Trial:
    """Sample the inputs, deform, bring the result back into the target's frame and
    evaluate it against the target's front surface (and the whole target if `full`)."""
    front = front_surface(subject.scan) if front is None else front
    s1, s2, frame = sample_inputs(subject, front, n_s2, seed)
    mesh, report = deform(generic, s1, s2, params=params)
    back = frame.inverse()
    V = back.apply(np.asarray(mesh.vertices))
    model = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), mesh.triangles)
    model.compute_vertex_normals()
    landmarks = {k: V[i] for k, i in report.labels.items()}
    truth = {k: np.asarray(v, float) for k, v in subject.landmarks.points.items()}
    measure = lambda target: evaluate(model, landmarks, target, truth, subject.landmarks.head_height,
                                      EvaluationParams(refine=False))
    return Trial(subject.name, n_s2, seed, frame, model, landmarks, report,
                 measure(front), measure(subject.scan) if full else None)
