"""The calibration stage as `reconstruct` and `o3dface calibrate` share it: the tracks'
calibration with the lips and jaw held out, the photographs' EXIF focal length as a
fallback, what the console says of it, and the Cameras of cameras.json it gives. Free of
Open3D, so that `o3dface calibrate` starts without loading it.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable, Collection

import numpy as np

from ..features.points import Tracks
from ..features.tracking import BASE_SIZE_PX
from ..errors import DegenerateInputError, UnplacedViewError
from ..io import Cameras, Features, View, exif_focal_px
from .calibrate import Calibration, CalibrationParams, calibrate
from .projective import homography_parallax


def with_exif_focal(calibration: CalibrationParams, photo_files) -> CalibrationParams:
    """`calibration` with the photographs' EXIF focal length (`io.exif_focal_px`) as its
    fallback, where they carry one; not read when the focal length is given or a
    fallback is already set."""
    if calibration.focal_given or calibration.fallback_focal_px is not None:
        return calibration
    return replace(calibration, fallback_focal_px=exif_focal_px(photo_files))


def describe_exif(calibration: CalibrationParams) -> str:
    """The console's line for a fallback focal length (`with_exif_focal`)."""
    return (f"the photographs' {calibration.fallback_source} gives a focal length of "
            f"{calibration.fallback_focal_px:.1f} px: the start if the views refuse to self-calibrate")


def describe_distortion(c: Calibration) -> str:
    """The lens for the console: ', radial distortion k1 ... (±std)', or '' for a pinhole."""
    if c.distortion is None:
        return ""
    (k1, k2), (s1, s2) = c.distortion, c.report.distortion_std
    return f", radial distortion k1 {k1:+.4f} (±{s1:.4f})" + (f", k2 {k2:+.4f} (±{s2:.4f})" if k2 or s2 else "")


def calibrate_tracks(tracks: Tracks, size: tuple[int, int], params: CalibrationParams,
                     detected: Collection[str] = ()) -> Calibration:
    """The calibration of `tracks` (`features.build_tracks`) in images of `size` (w, h),
    the lips and jaw (`Tracks.expression_tracks`) held out unless they turn out rigid:
    the one place `reconstruct` and `o3dface calibrate` both calibrate through. The
    tracks of `detected` labels calibrate nothing (their points are triangulated from the
    cameras afterwards, as every label's is): the face detector's points lie 5-25 px from
    view to view where S2's lie within a pixel, and on a face it fits badly in some views
    (ict:105 at 30-40° of turn, unlit: nose, mouth and chin 90-160 px off) its nine tracks
    among 5,700 left no real camera to self-calibrate (0.15 % focal error without them)."""
    observations = tracks.observations()
    held = tracks.label_tracks(detected)[observations.track]
    calibration = calibrate(observations.select(~held), size, params=params, suspect=tracks.expression_tracks())
    inliers = np.zeros(len(held), bool)
    inliers[~held] = calibration.inliers
    return replace(calibration, inliers=inliers)


MIN_VIEW_INLIERS = 8  # sightings a view's camera needs among the calibration's inliers (as two views' shared tracks)


def unfitted_views(calibration: Calibration, tracks: Tracks, minimum: int = MIN_VIEW_INLIERS) -> dict[str, str]:
    """{view: why} for the views with fewer than `minimum` sightings among the
    calibration's inliers: their cameras are not determined by the points (ict:2 turned
    60°, its landmarks found 42 px off: 162 sightings in the last view, 1 kept, and that
    camera came out turned 178° from its neighbour's, with the RMSE at 0.11 px)."""
    total = np.bincount(tracks.view, minlength=len(tracks.views))  # the sightings as `observations()` holds them
    kept = np.bincount(tracks.view[calibration.inliers], minlength=len(tracks.views))
    return {view: f"{kept[i]} of its {total[i]} sightings fit the calibration (fewer than {minimum})"
            for i, view in enumerate(tracks.views) if kept[i] < minimum}


