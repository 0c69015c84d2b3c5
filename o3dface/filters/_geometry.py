"""Geometric predicates used by the cavity insertion and the mesh improvement, vectorised
over many triangles at once: cross products, closest points, segment-triangle crossings.
"""
from __future__ import annotations

import numpy as np

_TINY = 1e-300


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays; several times faster than np.cross on small input."""
    out = np.empty(u.shape if u.shape == v.shape else np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def closest_points_on_triangles(point: np.ndarray, a: np.ndarray, b: np.ndarray,
                                c: np.ndarray) -> np.ndarray:
    """(m, 3) closest point to `point` ((3,) or (m, 3)) on each triangle (a, b, c), each
    (m, 3): the projection onto the plane when it falls inside, else the closest point of
    the edges."""
    alpha, beta, _, _ = _closest_coordinates(point, a, b, c)
    return a + alpha[:, None] * (b - a) + beta[:, None] * (c - a)


def squared_distances_to_triangles(point: np.ndarray, a: np.ndarray, b: np.ndarray,
                                   c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m,) squared distance from `point` ((3,) or (m, 3)) to each triangle (a, b, c), and
    (m,) whether the point projects into the triangle (its closest point is interior)."""
    _, _, distance, inside = _closest_coordinates(point, a, b, c)
    return distance, inside


def _closest_coordinates(point, a, b, c) -> tuple[np.ndarray, ...]:
    """The closest point a + alpha (b - a) + beta (c - a) on each triangle, its squared
    distance and whether it is the projection, (m,) each, from six dot products a
    triangle: the barycentric projection when it falls inside, else the nearest of the
    three edges' clamped projections."""
    u, v, w = b - a, c - a, point - a
    uu, uv, vv = _dots(u, u), _dots(u, v), _dots(v, v)
    wu, wv, ww = _dots(w, u), _dots(w, v), _dots(w, w)
    denominator = uu * vv - uv * uv
    scale = 1.0 / np.maximum(denominator, _TINY)
    alpha, beta = (vv * wu - uv * wv) * scale, (uu * wv - uv * wu) * scale
    flat = denominator <= 1e-12 * uu * vv                  # degenerate: its edges only
    inside = (alpha >= 0) & (beta >= 0) & (alpha + beta <= 1) & ~flat
    plane = np.maximum(ww - alpha * wu - beta * wv, 0.0)
    ee, we = uu - 2 * uv + vv, wv - wu - uv + uu           # edge b-c: e = v - u, w - u
    s_ab = np.clip(wu / np.maximum(uu, _TINY), 0.0, 1.0)
    s_ac = np.clip(wv / np.maximum(vv, _TINY), 0.0, 1.0)
    s_bc = np.clip(we / np.maximum(ee, _TINY), 0.0, 1.0)
    d_ab = ww - s_ab * (2 * wu - s_ab * uu)
    d_ac = ww - s_ac * (2 * wv - s_ac * vv)
    d_bc = ww - 2 * wu + uu - s_bc * (2 * we - s_bc * ee)
    edge_alpha = np.where(d_ab <= d_ac, s_ab, 0.0)
    edge_beta = np.where(d_ab <= d_ac, 0.0, s_ac)
    edge = np.minimum(d_ab, d_ac)
    on_bc = d_bc < edge
    edge_alpha, edge_beta = np.where(on_bc, 1 - s_bc, edge_alpha), np.where(on_bc, s_bc, edge_beta)
    distance = np.where(inside, plane, np.maximum(np.minimum(edge, d_bc), 0.0))
    return np.where(inside, alpha, edge_alpha), np.where(inside, beta, edge_beta), distance, inside


def _dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def segments_pierce(start: np.ndarray, end: np.ndarray, a: np.ndarray, b: np.ndarray,
                    c: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(m,) True where the open segment start-end crosses the interior of triangle
    (a, b, c), (m, 3) each (Moller-Trumbore; touching an edge or an end does not count)."""
    direction = end - start
    e1, e2 = b - a, c - a
    pvec = cross(direction, e2)
    det = _dots(e1, pvec)
    scale = np.sqrt(_dots(e1, e1) * _dots(e2, e2) * _dots(direction, direction))
    valid = np.abs(det) > eps * scale
    inverse = 1.0 / np.where(valid, det, 1.0)
    tvec = start - a
    u = _dots(tvec, pvec) * inverse
    qvec = cross(tvec, e1)
    v = _dots(qvec, direction) * inverse
    s = _dots(e2, qvec) * inverse
    return valid & (u > eps) & (v > eps) & (u + v < 1 - eps) & (s > eps) & (s < 1 - eps)
