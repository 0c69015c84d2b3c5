"""The sanity check every S1 set passes before calibration, clicked or detected: in each
view, the subject's right side on the right of its left side, top-to-bottom order, and
plausible proportions. A set with labels swapped (left and right outer eye corners
exchanged in every view, say) otherwise calibrates and deforms into a garbage head with
exit code 0; refusing it names the view and the labels. Once S1 is in 3D, the nose tip
must lie between the eyes and the mouth as on a face (`check_s1_in_3d`): a detector that
fits the whole face shifted (ict:1's renders: eyes on the brows, mouth on the nostrils, the
same in every view) keeps every order and proportion in the images.

Frame of a view: "down" runs from the mean of its eye points (and nose bridge) to the
mean of its mouth points (and chin); "across" is down turned by -90° in the image (x
right, y down: down (0, 1) gives across (1, 0)), so for an upright face across points from
the subject's right to its left (the subject faces the camera, so its right is on the image's left). Turning the head (yaw), tilting it or the camera leaves both orders intact.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import Features
from ..labels import LABELS, MIRROR_PAIRS
from .surface import eyes_and_mouth

_UPPER = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer", "nose_bridge")
_LOWER = ("mouth_right", "mouth_left", "chin")
# top to bottom along "down": each label is above the next ones that are present
_TOP_TO_BOTTOM = (("nose_bridge", "nose_tip"), ("nose_tip", "mouth_right"), ("nose_tip", "mouth_left"),
                  ("mouth_right", "chin"), ("mouth_left", "chin"))
# subject's right to left along "across", among the eye corners
_RIGHT_TO_LEFT = ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer")


@dataclass(frozen=True)
class SanityParams:
    """Proportions a face keeps in views up to ±60° of yaw and 20° of pitch: the outer
    eye corners' distance over the eye-to-mouth distance within [min_ratio, max_ratio]
    (measured 0.33-1.40 on the exact landmarks of the sample and ict:1-3 at ±40° and
    ±60° of yaw and 20° of pitch); orders must hold by `tolerance` x the eye-to-mouth
    distance (detections near a profile touch)."""
    min_ratio: float = 0.25
    max_ratio: float = 3.0
    tolerance: float = 0.05

    def check(self) -> None:
        if not 0 < self.min_ratio < self.max_ratio or self.tolerance < 0:
            raise InputError("SanityParams", "need 0 < min_ratio < max_ratio and tolerance >= 0")


def check_s1(features: Features, source="features", params: SanityParams = SanityParams()) -> None:
    """Raise InputError naming `source`, the view and the labels when a view's S1 points
    break left/right order, top-to-bottom order or proportions (see the module)."""
    params.check()
    layout = _layout(features)
    broken = _violations(layout, params)
    if broken:
        first, second, relation = broken[0][1:]
        listed = [view for view, *pair in broken if pair == [first, second, relation]]
        views = ", ".join(listed[:3]) + (f" and {len(listed) - 3} more" if len(listed) > 3 else "")
        raise InputError(source, f"{first} is not {relation} {second} in {views}: "
                                 f"the labels {first} and {second} look swapped")
    views, xy, _, _, height = layout
    i, j = LABELS.index("right_eye_outer"), LABELS.index("left_eye_outer")
    ratio = np.linalg.norm(xy[:, j] - xy[:, i], axis=1) / height
    bad = np.nonzero((ratio < params.min_ratio) | (ratio > params.max_ratio))[0]
    if len(bad):
        v = bad[0]
        raise InputError(source, f"{views[v]}: the outer eye corners are {ratio[v]:.2f} x the eye-to-mouth "
                                 f"distance apart (a face: {params.min_ratio:g}-{params.max_ratio:g}); "
                                 "right_eye_outer, left_eye_outer or the mouth corners are mislabelled")


def order_violations(features: Features, params: SanityParams = SanityParams()) -> list[tuple[str, str, str, str]]:
    """(view, first, second, relation) for each order a view's points break: `first` is
    not `relation` ("on the subject's right of", "above") `second` by the tolerance."""
    params.check()
    return _violations(_layout(features), params)


def _violations(layout, params: SanityParams) -> list[tuple[str, str, str, str]]:
    views, xy, down, across, height = layout
    slack = params.tolerance * height
    broken = []
    for coordinate, pairs, relation in (
            (np.einsum("vlc,vc->vl", xy, across), [*MIRROR_PAIRS, *zip(_RIGHT_TO_LEFT, _RIGHT_TO_LEFT[1:])],
             "on the subject's right of"),
            (np.einsum("vlc,vc->vl", xy, down), _TOP_TO_BOTTOM, "above")):
        for first, second in pairs:
            a, b = coordinate[:, LABELS.index(first)], coordinate[:, LABELS.index(second)]
            with np.errstate(invalid="ignore"):  # views without both, or without a frame: NaN
                broken += [(views[v], first, second, relation) for v in np.nonzero(a > b + slack)[0]]
    return broken


def _layout(features: Features):
    """(views, (views, labels, 2) pixels with NaN where a view lacks a label, and the
    views' frames: down, across, eye-to-mouth distance, `_frames`)."""
    views = features.views()
    row = {view: i for i, view in enumerate(views)}
    xy = np.full((len(views), len(LABELS), 2), np.nan)
    for label, per_view in features.points.items():
        for view, p in per_view.items():
            xy[row[view], LABELS.index(label)] = p
    return (views, xy, *_frames(xy))


def _frames(xy: np.ndarray):
    """Per view: unit down (v, 2), unit across (v, 2), eye-to-mouth distance (v,) from
    the upper and lower label groups (NaN where a view lacks one)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a view with no upper or lower label: NaN
        upper = np.nanmean(xy[:, [LABELS.index(l) for l in _UPPER]], axis=1)
        lower = np.nanmean(xy[:, [LABELS.index(l) for l in _LOWER]], axis=1)
    vector = lower - upper
    height = np.linalg.norm(vector, axis=1)
    down = vector / np.where(height > 0, height, np.nan)[:, None]
    return down, np.stack([down[:, 1], -down[:, 0]], axis=1), height


#: Where a face's nose tip lies from the outer eye corners' midpoint towards the mouth
#: corners', over that distance: 0.51-0.64 on 28 reconstructions of the sample and ict:2,
#: 3 and 101, clicked and detected, plain and photo-like (the true landmarks: 0.53-0.61);
#: ict:105's detections, 90-160 px off in 4 of 9 views, 0.78; ict:1's shifted ones 1.08.
NOSE_ALONG_FACE = (0.35, 0.85)


def check_s1_in_3d(s1: dict[str, np.ndarray], source="features", detected: bool = False) -> None:
    """Raise InputError naming `source` and the labels when the 3D nose tip does not lie
    between the eyes and the mouth as on a face (NOSE_ALONG_FACE); S1 sets lacking those
    labels pass."""
    face = ("right_eye_outer", "left_eye_outer", "nose_tip", "mouth_right", "mouth_left")
    if any(label not in s1 for label in face):
        return
    eyes, mouth = eyes_and_mouth(s1)
    along = float((s1["nose_tip"] - eyes) @ (mouth - eyes) / ((mouth - eyes) @ (mouth - eyes)))
    low, high = NOSE_ALONG_FACE
    if not low <= along <= high:
        fix = ("the detector placed the eyes or the mouth on other features: click the nine labels "
               "(features.json)" if detected else "check the clicks of these labels")
        raise InputError(source, f"the nose tip lies {along:.2f} of the way from the outer eye corners to the "
                                 f"mouth corners in 3D (a face: {low:g}-{high:g}): {', '.join(face)} do not fit "
                                 f"a face; {fix}")
