"""S2 tracks followed from view to view (our reading of Section 3.1 of the paper, where
its matching is vague): Harris corners on the face, each followed into the next view
by pyramidal Lucas-Kanade (OpenCV) from the affine prediction of S1, kept while the
step is undone by tracking back (forward-backward check), the patches still correlate
(NCC), the point lies in the epipolar band of F (MAGSAC on S1 and the steps) and its
displacement agrees with its neighbours' (disparity consistency). Then every sighting
is measured again against the track's first (seed) view by an affine Lucas-Kanade fit
in a Gaussian window, so that the steps' errors do not add up.

Why: corners detected anew in every view and matched pairwise rarely chain across more
than two views, and a focal length seen through two-view tracks is poorly determined.
A followed corner stays one surface point from its first view to its last, so tracks
span most views. Measured on `ict:2` (9 views, ±40°, 1024², 0.5 px clicks): focal
error 2.3 % (standard deviation 1.25 %) with matched pairs, 0.2–0.3 % with tracks.
Against the true surface point (ray cast from the seed sighting, the sample), a
sighting four views (40°) from its seed is off by 0.11 px (median) with no bias above
0.02 px; followed without the re-measurement, 0.71 px with a 0.3–0.5 px drift.

Also the corner, patch and consistency primitives that S2 matching (`features`) shares.
Positions follow DESIGN.md (OpenCV pixels); distances are given for a 1024-pixel image
and scaled with max(w, h) / 1024 (`scale`), or with the face's span where the face is small
in its frame or the image larger than 2048 pixels (`TrackingParams.max_side_px`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import partial
from typing import Iterable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..io import resized_pixels
from ..parallel import in_parallel


#: The S1 labels' extent in a view of the standard capture (9 views ±40°, 1024², the head
#: filling 0.6 of the frame): the sample 374 px, ict:2 386, ict:101 345.
FACE_SPAN_PX = 370.0
FACE_LIMIT = 1.6  # a face this many times smaller than its image's size calls for is small in the frame
BASE_SIZE_PX = 1024.0  # the image side every size in pixels is given for
REFINE_CHUNK = 256  # sightings re-measured at once: the patch arrays stay in the core's cache (1024: 22 % slower)


@dataclass(frozen=True)
class TrackingParams:
    """Corners: `max_corners` per view, Harris response above `quality` x the strongest,
    `min_distance_px` apart (also from the tracks a view already holds), `block_px`
    window, Harris k, inside the S1 hull grown by `margin` x its size. Steps: Lucas-Kanade
    window `window_px`, `levels` pyramid levels; a step is kept when tracking back lands
    within `max_back_px`, the `patch_px` patches correlate with NCC >= `min_ncc`, the point
    is within `band_px` of its epipolar line (MAGSAC, `ransac_px`) and within
    `disparity_px` of the median displacement of its `neighbours` nearest points.
    Re-measurement against the seed view: affine fit started from the local affine map of
    `refine_neighbours` tracks, in a Gaussian window of `weight_sigma` x the half-window
    (the warp is affine only near the centre: measured 40° from the seed, the mean shift
    is 0.01 px at 0.25, 0.14 px at 0.5, 0.19 px at 0.7), at most `max_refine_px` from the
    followed position, `refine_iterations` Gauss-Newton steps. Corners down to 1e-4 of the strongest response and 4 px apart, in
    the S1 hull grown by 0.6: more points on weak skin texture (forehead, cheeks), where
    the deformation otherwise keeps the generic head's shape (the demo's face RMS against
    the scan, aligned by the cameras: 0.0117 with 3e-4, 6 px, 0.45; 0.0057 with these).
    forehead: the region also reaches the outer eye corners raised by this x the
    mouth-to-eyes distance, the upper forehead the grown hull leaves out (it ends about
    0.9 x that distance above the eyes, and there the generic head's forehead stayed).
    Measured (9 views, ±40°, 1024², face RMS aligned by the cameras), 0 -> 1.2 -> 1.6:
    sample 0.0049 -> 0.0034 -> 0.0035, ict:101 0.0163 -> 0.0101 -> 0.0097, ict:109
    0.0104 -> 0.0031 -> 0.0032, ict:105 0.0079 -> 0.0061 -> 0.0059, ict:103 0.0040 ->
    0.0029 -> 0.0030, ict:100 0.0089 -> 0.0089 -> 0.0087 (its lips part: the rest of
    its error); under the photo preset the sample 0.0103 -> 0.0077 (1.6).
    contrast_px: the images are tracked after local contrast normalisation in a Gaussian
    window of this std (`normalised_contrast`): shading from a light fixed in the room
    changes from view to view and is smooth, skin texture is fine. Measured on the sample
    (9 views, 1024²), against CLAHE: 5,530 tracks of 4.3 views on plain renders (CLAHE:
    3,520 of 4.0) and 5,290 of 3.8 under a room light (CLAHE: 1,300 of 2.6, the Harris
    threshold set by highlights and the skin's texture weak in the shade). Every image is
    first smoothed by a Gaussian of `presmooth_px` (x the image's scale): sensor noise, and
    the blocks JPEG makes of it, otherwise fail weak skin texture in the NCC test. Measured
    (9 views, ±40°, `reconstruct`, face RMS aligned by the cameras): the sample under the
    photo preset 0.0266 -> 0.0103 (2,400 -> 4,250 tracks), sensor noise 2.5 + JPEG 85
    0.0181 -> 0.0091, and clean renders no worse (sample 0.0049 -> 0.0049, ict:1 0.0055 ->
    0.0048, 7 views of 512² over ±30° 0.0141 -> 0.0085); 0.7 and 1.4 px did no better. A
    noise estimate cannot decide where to smooth: JPEG removes the fine-scale noise it
    reads (0.42 grey levels on the photo preset, 0.34 on a clean render). static_px: a
    track whose sightings all lie within this distance of its first while the S1 clicks
    of those views moved at least ten times as far is the room behind the head (a fixed
    camera sees the background still), not the face; measured on ict:1 under the photo
    preset: 184 of 4,500 tracks. Every size in pixels is for a 1024-pixel image and
    scales with it, the Harris window included; the forward-backward distance grows with
    larger images but never falls below `max_back_px` (Lucas-Kanade's own noise is in
    pixels). Held at 5 px and 0.3 px, 2048² found corners on finer texture and lost the
    tracks of the eyelids' creases and the nose's sides (photo-like, 9 views: the S2
    points closer to the scan, p95 0.0054 -> 0.0025 on ict:2, but the face RMS 0.0041 at
    1024² -> 0.0049; scaled: 0.0042; ict:3 0.0037 -> 0.0047 -> 0.0034, the sample 0.0084
    -> 0.0056 -> 0.0044). Over the grid's 21 heads (plain, 9 views), held -> scaled:
    2048² RMS median 0.0043 -> 0.0042, 10 heads better by more than 0.0005, none worse;
    768² 0.0044 -> 0.0041; 640x480 0.0088 -> 0.0093, max 0.0201 -> 0.0171 (the distance
    scaled down as well: 0.0092, max 0.0210). min_side_px: images whose longer side is
    shorter are tracked enlarged (bilinear) by the smallest whole factor that reaches it,
    the positions mapped back: at 640x480 the same tracker, its sizes scaled down, lost
    the focal length by per cents (ict:115 and ict:118 4.4 %, ict:101 3.2 %; twice the
    size: 0.9-1.0 %, 0.6 % on ict:112 from 1.5 %), while at 768² twice the size gained
    little (RMS 0.0003-0.0009 on four heads) for four times the tracking's time. The
    corners' spacing is not enlarged with the image (`min_distance_px` x the original's
    scale, in the enlarged pixels): enlarging adds no texture to space them by, and with
    the spacing enlarged too, 640x480 kept half the tracks of 1024² (ict:108: 3,650 against
    7,000) and its cameras shared a 0.3° tilt against the head. Measured over the grid's
    21 heads at 640x480, seeds 0 / 1: RMS median 0.0056 / 0.0057 -> 0.0055 / 0.0057, max
    0.0138 / 0.0114 -> 0.0083 / 0.0086, focal error median 0.29 / 0.25 -> 0.17 / 0.21 %,
    S2 about 3,900 -> 7,900 points, 20 % more time. max_side_px: images whose longer side
    is longer are tracked at the face's scale (`face_scale`), reduced (area averaging) while
    the face spans more than in a standard capture of this size, the positions mapped back:
    the tracking's cost grows with the pixels and its accuracy, in angle, no longer does;
    so are faces small in their frame (the image's scale over FACE_LIMIT x the face's),
    whose image-sized windows and spacing left a few hundred tracks. 9 views, ±40°
    (`reconstruct`, face RMS aligned by the cameras / focal error), tracked as the image
    -> at the face's scale: a phone's 4000x3000, the sample 0.0038 / 0.16 % -> 0.0028-0.0030
    / 0.02 %, ict:101 0.0071 / 0.01 % -> 0.0065-0.0069 / 0.00 %, the sample under the photo preset
    0.0061 / 0.58 % -> 0.0045 / 0.12 %, the whole run 53-60 s -> 28-33 s; the head filling
    a quarter of the frame, 0.0604 / 2.14 % -> 0.0029 / 0.03 %; a webcam's 1920x1080, the
    head a third of the frame (face span 179 px), 0.1154 / 5.44 % -> 0.0053 / 0.12 %.
    Reduced to 2048 pixels at the image's scale instead: 0.0036 / 0.02 %, 0.0072 / 0.16 %,
    0.0056 / 0.55 %, 0.0337 / 1.07 %. The face's scale everywhere was worse where the
    image's had been measured: 640x480 (enlarged) the sample 0.0039 -> 0.0059, ict:3 0.0058
    -> 0.0076; the photo preset at 1024² the sample 0.0077 -> 0.0085, ict:3 0.0098 -> 0.0132.
    """
    max_corners: int = 4000
    quality: float = 1e-4
    min_distance_px: float = 4.0
    block_px: int = 5
    harris_k: float = 0.04
    margin: float = 0.6
    forehead: float = 1.6
    window_px: int = 21
    levels: int = 3
    max_back_px: float = 0.3
    patch_px: int = 15
    min_ncc: float = 0.8
    band_px: float = 1.5
    ransac_px: float = 1.0
    neighbours: int = 8
    disparity_px: float = 3.0
    refine_neighbours: int = 12
    weight_sigma: float = 0.25
    max_refine_px: float = 2.0
    refine_iterations: int = 5
    contrast_px: float = 8.0
    presmooth_px: float = 1.0
    static_px: float = 2.0
    min_side_px: int = 768
    max_side_px: int = 2048

    def check(self) -> None:
        if (self.max_corners < 1 or self.window_px < 5 or self.levels < 0 or self.patch_px < 3 or self.min_side_px < 0
                or not (self.max_side_px == 0 or self.max_side_px >= self.min_side_px)
                or self.neighbours < 2 or self.refine_neighbours < 3 or self.refine_iterations < 1 or min(
                    self.max_back_px, self.band_px, self.min_distance_px, self.weight_sigma, self.max_refine_px,
                    self.contrast_px, self.presmooth_px, self.static_px) <= 0):
            raise InputError("TrackingParams", "max_corners >= 1, window_px >= 5, levels >= 0, "
                                               "patch_px >= 3, neighbours >= 2, refine_neighbours >= 3, "
                                               "refine_iterations >= 1, min_side_px >= 0, max_side_px 0 (none) "
                                               "or >= min_side_px and positive distances are required")


@dataclass(frozen=True)
class TrackingReport:
    """S2 counts: `seeded` new corners per view; per step (from view a to b, in the order
    taken) `steps` (a, b), `followed` points tracked into b and `kept` those that passed
    every check; `tracks_by_length` {views seen: tracks}; `static` tracks dropped as the
    still background; `size` (w, h) of the images as tracked (`TrackingParams.min_side_px`,
    `max_side_px`)."""
    seeded: list
    steps: list
    followed: list
    kept: list
    tracks_by_length: dict
    static: int = 0
    size: tuple = ()


def track_points(grey: list, s1_xy: list, params: TrackingParams = TrackingParams(), *,
                 scale: float | None = None) -> tuple[np.ndarray, TrackingReport]:
    """Follow corners through views in turning order.

    grey: per view (h, w) grey image (uint8 or float32); s1_xy: per view {label: (2,)
    pixels} of the S1 points. Returns positions (n_tracks, n_views, 2) float64 pixels, NaN where a track
    is not seen, every track seen in two views or more, strongest corner first (its Harris
    response relative to its view's strongest), and the report. Views are seeded
    from the middle outwards: each seeds the corners not already near a track's sighting
    there and follows them towards both ends of the turn. Sizes in pixels are scaled by
    `scale`, by default the image's longer side over 1024, or the face's span over the
    standard capture's (`face_scale`) for a face small in its frame (`FACE_LIMIT`) and in
    images larger than `params.max_side_px`; those are tracked reduced while the face
    spans more than the standard capture's of that size, images smaller than
    `params.min_side_px` enlarged, the positions given in the images' pixels."""
    params.check()
    side = max(grey[0].shape) if grey else BASE_SIZE_PX
    face = face_scale(s1_xy, side) if grey else 1.0
    large = bool(params.max_side_px) and side > params.max_side_px
    if scale is None:
        scale = face if large or side / BASE_SIZE_PX > FACE_LIMIT * face else side / BASE_SIZE_PX
    factor = math.ceil(params.min_side_px / side)
    if factor > 1:
        enlarged = [cv2.resize(g, None, fx=factor, fy=factor, interpolation=cv2.INTER_LINEAR) for g in grey]
        clicks = [{label: resized_pixels(xy, factor) for label, xy in view.items()} for view in s1_xy]
        spaced = replace(params, min_side_px=0, min_distance_px=params.min_distance_px / factor)
        positions, report = track_points(enlarged, clicks, spaced, scale=scale * factor)
        return resized_pixels(positions, 1 / factor), report
    reduction = params.max_side_px / BASE_SIZE_PX / face
    if large and reduction < 1:
        h, w = grey[0].shape
        size = (round(w * reduction), round(h * reduction))
        small = [cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in grey]
        to_small = np.array(size) / (w, h)
        clicks = [{label: resized_pixels(xy, to_small) for label, xy in view.items()} for view in s1_xy]
        positions, report = track_points(small, clicks, replace(params, max_side_px=0), scale=face * reduction)
        return resized_pixels(positions, 1 / to_small), report
    n = len(grey)

    def prepare(view: int):
        image = normalised_contrast([_presmoothed(grey[view], params, scale)], params.contrast_px * scale)[0]
        mask = face_mask(grey[view].shape, s1_xy[view], params.margin, params.forehead)
        corners = harris_corners(image, mask, params, scale)
        return image, mask, corners, _relative_response(image, corners, params)

    images, masks, corners_in, responses = zip(*in_parallel(prepare, range(n)))
    positions, seeds, strength = np.full((0, n, 2), np.nan), np.zeros(0, np.int64), np.zeros(0)
    seeded, steps, followed, kept = [], [], [], []
    for view in sorted(range(n), key=lambda v: (abs(v - (n - 1) / 2), v)):
        corners, response = corners_in[view], responses[view]
        held = positions[:, view][np.isfinite(positions[:, view, 0])]
        if len(held) and len(corners):
            far = cKDTree(held).query(corners)[0] >= params.min_distance_px * scale
            corners, response = corners[far], response[far]
        strength = np.concatenate([strength, response])
        new = np.full((len(corners), n, 2), np.nan)
        new[:, view] = corners
        seeded.append(len(corners))
        for record in in_parallel(partial(_follow, images, masks, s1_xy, new, view, params, scale), (-1, 1)):
            for step, count, good in record:
                steps.append(step)
                followed.append(count)
                kept.append(good)
        positions = np.concatenate([positions, new])
        seeds = np.concatenate([seeds, np.full(len(new), view)])
    positions = _refine_to_seed(positions, seeds, images, params, scale)
    static = static_tracks(positions, s1_xy, params.static_px * scale)
    positions, strength = positions[~static], strength[~static]
    seen = np.isfinite(positions[:, :, 0]).sum(axis=1)
    positions = positions[np.argsort(-np.where(seen >= 2, strength, -np.inf), kind="stable")[:int((seen >= 2).sum())]]
    lengths, counts = np.unique(seen[seen >= 2], return_counts=True)
    return positions, TrackingReport(seeded, steps, followed, kept, dict(zip(lengths.tolist(), counts.tolist())),
                                     int(static.sum()), grey[0].shape[::-1] if n else ())


def face_scale(s1_xy: list, side: int) -> float:
    """The face's size in these images over the standard capture's: the S1 labels'
    extent (the larger side of their box, median over the views holding three or more)
    over `FACE_SPAN_PX`; where no view holds three, the images' longer `side` over 1024."""
    spans = [np.ptp(np.array(list(view.values())), axis=0).max() for view in s1_xy if len(view) >= 3]
    return float(np.median(spans)) / FACE_SPAN_PX if spans else side / BASE_SIZE_PX


def static_tracks(positions: np.ndarray, s1_xy: list, still_px: float) -> np.ndarray:
    """(n_tracks,) bool: tracks (positions (n_tracks, n_views, 2) pixels, NaN: unseen)
    seen twice or more whose sightings all lie within `still_px` of their first while the
    S1 points ({label: (2,)} per view) moved at least ten times as far between that first
    view and each other (median over the labels): the still room behind a turning head."""
    n_views = positions.shape[1]
    moved = np.zeros((n_views, n_views))
    for a in range(n_views):  # a few views: one small median per pair
        for b in range(n_views):
            xa, xb = shared_clicks(s1_xy[a], s1_xy[b])
            moved[a, b] = np.median(np.linalg.norm(xb - xa, axis=1)) if len(xa) else 0.0
    seen = np.isfinite(positions[:, :, 0])
    rows = np.arange(len(positions))
    first = np.argmax(seen, axis=1)
    shift = np.where(seen, np.linalg.norm(positions - positions[rows, first][:, None], axis=2), 0.0)
    head = np.where(seen, moved[first], np.inf)
    head[rows, first] = np.inf
    return (seen.sum(axis=1) >= 2) & (shift.max(axis=1) <= still_px) & (head.min(axis=1) >= 10 * still_px)


# ---------------------------------------------------------------- shared S2 primitives
def face_mask(shape: tuple, s1_xy: dict, margin: float, forehead: float = 0.0) -> np.ndarray:
    """(h, w) uint8 mask: the convex hull of a view's S1 points {label: (2,)} grown by
    `margin` x its size (empty with fewer than three points), and of the outer eye corners
    raised by `forehead` x the mouth-to-eyes vector (the upper forehead, which the grown
    hull leaves out). A hidden chin (a camera above eye level hides it) is put
    CHIN_BELOW_MOUTH x the eye-to-mouth distance below the mouth, so the region does not
    shrink up off the forehead without it."""
    mask = np.zeros(shape, np.uint8)
    points = dict(s1_xy)
    raised = np.empty((0, 2))
    centres = _eyes_and_mouth(s1_xy)
    if centres is not None:
        eye, lip = centres
        points.setdefault("chin", lip + CHIN_BELOW_MOUTH * (lip - eye))
        outer = [s1_xy[k] for k in ("right_eye_outer", "left_eye_outer") if k in s1_xy]
        if forehead > 0 and outer:
            raised = np.array(outer, float) + forehead * (eye - lip)
    xy = np.array(list(points.values()), float).reshape(-1, 2)
    if len(xy) < 3:
        return mask
    centre = xy.mean(axis=0)
    grown = np.vstack([centre + (xy - centre) * (1.0 + 2.0 * margin), raised])
    hull = cv2.convexHull(np.round(grown).astype(np.int32))
    return cv2.fillConvexPoly(mask, hull, 255)


CHIN_BELOW_MOUTH = 0.65  # the chin below the mouth, over the eye-to-mouth distance (sample 0.71, ICT 0.59-0.65)


def _eyes_and_mouth(s1_xy: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(2,) means of a view's eye corners and of its mouth corners; None without either."""
    eyes = [s1_xy[k] for k in ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer") if k in s1_xy]
    mouth = [s1_xy[k] for k in ("mouth_right", "mouth_left") if k in s1_xy]
    return (np.mean(eyes, axis=0), np.mean(mouth, axis=0)) if eyes and mouth else None


def harris_corners(grey: np.ndarray, mask: np.ndarray, params, scale: float) -> np.ndarray:
    """(n, 2) float64 Harris corners inside `mask`, refined to sub-pixel by cv2.cornerSubPix.
    params: any of the S2 parameter objects (max_corners, quality, min_distance_px,
    block_px, harris_k)."""
    found = cv2.goodFeaturesToTrack(grey.astype(np.float32), params.max_corners, params.quality,
                                    params.min_distance_px * scale, mask=mask,
                                    blockSize=max(2, round(params.block_px * scale)),
                                    useHarrisDetector=True, k=params.harris_k)
    if found is None:
        return np.zeros((0, 2))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
    refined = cv2.cornerSubPix(grey.astype(np.float32), found.astype(np.float32), (3, 3), (-1, -1), criteria)
    return refined.reshape(-1, 2).astype(np.float64)


def ncc_patches(grey: np.ndarray, xy: np.ndarray, patch: int) -> np.ndarray:
    """(n, patch²) float32 zero-mean unit-norm patches around the rounded points (n, 2):
    the dot product of two rows is their NCC."""
    half = patch // 2
    grey = np.asarray(grey)
    h, w = grey.shape[:2]
    col, row = np.clip(np.rint(xy), 0, [w - 1, h - 1]).astype(int).T  # a point on the border's edge
    offsets = np.arange(-half, half + 1)
    rows = grey[_reflected(row[:, None] + offsets, h)[:, :, None], _reflected(col[:, None] + offsets, w)[:, None, :]]
    flat = rows.reshape(len(xy), patch * patch).astype(np.float32)
    flat = flat - flat.mean(axis=1, keepdims=True)
    return flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-6)


def _reflected(index: np.ndarray, n: int) -> np.ndarray:
    """Indices reflected into [0, n) about the first and last ones (numpy's "reflect" padding)."""
    period = 2 * (n - 1) if n > 1 else 1
    index = np.abs(index) % period
    return np.where(index > n - 1, period - index, index)


def consistent_disparity(xa: np.ndarray, xb: np.ndarray, params, scale: float) -> np.ndarray:
    """(m,) bool: the displacement xb - xa is within disparity_px of the median
    displacement of the point's `neighbours` nearest points (in the first view)."""
    k = min(params.neighbours, len(xa) - 1)
    if k < 2:
        return np.zeros(len(xa), bool)
    shift = xb - xa
    neighbours = cKDTree(xa).query(xa, k + 1)[1][:, 1:]
    median = np.median(shift[neighbours], axis=1)
    return np.linalg.norm(shift - median, axis=1) <= params.disparity_px * scale


def clicks_by_view(s1, names: list) -> list[dict]:
    """Per view name, {label: (2,) pixels} of the S1 points (`io.Features`) it holds."""
    return [{label: pv[name] for label, pv in s1.points.items() if name in pv} for name in names]


def shared_clicks(s1_a: dict, s1_b: dict) -> tuple[np.ndarray, np.ndarray]:
    """(k, 2), (k, 2): the S1 points two views both hold, in label order."""
    shared = sorted(set(s1_a) & set(s1_b))
    return (np.array([s1_a[k] for k in shared], float).reshape(-1, 2),
            np.array([s1_b[k] for k in shared], float).reshape(-1, 2))


def equalised(grey: list, clahe: float) -> list:
    """uint8 grey images, CLAHE-equalised when clahe > 0 (Lucas-Kanade takes 8-bit)."""
    images = [np.clip(np.rint(g), 0, 255).astype(np.uint8) for g in grey]
    if clahe > 0:
        equaliser = cv2.createCLAHE(clipLimit=clahe, tileGridSize=(8, 8))
        images = [equaliser.apply(g) for g in images]
    return images


def _presmoothed(grey: np.ndarray, params: TrackingParams, scale: float) -> np.ndarray:
    return cv2.GaussianBlur(np.asarray(grey, np.float32), (0, 0), params.presmooth_px * scale)


def normalised_contrast(grey: Iterable, sigma_px: float, gain: float = 40.0, floor: float = 2.0) -> list:
    """uint8 grey images after local contrast normalisation, (I - μ) / (σ + floor) about
    mid-grey, with μ and σ the Gaussian-weighted (std `sigma_px`) local mean and standard
    deviation: smooth shading and exposure drop out, fine texture stays, at one contrast
    from the lit to the shaded side of the face. `floor` (grey levels) keeps flat areas'
    noise from being raised to full contrast."""
    out = []
    for g in grey:
        g = np.asarray(g, np.float32)
        detail = g - cv2.GaussianBlur(g, (0, 0), sigma_px)
        spread = np.sqrt(cv2.GaussianBlur(detail * detail, (0, 0), sigma_px))
        out.append(np.clip(np.rint(128.0 + gain * detail / (spread + floor)), 0, 255).astype(np.uint8))
    return out


def affine_prediction(s1_a: dict, s1_b: dict) -> np.ndarray | None:
    """(2, 3) affine map from view a to view b, the least-squares fit to the S1 points both
    hold, or None with fewer than three. (Every S1 point is a labelled click, so no robust
    fit is needed; a least-median fit to nine points can fit five exactly and miss the
    other four by a hundred pixels.)"""
    a, b = shared_clicks(s1_a, s1_b)
    if len(a) < 3:
        return None
    return np.linalg.lstsq(np.hstack([a, np.ones((len(a), 1))]), b, rcond=None)[0].T


def fundamental_magsac(a: np.ndarray, b: np.ndarray, threshold_px: float,
                       max_iterations: int = 10000) -> np.ndarray | None:
    """(3, 3) fundamental matrix from matched points a, b (n, 2) by OpenCV's MAGSAC, or
    None when it finds none (OpenCV raises on some point sets instead of returning none)."""
    try:
        F, _ = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, threshold_px, 0.999, max_iterations)
    except cv2.error:
        return None
    return F if F is not None and F.shape == (3, 3) else None


def epipolar_distance(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """(m,) distance (pixels) of each xb from the epipolar line F xa."""
    lines = np.hstack([xa, np.ones((len(xa), 1))]) @ F.T
    return np.abs(np.einsum("ij,ij->i", lines[:, :2], xb) + lines[:, 2]) / np.linalg.norm(lines[:, :2], axis=1)


# ---------------------------------------------------------------- helpers
def _relative_response(image: np.ndarray, corners: np.ndarray, params: TrackingParams) -> np.ndarray:
    """(n,) Harris response at the corners over the strongest in the image: the measure
    `quality` thresholds, comparable between views."""
    response = cv2.cornerHarris(np.float32(image), params.block_px, 3, params.harris_k)
    h, w = response.shape
    col = np.clip(np.rint(corners[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.rint(corners[:, 1]).astype(int), 0, h - 1)
    return response[row, col] / max(float(response.max()), 1e-12)


def _follow(images, masks, s1_xy, new: np.ndarray, view: int, params: TrackingParams, scale: float,
            direction: int) -> list[tuple]:
    """Track the corners seeded in `view` (`new[:, view]`) to one end of the turn, step by
    step, into `new`'s columns on that side: [((a, b), followed, kept)] a step."""
    record, alive, a = [], np.flatnonzero(np.isfinite(new[:, view, 0])), view
    while len(alive) and 0 <= a + direction < len(images):
        b = a + direction
        xy, ok = _step(images[a], images[b], new[alive, a], s1_xy[a], s1_xy[b], masks[b], params, scale)
        record.append(((a, b), len(alive), int(ok.sum())))
        new[alive[ok], b] = xy[ok]
        alive, a = alive[ok], b
    return record


def _step(image_a, image_b, xa, s1_a, s1_b, mask_b, params: TrackingParams, scale: float):
    """Follow points xa (m, 2) from image a into image b: ((m, 2) positions, (m,) kept)."""
    affine = affine_prediction(s1_a, s1_b)
    if affine is None or len(xa) == 0:
        return xa.copy(), np.zeros(len(xa), bool)
    guess = xa @ affine[:, :2].T + affine[:, 2]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.02)
    lk = dict(winSize=(_odd(params.window_px * scale),) * 2, maxLevel=params.levels, criteria=criteria,
              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    # both images cut to the points' box grown by what the pyramid's coarsest window reaches:
    # building the pyramids costs as much as the whole image, the points' tracking far less
    origin, crop_a, crop_b = _lk_crop(image_a, image_b, np.vstack([xa, guess]), lk["winSize"][0], params.levels)
    pa = (xa - origin).astype(np.float32).reshape(-1, 1, 2)
    pb, found, _ = cv2.calcOpticalFlowPyrLK(crop_a, crop_b, pa, (guess - origin).astype(np.float32).reshape(-1, 1, 2), **lk)
    xb = pb.reshape(-1, 2).astype(np.float64) + origin
    h, w = mask_b.shape
    ok = (found.ravel() == 1) & (xb[:, 0] >= 0) & (xb[:, 0] <= w - 1) & (xb[:, 1] >= 0) & (xb[:, 1] <= h - 1)
    ok[ok] &= mask_b[np.rint(xb[ok, 1]).astype(int), np.rint(xb[ok, 0]).astype(int)] > 0
    patch = _odd(params.patch_px * scale)
    ok[ok] &= np.einsum("ij,ij->i", ncc_patches(image_a, xa[ok], patch),
                        ncc_patches(image_b, xb[ok], patch)) >= params.min_ncc
    if ok.any():  # tracked back only where every test so far passed (each point is tracked on its own)
        back, found_back, _ = cv2.calcOpticalFlowPyrLK(crop_b, crop_a, pb[ok], pa[ok].copy(), **lk)
        ok[ok] &= (found_back.ravel() == 1) & (np.linalg.norm(back.reshape(-1, 2) + origin - xa[ok], axis=1)
                                               <= params.max_back_px * max(scale, 1.0))
    ok[ok] &= _epipolar_inliers(xa[ok], xb[ok], s1_a, s1_b, params, scale)
    ok[ok] &= consistent_disparity(xa[ok], xb[ok], params, scale)
    return xb, ok


def _lk_crop(image_a, image_b, points, window: int, levels: int):
    """The part of both images the pyramidal tracking of `points` (k, 2) can read: their
    bounding box grown by the coarsest level's window and the pyramid's border, in pixels of
    the full image. Returns ((2,) origin, crop of a, crop of b)."""
    h, w = image_a.shape[:2]
    reach = (window // 2 + 4) * 2 ** levels + 32
    x0, y0 = np.maximum(np.floor(np.nanmin(points, axis=0)).astype(int) - reach, 0)
    x1, y1 = np.minimum(np.ceil(np.nanmax(points, axis=0)).astype(int) + reach + 1, (w, h))
    box = (slice(y0, y1), slice(x0, x1))
    return np.array([x0, y0], float), image_a[box], image_b[box]


def _epipolar_inliers(xa, xb, s1_a, s1_b, params: TrackingParams, scale: float) -> np.ndarray:
    """(m,) bool: within band_px of the epipolar line of F fitted (MAGSAC) to S1 and the steps."""
    clicks_a, clicks_b = shared_clicks(s1_a, s1_b)
    if len(xa) + len(clicks_a) < 8:
        return np.zeros(len(xa), bool)
    F = fundamental_magsac(np.vstack([clicks_a, xa]), np.vstack([clicks_b, xb]), params.ransac_px * scale)
    if F is None:
        return np.zeros(len(xa), bool)
    return epipolar_distance(F, xa, xb) <= params.band_px * scale


def _refine_to_seed(positions, seeds, images, params: TrackingParams, scale: float) -> np.ndarray:
    """Re-measure every sighting against its track's seed-view patch, so that steps do not
    add up their errors and foreshortening does not shift the match: Gauss-Newton on an
    affine warp with gain and bias (Lucas-Kanade), started from the local affine map of
    the neighbouring tracks' sightings. A sighting that
    moves more than max_refine_px or ends with NCC < min_ncc is dropped."""
    out = positions.copy()
    n_views = positions.shape[1]
    sigma = params.weight_sigma * (_odd(params.window_px * scale) // 2)
    half = int(np.ceil(3 * sigma))  # the Gaussian's weight beyond 3 sigma is below 1 %
    grid = np.stack(np.meshgrid(np.arange(-half, half + 1.0), np.arange(-half, half + 1.0)), -1).reshape(-1, 2)
    weights = np.exp(-0.5 * (grid ** 2).sum(axis=1) / sigma ** 2)
    design = _GaussNewtonDesign(grid, weights)
    seen = np.isfinite(positions[:, :, 0])
    # the tracks seeded in each view and seen in another: each one's patch in its seed
    # view is sampled once (row[track] in `templates`) for all the views it is seen in
    twice = seen.sum(axis=1) >= 2
    seeded_in = [np.flatnonzero((seeds == s) & seen[:, s] & twice) for s in range(n_views)]
    templates = np.concatenate([np.empty((0, len(grid)), np.float32)] + [
        _patches(images[s], positions[tracks, s], grid, half) for s, tracks in enumerate(seeded_in) if len(tracks)])
    row = np.zeros(len(positions), np.int64)
    row[np.concatenate(seeded_in)] = np.arange(len(templates))

    def measure_in(u: int) -> None:
        # view u as (h, w, 3) float32: grey, d/dx, d/dy, so that one remap samples all
        # three; one view at a time a thread, so that memory does not grow with the views
        g = np.float32(images[u])
        stack = cv2.merge([g, cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8, cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8])
        tracks, maps = [], []
        for s in range(n_views):
            both = seeded_in[s][seen[seeded_in[s], u]]
            if u == s or len(both) == 0:
                continue
            pool = np.flatnonzero(seen[:, s] & seen[:, u])
            tracks.append(both)
            maps.append(_local_affine(positions[pool, s], positions[pool, u], positions[both, s], params.refine_neighbours))
        if not tracks:
            return
        # the sightings of every seed view fitted together, in chunks that fill the cache
        tracks, A = np.concatenate(tracks), np.concatenate(maps)
        xu, ncc = positions[tracks, u].copy(), np.empty(len(tracks))
        for chunk in np.array_split(np.arange(len(tracks)), -(-len(tracks) // REFINE_CHUNK)):
            xu[chunk], ncc[chunk] = _fitted(stack, templates[row[tracks[chunk]]], xu[chunk], A[chunk], grid, design,
                                            params.refine_iterations)
        good = (np.linalg.norm(xu - positions[tracks, u], axis=1) <= params.max_refine_px * scale) & (ncc >= params.min_ncc)
        out[tracks, u] = np.where(good[:, None], xu, np.nan)

    in_parallel(measure_in, range(n_views))  # each view's sightings are its own column of `out`
    return out


def _fitted(stack, template, x, A, grid, design: "_GaussNewtonDesign", iterations: int):
    """The affine Lucas-Kanade fit of the `template` patches (n, k) in `stack` (grey,
    d/dx, d/dy), started at x (n, 2), A (n, 2, 2): the positions (n, 2) and the final NCC
    (n,). A point stops once its steps are below 1e-3 px."""
    x, A = x.copy(), A.copy()
    active = np.arange(len(x))
    for _ in range(iterations):
        sampled = _sample(stack, _warped(grid, x[active], A[active]))
        shift, dA = design.step(sampled[..., 0], sampled[..., 1], sampled[..., 2], template[active])
        x[active] += shift
        A[active] += dA
        active = active[np.abs(shift).max(axis=1) >= 1e-3]
        if not len(active):
            break
    return x, _ncc(_sample(stack, _warped(grid, x, A))[..., 0], template)


def _local_affine(src, dst, at, k: int) -> np.ndarray:
    """(m, 2, 2) linear part of the affine map src -> dst fitted to the k points of src
    (n, 2) nearest each of `at` (m, 2); the identity where fewer than 3 are near."""
    k = min(k, len(src))
    if k < 3:
        return np.broadcast_to(np.eye(2), (len(at), 2, 2)).copy()
    idx = cKDTree(src).query(at, k)[1]
    P, Q = src[idx], dst[idx]
    P = P - P.mean(axis=1, keepdims=True)
    Q = Q - Q.mean(axis=1, keepdims=True)
    PtP = np.swapaxes(P, 1, 2) @ P + 1e-6 * np.eye(2)
    QtP = np.swapaxes(Q, 1, 2) @ P
    return QtP @ np.linalg.inv(PtP)


def _warped(grid: np.ndarray, x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """(n, k, 2) float32 positions x + A o of the offsets `grid` (k, 2) about points x
    (n, 2), A (n, 2, 2): one matrix product over every point."""
    out = (A.reshape(-1, 2).astype(np.float32) @ grid.T.astype(np.float32)).reshape(len(x), 2, -1)
    out += x.astype(np.float32)[:, :, None]
    return np.ascontiguousarray(out.transpose(0, 2, 1))


def _patches(image: np.ndarray, centres: np.ndarray, grid: np.ndarray, half: int) -> np.ndarray:
    """(n, k) float32 samples of a uint8 `image` (h, w) at the offsets `grid` (k, 2), all
    within `half` pixels, about `centres` (n, 2): only the box they cover is converted to
    float32."""
    h, w = image.shape[:2]
    x0, y0 = np.clip(np.floor(centres.min(axis=0)).astype(int) - half - 2, 0, (w - 1, h - 1))
    x1, y1 = np.clip(np.ceil(centres.max(axis=0)).astype(int) + half + 3, 1, (w, h))
    return _sample(np.float32(image[y0:y1, x0:x1]), centres[:, None] - np.array([x0, y0], float) + grid[None])[..., 0]


def _sample(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` (h, w) or (h, w, c) at (n, k, 2) positions: (n, k, c) float32."""
    maps = np.ascontiguousarray(xy, np.float32)
    rows = [cv2.remap(image, part, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            for part in np.array_split(maps, max(1, -(-len(maps) // 30000)))]
    return np.concatenate(rows).reshape(*xy.shape[:2], -1)


class _GaussNewtonDesign:
    """Gauss-Newton steps of the affine Lucas-Kanade fit of patches (n, k), sampled at
    x + A o for the offsets `grid` (k, 2), to gain x template + bias, pixels weighted by
    `weights` (k,). Each of the Jacobian's eight columns is an image term (∂x, ∂y, the
    template or 1) times an offset term (1, o_x or o_y), so JᵀWJ and JᵀWr are sums over
    the pixels of two image terms' product times a weighted polynomial in the offsets:
    (n, k) x (k, 6) matrix products instead of an (n, k, 8) Jacobian."""

    BASES = (0, 1, 0, 0, 1, 1, 2, 3)    # per column: ∂x, ∂y, ∂x, ∂x, ∂y, ∂y, -template, -1
    OFFSETS = (0, 0, 1, 2, 1, 2, 0, 0)  # per column: 1, 1, o_x, o_y, o_x, o_y, 1, 1
    PAIRS = tuple((a, b) for a in range(4) for b in range(a, 4))
    MOMENTS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

    def __init__(self, grid: np.ndarray, weights: np.ndarray):
        offsets = (np.ones(len(grid)), grid[:, 0], grid[:, 1])
        self.moments = np.stack([weights * offsets[a] * offsets[b] for a, b in self.MOMENTS], axis=1).astype(np.float32)  # (k, 6)
        pair = {p: i for i, p in enumerate(self.PAIRS)}
        moment = {m: i for i, m in enumerate(self.MOMENTS)}
        columns = range(8)
        self.pair_index = np.array([[pair[tuple(sorted((self.BASES[i], self.BASES[j])))] for j in columns]
                                    for i in columns])
        self.moment_index = np.array([[moment[tuple(sorted((self.OFFSETS[i], self.OFFSETS[j])))] for j in columns]
                                      for i in columns])

    def step(self, patch, gx, gy, template):
        """One step from the patches (n, k) and their gradients: ((n, 2) shift of x,
        (n, 2, 2) change of A)."""
        bases = (gx, gy, -template, -np.ones_like(template))
        sums = np.stack([(bases[a] * bases[b]) @ self.moments for a, b in self.PAIRS], axis=1)  # (n, 10, 6)
        JtJ = sums[:, self.pair_index, self.moment_index]
        residual = patch - template
        first = np.stack([(b * residual) @ self.moments[:, :3] for b in bases], axis=1)        # (n, 4, 3)
        Jtr = first[:, self.BASES, self.OFFSETS]
        # a little damping of the four warp terms, so that faint texture cannot bend the warp
        scale = np.trace(JtJ, axis1=1, axis2=2)[:, None, None] / 8
        JtJ = JtJ + 1e-3 * scale * np.diag([0.0, 0, 1, 1, 1, 1, 0, 0]) + 1e-6 * np.eye(8)
        step = -np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        return np.clip(step[:, :2], -1.0, 1.0), np.clip(step[:, 2:6], -0.05, 0.05).reshape(-1, 2, 2)


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    return (a * b).sum(axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-6)


def _odd(size: float) -> int:
    return max(3, int(round(size)) // 2 * 2 + 1)