def without_views(photos: dict, clicks: Features, unfitted: dict[str, str]) -> tuple[dict, Features]:
    """The photographs and clicks without the views whose cameras the calibration did
    not determine (`unfitted_views`), to calibrate again; refused where fewer than three
    views would be left."""
    kept = {name: image for name, image in photos.items() if name not in unfitted}
    if len(kept) < 3:
        raise DegenerateInputError(", ".join(unfitted), f"{len(kept)} view(s) left once these are left out; "
                                                        "self-calibration needs at least 3")
    points = {label: {v: xy for v, xy in per_view.items() if v in kept} for label, per_view in clicks.points.items()}
    return kept, replace(clicks, points={label: pv for label, pv in points.items() if len(pv) >= 2})


def describe_unfitted(unfitted: dict[str, str]) -> list[str]:
    """One line a view left out by `unfitted_views`."""
    return [f"{view} left out: {why}, its camera not determined; the other views calibrated again"
            for view, why in unfitted.items()]


SAME_POSE_PX = 0.3  # parallax (px per 1024 px of image) below which two views show one pose


def repeated_views(tracks: Tracks, size: tuple[int, int]) -> dict[str, str]:
    """{view: why} for the views that show the head as the view before them along the turn
    does: the tracks both hold fit one homography within SAME_POSE_PX (median), i.e.
    about a degree of turn or less. A photograph copied, or a burst of a head held
    still, gave tracks seen in those two views alone with no depth, and the calibration
    was singular ("the focal length is undetermined (±inf %)"); views 2.5° apart (33 over
    ±40°) measure 0.70-0.76 px, the same view with sensor noise 0.17 px. Of each such pair
    the view with the longer name ("IMG_1 copy.jpg"), or of names as long the later, is
    named; a run of them (video frames) is thinned to views that far apart."""
    limit = SAME_POSE_PX * max(size) / BASE_SIZE_PX
    by_view = [tracks.view == i for i in range(len(tracks.views))]
    repeated, kept = {}, 0
    for i in range(1, len(tracks.views)):
        common, at_kept, at_i = np.intersect1d(tracks.track[by_view[kept]], tracks.track[by_view[i]],
                                               return_indices=True)
        parallax = homography_parallax(tracks.xy[by_view[kept]][at_kept], tracks.xy[by_view[i]][at_i]) \
            if len(common) >= MIN_VIEW_INLIERS else np.inf
        if parallax >= limit:
            kept = i
            continue
        first, later = sorted((tracks.views[kept], tracks.views[i]), key=lambda name: (len(name), name))
        repeated[later] = f"shows the head as {first} does ({parallax:.2f} px of parallax over {len(common)} points)"
        kept = tracks.views.index(first)
    return repeated


def calibrate_every_view(photos: dict, clicks: Features, track: Callable, calibrate_views: Callable,
                         say: Callable[[str], None]) -> tuple[dict, Features, Tracks, Calibration, list[str]]:
    """`track(photos, clicks) -> Tracks` and `calibrate_views(photos, clicks, tracks) ->
    Calibration`, again without the views that repeat the one before them
    (`repeated_views`), then without one the projective reconstruction cannot place
    among the others (`UnplacedViewError`: ict:105 without clicks, its last view's
    landmarks found 45-160 px off, shared 55 sightings with its neighbour and stopped the
    whole calibration), then without those whose cameras the calibration did not
    determine (`unfitted_views`), each said as a warning, until every view is calibrated:
    (photos, clicks, tracks, calibration, the warnings)."""
    left_out = []
    while True:
        tracks = track(photos, clicks)
        dropped = repeated_views(tracks, clicks.size)
        if dropped:
            lines = [f"{view} left out: it {why}; the other views calibrated" for view, why in dropped.items()]
        else:
            try:
                calibration = calibrate_views(photos, clicks, tracks)
                dropped = unfitted_views(calibration, tracks)
            except UnplacedViewError as error:
                dropped = {tracks.views[error.view]: f"it {error.problem}"}
            if not dropped:
                return photos, clicks, tracks, calibration, left_out
            lines = describe_unfitted(dropped)
        photos, clicks = without_views(photos, clicks, dropped)
        for line in lines:
            say(f"warning: {line}")
            left_out.append(line)


