"""Input points of the calibration (Section 3.1 of the paper): S1, the user's clicks
on labelled features refined by normalised cross-correlation (NCC), and S2, corners on
the face seen in several views. S2 comes either from following corners from view to
view (`tracking`, the default: tracks span most views) or from the paper's matching:
Harris corners matched between neighbouring views by NCC along the epipolar band with
disparity consistency, chained into tracks across views.

Views are taken in the order of the head's turn, found from the S1 clicks
(`view_order.turning_order`): the file names need not follow it. Pixels
follow DESIGN.md (OpenCV, origin at the top-left pixel's centre). Patch sizes and
S2 distances are given for a 1024-pixel image and scaled with max(w, h) / 1024.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import InputError
from ..io import Features
from .tracking import (BASE_SIZE_PX, TrackingParams, TrackingReport, affine_prediction, clicks_by_view,
                       consistent_disparity, epipolar_distance, equalised, face_mask, fundamental_magsac,
                       harris_corners, ncc_patches, shared_clicks, track_points)
from .view_order import turning_order


@dataclass(frozen=True)
class ClickParams:
    """S1 refinement. mode: 'chain' (default): each view's click is matched into its
    neighbour (NCC, search window of half-width `search_px` around the neighbour's
    click); the measured displacements and the clicks are fused per label by least
    squares, clicks weighted 1 / click_sigma_px², displacements 1 / match_sigma_px²;
    'reference': the paper's literal reading, every view's click moved to the best
    NCC match of the reference (middle) view's patch in the search window; 'none'
    keeps the clicks. patch_px: side of the NCC patch (scaled with the image); the
    search window and the sigmas are in the image's own pixels, as click noise is.
    A match with NCC below min_ncc, or with its peak on the window's border, is not
    used (the click is kept) and reported. Defaults chosen by measurement against
    ground truth (synthetic datasets, 0.5 and 2 px click noise)."""
    mode: str = "chain"
    search_px: int = 6
    patch_px: int = 17
    min_ncc: float = 0.7
    click_sigma_px: float = 0.7
    match_sigma_px: float = 0.5
    max_residual_px: float = 2.0

    def check(self) -> None:
        if self.mode not in ("chain", "reference", "none"):
            raise InputError("ClickParams.mode", f"must be 'chain', 'reference' or 'none', got {self.mode!r}")
        if self.search_px < 1 or self.patch_px < 3 or min(self.click_sigma_px, self.match_sigma_px) <= 0:
            raise InputError("ClickParams", "search_px >= 1, patch_px >= 3 and positive sigmas are required")


@dataclass(frozen=True)
class MatchParams:
    """S2 matching. Harris corners (`max_corners` per view, response above `quality`
    x the strongest, `min_distance_px` apart, `block_px` window, Harris k) inside the
    convex hull of the S1 points grown by `margin` x its size; NCC on `patch_px`
    patches after CLAHE (`clahe`, clip limit; 0 = off); candidates within `search_px`
    of the affine prediction from S1, then within `band_px` of the epipolar line of F
    (MAGSAC, `ransac_px`); matches kept when mutual, NCC >= `min_ncc`, and within
    `disparity_px` of the median displacement of their `neighbours` nearest matches.
    span: views i and i + 1 .. i + span are matched."""
    max_corners: int = 4000
    quality: float = 0.001
    min_distance_px: float = 6.0
    block_px: int = 5
    harris_k: float = 0.04
    margin: float = 0.15
    patch_px: int = 15
    clahe: float = 2.0
    search_px: float = 40.0
    band_px: float = 1.5
    ransac_px: float = 1.0
    min_ncc: float = 0.8
    neighbours: int = 8
    disparity_px: float = 3.0
    span: int = 1

    def check(self) -> None:
        if self.span < 1 or self.max_corners < 1 or self.patch_px < 3 or self.neighbours < 2:
            raise InputError("MatchParams", "span >= 1, max_corners >= 1, patch_px >= 3 and neighbours >= 2 "
                                            "are required")


@dataclass(frozen=True)
class ClickReport:
    """S1: `moved_px` (k,) pixels each click moved; `low_ncc` [(label, view, or link
    'view_a->view_b' in chain mode)] whose match was rejected (NCC or window border)."""
    moved_px: np.ndarray
    low_ncc: list


@dataclass(frozen=True)
class MatchReport:
    """S2 counts: corners per view, and per neighbouring pair the candidate pairs
    (near the prediction and in the epipolar band), mutual matches and consistent matches;
    `tracks_by_length` {views seen: tracks}, `dropped_tracks` (two points in one view)."""
    corners: list
    candidates: list
    mutual: list
    consistent: list
    tracks_by_length: dict
    dropped_tracks: int


@dataclass(frozen=True)
class TrackParams:
    """s2: "track" (corners followed from view to view, `tracking`) or "match" (the
    paper's pairwise matching, `matches`). Measured on ict:2 (9 views, ±40°, 1024²,
    0.5 px click noise): focal error 2.3 % with matching, 0.2–0.3 % with tracking."""
    clicks: ClickParams = ClickParams()
    s2: str = "track"
    tracking: TrackingParams = TrackingParams()
    matches: MatchParams = MatchParams()

    def check(self) -> None:
        if self.s2 not in ("track", "match"):
            raise InputError("TrackParams.s2", f"must be 'track' or 'match', got {self.s2!r}")


FACE_TRACKS = TrackParams(matches=MatchParams(margin=0.45, quality=0.0003))
"""The features of `reconstruct` and `o3dface calibrate`. With S2 matched (`s2 = "match"`),
the corners are sought in the S1 hull grown by 0.45 (up onto the forehead and out to the
face's sides) down to 3e-4 x the strongest response (low-texture skin); S2 tracking's own
defaults reach further."""


@dataclass(frozen=True)
class TrackReport:
    """What `build_tracks` did: S1 and S2 reports (a TrackingReport or a MatchReport),
    timings {stage: seconds}, `views` the view names in the turning order taken."""
    clicks: ClickReport
    s2: TrackingReport | MatchReport
    timings: dict = field(default_factory=dict)
    views: list = field(default_factory=list)


@dataclass(frozen=True)
class Tracks:
    """Sightings of tracks: view (k,) int64 index into `views` (names), track (k,) int64,
    xy (k, 2) float64 pixels; `labels` (n_tracks,): the S1 label, or None for S2;
    `report` of the run that made them, if any."""
    view: np.ndarray
    track: np.ndarray
    xy: np.ndarray
    labels: list
    views: list
    report: TrackReport | None = None

    def observations(self):
        """The calibration's input (`o3dface.calib.observations.Observations`), S1 tracks first."""
        from ..calib.observations import Observations
        order = self._order()
        new_index = np.empty(len(order), np.int64)
        new_index[order] = np.arange(len(order))
        return Observations.from_arrays(self.view, new_index[self.track], self.xy, source="tracks")

    def expression_tracks(self) -> np.ndarray:
        """(n_tracks,) bool in `observations()` order: the S2 tracks below the midpoint
        from the eyes' inner corners to the mouth corners (their sightings' mean position
        along that axis, in each view's own S1 clicks): the lips and jaw, which a talking
        face moves apart from the skull. False where a view lacks those labels."""
        n_views = len(self.views)

        def centre(labels):
            xy = np.full((len(labels), n_views, 2), np.nan)
            for i, label in enumerate(labels):
                if label in self.labels:
                    mine = self.track == self.labels.index(label)
                    xy[i, self.view[mine]] = self.xy[mine]
            return xy.mean(axis=0)

        eyes, mouth = centre(("right_eye_inner", "left_eye_inner")), centre(("mouth_right", "mouth_left"))
        axis = mouth[self.view] - eyes[self.view]
        along = np.einsum("kj,kj->k", self.xy - eyes[self.view], axis) / np.einsum("kj,kj->k", axis, axis)
        seen = np.isfinite(along)
        total = np.bincount(self.track[seen], weights=along[seen], minlength=len(self.labels))
        count = np.bincount(self.track[seen], minlength=len(self.labels))
        unlabelled = np.array([label is None for label in self.labels])
        with np.errstate(invalid="ignore", divide="ignore"):
            below = unlabelled & (count > 0) & (total / count > 0.5)
        return below[self._order()]

    def label_tracks(self, labels) -> np.ndarray:
        """(n_tracks,) bool in `observations()` order: the S1 tracks of `labels`."""
        return np.array([label in labels for label in self.labels], bool)[self._order()]

    def _order(self) -> np.ndarray:
        """The tracks in `observations()` order: S1 first, each part as built."""
        return np.argsort([label is None for label in self.labels], kind="stable")


# ---------------------------------------------------------------- public API
def build_tracks(images: dict, features: Features, params: TrackParams = TrackParams()) -> Tracks:
    """S1 refinement + S2 matching in one call: S1 tracks (labels sorted) first, then
    S2; `Tracks.report` holds the counts per stage and timings."""
    params.check()
    clock = time.perf_counter()
    names, grey = check_inputs(images, features)  # the turning order, found once for both stages
    s1, clicks = _refined(names, grey, features, params.clicks)
    timings = {"s1": time.perf_counter() - clock}
    follow = _followed if params.s2 == "track" else _matched
    s2, s2_report = follow(names, grey, s1, params.tracking if params.s2 == "track" else params.matches)
    timings["s2"] = time.perf_counter() - clock - timings["s1"]
    labels = sorted(s1.points)
    sightings = [(s2.views.index(v), i, xy) for i, label in enumerate(labels)
                 for v, xy in sorted(s1.points[label].items())]
    view, track, xy = zip(*sightings)
    return Tracks(np.concatenate([np.asarray(view, np.int64), s2.view]),
                  np.concatenate([np.asarray(track, np.int64), s2.track + len(labels)]),
                  np.vstack([np.array(xy), s2.xy]), labels + s2.labels, s2.views,
                  TrackReport(clicks, s2_report, timings, list(s2.views)))


def refine_clicks(images: dict, features: Features, *, params: ClickParams = ClickParams()) -> Features:
    """The S1 clicks refined by NCC (see `ClickParams`); images {view: (h, w, 3) uint8}."""
    return refine_clicks_report(images, features, params=params)[0]


def refine_clicks_report(images: dict, features: Features, *,
                         params: ClickParams = ClickParams()) -> tuple[Features, ClickReport]:
    return _refined(*check_inputs(images, features), features, params)


def _refined(names: list, grey: dict, features: Features, params: ClickParams) -> tuple[Features, ClickReport]:
    params.check()
    scale = max(features.size) / BASE_SIZE_PX
    patch, search = _odd(params.patch_px * scale), params.search_px
    points, moved, low = {}, [], []
    for label, per_view in features.points.items():
        order = sorted(per_view, key=names.index)
        clicks = np.array([per_view[v] for v in order])
        if params.mode == "none":
            refined = clicks
        elif params.mode == "reference":
            refined, bad = _to_reference(grey, order, clicks, patch, search, params.min_ncc)
            low += [(label, order[i]) for i in bad]
        else:
            refined, bad = _chain(grey, order, clicks, patch, search, params)
            low += [(label, f"{order[i]}->{order[i + 1]}") for i in bad]
        points[label] = dict(zip(order, refined))
        moved.append(np.linalg.norm(refined - clicks, axis=1))
    return Features(features.size, points, features.source), ClickReport(np.concatenate(moved), low)


def follow_points_report(images: dict, s1: Features, *,
                         params: TrackingParams = TrackingParams()) -> tuple[Tracks, TrackingReport]:
    return _followed(*check_inputs(images, s1), s1, params)


def _followed(names: list, grey: dict, s1: Features, params: TrackingParams) -> tuple[Tracks, TrackingReport]:
    positions, report = track_points([grey[n] for n in names], clicks_by_view(s1, names), params)
    track, view = np.nonzero(np.isfinite(positions[:, :, 0]))
    tracks = Tracks(view.astype(np.int64), track.astype(np.int64), positions[track, view],
                    [None] * len(positions), names)
    return tracks, report


def match_points(images: dict, s1: Features, *, params: MatchParams = MatchParams()) -> Tracks:
    """S2 tracks (labels None) from Harris corners matched between neighbouring views."""
    return match_points_report(images, s1, params=params)[0]


def match_points_report(images: dict, s1: Features, *,
                        params: MatchParams = MatchParams()) -> tuple[Tracks, MatchReport]:
    return _matched(*check_inputs(images, s1), s1, params)


def _matched(names: list, grey: dict, s1: Features, params: MatchParams) -> tuple[Tracks, MatchReport]:
    params.check()
    scale = max(s1.size) / BASE_SIZE_PX
    grey = equalised([grey[n] for n in names], params.clahe)
    s1_xy = clicks_by_view(s1, names)
    corners = [harris_corners(g, face_mask(g.shape, xy, params.margin), params, scale)
               for g, xy in zip(grey, s1_xy)]
    patch = _odd(params.patch_px * scale)
    descriptors = [ncc_patches(g, c, patch) for g, c in zip(grey, corners)]
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, min(i + params.span + 1, len(names)))]
    matched = [_match_pair(corners, descriptors, s1_xy, i, j, params, scale) for i, j in pairs]
    edges = [(i, j, m) for (i, j), (m, _) in zip(pairs, matched)]
    tracks, by_length, dropped = _chain_tracks(corners, edges, names)
    counts = {key: [stats[key] for _, stats in matched] for key in ("candidates", "mutual", "consistent")}
    return tracks, MatchReport([len(c) for c in corners], **counts, tracks_by_length=by_length,
                               dropped_tracks=dropped)


