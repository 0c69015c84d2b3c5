"""The order of the views along the head's turn, found from the S1 clicks and the
images rather than assumed from the file names.

S1 refinement and S2 tracking follow points from a view into its neighbour, so they
need neighbouring views to be neighbouring yaws. Photographs rarely come named that
way (a camera's IMG_1000..., files copied in any order). The turn is one-dimensional:
two views are the more alike the less the head turned between them. Two measures of
how unlike they are, each scaled by its median over the pairs and summed:
- the clicks': the residual of the best affine map between the labels both views hold,
  per degree of freedom, over the capture's face size (an affine map explains a small
  turn of a flat face; the face's relief, seen turning, is what it cannot explain, and
  that grows with the angle between the views: measured on the sample, 4-5 % for 10°
  apart, 27 % for 80°);
- the images': the share of their ORB features, within the face, that match with one
  epipolar geometry (fewer the more the head turned between them). Nine labels alone are
  few: a talking mouth, lids that hide the eye corners and a wrong click in the same view
  left the frontal view at the end of the chain in 5 of 12 photo-like captures of 9
  views; with the matches, in none of them, and every capture of 5 to 9 views in order
  among 200 stored ones, plain and photo-like (17 and 33 views: a few neighbours
  swapped).
The order is the shortest chain through every view (a shortest Hamiltonian path on
those dissimilarities: exact up to EXACT_VIEWS views, by dynamic programming over the
subsets; beyond, a greedy chain from each view improved by 2-opt and segment moves).
"""
from __future__ import annotations

from itertools import combinations

import cv2
import numpy as np

from ..io import Features
from .tracking import epipolar_distance, fundamental_magsac

#: Labels two views must share for their affine residual to mean anything (an affine
#: map fits three points exactly).
MIN_SHARED = 4
#: Labels the affine residual may leave out (wrong clicks).
TRIMMED = 2
#: The most views ordered exactly (the dynamic programme's cost grows as 2**n n**2:
#: 12 views take about 0.1 s).
EXACT_VIEWS = 12
#: Beyond EXACT_VIEWS, each view's images are matched with its this many nearest views
#: by the clicks only (the chain joins near views; far pairs keep a large dissimilarity).
MATCHED_NEIGHBOURS = 6
#: ORB features per view, in the face's region brought to FACE_SIDE_PX, their FAST
#: threshold low for skin's faint texture (at ORB's default of 20, 13-16 features on a
#: plain render's frontal views; at 5, 700-800 in every view); pairs where a view has
#: fewer than MIN_FEATURES are left to the clicks.
ORB_FEATURES = 800
ORB_FAST_THRESHOLD = 5
FACE_SIDE_PX = 400
MIN_FEATURES = 50
#: Epipolar distance, in the crops' pixels, within which a match fits its pair's geometry,
#: and MAGSAC's iterations: the share of matches that fit is all the order needs (1,000
#: instead of the tracker's 10,000: the fit's time over 36 pairs 0.51 -> 0.14 s, the
#: shares within 0.01).
MATCH_PX = 1.0
MATCH_ITERATIONS = 1000


def turning_order(features: Features, names: list[str], grey: dict | None = None) -> list[str]:
    """`names` reordered along the turn (see the module docstring); `grey`, {name: (h, w)
    uint8}, adds the images' matches to the clicks. The given order is kept when it is
    already a shortest chain (so views named in turning order are taken as they are);
    otherwise the chain runs from its end whose name sorts first."""
    if len(names) < 3:
        return list(names)
    D = view_dissimilarity(features, names)
    if grey is not None:
        near = np.argsort(D, axis=1)[:, 1:MATCHED_NEIGHBOURS + 1] if len(names) > EXACT_VIEWS else None
        clicks, matches = _unit_median(D), _unit_median(match_dissimilarity(grey, features, names, near))
        D = clicks + np.where(np.isfinite(matches), matches, clicks)
    path = shortest_chain(D)
    given = np.arange(len(names))
    if _chain_length(D, given) <= _chain_length(D, path) * (1 + 1e-9):
        return list(names)
    if names[path[-1]] < names[path[0]]:
        path = path[::-1]
    return [names[i] for i in path]


def view_dissimilarity(features: Features, names: list[str]) -> np.ndarray:
    """(n, n) symmetric, zero diagonal: the RMS residual per degree of freedom of the
    least-squares affine map between the S1 clicks two views share, over the capture's
    face size (the median over the views of their clicks' RMS spread), both directions
    averaged. Per degree of freedom and over one size for every pair, so that pairs that
    share fewer labels (an eye corner hidden by the turn or a blink) compare with the
    others. Pairs sharing fewer than MIN_SHARED labels get twice the largest measured
    value (they are far apart on the turn, or unrelated)."""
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
    D = (D + D.T) / 2 / _face_size(xy)  # both directions share the same labels, so the same NaNs
    D[~np.isfinite(D)] = 2.0 * np.nanmax(D) if np.isfinite(D).any() else 1.0
    np.fill_diagonal(D, 0.0)
    return D


