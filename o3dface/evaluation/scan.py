"""Accuracy of a reconstructed head against a ground-truth scan (Section 4 of the paper).

The model is aligned to the scan by a similarity from the labelled points, then a rigid
ICP refinement on the face region. That refinement **flatters** the error: it removes
whatever misplacement a global rigid motion can explain, so figures measured this way
are the shape error alone, not the reconstruction's error in its own frame (for that,
align by the cameras, as an independent check does).

All figures are in normalised units: the scan is scaled so that the head height (top of
the scan minus the chin's y, or `head_height` of a face mask) is 2, as in Table 1.

The alignment is checked, not trusted: the labels' RMS residual (normalised) after the
similarity and after the ICP are measured and kept. An ICP that moves the labels away
from the scan's by more than it may (measured: on a face mask wound inwards, the ICP
turned the model 33-82° away from the similarity and left Table 1 without points) is
dropped for the similarity; a similarity whose labels miss the scan's by more than any
head shape explains is refused. Face regions wound away from the viewer (-z, as some
tools write face masks) are rewound, since Table 1 and the face region read the facets'
facing.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..filters.quality import make_mesh
from ..raycasting import float_tensor, mesh_scene
from ..transforms import Similarity, fit_similarity

# Table 1's regions, as the pairs of labels whose joining lines carry their test points.
_EYES = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_bridge")
_MOUTH = ("mouth_right", "mouth_left", "nose_tip", "chin")
_CHEEKS = (("right_eye_outer", "mouth_right"), ("right_eye_inner", "mouth_right"),
           ("right_eye_outer", "nose_tip"), ("left_eye_outer", "mouth_left"),
           ("left_eye_inner", "mouth_left"), ("left_eye_outer", "nose_tip"))
REGIONS = ("eyes", "mouth", "cheeks")


@dataclass(frozen=True)
class EvaluationParams:
    """face_radius: the face region is the surface within face_radius x the outer-eye
    distance of the point between nose tip and nose bridge, facing +z.
    samples: surface samples per distance direction. refine: run the rigid ICP.
    icp_label_slack: the ICP is kept while it leaves the labels' RMS residual within
    max(2x, + this) of the similarity's (normalised units; labels are approximate, so a
    right ICP moves them a little: measured 0.001-0.004 on reconstructions of the sample
    and on the generic head, 0.025 for a sphere cap slid back by it, 0.26-0.53 for ICPs
    that turned off a face mask). max_label_rms: a similarity leaving a larger residual
    is refused (the generic head, another person's shape, leaves 0.04 on the sample)."""
    face_radius: float = 1.1
    samples: int = 200_000
    refine: bool = True
    icp_iterations: int = 50
    seed: int = 0
    icp_label_slack: float = 0.05
    max_label_rms: float = 0.2

    def check(self) -> None:
        if not (self.face_radius > 0 and self.samples >= 1 and self.icp_iterations >= 1
                and self.icp_label_slack >= 0 and self.max_label_rms > 0):
            raise InputError("EvaluationParams", "face_radius, samples, icp_iterations and max_label_rms "
                                                 "must be positive, icp_label_slack non-negative")


@dataclass(frozen=True)
class AlignmentCheck:
    """The labels' RMS residual (normalised) after the label similarity and after the
    ICP (nan when not run), the ICP's rotation away from the similarity (degrees), which
    alignment was used ("icp" or "similarity"), the labels measured, and whether the
    scan's or the model's face region was rewound to face the viewer."""
    label_rms_similarity: float
    label_rms_icp: float
    icp_rotation_deg: float
    used: str
    labels: int
    scan_rewound: bool = False
    model_rewound: bool = False


@dataclass(frozen=True)
class DistanceStats:
    """Unsigned surface distances, normalised units."""
    rms: float
    mean: float
    median: float
    p95: float
    max: float
    count: int

    @staticmethod
    def of(d: np.ndarray) -> "DistanceStats":
        if len(d) == 0:
            raise InputError(None, "no surface samples fall in the face region")
        return DistanceStats(float(np.sqrt(np.mean(d ** 2))), float(d.mean()), float(np.median(d)),
                             float(np.percentile(d, 95)), float(d.max()), int(len(d)))


@dataclass(frozen=True)
class Evaluation:
    """What `evaluate` measured. `model_errors` is each model vertex's distance to the scan
    (normalised), for heat maps; `alignment` maps model coordinates into the scan's."""
    table: dict[str, float]
    table_counts: dict[str, int]
    scan_to_model: DistanceStats
    model_to_scan: DistanceStats
    hausdorff: float
    alignment: Similarity
    normalisation: float
    model_errors: np.ndarray = field(repr=False)
    alignment_check: AlignmentCheck | None = None

    def summary(self) -> dict:
        return {"table1_mean_abs_dz": self.table, "table1_points": self.table_counts,
                "scan_to_model": vars(self.scan_to_model), "model_to_scan": vars(self.model_to_scan),
                "hausdorff": self.hausdorff, "normalisation": self.normalisation,
                "alignment": self.alignment.as_dict(),
                "alignment_check": None if self.alignment_check is None else vars(self.alignment_check)}


def evaluate(model: o3d.geometry.TriangleMesh, model_landmarks: dict[str, np.ndarray],
             scan: o3d.geometry.TriangleMesh, scan_landmarks: dict[str, np.ndarray],
             head_height: float | None = None, params: EvaluationParams = EvaluationParams(),
             source: str | None = None) -> Evaluation:
    """Align `model` to `scan`, then measure Table 1's depth errors and the face-region
    surface distances both ways. Landmarks: label -> (3,) position, each mesh's units.
    source: what to name in errors (e.g. "head.ply against scan.ply")."""
    params.check()
    norm = normalisation(scan, scan_landmarks, head_height)
    scan_lm = {k: np.asarray(v, float) for k, v in scan_landmarks.items()}
    centre, radius = face_region(scan_lm, params.face_radius)
    scan, scan_rewound = facing_viewer(scan, centre, radius)
    rough = align(model, model_landmarks, scan, scan_lm, replace(params, refine=False))
    model, model_rewound = facing_viewer(model, rough.inverse().apply(centre[None])[0], radius / rough.scale, rough.R)
    alignment, check = checked_alignment(model, model_landmarks, scan, scan_lm, norm, params, source)
    check = replace(check, scan_rewound=scan_rewound, model_rewound=model_rewound)
    model_v = alignment.apply(np.asarray(model.vertices)) * norm
    scan_v = np.asarray(scan.vertices) * norm
    lm = {k: np.asarray(v, float) * norm for k, v in scan_landmarks.items()}
    model_n = make_mesh(model_v, np.asarray(model.triangles))
    scan_n = make_mesh(scan_v, np.asarray(scan.triangles))
    model_scene, scan_scene = mesh_scene(model_n), mesh_scene(scan_n)  # each built once: the scan's is costly
    table, counts = depth_errors(model_n, scan_n, lm, model_scene, scan_scene)
    centre, radius = face_region(lm, params.face_radius)
    s2m = _face_distances(scan_n, model_scene, centre, radius, params)
    m2s = _face_distances(model_n, scan_scene, centre, radius, params)
    vertex_err = scan_scene.compute_distance(float_tensor(model_v)).numpy().astype(float)
    return Evaluation(table, counts, DistanceStats.of(s2m), DistanceStats.of(m2s),
                      float(max(s2m.max(), m2s.max())), alignment, norm, vertex_err, check)


def normalisation(scan, landmarks, head_height: float | None = None) -> float:
    """The factor that makes the head height 2 (y spans [-1, 1] in the paper)."""
    if head_height is None:
        if "chin" not in landmarks:
            raise InputError(None, "scan landmarks need 'chin' (or a head_height) to normalise")
        head_height = float(np.asarray(scan.vertices)[:, 1].max() - landmarks["chin"][1])
    if not head_height > 0:
        raise InputError(None, f"head height must be positive, got {head_height}")
    return 2.0 / head_height


def face_region(landmarks: dict[str, np.ndarray], factor: float) -> tuple[np.ndarray, float]:
    """Centre and radius of the face region: factor x outer-eye distance around the
    point between nose tip and nose bridge."""
    need = ("nose_tip", "nose_bridge", "right_eye_outer", "left_eye_outer")
    missing = [k for k in need if k not in landmarks]
    if missing:
        raise InputError(None, f"landmarks lack {', '.join(missing)} for the face region")
    centre = (landmarks["nose_tip"] + landmarks["nose_bridge"]) / 2
    return centre, factor * float(np.linalg.norm(landmarks["right_eye_outer"] - landmarks["left_eye_outer"]))


def checked_alignment(model, model_landmarks, scan, scan_landmarks, norm: float, params: EvaluationParams,
                      source: str | None = None) -> tuple[Similarity, AlignmentCheck]:
    """`align`, checked at the labels (see the module docstring): the ICP's result when it
    keeps the labels' RMS residual (normalised by `norm`) within max(2x, +icp_label_slack)
    of the similarity's, else the similarity; InputError naming `source` when even the
    similarity misses by more than max_label_rms."""
    shared = sorted(set(model_landmarks) & set(scan_landmarks))
    similarity = align(model, model_landmarks, scan, scan_landmarks, replace(params, refine=False))
    A = np.array([model_landmarks[k] for k in shared], float)
    B = np.array([scan_landmarks[k] for k in shared], float)
    label_rms = lambda sim: float(np.sqrt(np.mean(np.sum((sim.apply(A) - B) ** 2, axis=1))) * norm)
    before = label_rms(similarity)
    if not before <= params.max_label_rms:
        raise InputError(source, f"the model's labels miss the scan's by {before:.3f} (RMS, head height 2; "
                                 f"at most {params.max_label_rms} is plausible) after the best similarity: "
                                 "the landmarks do not belong to these meshes, or are in other units or labels")
    if not params.refine:
        return similarity, AlignmentCheck(before, float("nan"), float("nan"), "similarity", len(shared))
    refined = align(model, model_landmarks, scan, scan_landmarks, params)
    after = label_rms(refined)
    turn = refined.R @ similarity.R.T
    degrees = float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1.0, 1.0))))
    keep = after <= max(2.0 * before, before + params.icp_label_slack)
    return (refined if keep else similarity), AlignmentCheck(before, after, degrees, "icp" if keep else "similarity",
                                                             len(shared))


