"""MediaPipe's face mesh on each photograph: 478 points a face, offline on the CPU.

The model (`face_landmark.tflite` with attention, Apache 2.0) ships inside the
`mediapipe` 0.10.14 wheel; nothing is downloaded at run time. mediapipe's x, y are
normalised with pixel edges at 0 and 1: times the image size minus 0.5 gives this
project's pixels (DESIGN.md: origin at the top-left pixel's centre). Its z is a depth
in the units of x (times the image width), relative to the face's centre.
"""
from __future__ import annotations

import contextlib
import os
import sys
import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

DETECTOR = "mediapipe.face_mesh"
N_POINTS = 478


@dataclass(frozen=True)
class Detection:
    """One face in one view: `xy` (478, 2) float64 pixels, `z` (478,) depth in pixels
    (larger is farther), `yaw_deg` the head's turn estimated from the points (positive
    shows the subject's left side, as `o3dface synth`'s yaw)."""
    xy: np.ndarray
    z: np.ndarray
    yaw_deg: float


def detector_version() -> str:
    """The installed mediapipe's version (the detector's model ships with it)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("mediapipe")
    except PackageNotFoundError:
        raise InputError("mediapipe", "the face-landmark detector is not installed "
                                      "(`make setup` installs mediapipe 0.10.14)") from None


# Detection confidences: the face detector scores rendered and photographed heads at
# 0.57-0.76 at yaws up to 35° and below 0.5 from about 40° on (ict:2, 9 views ±40°, 1024²:
# no face in the last view at 0.5, found at 0.3). A view missed at CONFIDENCE is searched
# again at RETRY_CONFIDENCE, and what that finds is kept only where the other views put
# the head (`_where_the_head_is`), so that a face-like patch of the room is not taken.
CONFIDENCE = 0.5
RETRY_CONFIDENCE = 0.2


def detect_faces(images: dict) -> dict[str, Detection]:
    """{view: (h, w, 3) uint8 RGB} -> {view: Detection} for the views where a face was
    found (one face a view, the most confident). A view missed at the detector's usual
    confidence is searched again at a lower one where other views found the head."""
    detector_version()
    found = _detect(images, CONFIDENCE)
    missed = {name: images[name] for name in images if name not in found}
    if found and missed:
        found.update({name: detection for name, detection in _detect(missed, RETRY_CONFIDENCE).items()
                      if _where_the_head_is(detection, found.values())})
    return dict(sorted(found.items()))


def _detect(images: dict, confidence: float) -> dict[str, Detection]:
    """One face mesh (detection confidence `confidence`) over every view of `images`."""
    found = {}
    with _quiet(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # protobuf's deprecation notices inside mediapipe
        from mediapipe.python.solutions.face_mesh import FaceMesh
        with FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True,
                      min_detection_confidence=confidence) as mesh:
            for name in sorted(images):
                image = np.ascontiguousarray(images[name], dtype=np.uint8)
                result = mesh.process(image)
                if result.multi_face_landmarks:
                    found[name] = _detection(result.multi_face_landmarks[0].landmark, image.shape)
    return found


def _where_the_head_is(detection: Detection, others) -> bool:
    """Whether `detection`'s centre lies within the box that holds every face of `others`
    (the head turns in place: its position in the frame moves little)."""
    points, centre = np.vstack([other.xy for other in others]), detection.xy.mean(axis=0)
    return bool(np.all((centre >= points.min(axis=0)) & (centre <= points.max(axis=0))))


@contextlib.contextmanager
def _quiet():
    """Silence what mediapipe's C++ side (glog, absl, TensorFlow Lite) writes to the
    process's stderr, so the command line keeps its one-line errors."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _detection(landmarks, shape) -> Detection:
    h, w = shape[:2]
    raw = np.array([(p.x, p.y, p.z) for p in landmarks], float)
    xy = raw[:, :2] * [w, h] - 0.5
    z = raw[:, 2] * w
    # the outer eye corners' chord (33: subject's right, 263: left) turns in depth with the
    # head: showing the subject's left side brings the right corner nearer (smaller z)
    chord = np.array([xy[263, 0] - xy[33, 0], z[263] - z[33]])
    return Detection(xy, z, float(-np.degrees(np.arctan2(chord[1], chord[0]))))
