"""The nine S1 labels from detections: each label one detector point, kept in the views
that can see it, then refined as the paper refines clicks (NCC between neighbouring
views, fused with the detections by least squares: `features.refine_clicks`), with a
detection that disagrees with the others replaced by where the refined track puts it.

Definitions, measured on 7 synthetic subjects (the sample and ict:1-6, 9 views over
±40°, 1024², against the exact landmark projections of `o3dface synth --noise 0`):
of the detector points nearest each label, the one with the smallest median distance
over subjects (eye corners 33, 133, 362, 263; mouth corners 61, 291; nose tip 4; nose
bridge 168; chin 152); mirror pairs keep mirror points. Fitted affine combinations of
3 to 12 nearby points did worse on subjects left out of the fit (the detector's error
differs more between subjects than between views), so none is used.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import DegenerateInputError, InputError
from ..features.points import ClickParams, refine_clicks_report
from ..features.view_order import turning_order
from ..io import Features
from ..labels import LABELS
from .detect import DETECTOR, detect_faces, detector_version

# label -> the face-mesh point that defines it (see the module docstring)
DEFINITIONS: dict[str, int] = {
    "right_eye_outer": 33, "right_eye_inner": 133, "left_eye_inner": 362, "left_eye_outer": 263,
    "nose_tip": 4, "mouth_right": 61, "mouth_left": 291, "nose_bridge": 168, "chin": 152,
}

# label -> the sign of the yaw (synth's: positive shows the subject's left side) that turns it away
_FAR_SIDE = {"right_eye_outer": 1, "right_eye_inner": 1, "mouth_right": 1,
             "left_eye_outer": -1, "left_eye_inner": -1, "mouth_left": -1}


@dataclass(frozen=True)
class LandmarkParams:
    """hide_deg: a side label is left out of a view whose estimated yaw turns it away
    by more than this (inner eye corners go behind the nose first: measured hidden from
    25-30° on, mouth corners from 35-40°, outer eye corners stay visible to 40° on the
    ICT heads). refine: the NCC refinement (`features.ClickParams`): detections scatter
    by 3-8 px from view to view, hence the wider search and the larger click sigma than
    for clicks (measured on the sample, ict:2, ict:3, ict:5: median error 5.2, 5.0, 7.7,
    7.2 px with this; 6.5, 8.8, 10.8, 9.5 px unrefined; 7.3, 9.5, 3.8, 7.7 px moved to
    the reference view's match instead of chained). outlier_px: a detection farther than
    this from its refined track is replaced by the track's position there.
    shortfall_deg: a view at an end of the turn whose estimated yaw falls short of the
    turn's line by more than this is left out: past about 55° the face mesh may fit a
    face less turned than the head (the sample turned 60°: estimated 35° where the line
    of the other views gives 63°, its points 90-120 px off; 9 views of it over ±60°
    failed to calibrate on them). Measured on 21 captures of 9-33 views over ±40° and
    ±60°: no other view left out (ict:2 at 60°: 56° for 63°, 42 px off, kept)."""
    hide_deg: dict = field(default_factory=lambda: {"eye_inner": 25.0, "mouth": 35.0, "eye_outer": 50.0})
    refine: ClickParams = ClickParams(mode="chain", search_px=20, click_sigma_px=4.0, match_sigma_px=0.5,
                                      min_ncc=0.6)
    outlier_px: float = 8.0
    shortfall_deg: float = 15.0

    def check(self) -> None:
        if set(self.hide_deg) != {"eye_inner", "mouth", "eye_outer"} or min(self.hide_deg.values()) <= 0:
            raise InputError("LandmarkParams.hide_deg", "needs positive eye_inner, mouth and eye_outer angles")
        if self.outlier_px <= 0 or self.shortfall_deg <= 0:
            raise InputError("LandmarkParams", f"outlier_px and shortfall_deg must be positive, got "
                                               f"{self.outlier_px} and {self.shortfall_deg}")
        self.refine.check()


@dataclass(frozen=True)
class LandmarkReport:
    """found: views with a face kept; missed: views without; turned_back: views left
    out, their face found turned less than the turn puts them; yaw_deg {view: estimate};
    replaced [(label, view)] detections replaced by their track; moved_px (k,) how far
    refinement moved each detection; seconds {step: s}."""
    found: list
    missed: list
    turned_back: list
    yaw_deg: dict
    replaced: list
    moved_px: np.ndarray
    seconds: dict


def find_landmarks(images: dict, params: LandmarkParams = LandmarkParams()) -> tuple[Features, LandmarkReport]:
    """{view: (h, w, 3) uint8} -> (Features of the nine labels in the views that see
    them, with `source` naming the detector and its version; the report)."""
    params.check()
    clock = time.perf_counter()
    detections = detect_faces(images)
    detected = time.perf_counter()
    missed = sorted(set(images) - set(detections))
    if len(detections) < 2:
        raise DegenerateInputError("images", f"a face was found in {len(detections)} of {len(images)} views "
                                             f"({', '.join(sorted(detections)) or 'none'}); need two or more")
    h, w = next(iter(images.values())).shape[:2]
    turned_back = _turned_back(detections, (w, h), params)
    detections = {v: d for v, d in detections.items() if v not in turned_back}
    features = _labelled(detections, (w, h), params)
    refined, click_report = refine_clicks_report(images, features, params=params.refine)
    refined, replaced = _replace_outliers(images, features, refined, params)
    source = {"detector": DETECTOR, "version": detector_version()}
    report = LandmarkReport(sorted(detections), missed, turned_back, {v: d.yaw_deg for v, d in detections.items()},
                            replaced, click_report.moved_px,
                            {"detect": detected - clock, "refine": time.perf_counter() - detected})
    return replace(refined, source=source), report


def complete_features(given: Features, found: Features) -> tuple[Features, list]:
    """`given` (clicks) completed by `found` (detections) label by label: a label
    clicked keeps its clicks only (a click and a detection of one label are different
    definitions, 4-25 px apart, and would not mix into one track), a label missing
    from `given` is taken whole from `found`. Returns (features, the labels taken)."""
    taken = [label for label in LABELS if label not in given.points and label in found.points]
    if not taken:
        return given, []
    points = {**given.points, **{label: found.points[label] for label in taken}}
    source = {**found.source, "labels": taken}
    return Features(given.size, points, source), taken


def _labelled(detections: dict, size, params: LandmarkParams) -> Features:
    """The nine labels' detector points in the views that can see them (labels seen in
    fewer than two views left out)."""
    w, h = size
    raw = {}
    for label in LABELS:
        per_view = {v: np.clip(d.xy[DEFINITIONS[label]], -0.5, [w - 0.5, h - 0.5]) for v, d in detections.items()
                    if _visible(label, d.yaw_deg, params.hide_deg)}
        if len(per_view) >= 2:
            raw[label] = per_view
    return Features(size, raw)


def _turned_back(detections: dict, size, params: LandmarkParams) -> list:
    """The views at the ends of the turn (`features.view_order`, from the detections)
    whose estimated yaw falls short of the turn's line (a Theil-Sen fit of yaw against
    the position along the turn) by more than shortfall_deg, outermost first: the line
    is refitted after each view left out."""
    order = turning_order(_labelled(detections, size, params), sorted(detections))
    yaw = np.array([detections[v].yaw_deg for v in order])
    back = []
    while len(order) > 3:
        slope, line = _turn_line(yaw)
        ends = np.sign(slope) * (yaw[[0, -1]] - line[[0, -1]]) * [-1, 1]  # < 0: turned less than the line
        if ends.min() >= -params.shortfall_deg:
            break
        end = int(np.argmin(ends)) * (len(order) - 1)
        back.append(order.pop(end))
        yaw = np.delete(yaw, end)
    return back


def _turn_line(yaw: np.ndarray) -> tuple[float, np.ndarray]:
    """(the median slope of yaw over the position along the turn, the line's yaw at each position)."""
    i, j = np.triu_indices(len(yaw), 1)
    slope = float(np.median((yaw[j] - yaw[i]) / (j - i)))
    position = np.arange(len(yaw))
    return slope, np.median(yaw - slope * position) + slope * position


def _visible(label: str, yaw_deg: float, hide_deg: dict) -> bool:
    side = _FAR_SIDE.get(label)
    if side is None:
        return True
    kind = "mouth" if label.startswith("mouth") else ("eye_inner" if label.endswith("inner") else "eye_outer")
    return side * yaw_deg <= hide_deg[kind]


def _replace_outliers(images, detected: Features, refined: Features, params: LandmarkParams):
    """A detection farther than outlier_px from its refined track is replaced by the
    track's position and the refinement is run again; returns (features, [(label, view)])."""
    replaced = [(label, v) for label, per_view in detected.points.items() for v, xy in per_view.items()
                if np.linalg.norm(refined.points[label][v] - xy) > params.outlier_px]
    if not replaced:
        return refined, []
    points = {label: dict(per_view) for label, per_view in detected.points.items()}
    for label, v in replaced:
        points[label][v] = refined.points[label][v]
    again, _ = refine_clicks_report(images, Features(detected.size, points), params=params.refine)
    return again, replaced