def check_inputs(images: dict, features: Features) -> tuple[list, list]:
    """Validate images and clicks; return the view names in turning order
    (`view_order.turning_order`) and {name: (h, w) uint8 grey} (a quarter of float32's
    memory: 33 views of 1024² hold 35 MB, not 140).
    Raises InputError naming the view or label that is wrong."""
    if not isinstance(images, dict) or len(images) < 2:
        raise InputError("images", "need a dict of at least two views {name: (h, w, 3) uint8}")
    names = sorted(images)
    for name in names:
        shape = np.shape(images[name])
        if len(shape) != 3 or shape[2] != 3:
            raise InputError(f"images[{name}]", f"expected an (h, w, 3) image, got shape {shape}")
        if shape[:2] != np.shape(images[names[0]])[:2]:
            raise InputError(f"images[{name}]", f"is {shape[1]}x{shape[0]}, but {names[0]} is "
                                                f"{np.shape(images[names[0]])[1]}x{np.shape(images[names[0]])[0]}")
    h, w = np.shape(images[names[0]])[:2]
    if tuple(features.size) != (w, h):
        raise InputError("features", f"image size {list(features.size)} does not match the images ({w}x{h})")
    for label, per_view in features.points.items():
        if len(per_view) < 2:
            raise InputError(f"features.{label}", f"clicked in {len(per_view)} view(s) "
                                                  f"({', '.join(per_view) or 'none'}); need at least two")
        for view, xy in per_view.items():
            if view not in images:
                raise InputError(f"features.{label}.{view}", "no such image")
            x, y = np.asarray(xy, float)
            if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
                raise InputError(f"features.{label}.{view}", f"({x:g}, {y:g}) lies outside the {w}x{h} image")
    grey = {n: cv2.cvtColor(np.asarray(images[n], np.uint8), cv2.COLOR_RGB2GRAY) for n in names}
    return turning_order(features, names, grey), grey


