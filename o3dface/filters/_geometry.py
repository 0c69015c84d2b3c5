"""Geometric predicates used by the cavity insertion and the mesh improvement.

Two forms: vectorised numpy functions for many triangles at once (closest points,
cross products), and plain-float functions on 3-tuples for the insertion loop, which
handles a few triangles per point: there numpy's per-call overhead (microseconds on
3-element arrays) would dominate, while tuple arithmetic costs tens of nanoseconds.
"""
from __future__ import annotations

import math

import numpy as np

Vec = tuple[float, float, float]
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
    """(m, 3) closest point to `point` (3,) on each triangle (a, b, c), each (m, 3): the
    projection onto the plane when it falls inside, else the closest point of the edges."""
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


def sub(u: Vec, v: Vec) -> Vec:
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def dot(u: Vec, v: Vec) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def cross3(u: Vec, v: Vec) -> Vec:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def norm(u: Vec) -> float:
    return math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


def distance(u: Vec, v: Vec) -> float:
    x, y, z = u[0] - v[0], u[1] - v[1], u[2] - v[2]
    return math.sqrt(x * x + y * y + z * z)


def closest_on_triangle(t: Vec, a: Vec, b: Vec, c: Vec) -> tuple[Vec, float]:
    """The closest point to t on triangle (a, b, c) and its distance (the scalar form of
    `closest_points_on_triangles`, written out: it runs for every located point)."""
    tx, ty, tz = t
    ax, ay, az = a
    bx, by, bz = b
    cx, cy, cz = c
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    k = ((tx - ax) * nx + (ty - ay) * ny + (tz - az) * nz) \
        / max(nx * nx + ny * ny + nz * nz, _TINY)
    qx, qy, qz = tx - k * nx, ty - k * ny, tz - k * nz
    inside = True
    for px, py, pz, ex, ey, ez in ((ax, ay, az, ux, uy, uz),
                                   (bx, by, bz, cx - bx, cy - by, cz - bz),
                                   (cx, cy, cz, -vx, -vy, -vz)):
        wx, wy, wz = qx - px, qy - py, qz - pz
        if (ey * wz - ez * wy) * nx + (ez * wx - ex * wz) * ny + (ex * wy - ey * wx) * nz < 0:
            inside = False
            break
    if inside:
        dx, dy, dz = tx - qx, ty - qy, tz - qz
        return (qx, qy, qz), math.sqrt(dx * dx + dy * dy + dz * dz)
    best, best_d = (qx, qy, qz), math.inf
    for px, py, pz, ex, ey, ez in ((ax, ay, az, ux, uy, uz),
                                   (bx, by, bz, cx - bx, cy - by, cz - bz),
                                   (cx, cy, cz, ax - cx, ay - cy, az - cz)):
        s = ((tx - px) * ex + (ty - py) * ey + (tz - pz) * ez) \
            / max(ex * ex + ey * ey + ez * ez, _TINY)
        s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
        ox, oy, oz = px + s * ex, py + s * ey, pz + s * ez
        dx, dy, dz = tx - ox, ty - oy, tz - oz
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d < best_d:
            best, best_d = (ox, oy, oz), d
    return best, best_d


def triangle_ball(a: Vec, b: Vec, c: Vec) -> tuple[Vec, float, float]:
    """The diametral ball of (a, b, c): centre (in the triangle's plane) and radius, and
    the radius-edge ratio (circumradius / shortest edge; inf when degenerate, as
    quality.radius_edge_ratios)."""
    ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    vx, vy, vz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    wx, wy, wz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    w2 = wx * wx + wy * wy + wz * wz
    uu, vv = ux * ux + uy * uy + uz * uz, vx * vx + vy * vy + vz * vz
    denominator = 2.0 * max(w2, _TINY)
    ox = (uu * (vy * wz - vz * wy) + vv * (wy * uz - wz * uy)) / denominator
    oy = (uu * (vz * wx - vx * wz) + vv * (wz * ux - wx * uz)) / denominator
    oz = (uu * (vx * wy - vy * wx) + vv * (wx * uy - wy * ux)) / denominator
    radius = math.sqrt(ox * ox + oy * oy + oz * oz)
    lengths = (distance(c, b), math.sqrt(vv), math.sqrt(uu))
    longest = max(max(lengths), _TINY)
    if not math.sqrt(w2) > 1e-14 * (longest * longest):
        ratio = math.inf
    else:
        ratio = radius / max(min(lengths), _TINY)
    return (a[0] + ox, a[1] + oy, a[2] + oz), radius, ratio


def segment_pierces(start: Vec, end: Vec, facets, eps: float = 1e-9) -> bool:
    """True if the open segment start-end crosses the interior of any of the triangles
    `facets` (3-tuples of 3-tuples) (Moller-Trumbore; touching an edge or an end does not
    count)."""
    direction = sub(end, start)
    length = norm(direction)
    for a, b, c in facets:
        e1, e2 = sub(b, a), sub(c, a)
        pvec = cross3(direction, e2)
        det = dot(e1, pvec)
        if not abs(det) > eps * norm(e1) * norm(e2) * length:
            continue
        inv = 1.0 / det
        tvec = sub(start, a)
        u = dot(tvec, pvec) * inv
        qvec = cross3(tvec, e1)
        v = dot(qvec, direction) * inv
        s = dot(e2, qvec) * inv
        if u > eps and v > eps and u + v < 1 - eps and eps < s < 1 - eps:
            return True
    return False
