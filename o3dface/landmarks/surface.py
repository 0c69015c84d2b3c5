"""A detected nose tip placed on the reconstructed face points instead of triangulated,
and one that was not reconstructed at all found there.

On a face whose photographs show little shading the detector's nose tip wanders by tens
of pixels from view to view, and its triangulation lands far in front of or behind the
nose (ict:3, 9 views, 1024²: 0.14 of the head height off in 3D). The tip's anatomical
definition, the most forward point of the nose, is read from the S2 points instead: they
are sub-pixel tracks, and the nose is the face's most forward part.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_FACE = ("right_eye_outer", "left_eye_outer", "mouth_right", "mouth_left", "nose_tip")

#: How far the nose tip lies from the outer eye corners' midpoint towards the mouth
#: corners', over that distance (the sample 0.61, ict:1-3 0.53-0.59).
TIP_DOWN_THE_FACE = 0.57


@dataclass(frozen=True)
class NoseTipParams:
    """radius: the S2 points searched lie within this x the outer eye corners' distance
    of the nose tip, measured across the face (the forward component left out, where the
    triangulated tip is least sure); top: the tip is the mean of this many points most
    forward (one point's noise averaged away); min_points: fewer points there leave the
    tip as it was; tilt_deg: forward is the normal of the plane through the outer eye
    corners and the mouth corners turned down by this: the mouth corners lie in front of
    the eyes' and the plane's normal points 15° (the sample) to 21° (ICT heads) above the
    head's forward direction. Measured, nose tip error over the head height, detections
    triangulated -> tilt 0° -> 15° (9 views, ±40°, 1024²): sample 0.0100 -> 0.0107 ->
    0.0048, ict:2 0.0320 -> 0.0115 -> 0.0059, ict:3 0.0232 -> 0.0085 -> 0.0079; 5 views of
    the sample 0.0163 -> 0.0211 -> 0.0109."""
    radius: float = 0.35
    top: int = 5
    min_points: int = 20
    tilt_deg: float = 15.0


def forward_direction(s1: dict[str, np.ndarray], camera_centres: np.ndarray, tilt_deg: float) -> np.ndarray:
    """(3,) unit forward direction of the face, towards the cameras: the normal of the
    eyes' and mouth's plane (eye axis x mouth-to-eyes) turned down by `tilt_deg`."""
    eyes, mouth = eyes_and_mouth(s1)
    up = eyes - mouth
    normal = np.cross(s1["left_eye_outer"] - s1["right_eye_outer"], up)
    normal /= np.linalg.norm(normal)
    normal = normal if normal @ (camera_centres.mean(axis=0) - eyes) > 0 else -normal
    up = up - (up @ normal) * normal
    tilt = np.radians(tilt_deg)
    return np.cos(tilt) * normal - np.sin(tilt) * up / np.linalg.norm(up)


def nose_tip_on_points(s1: dict[str, np.ndarray], s2: np.ndarray, camera_centres: np.ndarray,
                       params: NoseTipParams = NoseTipParams()) -> tuple[dict[str, np.ndarray], float | None]:
    """(S1 with its nose tip the most forward S2 points near it, how far it moved); the
    S1 set unchanged and None when a label the face's direction needs is missing or too
    few S2 points lie near the tip."""
    if any(label not in s1 for label in _FACE) or len(s2) == 0:
        return s1, None
    forward = forward_direction(s1, camera_centres, params.tilt_deg)
    offset = s2 - s1["nose_tip"]
    along = offset @ forward
    across = np.linalg.norm(offset - along[:, None] * forward, axis=1)
    near = np.flatnonzero(across <= params.radius * np.linalg.norm(s1["left_eye_outer"] - s1["right_eye_outer"]))
    if len(near) < params.min_points:
        return s1, None
    tip = s2[near[np.argsort(along[near])[-params.top:]]].mean(axis=0)
    return {**s1, "nose_tip": tip}, float(np.linalg.norm(tip - s1["nose_tip"]))


def nose_tip_start(s1: dict[str, np.ndarray]) -> np.ndarray | None:
    """(3,) where to look for a nose tip that was not reconstructed: TIP_DOWN_THE_FACE of
    the way from the outer eye corners' midpoint to the mouth corners'; None without them."""
    if any(label not in s1 for label in _FACE[:4]):
        return None
    eyes, mouth = eyes_and_mouth(s1)
    return eyes + TIP_DOWN_THE_FACE * (mouth - eyes)


def eyes_and_mouth(s1: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(3,) midpoints of the outer eye corners and of the mouth corners: the face's axis
    from the eyes down to the mouth."""
    return ((s1["right_eye_outer"] + s1["left_eye_outer"]) / 2, (s1["mouth_right"] + s1["mouth_left"]) / 2)