# ---------------------------------------------------------------- S1 helpers
def _to_reference(grey, order, clicks, patch, search, min_ncc):
    """Each click moved to the best match of the middle view's patch (the paper's S1
    refinement); returns (n, 2) positions and the indices whose match was rejected."""
    ref = len(order) // 2
    found = [match_patch(grey[order[ref]], clicks[ref], grey[v], clicks[i], patch, search) for i, v in enumerate(order)]
    good = np.array([interior and score >= min_ncc for _, score, interior in found])
    good[ref] = False
    refined = np.where(good[:, None], np.array([xy for xy, _, _ in found]), clicks)
    return refined, [i for i in range(len(order)) if not good[i] and i != ref]


def _chain(grey, order, clicks, patch, search, params: ClickParams):
    """Clicks fused with the NCC displacements between neighbouring views: least squares
    over p (n, 2) of sum |p_i - c_i|² / σc² + sum |p_i+1 - p_i - d_i|² / σm², where
    d_i is where the patch at click i lands in view i + 1, minus click i. A displacement
    whose residual exceeds max_residual_px after a first solve is dropped, the fit repeated."""
    n = len(order)
    links, shifts, bad = [], [], []
    for i in range(n - 1):
        xy, score, interior = match_patch(grey[order[i]], clicks[i], grey[order[i + 1]], clicks[i + 1],
                                          patch, search)
        if not interior or score < params.min_ncc:
            bad.append(i)
        else:
            links.append(i)
            shifts.append(xy - clicks[i])
    links, shifts = np.asarray(links, int), np.reshape(shifts, (-1, 2))
    keep = np.ones(len(links), bool)
    for _ in range(2):
        A = np.zeros((int(keep.sum()), n))
        A[np.arange(len(A)), links[keep]], A[np.arange(len(A)), links[keep] + 1] = -1.0, 1.0
        system = np.vstack([np.eye(n) / params.click_sigma_px, A / params.match_sigma_px])
        rhs = np.vstack([clicks / params.click_sigma_px, shifts[keep] / params.match_sigma_px])
        solution = np.linalg.lstsq(system, rhs, rcond=None)[0]
        residual = np.linalg.norm(solution[links + 1] - solution[links] - shifts, axis=1)
        keep = residual <= params.max_residual_px
    return solution, bad + [int(i) for i in links[~keep]]


