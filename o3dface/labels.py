"""The facial feature labels (S1) and how they pair, as fixed by DESIGN.md.

"right" is the subject's right; in the head frame (X to the subject's left) right-side
points have negative x.
"""
from __future__ import annotations

LABELS: tuple[str, ...] = (
    "right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer",
    "nose_tip", "mouth_right", "mouth_left", "nose_bridge", "chin",
)

# Left/right pairs, mirror images of each other through the head's mid-plane x = 0.
MIRROR_PAIRS: tuple[tuple[str, str], ...] = (
    ("right_eye_outer", "left_eye_outer"),
    ("right_eye_inner", "left_eye_inner"),
    ("mouth_right", "mouth_left"),
)

# The labels on the mid-plane.
MIDLINE: tuple[str, ...] = ("nose_bridge", "nose_tip", "chin")

# Band boundaries of the local scaling (Section 3.3 of the paper), top to bottom.
BAND_BOUNDARIES: dict[str, tuple[str, ...]] = {
    "eyes": ("right_eye_outer", "right_eye_inner", "left_eye_inner", "left_eye_outer"),
    "nose": ("nose_tip",),
    "mouth": ("mouth_right", "mouth_left"),
}