def calibration_warnings(calibration: Calibration, exif_focal: float | None = None) -> list[str]:
    """What the user should know about a calibration that was accepted. Tracks of the lips
    and jaw held out as not rigid with the rest mean a face that moved between the views
    (talking): the rest then still moves a little with it, and the focal length comes out a
    few per cent off (the photo preset on ict:1-3: 1.8-8 %, against 0.02-0.04 % for the
    same captures without expressions), a bias its standard deviation does not show; found
    by the sweep, where the self-calibration found no camera, it can be tens of per cent
    off (the photo preset at 640x480: 4-29 %, with deviations of 0.7-2.9 %). A
    self-calibration refused and replaced by the EXIF's focal length says so; one that
    lands more than EXIF_DISAGREES from the EXIF's is named beside it; a lens distortion
    asked for and not estimated says why."""
    report, warnings = calibration.report, []
    if report.refusal is not None:
        how = ("started the bundle adjustment instead, which then pinned it down" if report.focal_source.endswith("adjusted")
               else "was held instead")
        warnings.append(f"self-calibration refused ({report.refusal}); the focal length of the photographs' EXIF "
                        f"{how}: {calibration.K[0, 0]:.1f} px")
    elif exif_focal is not None and report.focal_source == "self-calibration":
        off = calibration.K[0, 0] / exif_focal - 1
        if abs(off) > EXIF_DISAGREES:
            warnings.append(f"the self-calibrated focal length, {calibration.K[0, 0]:.1f} px, is {100 * off:+.1f} % "
                            f"from the EXIF's {exif_focal:.1f} px: if the EXIF is right, give --focal "
                            f"{exif_focal:.1f}")
    if report.lens_refusal is not None:
        warnings.append(f"calibrated as a pinhole: {report.lens_refusal}")
    if report.n_held_out:
        warnings.append(f"{report.n_held_out} tracks of the lips and jaw moved apart from the rest of the head "
                        "between the views (a talking subject?) and were left out of the calibration" +
                        _focal_caveat(report.focal_source))
    return warnings


def _focal_caveat(source: str) -> str:
    """How far off a focal length found on a moving face may be, and the remedy."""
    off = {"self-calibration": "may still be a few per cent off",
           "sweep": "was swept, as the self-calibration found no camera, and may be tens of per cent off"}.get(source)
    return f"; the focal length {off}: give it with --focal PX or --fov DEG if it is known" if off else ""


EXIF_DISAGREES = 0.05  # phones round the 35 mm equivalent to a millimetre (26 mm: ±2 %)


def calibrated_cameras(calibration, views: list[str], size) -> Cameras:
    """A `Calibration` as the Cameras of cameras.json, views named `views` (index order)."""
    source = calibration.report.focal_source
    method = {"self-calibration": "self-calibration (absolute dual quadric, zero skew, unit aspect)",
              "sweep": "focal length swept over fields of view, then adjusted where the views pin it down",
              "EXIF, adjusted": "focal length from the photographs' EXIF as a start, then adjusted where the views "
                                "pin it down"}.get(
        source, f"focal length given ({source})")
    extra = {"method": f"{method} + bundle adjustment", "focal_source": source,
             "reprojection_rmse_px": float(calibration.rmse)}
    if calibration.distortion is not None:
        extra["distortion"] = {"model": "radial", "k": [float(k) for k in calibration.distortion]}
    return Cameras(size, calibration.K, {v: View(calibration.R[i], calibration.t[i]) for i, v in enumerate(views)}, extra)
