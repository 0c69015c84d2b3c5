"""Camera self-calibration from point tracks in uncalibrated views (Section 2 of the
paper): `calibrate(Observations.from_arrays(view, track, xy), (w, h))`."""
from .bundle import BundleParams
from .calibrate import Calibration, CalibrationParams, CalibrationReport, calibrate
from .observations import ImageFrame, Observations
from .projective import ProjectiveParams
from .selfcalib import SelfCalibParams

__all__ = ["BundleParams", "Calibration", "CalibrationParams", "CalibrationReport",
           "ImageFrame", "Observations", "ProjectiveParams", "SelfCalibParams", "calibrate"]
