"""The calibration pipeline (Section 2 of the paper): sightings of point tracks in
uncalibrated views -> projective reconstruction -> self-calibration (Q*∞, s = 0,
γ = 1) -> metric upgrade -> Euclidean bundle adjustment with one shared K.

Input: `Observations` (view index, track index, xy pixels). Output: `Calibration`
in the reconstruction's metric frame: the reference view's camera at R = I, t = 0,
unit distance from it to the points' centroid (an arbitrary similarity: downstream
stages fix the scale).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import DegenerateInputError, InputError
from ..lens import undistort
from .bundle import BundleParams, bundle_adjust
from .observations import ImageFrame, Observations
from .projective import ProjectiveParams, reconstruct_projective, reprojection_errors, triangulate_robust
from .selfcalib import SelfCalibParams, self_calibrate, upgrade_for_focal


SWEEP_TRACKS = 400  # tracks that score a field of view in the focal sweep (S1 and the strongest S2)


@dataclass(frozen=True)
class CalibrationParams:
    """min_views: fewest views accepted; min_rotation_deg: the largest rotation
    between two views must exceed it (below, self-calibration is ill-posed);
    max_focal_std: largest accepted relative standard deviation of the focal length
    (Gauss-Newton estimate of the bundle adjustment); max_rmse_px: largest accepted
    reprojection RMSE of the inliers; max_focal_move: largest accepted relative change of
    the focal length from the self-calibration to the bundle adjustment (two estimates
    that must agree: measured 0.1-2.8 % on the sample and ICT heads; on 7 views of ±30° at
    512², a bundle adjustment that slid 47 % along the focal-depth valley, with a 1.4 %
    Gauss-Newton deviation, is refused by it). outlier_rounds: times the Euclidean bundle
    adjustment is repeated without the sightings whose error exceeds outlier_sigmas x
    the robust noise level (from the median error), and at least min_outlier_px: a
    few wrong sightings a few pixels off, left in, shift the cameras against the points
    (measured on the sample: the head 0.02 units out of place behind the cameras' arc).
    At 4σ the noisy tail of weak-texture tracks went too: on the sample under the photo
    preset, 2.4 % focal error at 4σ, 0.5 % at 8σ.
    max_tracks: the calibration uses the first tracks, up to this many (number them in
    the order you trust them: `features.Tracks` puts S1 first, then S2 strongest corner
    first); the others are triangulated with its cameras afterwards. The bundle
    adjustments' cost grows with the tracks, their accuracy slowly: measured on ict:2,
    focal error +0.51 % with 1,500 of its 5,100 tracks, +0.12 % with all of them, in 2.5x
    the time. refine_all: then one more bundle adjustment over every track, started from
    that solution: the tilt of the cameras against their arc is a weak direction that the
    first tracks alone leave loose as the views grow (the sample at 17 views: 0.46° off
    with 1,500 of 6,100 tracks, 0.13° after the adjustment over all).
    Where the focal length comes from: `focal_px` (pixels), or `fov_deg` (the horizontal
    field of view), known — from the user or a photo's EXIF, named by `focal_source` —
    and held; else the self-calibration; and
    when that finds no camera or the bundle adjustment refuses its focal length, with
    `focal_sweep`, the horizontal field of view over `sweep_fov_deg` (5° steps, then 1°
    about the best) scored by the reprojection RMSE of a bundle adjustment holding it.
    The sweep is off by default: where the views leave the focal length loose, the RMSE
    is nearly flat along it too (measured on photo-like captures of the sample: 42-45 %
    off at 0.4 px RMSE), so a known focal length is the better remedy. With `sweep_start`
    (on by default) the sweep runs too, as a start only: its best field of view starts a
    bundle adjustment with the focal length free, kept when that pins the focal length
    down (max_focal_std, max_focal_move from the swept one), else the self-calibration's
    refusal stands; where the projective reconstruction of small images is too loose for
    the absolute dual quadric (the sample at 640x480 and 512x512: no camera), this finds
    the focal length to 0.11 % (640x480).
    suspect_ratio: tracks named `suspect` (that may move with the face's expression) that
    the calibration first leaves out rejoin its last bundle adjustment when their median
    reprojection error is within this factor of the others' (a rigid head).
    rejoin_min_views: with at least this many views, the suspect tracks left out so far
    compete with the others for the trimmed fit below (each kept or not by its own error):
    the rigid part of the lower face (nostrils, cheeks, chin) then holds the cameras' tilt
    against the head, which the upper face alone leaves loose (at 33 views the cameras
    came out tilted by 0.2-0.25° against the head, a bias more views did not average
    away). Measured through `reconstruct` on talking heads under the photo preset (±40°,
    1024², seed 0), face RMS aligned by the cameras (focal error), left out -> competing:
    33 views ict:1 0.0071 (1.06 %) -> 0.0058 (0.21 %), ict:2 0.0101 (0.18 %) -> 0.0089
    (0.10 %), ict:3 0.0097 (0.18 %) -> 0.0055 (0.16 %); 17 views ict:2 0.0114 (0.03 %) ->
    0.0107 (0.79 %), ict:3 0.0129 (0.10 %) -> 0.0063 (0.05 %). At 9 views a track spans
    three or four views, too few for its error to show that it moved: the cameras' points
    against the truth worsened on ict:2 (seeds 0 and 1), so there they stay out. The cost:
    the trimmed fit over about twice the tracks (ict:3 at 33 views: that fit 7.8 -> 14.0 s,
    the calibration 16.9 -> 22.0 s).
    trim_fraction: the cameras are last fitted to this fraction of the (not held out)
    tracks that fit them best, the set renewed with each fit until fewer than 1 % of it
    changes or `trim_rounds` fits (least trimmed squares over whole tracks, by C-steps;
    1 keeps every track). Tracks that follow shading rather than skin, or a face that
    moves, sit off one rigid point by a few tenths of a pixel, systematically with the
    turn, and pull the focal length along its valley: on the sample under a light fixed in
    the room with clutter, noise and JPEG, focal error 1.28 / 2.16 % at 9 / 33 views with
    every track, 0.64 / 0.50 % with the best half; on its plain render 0.27 -> 0.07 %.
    The trimmed fit is kept only where the tracks it left out show (`_contaminated`):
    it pins the focal length down better than every track did (a smaller Gauss-Newton
    deviation: they added scatter, not information), or its focal length lies more than
    `trim_shift_sigmas` deviations of every track's from it (they pulled it); with pure
    noise neither happens and every track stays. Not when the focal length is held.
    radial_terms: 1 (k1) or 2 (k1, k2) estimates a radial lens distortion (0: a pinhole
    camera): the pinhole calibration first, then one bundle adjustment over its inliers
    with the distortion free, then the whole calibration again on the sightings taken
    back through that distortion (`_with_radial_distortion`; kept where k1 is at least
    `min_lens_sigmas` of its deviation and the face did not move).
    fallback_focal_px: where the views refuse the self-calibration, the focal length that
    starts the bundle adjustment instead, before any sweep (the photographs' EXIF, named
    `fallback_source`): held, then freed and kept free where the views pin it down better
    than `fallback_std` (relative; the EXIF's own uncertainty: a 35 mm equivalent in whole
    millimetres is 1-2 % at 26-50 mm) and within `max_focal_move` of it (the source then
    reads "EXIF, adjusted"); the refusal is kept in the report (`refusal`). Not used when
    the focal length is given."""
    projective: ProjectiveParams = ProjectiveParams()
    selfcalib: SelfCalibParams = SelfCalibParams()
    bundle: BundleParams = BundleParams()
    min_views: int = 3
    min_rotation_deg: float = 5.0
    max_focal_std: float = 0.05
    max_rmse_px: float = 3.0
    max_focal_move: float = 0.15
    outlier_rounds: int = 2
    max_tracks: int = 1500
    refine_all: bool = True
    focal_px: float | None = None
    fov_deg: float | None = None
    focal_source: str = "user"
    focal_sweep: bool = False
    sweep_start: bool = True
    sweep_fov_deg: tuple[float, float] = (20.0, 75.0)
    outlier_sigmas: float = 8.0
    min_outlier_px: float = 0.5
    suspect_ratio: float = 1.5
    trim_fraction: float = 0.5
    trim_rounds: int = 8
    trim_shift_sigmas: float = 3.0
    rejoin_min_views: int = 13
    radial_terms: int = 0
    fallback_focal_px: float | None = None
    fallback_source: str = "EXIF"
    fallback_std: float = 0.01
    min_lens_sigmas: float = 2.0

    @property
    def focal_given(self) -> bool:
        """Whether the focal length is known (`focal_px` or `fov_deg`): then held."""
        return self.focal_px is not None or self.fov_deg is not None


@dataclass(frozen=True)
class CalibrationReport:
    """What each stage did: counts, residuals (pixels unless said), timings (seconds).
    linear_singular_values: (10,) of the linear Q*∞ system, relative to the largest;
    intrinsic_std_px: (3,) std of f, x0, y0 (NaN where held)."""
    n_views: int
    n_tracks: int
    n_points: int
    n_observations: int
    n_inliers: int
    reference_pair: tuple[int, int]
    projective_rmse_px: float
    selfcalib_residual: float
    linear_singular_values: np.ndarray
    focal_selfcalib_px: float
    intrinsic_std_px: np.ndarray
    max_rotation_deg: float
    focal_source: str = "self-calibration"
    n_held_out: int = 0
    n_trimmed: int = 0
    timings: dict = field(default_factory=dict)
    distortion_std: tuple[float, float] | None = None
    refusal: str | None = None
    lens_refusal: str | None = None


@dataclass(frozen=True)
class Calibration:
    """K (3,3) pixels, shared; R (n,3,3), t (n,3): x_cam = R X + t (OpenCV axes);
    points (m,3) per track (NaN: not reconstructed); point_errors (m,) RMS reprojection
    error of each point (pixels, NaN if none); inliers (k,) bool per input sighting;
    rmse: reprojection RMSE over the inliers (pixels)."""
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    point_errors: np.ndarray
    inliers: np.ndarray
    rmse: float
    report: CalibrationReport
    distortion: tuple[float, float] | None = None

    def undistort(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) pixels of the photographs -> where this calibration's pinhole K sees
        them (the identity without a distortion)."""
        return np.asarray(xy, float) if self.distortion is None else undistort(xy, self.K, self.distortion)


def calibrate(observations: Observations, image_size: tuple[int, int], *,
              params: CalibrationParams = CalibrationParams(), suspect: np.ndarray | None = None) -> Calibration:
    """Self-calibrate cameras with one shared K and reconstruct the tracks' 3D points.

    observations: pixel sightings (see `Observations.from_arrays`); image_size (w, h)
    pixels; suspect: (n_tracks,) bool, tracks that may not be rigid with the rest (the
    mouth and jaw of a talking subject): kept out of the bundle adjustments, and
    triangulated with the cameras found, unless their errors then match the others'
    (`suspect_ratio`); when the others alone cannot be calibrated, every track is used.
    Measured on ict:1 under the photo preset: below the midpoint from
    the eyes to the mouth, 54 % of the tracks are over 3 px from the true cameras' rays,
    above it none. Raises `DegenerateInputError` for too few views or points, collinear or
    coplanar points, or too little rotation; `InputError` for malformed input."""
    _check_counts(observations, params)
    suspect = np.zeros(observations.n_tracks, bool) if suspect is None else np.asarray(suspect, bool)
    if suspect.shape != (observations.n_tracks,):
        raise InputError("suspect", f"expected ({observations.n_tracks},) bools, one per track, got {suspect.shape}")
    if params.radial_terms not in (0, 1, 2):
        raise InputError("radial_terms", f"0, 1 (k1) or 2 (k1, k2), got {params.radial_terms}")
    if params.radial_terms and params.bundle.free_principal_point:
        raise InputError("radial_terms", "the distortion is estimated about the image centre: not with a free "
                                         "principal point")
    try:
        if params.radial_terms:
            return _with_radial_distortion(observations, image_size, params, suspect)
        return _pinhole(observations, image_size, params, suspect)
    except np.linalg.LinAlgError as error:
        raise DegenerateInputError("observations", f"a singular system in the calibration ({error}): the "
                                   "views do not determine the cameras (too few points shared between "
                                   "views, too little rotation, or views that are not one turning head)"
                                   ) from None


def _pinhole(observations: Observations, image_size, params: CalibrationParams, suspect: np.ndarray) -> Calibration:
    """The calibration of a pinhole camera; with every track when the trusted ones alone fail."""
    try:
        return _calibrate(observations, image_size, params, suspect)
    except DegenerateInputError:
        if not suspect.any():
            raise
        return _calibrate(observations, image_size, params, np.zeros_like(suspect))  # all tracks, as a start


def _with_radial_distortion(observations: Observations, image_size, params: CalibrationParams,
                            suspect: np.ndarray) -> Calibration:
    """A pinhole calibration, then a bundle adjustment from it over its inliers with the
    distortion free, then the pinhole calibration again on the
    sightings undistorted by what that found. Its K differs a little from the one the
    distortion was found with; the centre held, the distortion is the same with
    k1 (f/f')², k2 (f/f')⁴ for the new focal length f'. The pinhole stays, the reason in
    the report (`lens_refusal`), where the face moved between the views (lips and jaw
    held out: the rest still moves a little, and a lens takes up that motion: the photo
    preset's ict:2 gave k1 = +0.36 and a focal length 14 % off), or where the views do
    not determine k1 (|k1| under `min_lens_sigmas` deviations: on a pinhole capture at
    640x480, k1 -0.037 ± 0.033 cost 0.8 % of focal error)."""
    pinhole = replace(params, radial_terms=0)
    first = _pinhole(observations, image_size, pinhole, suspect)
    if first.report.n_held_out:
        return _without_lens(first, f"{first.report.n_held_out} tracks of the lips and jaw moved with the face: "
                                    "a lens's distortion cannot be told from that motion")
    frame = ImageFrame.of(image_size)
    normalised = observations.with_xy(frame.normalise(observations.xy)).select(first.inliers)  # no track held out
    lens = bundle_adjust(np.linalg.inv(frame.matrix) @ first.K, first.R, first.t, first.points, normalised,
                         first.report.reference_pair[0], frame.scale,
                         replace(params.bundle, radial_terms=params.radial_terms, hold_focal=params.focal_given))
    k1, k1_std = lens.distortion[0], lens.distortion_std[0]
    if not abs(k1) >= params.min_lens_sigmas * k1_std:
        return _without_lens(first, f"the views do not determine the lens's distortion (k1 {k1:+.4f} ± {k1_std:.4f})")
    K = frame.matrix @ lens.K
    second = _pinhole(observations.with_xy(undistort(observations.xy, K, lens.distortion)), image_size, pinhole,
                      suspect)
    scale = (K[0, 0] / second.K[0, 0]) ** np.array([2, 4])
    std = tuple(float(v) for v in np.nan_to_num(lens.distortion_std, nan=0.0) * scale)
    return replace(second, distortion=tuple(float(v) for v in lens.distortion * scale),
                   report=replace(second.report, distortion_std=std))


def _without_lens(calibration: Calibration, reason: str) -> Calibration:
    return replace(calibration, report=replace(calibration.report, lens_refusal=reason))


def _calibrate(observations: Observations, image_size, params: CalibrationParams, suspect: np.ndarray) -> Calibration:
    timings, clock = {}, time.perf_counter()
    frame = ImageFrame.of(image_size)
    every = observations.with_xy(frame.normalise(observations.xy))
    trusted = ~suspect
    if _first_tracks(every.select(trusted[every.track]), params.max_tracks).sum() < 4 * params.projective.min_common:
        trusted[:] = True  # too few trusted tracks to calibrate on: take every track
    core = _first_tracks(every.select(trusted[every.track]), params.max_tracks)
    core = np.pad(core, (0, every.n_tracks - len(core)))
    on_core = core[every.track]
    obs = Observations(every.view[on_core], (np.cumsum(core) - 1)[every.track[on_core]], every.xy[on_core])
    projective = reconstruct_projective(obs, frame.scale, params.projective)
    timings["projective"], clock = time.perf_counter() - clock, time.perf_counter()
    reference = projective.reference_pair[0]
    inliers = projective.inliers.copy()
    seen = obs.select(projective.inliers)
    known = params.focal_px or (None if params.fov_deg is None else
                                image_size[0] / 2 / np.tan(np.radians(params.fov_deg) / 2))
    if known is not None:
        metric, source = upgrade_for_focal(projective.P, projective.X, seen, reference,
                                           known / frame.scale, params.selfcalib), params.focal_source
    else:
        try:
            metric, source = self_calibrate(projective.P, projective.X, seen, reference, params.selfcalib), "self-calibration"
        except DegenerateInputError as error:
            if not (params.focal_sweep or params.sweep_start or params.fallback_focal_px):
                raise
            metric, source, refusal = None, "sweep", error
    timings["selfcalib"], clock = time.perf_counter() - clock, time.perf_counter()
    if metric is not None:
        _check_rotation(metric.R, params)
        try:
            result = _adjust_with_outlier_rounds(metric, obs, inliers, reference, frame, params, source != "self-calibration")
            _check_result(result, frame, params, metric.K[0, 0] * frame.scale, source != "self-calibration")
        except DegenerateInputError as error:
            if source != "self-calibration" or not (params.focal_sweep or params.sweep_start or params.fallback_focal_px):
                raise
            metric, source, inliers, refusal = None, "sweep", projective.inliers.copy(), error
    released, refused = False, None
    if metric is None and params.fallback_focal_px:  # the photographs' EXIF, before any sweep
        metric = upgrade_for_focal(projective.P, projective.X, seen, reference, params.fallback_focal_px / frame.scale,
                                   params.selfcalib)
        _check_rotation(metric.R, params)
        result = _adjust_with_outlier_rounds(metric, obs, inliers, reference, frame, params, True)
        _check_result(result, frame, params, params.fallback_focal_px, True)
        result, released = _release_focal(result, obs, inliers, reference, frame,
                                          replace(params, max_focal_std=min(params.max_focal_std, params.fallback_std)))
        source, refused = params.fallback_source + (", adjusted" if released else ""), str(refusal)
    elif metric is None:
        metric, result = _focal_sweep(projective, obs, inliers, reference, frame, params)
        _check_rotation(metric.R, params)
        result, released = _release_focal(result, obs, inliers, reference, frame, params)
        if not (released or params.focal_sweep):
            raise refusal
    held = source != "self-calibration" and not released
    timings["bundle"], clock = time.perf_counter() - clock, time.perf_counter()
    threshold = _outlier_threshold(result.errors, params) / frame.scale
    points, all_inliers, errors = _all_points(result, every, core, on_core, inliers, threshold)
    timings["triangulation"], clock = time.perf_counter() - clock, time.perf_counter()
    if not trusted.all() and _rigid(errors, trusted[every.track], params.suspect_ratio):
        trusted[:] = True
    if params.refine_all and not core.all():
        result, points, all_inliers, errors = _refit(result, every, trusted, points, all_inliers, reference, frame,
                                                     replace(params.bundle, hold_focal=held), threshold)
        _check_result(result, frame, params, metric.K[0, 0] * frame.scale, held)
        timings["bundle_all"], clock = time.perf_counter() - clock, time.perf_counter()
    kept = trusted
    if params.trim_fraction < 1 and not held:
        candidates = trusted if observations.n_views < params.rejoin_min_views else np.ones_like(trusted)
        trimmed = _trimmed_adjustment(result, every, candidates, points, all_inliers, errors, reference, frame,
                                      params, threshold)
        if _contaminated(result, trimmed[0], frame, params.trim_shift_sigmas):
            result, points, all_inliers, errors, kept = trimmed
            _check_result(result, frame, params, metric.K[0, 0] * frame.scale, held)
        timings["bundle_trimmed"] = time.perf_counter() - clock
    report = CalibrationReport(
        observations.n_views, observations.n_tracks, int(np.isfinite(points[:, 0]).sum()),
        len(every.view), int(all_inliers.sum()), projective.reference_pair, projective.rmse * frame.scale,
        metric.residual, metric.singular_values / metric.singular_values[0],
        metric.K[0, 0] * frame.scale, result.intrinsic_std_px, max_relative_rotation_deg(metric.R), source,
        int((~trusted & ~kept).sum()), int((trusted & ~kept).sum()), timings, refusal=refused)
    return Calibration(frame.matrix @ result.K, result.R, result.t, points,
                       track_rms_errors(every.track[all_inliers], errors[all_inliers] * frame.scale, len(points)),
                       all_inliers, result.rmse, report)


def _trimmed_adjustment(result, every: Observations, candidates, points, inliers, errors, reference: int,
                        frame: ImageFrame, params: CalibrationParams, threshold: float):
    """Refit the cameras to the `trim_fraction` of the `candidates` ((n_tracks,) bool)
    whose RMS error is least, and again with the best of the new fit's, until fewer than
    1 % of the set changes: C-steps of least trimmed squares (Rousseeuw and Van Driessen
    2006, "Computing LTS regression for large data sets", each lowers the trimmed cost).
    Every track keeps its point, triangulated with the final cameras. Returns (result,
    points, inliers, errors (normalised), the tracks of the last fit); the result's RMSE
    is over every inlier sighting, not the fitted ones alone."""
    kept = candidates
    for _ in range(params.trim_rounds):
        rms = track_rms_errors(every.track[inliers], errors[inliers], len(points))
        best = candidates & (rms <= np.nanquantile(rms[candidates], params.trim_fraction))
        if np.count_nonzero(best != kept) < 0.01 * np.count_nonzero(best):
            break
        kept = best
        result, points, inliers, errors = _refit(result, every, kept, points, inliers, reference, frame,
                                                 params.bundle, threshold)
    rmse = float(np.sqrt(np.mean(errors[inliers] ** 2))) * frame.scale
    return replace(result, rmse=rmse), points, inliers, errors, kept


def _contaminated(full, trimmed, frame: ImageFrame, shift_sigmas: float) -> bool:
    """Whether the best tracks' fit `trimmed` shows that the others were not one rigid
    head with them, against the `full` fit over every track: a smaller focal deviation, or
    a focal length more than `shift_sigmas` of the full fit's deviation away."""
    std, trimmed_std = full.intrinsic_std_px[0], trimmed.intrinsic_std_px[0]
    shift = abs(trimmed.K[0, 0] - full.K[0, 0]) * frame.scale
    return bool(trimmed_std < std or shift > shift_sigmas * std)


def max_relative_rotation_deg(R: np.ndarray) -> float:
    """Largest rotation angle (degrees) between two of the (n,3,3) rotations R."""
    cos = (np.einsum("aij,bij->ab", R, R) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())


def _check_rotation(R: np.ndarray, params: CalibrationParams) -> None:
    max_rotation = max_relative_rotation_deg(R)
    if max_rotation < params.min_rotation_deg:
        raise DegenerateInputError("observations", f"the views span only {max_rotation:.1f}° of "
                                   f"rotation (< {params.min_rotation_deg}°): too little to "
                                   "self-calibrate")


def _adjust_with_outlier_rounds(metric, obs: Observations, inliers: np.ndarray, reference: int,
                                frame: ImageFrame, params: CalibrationParams, hold_focal: bool):
    """The Euclidean bundle adjustment from a metric start, repeated without the outlying
    sightings (marked in `inliers`, in place)."""
    bundle = replace(params.bundle, hold_focal=hold_focal)
    result = bundle_adjust(metric.K, metric.R, metric.t, metric.points, obs.select(inliers),
                           reference, frame.scale, bundle)
    for _ in range(params.outlier_rounds):
        points = _drop_outliers(result, obs, inliers, _outlier_threshold(result.errors, params))
        if points is None:
            break
        result = bundle_adjust(result.K, result.R, result.t, points, obs.select(inliers),
                               reference, frame.scale, bundle)
    return result


def _focal_sweep(projective, obs: Observations, inliers: np.ndarray, reference: int,
                 frame: ImageFrame, params: CalibrationParams):
    """The focal length whose held bundle adjustment fits best, over the horizontal fields
    of view `sweep_fov_deg`: every 5°, then every 1° about the best, each scored on the
    first `SWEEP_TRACKS` tracks; the best then adjusted with all the first tracks and the
    outlier rounds. Returns the metric start and that result (`inliers` updated in place)."""
    width = (2 * frame.centre[0] + 1) / frame.scale  # the image's width, normalised
    seen = obs.select(projective.inliers)
    scored = obs.select(projective.inliers & (obs.track < SWEEP_TRACKS))
    quick = replace(params.bundle, hold_focal=True, max_evaluations=10)

    def start(fov: float):
        return upgrade_for_focal(projective.P, projective.X, seen, reference,
                                 width / 2 / np.tan(np.radians(fov) / 2), params.selfcalib)

    def score(fov: float) -> float:
        try:
            metric = start(fov)
        except DegenerateInputError:
            return np.inf
        return bundle_adjust(metric.K, metric.R, metric.t, metric.points, scored, reference, frame.scale, quick).rmse

    lo, hi = params.sweep_fov_deg
    scores = {fov: score(fov) for fov in np.arange(lo, hi + 1e-9, 5.0)}
    best = min(scores, key=scores.get)
    if not np.isfinite(scores[best]):
        raise DegenerateInputError("observations", f"no field of view between {lo:g}° and {hi:g}° gives a "
                                   "camera with the points in front of it: the views cannot be calibrated")
    scores.update({fov: score(fov) for fov in np.arange(best - 4.0, best + 4.5, 1.0) if lo <= fov <= hi})
    metric = start(min(scores, key=scores.get))
    return metric, _adjust_with_outlier_rounds(metric, obs, inliers, reference, frame, params, True)


def _release_focal(result, obs: Observations, inliers: np.ndarray, reference: int, frame: ImageFrame,
                   params: CalibrationParams):
    """The swept solution adjusted once more with the focal length free: where the views
    pin it down, this lands on it (the sweep's 1° steps leave a few per cent). Kept, with
    True, when it passes `_check_result` against the swept focal length (known to
    max_focal_std, moved less than max_focal_move); else the swept solution and False."""
    free = bundle_adjust(result.K, result.R, result.t, result.points, obs.select(inliers), reference,
                         frame.scale, replace(params.bundle, hold_focal=False))
    try:
        _check_result(free, frame, params, result.K[0, 0] * frame.scale)
    except DegenerateInputError:
        return result, False
    return free, True


def _check_counts(obs: Observations, params: CalibrationParams) -> None:
    if not isinstance(obs, Observations):
        raise InputError("observations", "expected an Observations (Observations.from_arrays)")
    n_views = len(np.unique(obs.view))
    if n_views < params.min_views:
        raise DegenerateInputError("observations", f"{n_views} view(s) seen; self-calibration "
                                   f"needs at least {params.min_views}")
    if np.sum(obs.counts() >= 2) < params.projective.min_common:
        raise DegenerateInputError("observations", f"fewer than {params.projective.min_common} "
                                   "points are seen in two views or more")


def _check_result(result, frame: ImageFrame, params: CalibrationParams, selfcalib_focal: float,
                  focal_held: bool = False) -> None:
    """Refuse a bundle adjustment that diverged, left the focal length undetermined, or
    moved it far from the self-calibration's (the last two unless the focal was held)."""
    focal = result.K[0, 0] * frame.scale
    if not (focal > 0 and result.rmse <= params.max_rmse_px):
        raise DegenerateInputError("observations", f"the bundle adjustment did not converge "
                                   f"(focal {focal:.0f} px, RMSE {result.rmse:.1f} px): too "
                                   "little rotation or too much noise")
    if focal_held:
        return
    focal_std = result.intrinsic_std_px[0] / focal
    if not focal_std <= params.max_focal_std:
        raise DegenerateInputError("observations", f"the focal length is undetermined (±"
                                   f"{100 * focal_std:.0f}% at 1σ > {100 * params.max_focal_std:.0f}%):"
                                   " too little rotation or too few points")
    move = focal / selfcalib_focal - 1
    if not abs(move) <= params.max_focal_move:
        raise DegenerateInputError("observations", f"the bundle adjustment moved the focal length from "
                                   f"{selfcalib_focal:.0f} px (self-calibration) to {focal:.0f} px "
                                   f"({100 * move:+.0f}%): the views do not pin it down (too little "
                                   "rotation or too small images)")


def _rigid(errors: np.ndarray, trusted: np.ndarray, ratio: float) -> bool:
    """Whether the sightings' errors (k,) (NaN: no point) of the untrusted tracks (trusted
    (k,) False) have a median within `ratio` of the trusted ones'."""
    seen = np.isfinite(errors)
    if not (seen & ~trusted).any():
        return True
    return bool(np.median(errors[seen & ~trusted]) <= ratio * np.median(errors[seen & trusted]))


def _first_tracks(obs: Observations, limit: int) -> np.ndarray:
    """(n_tracks,) bool: the first `limit` tracks seen in two views or more."""
    seen = obs.counts() >= 2
    return seen & (np.cumsum(seen) <= limit)


def _outlier_threshold(errors_px: np.ndarray, params: CalibrationParams) -> float:
    """Pixels: outlier_sigmas x the noise level σ estimated from the median error (the
    median of a 2-D Gaussian's norm is σ √(2 ln 2)), and at least min_outlier_px."""
    sigma = np.median(errors_px) / np.sqrt(2 * np.log(2))
    return max(params.outlier_sigmas * sigma, params.min_outlier_px)


def _drop_outliers(result, obs: Observations, inliers: np.ndarray, threshold_px: float):
    """Mark the sightings of `result` whose error exceeds `threshold_px` as outliers in `inliers` (in place); return the points to restart from (NaN for a
    track left with fewer than two sightings), or None when none was dropped."""
    used = np.flatnonzero(inliers)
    used = used[np.isfinite(result.points[obs.track[used], 0])]
    bad = used[result.errors > threshold_px]
    if len(bad) == 0:
        return None
    inliers[bad] = False
    points = result.points.copy()
    points[np.bincount(obs.track[inliers], minlength=len(points)) < 2] = np.nan
    return points


def _refit(result, every: Observations, subset, points, inliers, reference: int, frame: ImageFrame,
           bundle: BundleParams, threshold: float):
    """The cameras adjusted again over the tracks of `subset` ((n_tracks,) bool), from
    their `points` and `inliers` sightings, then every track's point with them
    (`_all_points`): (result, points, inliers, errors)."""
    result = bundle_adjust(result.K, result.R, result.t, np.where(subset[:, None], points, np.nan),
                           every.select(inliers), reference, frame.scale, bundle)
    result = replace(result, points=result.points[subset])
    on_subset = subset[every.track]
    return (result, *_all_points(result, every, subset, on_subset, inliers[on_subset], threshold))


def _all_points(result, every: Observations, core, on_core, core_inliers, threshold: float):
    """Every track's point: the bundle adjustment's for the core tracks, a robust linear
    triangulation with its cameras for the rest (sightings beyond `threshold`, normalised,
    dropped; points behind a camera left out). Returns points (n_tracks, 3) (NaN where
    none), inliers (k,) and reprojection errors (k,) normalised, per sighting of `every`."""
    P = result.K @ np.concatenate([result.R, result.t[:, :, None]], axis=2)
    rest = every.select(~on_core)
    points = np.full((every.n_tracks, 3), np.nan)
    rest_inliers = np.zeros(len(rest.view), bool)
    if len(rest.view):
        X, rest_inliers = triangulate_robust(P, rest, threshold)
        points[:len(X)] = X[:, :3] / X[:, 3:]
        depth = np.einsum("kj,kj->k", P[rest.view, 2, :3], points[rest.track]) + P[rest.view, 2, 3]
        points[np.unique(rest.track[rest_inliers & ~(depth > 0)])] = np.nan
    points[core] = result.points
    inliers = np.zeros(len(every.view), bool)
    inliers[np.flatnonzero(on_core)] = core_inliers
    inliers[np.flatnonzero(~on_core)] = rest_inliers
    inliers &= np.isfinite(points[every.track, 0])
    homogeneous = np.hstack([points, np.ones((len(points), 1))])
    return points, inliers, reprojection_errors(P, homogeneous, every)


def track_rms_errors(track: np.ndarray, errors_px: np.ndarray, n_tracks: int) -> np.ndarray:
    """(n_tracks,) RMS reprojection error per track (pixels) over its sightings `track`
    (k,) with errors (k,), NaN where none."""
    sums = np.bincount(track, weights=errors_px**2, minlength=n_tracks)
    counts = np.bincount(track, minlength=n_tracks)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(sums / counts)