def match_dissimilarity(grey: dict, features: Features, names: list[str], near: np.ndarray | None = None) -> np.ndarray:
    """(n, n) symmetric, zero diagonal: -log of the share of two views' ORB features in
    the face (around each view's clicks) that match both ways and fit one fundamental
    matrix (MAGSAC, within MATCH_PX of their epipolar lines), over the smaller feature
    count. Pairs with no such match, or not matched (`near`: (n, m) indices of the views
    each view is matched with; None: every pair), get -log(1e-3); NaN where a view has
    fewer than MIN_FEATURES."""
    n = len(names)
    faces = [_face_features(grey[name], _clicks_of(features, name)) for name in names]
    if near is None:
        pairs = list(combinations(range(n), 2))
    else:
        pairs = sorted({(min(i, int(k)), max(i, int(k))) for i in range(n) for k in near[i]})
    share = np.zeros((n, n))
    few = np.array([len(xy) < MIN_FEATURES for xy, _ in faces])
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    for i, k in pairs:
        (xy_i, des_i), (xy_k, des_k) = faces[i], faces[k]
        if few[i] or few[k]:
            continue
        matches = matcher.match(des_i, des_k)
        if len(matches) < 8:
            continue
        a = xy_i[[m.queryIdx for m in matches]]
        b = xy_k[[m.trainIdx for m in matches]]
        F = fundamental_magsac(a, b, MATCH_PX, MATCH_ITERATIONS)
        if F is not None:
            inliers = np.count_nonzero(epipolar_distance(F, a, b) <= MATCH_PX)
            share[i, k] = share[k, i] = inliers / min(len(xy_i), len(xy_k))
    D = -np.log(np.maximum(share, 1e-3))
    D[few] = D[:, few] = np.nan
    np.fill_diagonal(D, 0.0)
    return D


def shortest_chain(D: np.ndarray) -> np.ndarray:
    """(n,) view indices: the shortest open path through every view of the (n, n)
    dissimilarity D, exact up to EXACT_VIEWS views; beyond, the best greedy
    nearest-neighbour chain over all starts, then 2-opt (reverse the segment whose
    reversal shortens the path most) and moves of segments of up to three views
    elsewhere (which 2-opt cannot do: a view at the chain's end that belongs inside it)
    until neither shortens it."""
    if len(D) <= EXACT_VIEWS:
        return _exact_chain(D)
    best = min((_greedy_chain(D, start) for start in range(len(D))), key=lambda p: _chain_length(D, p))
    while True:
        better = _two_opt(D, best)
        better = _move_segments(D, better)
        if _chain_length(D, better) >= _chain_length(D, best) - 1e-12 * max(_chain_length(D, best), 1e-300):
            return best
        best = better


def _affine_residual(a: np.ndarray, b: np.ndarray) -> float:
    """RMS residual per degree of freedom, in pixels, of the affine fit a -> b over the
    labels both hold (NaN rows: not held), the least of the fits that leave out
    min(TRIMMED, shared - MIN_SHARED - 2) labels (a click 20 px off makes every pair
    with its view look far apart: measured on the photo preset of the sample, two such
    clicks in one view swapped it with its neighbour, and tracking across the 20° gaps
    failed); NaN when they share fewer than MIN_SHARED."""
    both = np.isfinite(a[:, 0]) & np.isfinite(b[:, 0])
    if both.sum() < MIN_SHARED:
        return np.nan
    a, b = a[both], b[both]
    dropped = max(0, min(TRIMMED, len(a) - MIN_SHARED - 2))
    keep = _subsets(len(a), dropped)                                           # (s, m) bool
    A = np.hstack([a, np.ones((len(a), 1))])[None] * keep[:, :, None]          # dropped rows zero
    fit = np.linalg.pinv(A) @ (b[None] * keep[:, :, None])                     # (s, 3, 2)
    residual = np.sum(np.sum((A @ fit - b) ** 2, axis=2) * keep, axis=1)
    return float(np.sqrt(residual.min() / (2 * (len(a) - dropped) - 6)))


def _subsets(m: int, dropped: int) -> np.ndarray:
    """(s, m) bool: every way to keep m - dropped of m items."""
    masks = []
    for left_out in combinations(range(m), dropped):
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