def match_patch(ref_grey: np.ndarray, ref_xy, grey: np.ndarray, guess_xy, patch: int, search: int):
    """Where the (patch, patch) patch of `ref_grey` centred at `ref_xy` best matches
    `grey` within +-search pixels of `guess_xy`: ((2,) pixels, best NCC, whether the
    peak is inside the window: one on its border is no local maximum, so no match).
    The NCC surface comes from cv2.matchTemplate; the peak is refined by a parabola per axis."""
    template = cv2.getRectSubPix(ref_grey, (patch, patch), (float(ref_xy[0]), float(ref_xy[1])), patchType=cv2.CV_32F)
    centre = np.rint(np.asarray(guess_xy, float))
    side = patch + 2 * search
    region = cv2.getRectSubPix(grey, (side, side), (float(centre[0]), float(centre[1])), patchType=cv2.CV_32F)
    ncc = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)
    iy, ix = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
    interior = 0 < ix < 2 * search and 0 < iy < 2 * search
    offset = np.array([ix, iy], float) - search
    if interior:
        offset += [_parabola_peak(*ncc[iy, ix - 1:ix + 2]), _parabola_peak(*ncc[iy - 1:iy + 2, ix])]
    return centre + offset, float(ncc[iy, ix]), interior


def _parabola_peak(left: float, mid: float, right: float) -> float:
    """Sub-pixel offset of the vertex of the parabola through three samples."""
    curvature = left - 2.0 * mid + right
    return float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5)) if curvature < 0 else 0.0


