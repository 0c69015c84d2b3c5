"""A reconstruction as a COLMAP text model: `cameras.txt`, `images.txt`, `points3D.txt`
(COLMAP's "Output format" documentation), so COLMAP, pycolmap and the tools that read
them take our calibration and the S1 and S2 tracks as they are.

One camera shared by all views: RADIAL (f, cx, cy, k1, k2) when the calibration carries
`"distortion": {"model": "radial", "k": [k1, k2]}` (`Cameras.distortion`: OpenCV's k1,
k2 on normalised coordinates, which is COLMAP's RADIAL), else SIMPLE_PINHOLE (f, cx, cy), or PINHOLE
(fx, fy, cx, cy) when fx != fy. COLMAP puts pixel (i, j)'s centre at (i + 0.5, j + 0.5),
we at (i, j) (DESIGN.md), so the principal point and every 2D point get +0.5.
`cam_from_world` is x_cam = R X + t in OpenCV axes in both; COLMAP's quaternion is
(qw, qx, qy, qz).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..calib.observations import Observations
from ..errors import InputError
from ..io import Cameras, write_text

COLMAP_FILES = ("cameras.txt", "images.txt", "points3D.txt")
COLMAP_PIXEL_OFFSET = 0.5  # COLMAP's pixel centres are at half integers, ours at integers
S1_COLOUR, S2_COLOUR = (230, 40, 40), (40, 120, 230)  # RGB of the labelled and the unlabelled points


def write_colmap_text(folder: str | Path, cameras: Cameras, points: np.ndarray, sightings: Observations,
                      labelled: int = 0, protect=()) -> dict[str, Path]:
    """Write `folder/cameras.txt`, `images.txt` and `points3D.txt`, atomically.

    cameras: the calibration (its views in index order are images 1..n); points (n, 3)
    world points, the first `labelled` of them S1 (coloured red), the rest S2 (blue);
    sightings: where each point was seen (`view` index into `cameras.views`, `track`
    index into `points`, `xy` pixels, our convention). Point ids are 1 + the index."""
    folder = Path(folder)
    points = np.asarray(points, float).reshape(-1, 3)
    names = list(cameras.views)
    _check(points, sightings, len(names))
    order = np.lexsort((sightings.track, sightings.view))  # per image, by point
    view, track, xy = sightings.view[order], sightings.track[order], sightings.xy[order]
    slot = np.empty(len(order), np.int64)  # each sighting's POINT2D_IDX within its image
    starts = np.searchsorted(view, np.arange(len(names)))
    slot[:] = np.arange(len(order)) - starts[view]
    errors = _reprojection_errors(cameras, names, points, view, track, xy)
    return {"cameras": write_text(folder / "cameras.txt", camera_text(cameras), protect),
            "images": write_text(folder / "images.txt", _images_text(cameras, names, view, track, xy), protect),
            "points3D": write_text(folder / "points3D.txt",
                                   _points_text(points, labelled, view, track, slot, errors), protect)}


def camera_text(cameras: Cameras) -> str:
    """cameras.txt: the one shared camera (id 1) in COLMAP's model and pixel convention."""
    model, params = colmap_camera(cameras)
    w, h = cameras.size
    return ("# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
            f"1 {model} {w} {h} {' '.join(_num(p) for p in params)}\n")


def colmap_camera(cameras: Cameras) -> tuple[str, list[float]]:
    """(COLMAP model name, its parameters) of `cameras`' K and distortion."""
    K = cameras.K
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise InputError("cameras", f"K has skew {K[0, 1]:g}; COLMAP's camera models have none")
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    k = cameras.distortion
    if k is not None:
        if abs(fx - fy) > 1e-9 * fx:
            raise InputError("cameras", "radial distortion with fx != fy has no COLMAP model (RADIAL has one f)")
        return "RADIAL", [fx, cx, cy, k[0], k[1]]
    if abs(fx - fy) <= 1e-9 * fx:
        return "SIMPLE_PINHOLE", [fx, cx, cy]
    return "PINHOLE", [fx, fy, cx, cy]


def _check(points: np.ndarray, sightings: Observations, n_views: int) -> None:
    if not np.isfinite(points).all():
        raise InputError("points", "non-finite 3D points cannot be written to a COLMAP model")
    if len(sightings.view) and (sightings.view.max() >= n_views or sightings.track.max() >= len(points)):
        raise InputError("sightings", f"view or point index out of range ({n_views} views, {len(points)} points)")


def _images_text(cameras: Cameras, names, view, track, xy) -> str:
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(names)}, mean observations per image: {len(view) / max(len(names), 1):g}"]
    colmap_xy = xy + COLMAP_PIXEL_OFFSET
    bounds = np.searchsorted(view, np.arange(len(names) + 1))
    for i, name in enumerate(names):
        pose = cameras.views[name]
        qx, qy, qz, qw = Rotation.from_matrix(pose.R).as_quat()
        lines.append(" ".join(_num(v) for v in (i + 1, qw, qx, qy, qz, *pose.t)) + f" 1 {name}")
        a, b = bounds[i], bounds[i + 1]
        xs, ys = map(_texts, colmap_xy[a:b].T)
        lines.append(" ".join(f"{x} {y} {p}" for x, y, p in zip(xs, ys, _texts(track[a:b] + 1))))
    return "\n".join(lines) + "\n"


def _points_text(points, labelled: int, view, track, slot, errors) -> str:
    by_point = np.lexsort((view, track))
    bounds = np.searchsorted(track[by_point], np.arange(len(points) + 1))
    rms = np.sqrt(np.bincount(track, weights=errors ** 2, minlength=len(points))
                  / np.maximum(np.bincount(track, minlength=len(points)), 1))
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points)}"]
    pairs = [f"{v} {s}" for v, s in zip(_texts(view[by_point] + 1), _texts(slot[by_point]))]
    xs, ys, zs = map(_texts, points.T)
    for i, (x, y, z, error) in enumerate(zip(xs, ys, zs, _texts(rms))):
        colour = S1_COLOUR if i < labelled else S2_COLOUR
        lines.append(f"{i + 1} {x} {y} {z} {colour[0]} {colour[1]} {colour[2]} {error} "
                     + " ".join(pairs[bounds[i]:bounds[i + 1]]))
    return "\n".join(lines) + "\n"


def _texts(values: np.ndarray) -> list[str]:
    """Each number of a 1D array as `_num` writes it, by Python's own float repr in C (`map`
    over `tolist`), not one call a number."""
    return list(map(repr if values.dtype.kind == "f" else str, values.tolist()))


def _reprojection_errors(cameras: Cameras, names, points, view, track, xy) -> np.ndarray:
    """(k,) pixel distance of each sighting from its point projected by its view (with distortion)."""
    errors = np.empty(len(view))
    for i, name in enumerate(names):
        mine = view == i
        errors[mine] = np.linalg.norm(cameras.project(name, points[track[mine]]) - xy[mine], axis=1)
    return errors


def _num(value) -> str:
    return repr(float(value)) if isinstance(value, (float, np.floating)) else str(value)
