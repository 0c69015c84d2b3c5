"""What a capture looks like beyond an exact render: one frozen dataclass, each condition
off by default, and the presets `o3dface synth --realism` names."""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import InputError

EXPRESSIONS = ("talk", "blink", "smile")


@dataclass(frozen=True)
class CaptureConditions:
    """lighting: a key light fixed in the room, a fill and ambient light, with a specular
    lobe (else unlit texture colours). background: "white" or "clutter" (a static room).
    sensor_noise: std in grey levels at mid-grey, one third of its variance read noise and
    two thirds shot noise (which grows with the signal). jpeg_quality: 0 for PNG, else
    1-100. defocus_px: Gaussian blur std of the whole image; motion_px: length of the
    horizontal smear of the turning head (the static room stays sharp). exposure_stops,
    white_balance: per-view std of the exposure (in stops) and of each channel's log
    gain. distortion: radial (k1, k2) on normalised coordinates, written to cameras.json.
    texture_scale: the skin texture's resolution factor (< 1: low-resolution, blurry).
    expressions: any of "talk" (jaw and lips), "blink", "smile", changing view to view
    (subjects with blendshapes: ICT identities). wobble_deg: per-view std of the head's
    pitch and roll; sway: std of its translation (x head height); axis_drift_deg: how far
    the turning axis tilts from the first view to the last. click_outliers: clicks moved
    10-30 px off. shuffle_names: IMG_NNNN files numbered out of turning order. exif: JPEG
    files carry the 35 mm equivalent focal length in their EXIF, rounded to a millimetre
    as cameras write it."""
    lighting: bool = False
    background: str = "white"
    sensor_noise: float = 0.0
    jpeg_quality: int = 0
    defocus_px: float = 0.0
    motion_px: float = 0.0
    exposure_stops: float = 0.0
    white_balance: float = 0.0
    distortion: tuple[float, float] = (0.0, 0.0)
    texture_scale: float = 1.0
    expressions: tuple[str, ...] = ()
    wobble_deg: float = 0.0
    sway: float = 0.0
    axis_drift_deg: float = 0.0
    click_outliers: int = 0
    shuffle_names: bool = False
    exif: bool = False

    def check(self) -> None:
        """Raise InputError naming the option that is out of range."""
        ranges = {"sensor_noise": (0, 50), "defocus_px": (0, 20), "motion_px": (0, 50), "exposure_stops": (0, 2),
                  "white_balance": (0, 0.5), "texture_scale": (0.01, 1), "wobble_deg": (0, 15), "sway": (0, 0.2),
                  "axis_drift_deg": (0, 30), "click_outliers": (0, 1000)}
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (np.isfinite(value) and lo <= value <= hi):
                raise InputError(_flag(name), f"must be between {lo:g} and {hi:g}, got {value:g}")
        if self.background not in ("white", "clutter"):
            raise InputError("--background", f"must be 'white' or 'clutter', got {self.background!r}")
        if not (self.jpeg_quality == 0 or 1 <= self.jpeg_quality <= 100):
            raise InputError("--jpeg-quality", f"quality must be between 1 and 100 (0: PNG), got {self.jpeg_quality}")
        if len(self.distortion) != 2 or not all(abs(k) <= 1.0 for k in self.distortion):
            raise InputError("--distortion", f"needs two coefficients k1,k2 within +-1, got {self.distortion}")
        if self.exif and not self.jpeg_quality:
            raise InputError("--exif", "EXIF is written into JPEG files: give --jpeg-quality too")
        unknown = [e for e in self.expressions if e not in EXPRESSIONS]
        if unknown:
            raise InputError("--expressions", f"unknown {', '.join(unknown)} (known: {', '.join(EXPRESSIONS)})")

    @property
    def image_extension(self) -> str:
        return ".jpg" if self.jpeg_quality else ".png"

    @property
    def photometric(self) -> bool:
        """Whether any condition changes the pixels of an exact unlit render."""
        return (self.lighting or self.background != "white" or self.sensor_noise > 0 or self.defocus_px > 0
                or self.motion_px > 0 or self.exposure_stops > 0 or self.white_balance > 0)


PLAIN = CaptureConditions()

# A plausible phone or consumer camera on a tripod in a room, the subject on a swivel chair:
# a key light 45 degrees to the side, clutter behind, ISO noise of 2.5 grey levels, JPEG at
# 85, a slight defocus and smear, exposure and white balance drifting a little from shot
# to shot, a talking and blinking subject whose turn wobbles by a degree, two bad clicks
# and camera file names. Distortion stays off: phone JPEGs come out distortion-corrected.
PRESETS: dict[str, CaptureConditions] = {
    "plain": PLAIN,
    "photo": CaptureConditions(lighting=True, background="clutter", sensor_noise=2.5, jpeg_quality=85,
                               defocus_px=0.6, motion_px=1.0, exposure_stops=0.15, white_balance=0.03,
                               expressions=("talk", "blink"), wobble_deg=1.0, sway=0.01, axis_drift_deg=2.0,
                               click_outliers=2, shuffle_names=True),
}


def conditions_from(preset: str = "plain", **overrides) -> CaptureConditions:
    """The named preset with the given fields replaced (None leaves a field as the preset has it)."""
    if preset not in PRESETS:
        raise InputError("--realism", f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    known = {f.name for f in fields(CaptureConditions)}
    given = {k: v for k, v in overrides.items() if v is not None}
    unknown = sorted(set(given) - known)
    if unknown:
        raise InputError("capture conditions", f"unknown {', '.join(unknown)}")
    conditions = replace(PRESETS[preset], **given)
    conditions.check()
    return conditions


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")
