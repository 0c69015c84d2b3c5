"""Geometric predicates used by the cavity insertion and the mesh improvement, vectorised
over many triangles at once: cross products, closest points, segment-triangle crossings.
"""
from __future__ import annotations

import numpy as np

_TINY = 1e-300


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays; several times faster than np.cross on small input."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def closest_points_on_triangles(point: np.ndarray, a: np.ndarray, b: np.ndarray,
                                c: np.ndarray) -> np.ndarray:
    """(m, 3) closest point to `point` ((3,) or (m, 3)) on each triangle (a, b, c), each
    (m, 3): the projection onto the plane when it falls inside, else the closest point of
    the edges."""
    normal = cross(b - a, c - a)
    n2 = np.maximum(np.einsum("ij,ij->i", normal, normal), _TINY)
    projected = point - (np.einsum("ij,ij->i", point - a, normal) / n2)[:, None] * normal
    inside = np.ones(len(a), bool)
    for p, q in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", cross(q - p, projected - p), normal) >= 0
    best = projected.copy()
    best_d = np.where(inside, np.linalg.norm(point - projected, axis=1), np.inf)
    for p, q in ((a, b), (b, c), (c, a)):
        edge = q - p
        s = np.clip(np.einsum("ij,ij->i", point - p, edge)
                    / np.maximum(np.einsum("ij,ij->i", edge, edge), _TINY), 0.0, 1.0)
        on_edge = p + s[:, None] * edge
        d = np.linalg.norm(point - on_edge, axis=1)
        closer = (d < best_d) & ~inside
        best[closer], best_d[closer] = on_edge[closer], d[closer]
    return best


def segments_pierce(start: np.ndarray, end: np.ndarray, a: np.ndarray, b: np.ndarray,
                    c: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(m, k) True where the open segment start-end, (m, 3) each, crosses the interior of
    triangle (a, b, c), (m, k, 3) each (Moller-Trumbore; touching an edge or an end does
    not count)."""
    direction = (end - start)[:, None]
    length = np.linalg.norm(direction, axis=2)
    e1, e2 = b - a, c - a
    pvec = cross(direction, e2)
    det = np.einsum("mki,mki->mk", e1, pvec)
    valid = np.abs(det) > eps * np.linalg.norm(e1, axis=2) * np.linalg.norm(e2, axis=2) * length
    inverse = 1.0 / np.where(valid, det, 1.0)
    tvec = start[:, None] - a
    u = np.einsum("mki,mki->mk", tvec, pvec) * inverse
    qvec = cross(tvec, e1)
    v = np.einsum("mki,mki->mk", qvec, np.broadcast_to(direction, qvec.shape)) * inverse
    s = np.einsum("mki,mki->mk", e2, qvec) * inverse
    return valid & (u > eps) & (v > eps) & (u + v < 1 - eps) & (s > eps) & (s < 1 - eps)
