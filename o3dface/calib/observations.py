"""Image measurements of tracked points, the input of the calibration.

One row per sighting: `view` (which image), `track` (which 3D point) and `xy` (where,
in pixels, OpenCV convention: origin at the top-left pixel's centre). A track seen in
some views only is the normal case. Pixels are normalised before any geometry
(Hartley's conditioning): the image centre becomes the origin and one unit is
max(w, h) pixels, so a normal lens has a focal length of about 1 to 3 units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class Observations:
    """Sightings of tracks in views.

    view: (k,) int64, view index 0..n_views-1; track: (k,) int64, track index
    0..n_tracks-1; xy: (k, 2) float64, pixels (or normalised units, see `ImageFrame`).
    A (view, track) pair appears at most once.
    """
    view: np.ndarray
    track: np.ndarray
    xy: np.ndarray

    @classmethod
    def from_arrays(cls, view, track, xy, source: str = "observations") -> "Observations":
        """Validated observations; bad shapes, negative indices, non-finite pixels or
        repeated (view, track) pairs raise `InputError` naming `source`."""
        try:
            view = np.asarray(view, dtype=np.int64).reshape(-1)
            track = np.asarray(track, dtype=np.int64).reshape(-1)
            xy = np.asarray(xy, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(source, f"view, track and xy must be numeric arrays ({exc})") from None
        if xy.ndim != 2 or xy.shape[1] != 2 or not (len(view) == len(track) == len(xy)):
            raise InputError(source, f"expected view (k,), track (k,), xy (k, 2); got "
                                     f"{view.shape}, {track.shape}, {xy.shape}")
        if len(view) and (view.min() < 0 or track.min() < 0):
            raise InputError(source, "view and track indices must be >= 0")
        if not np.isfinite(xy).all():
            raise InputError(source, "xy holds NaN or infinite pixel coordinates")
        pairs = np.unique(np.stack([view, track], axis=1), axis=0)
        if len(pairs) != len(view):
            raise InputError(source, "a (view, track) pair appears more than once")
        return cls(view, track, xy)

    @property
    def n_views(self) -> int:
        return int(self.view.max()) + 1 if len(self.view) else 0

    @property
    def n_tracks(self) -> int:
        return int(self.track.max()) + 1 if len(self.track) else 0

    def select(self, mask: np.ndarray) -> "Observations":
        """The sightings where the boolean (k,) `mask` is true."""
        return Observations(self.view[mask], self.track[mask], self.xy[mask])

    def with_xy(self, xy: np.ndarray) -> "Observations":
        """The same sightings at other (k, 2) coordinates."""
        return Observations(self.view, self.track, xy)

    def counts(self) -> np.ndarray:
        """(n_tracks,) int: number of views that see each track."""
        return np.bincount(self.track, minlength=self.n_tracks)


@dataclass(frozen=True)
class ImageFrame:
    """Pixel <-> normalised coordinates: u = (x - centre) / scale.

    centre: image centre ((w - 1) / 2, (h - 1) / 2) in pixels (pixel centres at
    integers); scale: max(w, h) pixels per normalised unit.
    """
    centre: np.ndarray
    scale: float

    @classmethod
    def of(cls, image_size: tuple[int, int]) -> "ImageFrame":
        w, h = image_size
        if not (w > 0 and h > 0):
            raise InputError("image_size", f"must be two positive numbers, got {image_size}")
        return cls(np.array([(w - 1) / 2.0, (h - 1) / 2.0]), float(max(w, h)))

    @property
    def matrix(self) -> np.ndarray:
        """3x3 T with pixel = T @ normalised (homogeneous)."""
        s, (cx, cy) = self.scale, self.centre
        return np.array([[s, 0.0, cx], [0.0, s, cy], [0.0, 0.0, 1.0]])

    def normalise(self, xy: np.ndarray) -> np.ndarray:
        return (xy - self.centre) / self.scale

    def to_pixels(self, uv: np.ndarray) -> np.ndarray:
        return uv * self.scale + self.centre