def _exact_chain(D: np.ndarray) -> np.ndarray:
    """The shortest open path through all views: best[S, k], the shortest path over the
    views of subset S (bit mask) that ends at k, from best[S - k, j] + D[j, k]."""
    n = len(D)
    bits = 1 << np.arange(n)
    best = np.full((1 << n, n), np.inf)
    before = np.zeros((1 << n, n), int)
    best[bits, np.arange(n)] = 0.0
    for S in range(1, 1 << n):
        outside = (S & bits) == 0
        if not outside.any() or not np.isfinite(best[S]).any():
            continue
        via = best[S][:, None] + D                       # (j, k): end at j, then go to k
        j = np.argmin(via, axis=0)
        k = np.flatnonzero(outside)
        best[S | bits[k], k] = via[j[k], k]
        before[S | bits[k], k] = j[k]
    S, k = (1 << n) - 1, int(np.argmin(best[-1]))
    path = [k]
    while S != bits[k]:
        S, k = S ^ bits[k], int(before[S, k])
        path.append(k)
    return np.array(path[::-1])


def _two_opt(D: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Reverse the segment whose reversal shortens the open path most, until none does."""
    i, j = np.triu_indices(len(path), 1)
    while True:
        gain = _two_opt_gain(D, path, i, j)
        k = int(np.argmax(gain))
        if gain[k] <= 1e-12 * max(_chain_length(D, path), 1e-300):
            return path
        path = np.concatenate([path[:i[k]], path[i[k]:j[k] + 1][::-1], path[j[k] + 1:]])


def _move_segments(D: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Move a run of one to three views, as it is or reversed, to wherever the path is
    shortest, while a move shortens it (or-opt)."""
    while (moved := _shorter_by_a_move(D, path)) is not None:
        path = moved
    return path


def _shorter_by_a_move(D: np.ndarray, path: np.ndarray) -> np.ndarray | None:
    """The first path found shorter than `path` by moving one run of up to three views, or None."""
    length = _chain_length(D, path)
    for size in (1, 2, 3):
        for start in range(len(path) - size + 1):
            run, rest = path[start:start + size], np.concatenate([path[:start], path[start + size:]])
            for piece in (run, run[::-1]):
                candidates = [np.concatenate([rest[:at], piece, rest[at:]]) for at in range(len(rest) + 1)]
                best = min(candidates, key=lambda p: _chain_length(D, p))
                if _chain_length(D, best) < length - 1e-12 * max(length, 1e-300):
                    return best
    return None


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


def _unit_median(D: np.ndarray) -> np.ndarray:
    """D over the median of its known (finite) pairs."""
    off = D[~np.eye(len(D), dtype=bool)]
    off = off[np.isfinite(off)]
    return D / max(float(np.median(off)), 1e-12) if len(off) else D


def _face_size(xy: np.ndarray) -> float:
    """The median over the views ((n, labels, 2), NaN: not clicked) that hold clicks of
    their clicks' RMS distance from their centre."""
    xy = xy[np.isfinite(xy[:, :, 0]).any(axis=1)]
    if not len(xy):
        return 1.0
    centre = np.nanmean(xy, axis=1, keepdims=True)
    spread = np.sqrt(np.nanmean(np.sum((xy - centre) ** 2, axis=2), axis=1))
    return max(float(np.median(spread)), 1e-12)


def _clicks_of(features: Features, name: str) -> np.ndarray:
    return np.array([per_view[name] for per_view in features.points.values() if name in per_view], float)


def _face_features(grey: np.ndarray, clicks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ORB features (positions in the crop, descriptors) inside the hull of the clicks
    enlarged 1.4 times about their centre, the square crop around them resized to
    FACE_SIDE_PX (the same features whatever the image's size and framing)."""
    none = np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    if len(clicks) < 3:
        return none
    low, high = clicks.min(axis=0), clicks.max(axis=0)
    half = 0.75 * (high - low).max()
    (x0, y0), (x1, y1) = np.maximum(((low + high) / 2 - half).astype(int), 0), ((low + high) / 2 + half).astype(int)
    crop = grey[y0:y1, x0:x1]
    if min(crop.shape) < 8:  # clicks on top of each other: no face to match
        return none
    scale = FACE_SIDE_PX / max(crop.shape)
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    inside = (clicks - [x0, y0]) * scale
    centre = inside.mean(axis=0)
    mask = np.zeros(crop.shape, np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(((inside - centre) * 1.4 + centre).astype(np.int32)), 255)
    orb = cv2.ORB_create(nfeatures=ORB_FEATURES, fastThreshold=ORB_FAST_THRESHOLD)
    keypoints, descriptors = orb.detectAndCompute(crop, mask)
    if descriptors is None:
        return none
    return np.float32([k.pt for k in keypoints]), descriptors
