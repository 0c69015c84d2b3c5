"""The nine S1 labels found in the photographs, with no clicks: a face-landmark
detector (`detect`), each label defined as one of its points, refined by NCC across
views (`refine`), the sanity checks every S1 set, clicked or detected, passes before
calibration and in 3D after it (`sanity`), the detected nose tip placed on the face's
points (`surface`), and the choice between clicks, detections or both (`supply`)."""
from .detect import DETECTOR, Detection, detect_faces
from .refine import LandmarkParams, LandmarkReport, complete_features, find_landmarks
from .sanity import SanityParams, check_s1, check_s1_in_3d

__all__ = ["DETECTOR", "Detection", "detect_faces", "LandmarkParams", "LandmarkReport", "complete_features",
           "find_landmarks", "SanityParams", "check_s1", "check_s1_in_3d"]