def facing_viewer(mesh: o3d.geometry.TriangleMesh, centre: np.ndarray, radius: float,
                  R: np.ndarray = np.eye(3)) -> tuple[o3d.geometry.TriangleMesh, bool]:
    """`mesh`, with its triangles' winding reversed when its face region (triangles within
    `radius` of `centre`, mesh units) faces away from the viewer on the whole (area-weighted
    normal along -z once turned by `R` into the scan's frame); and whether it was."""
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    corners = V[T]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # length: twice the area
    near = np.linalg.norm(corners.mean(axis=1) - centre, axis=1) < radius
    if not (normals[near] @ R[2]).sum() < 0:
        return mesh, False
    return make_mesh(V, T[:, ::-1]), True


def align(model, model_landmarks, scan, scan_landmarks, params: EvaluationParams) -> Similarity:
    """Similarity from the shared labels (Umeyama), then rigid point-to-plane ICP on the
    face region (when params.refine). Returns the model -> scan map."""
    shared = sorted(set(model_landmarks) & set(scan_landmarks))
    if len(shared) < 3:
        raise InputError(None, f"model and scan share only {len(shared)} labelled points; need 3")
    sim = fit_similarity(np.array([model_landmarks[k] for k in shared], float),
                         np.array([scan_landmarks[k] for k in shared], float))
    if not params.refine:
        return sim
    centre, radius = face_region({k: np.asarray(v, float) for k, v in scan_landmarks.items()},
                                 params.face_radius)
    source = face_cloud(make_mesh(sim.apply(np.asarray(model.vertices)), np.asarray(model.triangles)),
                         centre, radius, 20_000, params.seed)
    target = face_cloud(scan, centre, radius, 50_000, params.seed)
    return Similarity.from_matrix(rigid_icp(source, target, 0.1 * radius, params.icp_iterations)).compose(sim)


