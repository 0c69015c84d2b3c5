"""Deform the generic head onto the face points S1 (labelled) and S2 (unlabelled): the five
steps of Section 3 of the paper chained, in the head frame.

S1 and S2 arrive in any frame (the reconstruction's metric frame: any rotation, scale
and translation). The similarity that best maps the generic head's labelled vertices
onto S1 (Umeyama) gives the head frame; its inverse brings S1 and S2 into it, where the
bands are horizontal and the extents run along the head's axes. There the filters run
in order: global scaling -> local scaling (4 bands) -> coarse springs (S1 as handles) ->
smooth fit (the whole mesh bent towards S2 as soft constraints; S2's outliers set aside) ->
fine deformation (S2: move, insert with the modified Delaunay cavity, or reject) ->
mesh improvement (the labelled vertices kept fixed; in the smooth fit and the fine
deformation too, but for the labels given as `free_labels`). The result is mapped back into the
frame of S1; the report keeps that head-frame similarity (the texture stage needs the
head's axes) and every filter's report.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Collection, Mapping

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..head import GenericHead
from ..transforms import Similarity, fit_similarity
from .cavity import CavityParams, CavityReport, insert_points
from .improve import ImproveParams, ImproveReport, improve_mesh
from .quality import make_mesh, mesh_arrays
from .scale import GlobalScaleParams, ScaleReport, scale_global, scale_local
from .smooth import SmoothFitParams, SmoothFitReport, smooth_fit
from .springs import SpringParams, SpringReport, spring_deform


def _fine_defaults() -> CavityParams:
    """r = 0.2 mean edge: a point close to a vertex moves it, 10 rings following with the
    springs; the others are inserted through the modified cavity, adding resolution
    where S2 is dense; tau = 2 edges. Measured (scripts/deform_demo.py, ict:0..4 and the
    sample, 3,000 S2 points): face RMS 0.0036-0.0042 but ict:3 0.0096, against
    0.0047-0.0106 with r = 1 (moves only)."""
    return CavityParams(move_radius=0.2, max_distance=2.0, springs=SpringParams(rings=10))


@dataclass(frozen=True)
class DeformParams:
    """One parameter object per step. The fine-step and improvement defaults were
    chosen by measuring the face region's RMS distance on ICT identity heads and the
    sample scan (9 S1 + 300 / 3,000 S2 points with noise; `scripts/deform_demo.py`):
    3 improvement rounds, as more smoothing draws the surface off S2."""
    global_scale: GlobalScaleParams = field(default_factory=GlobalScaleParams)
    local_scale: bool = True
    springs: SpringParams = field(default_factory=SpringParams)
    smooth: SmoothFitParams | None = field(default_factory=SmoothFitParams)
    cavity: CavityParams = field(default_factory=_fine_defaults)
    improve: ImproveParams = field(default_factory=lambda: ImproveParams(rounds=3))


@dataclass(frozen=True)
class DeformReport:
    """What each step did. head_frame maps head-frame coordinates (Y up, +Z out of the
    face, generic-head units) into the frame of S1, the output's frame; `labels` gives
    the output vertex of each label, `free_labels` those whose vertices S2 could move;
    `seconds` per step and in total."""
    head_frame: Similarity
    labels: dict[str, int]
    free_labels: list[str]
    global_scale: ScaleReport
    local_scale: ScaleReport | None
    springs: SpringReport
    smooth: SmoothFitReport | None
    cavity: CavityReport
    improve: ImproveReport
    seconds: dict[str, float]

    def summary(self) -> dict:
        """The counts and quality a log or report.json shows."""
        c, q0, q1 = self.cavity, self.global_scale.quality_before, self.improve.quality_after
        outliers = 0 if self.smooth is None else self.smooth.n_outliers
        return {"head_frame": self.head_frame.as_dict(), "free_labels": self.free_labels,
                "s2": {"points": c.n_points + outliers, "outliers": outliers, "moved": c.moved, "inserted": c.inserted,
                       "face_splits": c.face_splits, "rejected_far": c.rejected_far,
                       "rejected_curvature": c.rejected_curvature,
                       "rejected_visibility": c.rejected_visibility,
                       "rejected_fixed": c.rejected_fixed},
                "improve": {"flips": self.improve.flips, "splits": self.improve.splits,
                            "collapses": self.improve.collapses},
                "quality_before": vars(q0), "quality_after": vars(q1), "seconds": self.seconds}


def deform(generic: GenericHead, s1: Mapping[str, np.ndarray], s2: np.ndarray, *,
           params: DeformParams = DeformParams(), free_labels: Collection[str] = ()
           ) -> tuple[o3d.geometry.TriangleMesh, DeformReport]:
    """Deform `generic` onto S1 (label -> (3,) point) and S2 ((n, 3) points), both in
    one frame of any pose and scale. Returns the deformed mesh in that frame and the
    DeformReport. The generic head is not modified.

    free_labels: S1 labels whose vertices S2 may move once the springs have put them on
    S1 (the others stay there): a face detector's points, which lie 2-50 px from the
    labels' definition where clicks lie within a pixel or two. Measured without clicks
    (9 views, ±40°, 1024², face RMS aligned by the cameras), held -> free: 22 heads plain
    (the sample, ict:2, 3, 100-119 but 103, refused), median 0.0052 -> 0.0050, 13 better
    (ict:116 0.0067 -> 0.0058, ict:110 0.0068 -> 0.0061, ict:2 0.0040 -> 0.0036), 3 worse
    (ict:118 0.0073 -> 0.0076, the sample and ict:113 by 0.0001); 8 under the photo preset
    blinking, 6 better by 0.0001-0.0003, none worse; talking, no change. Clicked labels
    freed did no better (ict:101 0.0072 -> 0.0075, the others within 0.0001)."""
    start = time.perf_counter()
    names, s1_points, s2 = _check_inputs(generic, s1, s2)
    index = np.array([generic.labels[name] for name in names], dtype=np.int64)
    free = np.array([name in free_labels for name in names], bool)
    held = index[~free]
    head_frame = fit_similarity(np.asarray(generic.mesh.vertices)[index], s1_points)
    to_head = head_frame.inverse()
    s1_head = dict(zip(names, to_head.apply(s1_points)))
    seconds = {}
    mesh, global_report = _timed(seconds, "global_scale", scale_global, generic.mesh,
                                 generic.labels, s1_head, params=params.global_scale)
    local_report = None
    if params.local_scale:
        mesh, local_report = _timed(seconds, "local_scale", scale_local, mesh, generic.labels, s1_head)
    mesh, spring_report = _timed(seconds, "springs", spring_deform, mesh, index,
                                 to_head.apply(s1_points), params=params.springs)
    s2_head, smooth_report = to_head.apply(s2), None
    if params.smooth is not None:
        mesh, smooth_report = _timed(seconds, "smooth", smooth_fit, mesh, s2_head, fixed=held,
                                     params=params.smooth)
        s2_head = s2_head[smooth_report.inliers]
    mesh, cavity_report = _timed(seconds, "cavity", insert_points, mesh, s2_head,
                                 params=params.cavity, fixed=held)
    mesh, improve_report = _timed(seconds, "improve", improve_mesh, mesh, params=params.improve,
                                  fixed=index)
    labels = {name: int(improve_report.vertex_map[i]) for name, i in zip(names, index)}
    vertices, triangles = mesh_arrays(mesh)
    seconds["total"] = time.perf_counter() - start
    return make_mesh(head_frame.apply(vertices), triangles), DeformReport(
        head_frame, labels, [name for name, loose in zip(names, free) if loose], global_report, local_report,
        spring_report, smooth_report, cavity_report, improve_report, seconds)


def _timed(seconds: dict, step: str, function, *args, **kwargs):
    begin = time.perf_counter()
    result = function(*args, **kwargs)
    seconds[step] = time.perf_counter() - begin
    return result


def _check_inputs(generic: GenericHead, s1, s2) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The labels shared by S1 and the head (>= 3), their (k, 3) points, and S2 (n, 3)."""
    if not isinstance(s1, Mapping):
        raise InputError("s1", "must map each label to a (3,) point")
    names = [name for name in generic.labels if name in s1]
    unknown = sorted(set(s1) - set(generic.labels))
    if unknown:
        raise InputError("s1", f"labels the generic head lacks: {', '.join(unknown)}")
    if len(names) < 3:
        raise InputError("s1", f"need at least 3 labelled points, got {len(names)}")
    try:
        points = np.array([np.asarray(s1[name], dtype=np.float64).reshape(3) for name in names])
    except (TypeError, ValueError):
        raise InputError("s1", "every labelled point must be 3 numbers") from None
    s2 = np.asarray(s2, dtype=np.float64)
    if s2.ndim != 2 or s2.shape[1] != 3:
        raise InputError("s2", f"must be an (n, 3) array, got shape {s2.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(s2))):
        raise InputError("s1/s2", "points must be finite")
    return names, points, s2
