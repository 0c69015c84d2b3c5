"""The labelled points (S1) from the calibrated cameras, robust to the clicks' own noise.

The calibration's outlier rounds judge every sighting against one threshold set by the
median error, which the thousands of S2 corners (a tenth of a pixel) fix: clicks a few
pixels off, or a single misclick, then lose their sightings there and a label is lost
(measured: 3 px clicks on the sample left none of the nine). Clicks are far fewer and
far noisier than corners, so they get their own threshold: `outlier_sigmas` x their own
noise level σ (from the median reprojection error of the labels triangulated with the
calibrated cameras), never below the calibration's. Each label is then triangulated from
its inlying clicks, its worst sighting dropped while above the threshold, and kept while
it is seen in two views or more and lies in front of them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .observations import ImageFrame, Observations
from .calibrate import track_rms_errors
from .projective import reprojection_errors, triangulate, triangulate_robust


@dataclass(frozen=True)
class LabelledParams:
    """outlier_sigmas: a sighting farther than this many σ (the labels' own noise level,
    from their median reprojection error) from its label's point is dropped; min_px:
    the threshold never goes below it (pixels); rounds: worst-sighting drops per label."""
    outlier_sigmas: float = 4.0
    min_px: float = 0.5
    rounds: int = 6

    def __post_init__(self):
        if not (self.outlier_sigmas > 0 and self.min_px > 0 and self.rounds >= 1):
            raise InputError("LabelledParams", "need outlier_sigmas > 0, min_px > 0 and rounds >= 1")


@dataclass(frozen=True)
class LabelledPoints:
    """points (n_labels, 3) in the calibration's frame (NaN: not reconstructed); errors
    (n_labels,) RMS reprojection error of each over its inliers (pixels, NaN if none);
    inliers (k,) bool per input sighting; threshold_px: the threshold used; sigma_px: the
    clicks' noise level it came from."""
    points: np.ndarray
    errors: np.ndarray
    inliers: np.ndarray
    threshold_px: float
    sigma_px: float


def triangulate_labelled(K: np.ndarray, R: np.ndarray, t: np.ndarray, observations: Observations,
                         n_labels: int, image_size: tuple[int, int],
                         params: LabelledParams = LabelledParams()) -> LabelledPoints:
    """Points of tracks 0 .. n_labels - 1 of `observations` (pixels) seen by the cameras
    K (3, 3), R (n, 3, 3), t (n, 3) (x_cam = R X + t), as the module says."""
    frame = ImageFrame.of(image_size)
    P = np.linalg.inv(frame.matrix) @ K @ np.concatenate([R, t[:, :, None]], axis=2)
    mine = observations.track < n_labels
    seen = Observations(observations.view[mine], observations.track[mine], frame.normalise(observations.xy[mine]))
    inliers = np.zeros(len(observations.view), bool)
    if not len(seen.view):
        nothing = np.full(n_labels, np.nan)
        return LabelledPoints(np.full((n_labels, 3), np.nan), nothing, inliers, params.min_px, np.nan)
    first = reprojection_errors(P, triangulate(P, seen, n_labels), seen) * frame.scale
    sigma = float(np.median(first[np.isfinite(first)])) / np.sqrt(2 * np.log(2)) if np.isfinite(first).any() else 0.0
    threshold = max(params.outlier_sigmas * sigma, params.min_px)
    X, kept = triangulate_robust(P, seen, threshold / frame.scale, params.rounds)
    errors = reprojection_errors(P, X, seen) * frame.scale
    kept &= errors <= threshold
    depth = np.einsum("kj,kj->k", P[seen.view, 2], X[seen.track])
    kept &= depth * np.sign(X[seen.track, 3]) > 0
    X = triangulate(P, seen.select(kept), n_labels)
    points = X[:, :3] / X[:, 3:]
    points[np.bincount(seen.track[kept], minlength=n_labels) < 2] = np.nan
    kept &= np.isfinite(points[seen.track, 0])
    errors = reprojection_errors(P, X, seen) * frame.scale
    inliers[np.flatnonzero(mine)] = kept
    return LabelledPoints(points, track_rms_errors(seen.track[kept], errors[kept], n_labels), inliers, threshold, sigma)