def rigid_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, max_distance: float,
              iterations: int) -> np.ndarray:
    """4x4 rigid transform taking `source` onto `target` (which carries normals): point-to-
    plane ICP from the identity, pairs at most `max_distance` apart."""
    return o3d.pipelines.registration.registration_icp(
        source, target, max_distance, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)).transformation


def depth_errors(model, scan, landmarks, model_scene, scan_scene) -> tuple[dict[str, float], dict[str, int]]:
    """The paper's protocol: test points at 1/4, 1/2, 3/4 of the lines joining labelled
    points; at each (x, y) compare the z of model and scan (rays cast along -z, all
    regions' points at once, through each mesh's RaycastingScene); mean |dz| per region.
    Normalised meshes and landmarks."""
    regions, points = [], []
    for region, pairs in _region_pairs(landmarks).items():
        a = np.array([landmarks[p] for p, _ in pairs]).reshape(-1, 3)
        b = np.array([landmarks[q] for _, q in pairs]).reshape(-1, 3)
        points.append((a[:, None] + np.array([0.25, 0.5, 0.75])[None, :, None] * (b - a)[:, None]).reshape(-1, 3))
        regions += [region] * len(points[-1])
    points, regions = np.concatenate(points), np.array(regions)
    dz = _front_depth(model, model_scene, points) - _front_depth(scan, scan_scene, points)
    table, counts = {}, {}
    for region in REGIONS:
        found = dz[(regions == region) & np.isfinite(dz)]
        table[region] = float(np.abs(found).mean()) if len(found) else float("nan")
        counts[region] = int(len(found))
    return table, counts


