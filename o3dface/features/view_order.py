"""The order of the views along the head's turn, found from the S1 clicks rather than
assumed from the file names.

S1 refinement and S2 tracking follow points from a view into its neighbour, so they
need neighbouring views to be neighbouring yaws. Photographs rarely come named that
way (a camera's IMG_1000..., files copied in any order). The turn is one-dimensional:
two views are the more alike the less the head turned between them. Their
dissimilarity is the residual of the best affine map between the labels both views
hold, relative to the labels' spread (an affine map explains a small turn of a flat
face; the face's relief, seen turning, is what it cannot explain, and that grows with
the angle between the views: measured on the sample, 4-5 % for 10° apart, 27 % for
80°). The order is the shortest chain through every view (a shortest Hamiltonian path
on those dissimilarities: a greedy chain from each view, improved by 2-opt, exact
enough for the few tens of views a head is photographed in).
"""
from __future__ import annotations

from itertools import combinations

import numpy as np

from ..io import Features

#: Labels two views must share for their affine residual to mean anything (an affine
#: map fits three points exactly).
MIN_SHARED = 4
#: Labels the affine residual may leave out (wrong clicks).
TRIMMED = 2


def turning_order(features: Features, names: list[str]) -> list[str]:
    """`names` reordered along the turn (see the module docstring). The given order is
    kept when it is already a shortest chain (so views named in turning order are taken
    as they are); otherwise the chain runs from its end whose name sorts first."""
    if len(names) < 3:
        return list(names)
    D = view_dissimilarity(features, names)
    path = shortest_chain(D)
    given = np.arange(len(names))
    if _chain_length(D, given) <= _chain_length(D, path) * (1 + 1e-9):
        return list(names)
    if names[path[-1]] < names[path[0]]:
        path = path[::-1]
    return [names[i] for i in path]


def view_dissimilarity(features: Features, names: list[str]) -> np.ndarray:
    """(n, n) symmetric, zero diagonal: the RMS residual of the least-squares affine map
    between the S1 clicks two views share, over the RMS spread of those clicks about their
    centre (both directions averaged). Pairs sharing fewer than MIN_SHARED labels get
    twice the largest measured value (they are far apart on the turn, or unrelated)."""
    n = len(names)
    labels = list(features.points)
    xy = np.full((n, len(labels), 2), np.nan)
    for j, label in enumerate(labels):
        for view, p in features.points[label].items():
            if view in names:
                xy[names.index(view), j] = p
    D = np.full((n, n), np.nan)
    for i in range(n):  # one affine fit per ordered pair; views are few
        for k in range(n):
            if i != k:
                D[i, k] = _affine_residual(xy[i], xy[k])
    D = (D + D.T) / 2  # both directions share the same labels, so the same NaNs
    D[~np.isfinite(D)] = 2.0 * np.nanmax(D) if np.isfinite(D).any() else 1.0
    np.fill_diagonal(D, 0.0)
    return D


def shortest_chain(D: np.ndarray) -> np.ndarray:
    """(n,) view indices: a short open path through every view of the (n, n)
    dissimilarity D: the best greedy nearest-neighbour chain over all starts, then
    2-opt (reverse the segment whose reversal shortens the path most) until none does."""
    n = len(D)
    best = min((_greedy_chain(D, start) for start in range(n)), key=lambda p: _chain_length(D, p))
    i, j = np.triu_indices(n, 1)
    while True:
        gain = _two_opt_gain(D, best, i, j)
        k = int(np.argmax(gain))
        if gain[k] <= 1e-12 * max(_chain_length(D, best), 1e-300):
            return best
        best = np.concatenate([best[:i[k]], best[i[k]:j[k] + 1][::-1], best[j[k] + 1:]])


def _affine_residual(a: np.ndarray, b: np.ndarray) -> float:
    """Relative residual of the affine fit a -> b over the labels both hold (NaN rows:
    not held), the least of the fits that leave out up to TRIMMED labels while at least
    MIN_SHARED + 2 remain (a click 20 px off makes every pair with its view look far
    apart: measured on the photo preset of the sample, two such clicks in one view swapped
    it with its neighbour, and tracking across the 20° gaps failed); NaN when they share
    fewer than MIN_SHARED."""
    both = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0])
    if both.sum() < MIN_SHARED:
        return np.nan
    a, b = a[both], b[both]
    keep = _subsets(len(a), max(0, min(TRIMMED, len(a) - MIN_SHARED - 2)))     # (s, m) bool
    A = np.hstack([a, np.ones((len(a), 1))])[None] * keep[:, :, None]          # dropped rows zero
    fit = np.linalg.pinv(A) @ (b[None] * keep[:, :, None])                     # (s, 3, 2)
    residual = np.sum((A @ fit - b) ** 2, axis=2) * keep
    centre = (b[None] * keep[:, :, None]).sum(axis=1) / keep.sum(axis=1)[:, None]
    spread = np.sum(np.sum((b[None] - centre[:, None]) ** 2, axis=2) * keep, axis=1)
    return float(np.sqrt(np.min(residual.sum(axis=1) / np.maximum(spread, 1e-24))))


def _subsets(m: int, dropped: int) -> np.ndarray:
    """(s, m) bool: every way to keep m items but at most `dropped` of them."""
    masks = [np.ones(m, bool)]
    for k in range(1, dropped + 1):
        for left_out in combinations(range(m), k):
            mask = np.ones(m, bool)
            mask[list(left_out)] = False
            masks.append(mask)
    return np.array(masks)


def _greedy_chain(D: np.ndarray, start: int) -> np.ndarray:
    path, left = [start], np.ones(len(D), bool)
    left[start] = False
    while left.any():
        candidates = np.flatnonzero(left)
        path.append(int(candidates[np.argmin(D[path[-1], candidates])]))
        left[path[-1]] = False
    return np.array(path)


def _two_opt_gain(D: np.ndarray, path: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Length saved by reversing path[i..j], for every pair i < j at once (an open path:
    an end of the segment at an end of the path has no outer edge to change)."""
    n = len(path)
    before = np.where(i > 0, path[np.maximum(i - 1, 0)], -1)
    after = np.where(j < n - 1, path[np.minimum(j + 1, n - 1)], -1)
    first, last = path[i], path[j]
    old = np.where(before >= 0, D[before, first], 0.0) + np.where(after >= 0, D[last, after], 0.0)
    new = np.where(before >= 0, D[before, last], 0.0) + np.where(after >= 0, D[first, after], 0.0)
    return old - new


def _chain_length(D: np.ndarray, path: np.ndarray) -> float:
    return float(D[path[:-1], path[1:]].sum())
