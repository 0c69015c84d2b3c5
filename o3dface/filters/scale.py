"""Global and local scaling of the generic head onto the labelled points S1 (Sections
3.2-3.3 of the paper).

Both work in the head frame (Y up, +Z out of the face): the bands are horizontal and the
extents are taken along the head's axes, so points reconstructed in another frame are
first brought into the head's (the pipeline does this with the labelled points).

`scale_global`: the similarity (Umeyama 1991) that best maps the head's labelled
vertices onto S1, then the paper's per-axis scaling, about the centroid of S1, that gives
the labelled vertices the extent (max - min per axis) of S1.

`scale_local`: the mesh is cut into 4 horizontal bands at the boundary features (eye
corners, nose tip, mouth corners; `labels.BAND_BOUNDARIES`). Each boundary is a curve
y_l(x) through its features; its features' vertices move exactly onto their S1 points,
and the displacement along the curve is interpolated linearly in x (held constant beyond
the outermost features). A vertex between two boundaries takes a smoothstep blend of the
two boundaries' displacements (C1 across the band borders); above the top boundary and
below the bottom one it takes that boundary's displacement.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import open3d as o3d

from ..errors import DegenerateInputError, InputError
from ..labels import BAND_BOUNDARIES
from ..transforms import fit_similarity
from .quality import QualityReport, make_mesh, measure, mesh_arrays


@dataclass(frozen=True)
class GlobalScaleParams:
    """per_axis: apply the paper's per-axis extent scaling after the similarity;
    max_axis_ratio: per-axis factors are clipped to [1/ratio, ratio] (a guard against
    an axis along which S1 is nearly flat)."""
    per_axis: bool = True
    max_axis_ratio: float = 1.5


@dataclass(frozen=True)
class ScaleReport:
    """What a scaling did; lengths in S1 units."""
    similarity_scale: float
    axis_scales: tuple[float, float, float]
    rms_label_error_before: float
    rms_label_error_after: float
    seconds: float
    quality_before: QualityReport
    quality_after: QualityReport


def scale_global(mesh: o3d.geometry.TriangleMesh, labels: Mapping[str, int],
                 s1: Mapping[str, np.ndarray], *, params: GlobalScaleParams = GlobalScaleParams()):
    """Similarity + per-axis scaling of `mesh` so its labelled vertices fit S1.
    labels: label -> vertex index; s1: label -> (3,) point. Returns (mesh, ScaleReport)."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    names, index, target = _pairs(labels, s1, len(vertices))
    similarity = fit_similarity(vertices[index], target)
    moved = similarity.apply(vertices)
    axis = np.ones(3)
    if params.per_axis:
        source_extent = np.ptp(moved[index], axis=0)
        target_extent = np.ptp(target, axis=0)
        axis = np.where(source_extent > 1e-12, target_extent / np.maximum(source_extent, 1e-12), 1.0)
        axis = np.clip(axis, 1 / params.max_axis_ratio, params.max_axis_ratio)
        centre = target.mean(axis=0)
        moved = (moved - centre) * axis + centre
    return _finish(mesh, moved, triangles, vertices[index], moved[index], target, start,
                   similarity.scale, tuple(float(a) for a in axis))


def scale_local(mesh: o3d.geometry.TriangleMesh, labels: Mapping[str, int],
                s1: Mapping[str, np.ndarray]):
    """Move the band-boundary vertices onto their S1 points and interpolate the others'
    displacement band by band (module docstring). Returns (mesh, ScaleReport)."""
    start = time.perf_counter()
    vertices, triangles = mesh_arrays(mesh)
    curves = []
    for boundary, names in BAND_BOUNDARIES.items():
        present = [n for n in names if n in labels and n in s1]
        if not present:
            raise DegenerateInputError("s1", f"no feature of the {boundary} boundary is given")
        _, index, target = _pairs({n: labels[n] for n in present}, s1, len(vertices), 1)
        order = np.argsort(vertices[index, 0])
        curves.append((vertices[index[order]], target[order] - vertices[index[order]]))
    heights = np.stack([_along(c[0][:, 0], c[0][:, 1], vertices[:, 0]) for c in curves])
    if np.any(np.diff(heights, axis=0) >= 0):
        raise DegenerateInputError("labels", "band boundaries must run top to bottom "
                                   "(eyes above nose above mouth) at every x")
    shifts = np.stack([np.column_stack([_along(c[0][:, 0], c[1][:, k], vertices[:, 0])
                                        for k in range(3)]) for c in curves])
    moved = vertices + _blend(vertices[:, 1], heights, shifts)
    all_index = np.concatenate([[labels[n] for n in names if n in labels and n in s1]
                                for names in BAND_BOUNDARIES.values()]).astype(int)
    target = np.array([s1[n] for names in BAND_BOUNDARIES.values() for n in names
                       if n in labels and n in s1], float)
    moved[all_index] = target
    return _finish(mesh, moved, triangles, vertices[all_index], moved[all_index], target,
                   start, 1.0, (1.0, 1.0, 1.0))


def _pairs(labels, s1, n_vertices, minimum=3) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The labels in both `labels` and `s1`: names, vertex indices (k,), targets (k, 3)."""
    names = [n for n in labels if n in s1]
    if len(names) < minimum:
        raise DegenerateInputError("s1", f"need >= {minimum} labelled points shared with the head, "
                                   f"got {len(names)}")
    index = np.array([labels[n] for n in names], dtype=np.int64)
    if index.min() < 0 or index.max() >= n_vertices:
        raise InputError("labels", f"vertex indices must lie in [0, {n_vertices})")
    target = np.array([np.asarray(s1[n], float).reshape(3) for n in names])
    if not np.all(np.isfinite(target)):
        raise InputError("s1", "points must be finite")
    return names, index, target


def _along(knots_x: np.ndarray, values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation in x through (knots_x, values), constant outside."""
    if len(knots_x) == 1:
        return np.full(len(x), values[0])
    return np.interp(x, knots_x, values)


def _blend(y: np.ndarray, heights: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(n, 3) displacement at heights y (n,) between boundary curves `heights` (b, n),
    top first, with displacements `shifts` (b, n, 3): smoothstep in each band."""
    result = np.where((y >= heights[0])[:, None], shifts[0], shifts[-1])
    for upper in range(len(heights) - 1):
        top, bottom = heights[upper], heights[upper + 1]
        inside = (y < top) & (y >= bottom)
        s = np.clip((y - bottom) / (top - bottom), 0.0, 1.0)
        w = s * s * (3 - 2 * s)
        mixed = w[:, None] * shifts[upper] + (1 - w[:, None]) * shifts[upper + 1]
        result = np.where(inside[:, None], mixed, result)
    return result


def _finish(mesh, moved, triangles, before, after, target, start, scale, axis):
    new_mesh = make_mesh(moved, triangles)
    return new_mesh, ScaleReport(
        similarity_scale=float(scale), axis_scales=axis,
        rms_label_error_before=_rms(before - target), rms_label_error_after=_rms(after - target),
        seconds=time.perf_counter() - start,
        quality_before=measure(mesh), quality_after=measure(new_mesh))


def _rms(residual: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))