def _odd(size: float) -> int:
    return max(3, int(round(size)) // 2 * 2 + 1)


# ---------------------------------------------------------------- S2 helpers
def _match_pair(corners, descriptors, s1_xy: list, i: int, j: int, params: MatchParams, scale: float):
    """Matches (m, 2) corner indices between views i and j, and counts per stage. First
    mutual NCC matches near the affine prediction from S1; then F (MAGSAC) from them and
    S1, and a second matching restricted to the epipolar band; then disparity consistency."""
    a, b = corners[i], corners[j]
    s1_a, s1_b = shared_clicks(s1_xy[i], s1_xy[j])
    stats = {"candidates": 0, "mutual": 0, "consistent": 0}
    if len(a) == 0 or len(b) == 0 or len(s1_a) < 3:
        return np.zeros((0, 2), int), stats
    affine = affine_prediction(s1_xy[i], s1_xy[j])
    predicted = a @ affine[:, :2].T + affine[:, 2]
    ia, ib = _candidates(predicted, b, params.search_px * scale)
    first = _mutual_best(ia, ib, descriptors[i], descriptors[j], params.min_ncc)
    F = fundamental_magsac(np.vstack([s1_a, a[first[:, 0]]]), np.vstack([s1_b, b[first[:, 1]]]),
                           params.ransac_px * scale)
    if F is not None:
        band = epipolar_distance(F, a[ia], b[ib]) <= params.band_px * scale
        ia, ib = ia[band], ib[band]
    matches = _mutual_best(ia, ib, descriptors[i], descriptors[j], params.min_ncc)
    stats["candidates"], stats["mutual"] = len(ia), len(matches)
    matches = matches[consistent_disparity(a[matches[:, 0]], b[matches[:, 1]], params, scale)]
    stats["consistent"] = len(matches)
    return matches, stats


def _candidates(predicted: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (index in predicted, index in b) with b within `radius` of the prediction."""
    pairs = cKDTree(predicted).sparse_distance_matrix(cKDTree(b), radius, output_type="ndarray")
    return pairs["i"].astype(int), pairs["j"].astype(int)


def _mutual_best(ia, ib, desc_a, desc_b, min_ncc: float) -> np.ndarray:
    """(m, 2) candidate pairs that are each other's best NCC, with NCC >= min_ncc."""
    ncc = np.einsum("ij,ij->i", desc_a[ia], desc_b[ib])
    keep = _is_best(ia, ncc) & _is_best(ib, ncc) & (ncc >= min_ncc)
    return np.stack([ia[keep], ib[keep]], axis=1)


def _is_best(keys: np.ndarray, score: np.ndarray) -> np.ndarray:
    """(m,) bool: the row has the highest score among the rows of its key."""
    order = np.lexsort((-score, keys))
    best = np.zeros(len(keys), bool)
    best[order[np.r_[True, keys[order][1:] != keys[order][:-1]]]] = True
    return best


def _chain_tracks(corners, edges, names) -> tuple[Tracks, dict, int]:
    """Union-find over the pairwise matches (connected components of the match graph);
    a component with two corners in one view is dropped."""
    offsets = np.cumsum([0] + [len(c) for c in corners])
    src = np.concatenate([offsets[i] + m[:, 0] for i, _, m in edges] + [np.zeros(0, int)])
    dst = np.concatenate([offsets[j] + m[:, 1] for _, j, m in edges] + [np.zeros(0, int)])
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(offsets[-1], offsets[-1]))
    _, component = connected_components(graph, directed=False)
    node_view = np.repeat(np.arange(len(corners)), np.diff(offsets))
    size = np.bincount(component)
    per_view = np.unique(np.stack([component, node_view], axis=1), axis=0)
    distinct = np.bincount(per_view[:, 0], minlength=len(size))
    good = (size >= 2) & (distinct == size)
    keep = good[component]
    new_id = np.cumsum(good) - 1
    xy = np.concatenate(corners + [np.zeros((0, 2))])
    tracks = Tracks(node_view[keep].astype(np.int64), new_id[component[keep]].astype(np.int64),
                    xy[keep], [None] * int(good.sum()), list(names))
    lengths, counts = np.unique(size[good], return_counts=True)
    return tracks, dict(zip(lengths.tolist(), counts.tolist())), int(((size >= 2) & ~good).sum())