def _region_pairs(landmarks) -> dict[str, list[tuple[str, str]]]:
    have = set(landmarks)
    within = lambda group: [(p, q) for i, p in enumerate(group) for q in group[i + 1:] if {p, q} <= have]
    return {"eyes": within(_EYES), "mouth": within(_MOUTH),
            "cheeks": [pair for pair in _CHEEKS if set(pair) <= have]}


def _front_depth(mesh, scene, points: np.ndarray) -> np.ndarray:
    """z of the first surface hit by a ray cast along -z through each point's (x, y); nan on
    a miss, or where the first facet hit faces away (-z): the ray went through a hole, such
    as an eye or mouth opening a range scan does not see into."""
    top = np.asarray(mesh.vertices)[:, 2].max() + 1.0
    rays = np.hstack([points[:, :2], np.full((len(points), 1), top), np.tile([0.0, 0.0, -1.0], (len(points), 1))])
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    t = hit["t_hit"].numpy().astype(float)
    facing = hit["primitive_normals"].numpy()[:, 2] > 0
    return np.where(np.isfinite(t) & facing, top - t, np.nan)


def _face_distances(sampled, target_scene, centre, radius, params) -> np.ndarray:
    points = np.asarray(face_cloud(sampled, centre, radius, params.samples, params.seed).points)
    return target_scene.compute_distance(float_tensor(points)).numpy().astype(float)


def face_cloud(mesh, centre, radius, n, seed) -> o3d.geometry.PointCloud:
    """Uniform samples of the mesh's face region (near `centre`, normal towards +z)."""
    o3d.utility.random.seed(seed)
    cloud = mesh.sample_points_uniformly(n, use_triangle_normal=True)
    P, N = np.asarray(cloud.points), np.asarray(cloud.normals)
    keep = np.flatnonzero((np.linalg.norm(P - centre, axis=1) < radius) & (N[:, 2] > 0))
    return cloud.select_by_index(keep)


def surface_distances(sampled: o3d.geometry.TriangleMesh, target: o3d.geometry.TriangleMesh,
                      samples: int, seed: int = 0) -> DistanceStats:
    """One-way distances from `samples` uniform points on `sampled` to `target`'s surface
    (Open3D RaycastingScene), in the meshes' units: the figure pymeshlab's Hausdorff
    filter computes, and `reference_distances` checks."""
    points = uniform_surface_points(sampled, samples, np.random.default_rng(seed))
    return DistanceStats.of(mesh_scene(target).compute_distance(o3d.core.Tensor(points)).numpy().astype(float))


def uniform_surface_points(mesh: o3d.geometry.TriangleMesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float32 points uniform over the area of `mesh`: a triangle drawn by area,
    then a point uniform in it (square-root barycentrics), drawn from `rng` alone. The
    points come in triangle order, so distance queries on them walk the target's BVH
    coherently: up to 1.5x faster than on `sample_points_uniformly`'s points."""
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    corners = V[T]
    area = np.cumsum(np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                             corners[:, 2] - corners[:, 0]), axis=1))
    if len(area) == 0 or not area[-1] > 0:
        raise InputError(None, "cannot sample a mesh of zero area")
    pick = np.minimum(np.searchsorted(area, np.sort(rng.random(n)) * area[-1], side="right"),
                      len(area) - 1)
    r1, r2 = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    a, b, c = corners[pick, 0], corners[pick, 1], corners[pick, 2]
    return ((1 - r1) * a + r1 * ((1 - r2) * b + r2 * c)).astype(np.float32)


def reference_distances(sampled: o3d.geometry.TriangleMesh, target: o3d.geometry.TriangleMesh,
                        samples: int) -> DistanceStats:
    """pymeshlab's one-way Hausdorff sampling of the same figure (mean, RMS, max; median
    and p95 are not reported by it and come back as nan)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    for mesh in (sampled, target):
        ms.add_mesh(pymeshlab.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles)))
    diag = float(np.linalg.norm(np.ptp(np.asarray(target.vertices), axis=0)))
    out = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplenum=samples, sampleface=True,
                                    samplevert=False, maxdist=pymeshlab.PureValue(diag))
    return DistanceStats(out["RMS"], out["mean"], float("nan"), float("nan"), out["max"], int(out["n_samples"]))


def write_evaluation(result: Evaluation, model: o3d.geometry.TriangleMesh, scan: o3d.geometry.TriangleMesh,
                     scan_landmarks: dict[str, np.ndarray], out_dir, protect=(), vmax: float = 0.03) -> dict:
    """evaluation.json, an error heat map on the model, a histogram of the scan-to-model
    distances and the model-beside-scan sheet, in `out_dir`. Returns name -> path."""
    from pathlib import Path

    from ..io import jsonable, write_json
    from .charts import histogram
    from .figures import comparison_sheet, heat_map
    out = Path(out_dir)
    aligned = o3d.geometry.TriangleMesh(model)
    aligned.vertices = o3d.utility.Vector3dVector(result.alignment.apply(np.asarray(model.vertices)))
    centre, radius = face_region({k: np.asarray(v, float) for k, v in scan_landmarks.items()}, 1.0)
    radius *= 1.6
    plain = o3d.geometry.TriangleMesh(aligned.vertices, aligned.triangles)
    return {"evaluation": write_json(out / "evaluation.json", jsonable(result.summary()), protect),
            "heat_map": heat_map(plain, result.model_errors, vmax, centre, radius, out / "error_heat_map.png",
                                 protect=protect),
            "histogram": histogram(result.model_errors, out / "error_histogram.png",
                                   "model-to-scan distance (normalised)", protect=protect),
            "comparison": comparison_sheet(aligned, scan, centre, radius, out / "model_and_scan.png",
                                           protect=protect)}


def table1(result: Evaluation) -> str:
    """Table 1's layout (mean |dz| per region) with the surface distances, as text."""
    t, s2m, m2s = result.table, result.scan_to_model, result.model_to_scan
    return "\n".join([
        f"{'':14}{'Eyes':>8}{'Mouth':>8}{'Cheeks':>8}",
        f"{'mean |dz|':14}{t['eyes']:8.4f}{t['mouth']:8.4f}{t['cheeks']:8.4f}",
        f"face RMS scan->model {s2m.rms:.4f}, model->scan {m2s.rms:.4f}, median {s2m.median:.4f}, "
        f"p95 {s2m.p95:.4f}, Hausdorff {result.hausdorff:.4f} (normalised, head height 2)"])
