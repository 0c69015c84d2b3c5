"""The end-to-end reconstruction (DESIGN.md): photographs and clicks -> a textured head.

Stages, each reported with counts, residuals and timings:
features (S1 refined, S2 matched into tracks) -> calibration (self-calibration and
bundle adjustment, S1 and S2 in 3D) -> deformation (the generic head's five steps) ->
texture (cylindrical, from the calibrated photos) -> outputs. With an output folder,
each finished stage is kept in `OUT/.stages/`, keyed by a fingerprint of the inputs and
parameters it depends on, so a re-run with `resume` starts after the last finished one.
"""
from __future__ import annotations

import hashlib
import pickle
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Collection

import numpy as np
import open3d as o3d

from .calib.calibrate import CalibrationParams
from .calib.labelled import LabelledParams, triangulate_labelled
from .calib.observations import Observations
from .calib.stage import (calibrate_every_view, calibrate_tracks, calibrated_cameras, calibration_warnings,
                          describe_distortion, describe_exif, with_exif_focal)
from .errors import DegenerateInputError, InputError
from .features.points import FACE_TRACKS, TrackParams, build_tracks
from .filters.deform import DeformParams, deform
from .filters.mouth import add_mouth_interior, load_mouth_interior
from .filters.quality import make_mesh
from .head import load_generic
from .io import Cameras, Features, image_files, load_images, read_features
from .labels import BAND_BOUNDARIES
from .landmarks.sanity import check_s1, check_s1_in_3d
from .landmarks.surface import nose_tip_on_points, nose_tip_start
from .texture import TextureParams, cylindrical_texture
from .transforms import Similarity

STAGES = ("features", "calibration", "deformation", "texture")
OUTPUT_NAMES = ("head.obj", "head.mtl", "head_texture.png", "head.ply", "head.glb", "cameras.json",
                "points_s1.ply", "points_s2.ply", "landmarks.json", "report.json", "report.html")


@dataclass(frozen=True)
class ReconstructParams:
    """generic: "coarse", "dense" or a mesh path; max_point_error_px: S2 points whose
    reprojection error exceeds it are left out of the deformation, and so are those whose
    rays from the first and last views that see them meet at less than min_s2_angle_deg
    (their depth is loose: with dense views, points seen over a step or two; measured on
    the sample over ±40°, face RMS at 17 views 0.0047 -> 0.0042, and on a photo-like
    capture 0.0113 -> 0.0073 at 17 views, 0.0122 -> 0.0116 at 33; 9 views keep every
    point; 8° did worse on the plain 17 views, 0.0056); labelled: how S1 is
    triangulated from the calibrated cameras (`calib.labelled`); features: the tracking
    (`features.points.FACE_TRACKS`).
    mouth_interior: the deformed head gets the inside of the mouth behind its lips
    (`filters.mouth`), which no view shows and a scan of a parted mouth has."""
    generic: str = "dense"
    features: TrackParams = FACE_TRACKS
    calibration: CalibrationParams = field(default_factory=CalibrationParams)
    deform: DeformParams = field(default_factory=DeformParams)
    texture: TextureParams = field(default_factory=TextureParams)
    max_point_error_px: float = 2.0
    min_s2_angle_deg: float = 5.0
    labelled: LabelledParams = LabelledParams()
    mouth_interior: bool = True


@dataclass
class Result:
    """A reconstruction, in its own metric frame (the one `cameras` describes): `mesh`
    textured, `s1` label -> (3,), `s2` (n, 3), `landmarks` the mesh's labelled vertices,
    `head_frame` head frame -> this frame, `report` per stage; `sightings` the inlying
    image points of S1 and S2 (`view` index into `cameras.views`, `track` index into S1's
    values then S2's rows, `xy` pixels); `photos` name -> (h, w, 3) uint8, the input."""
    mesh: o3d.geometry.TriangleMesh
    cameras: Cameras
    s1: dict[str, np.ndarray]
    s2: np.ndarray
    landmarks: dict[str, np.ndarray]
    head_frame: Similarity
    report: dict
    sightings: Observations | None = None
    photos: dict[str, np.ndarray] = field(default_factory=dict)


def reconstruct(images, features, generic: str | None = None, *,
                params: ReconstructParams = ReconstructParams(), cache_dir: Path | None = None,
                resume: bool = False, progress: Callable[[str], None] | None = None) -> Result:
    """Reconstruct a textured head from `images` (a folder, a list of files, or a dict
    name -> (h, w, 3) uint8) and `features` (a features.json path or Features)."""
    say = progress or (lambda message: print(message, file=sys.stderr, flush=True))
    if generic is not None:
        params = replace(params, generic=generic)
    photos = load_images(images)
    if not isinstance(images, dict):
        files = image_files(images) if isinstance(images, (str, Path)) else images
        params = replace(params, calibration=with_exif_focal(params.calibration, files))
    exif = None if params.calibration.focal_given else params.calibration.fallback_focal_px
    if exif is not None:
        say(describe_exif(params.calibration))
    clicks = features if isinstance(features, Features) else read_features(
        features, image_size=_size(photos), views=list(photos))
    source = features if not isinstance(features, Features) else (
        "the landmarks found in the photographs" if clicks.detected() else "features")
    _check_labels(clicks, source)
    check_s1(clicks, source)
    unseen = sorted(set(photos) - set(clicks.views()))
    if unseen:  # no face found there: nothing could place its camera
        say(f"no labelled point in {', '.join(unseen)}: left out")
        photos = {name: image for name, image in photos.items() if name not in unseen}
    generic_head = load_generic(params.generic)
    run = None

    def track(photos, clicks):
        nonlocal run  # the stages that follow run on from the last of these
        run = _StageRunner(cache_dir, resume, say, _fingerprint(photos, clicks))
        return run("features", (params.features,), lambda: build_tracks(photos, clicks, params.features),
                   lambda t: _describe_tracks(t, _size(photos)))

    def calibrate_views(photos, clicks, tracks):
        return run("calibration", (params.calibration,),
                   lambda: calibrate_tracks(tracks, _size(photos), params.calibration, clicks.detected()),
                   lambda c: f"K f={c.K[0, 0]:.1f}{_deviation(c.report.intrinsic_std_px[0])} px (from the "
                             f"{c.report.focal_source}), RMSE {c.rmse:.2f} px, {c.report.n_points} points"
                             + describe_distortion(c))
    photos, clicks, tracks, calibration, left_out = calibrate_every_view(photos, clicks, track, calibrate_views, say)
    warnings = calibration_warnings(calibration, exif)
    for warning in warnings:
        say(f"warning: {warning}")
    warnings = left_out + warnings
    cameras = calibrated_cameras(calibration, tracks.views, _size(photos))
    s1, s2, sightings = _points(calibration, tracks, _size(photos), params)
    s1, placed, tip_warnings = _nose_tip_on_surface(s1, s2, cameras, clicks)
    for warning in tip_warnings:
        say(f"warning: {warning}")
    warnings = warnings + tip_warnings
    if "nose_tip" not in clicks.detected() or placed or tip_warnings:  # a detected tip only once on the S2 points
        check_s1_in_3d(s1, source, bool(clicks.detected()))
    detected = tuple(clicks.detected())  # their vertices left to S2 (`deform(free_labels=)`)
    deformed = run("deformation", (params.generic, params.deform, params.max_point_error_px, params.min_s2_angle_deg,
                                   params.labelled, params.mouth_interior, detected),
                   lambda: _deform(generic_head, s1, s2, params.deform, params.mouth_interior, detected),
                   _describe_deformation)
    vertices, triangles, deform_report, mouth = deformed
    mesh = make_mesh(vertices, triangles)
    textured, texture_report = run("texture", (params.texture,),
                                   lambda: _texture(mesh, cameras, photos, deform_report.head_frame, params.texture),
                                   lambda t: f"{t[1].views_used} views, {t[1].texels_covered} texels seen")
    report = {"stages": run.timings, "s1_source": clicks.source or "clicks", "features": tracks.report,
              "calibration": calibration.report, "calibration_rmse_px": calibration.rmse,
              "lens_distortion": calibration.distortion, "warnings": warnings,
              "s1_points": len(s1), "s1_on_surface": placed,
              "s2_points": len(s2),
              "deformation": deform_report.summary(), "mouth_interior": mouth and vars(mouth),
              "texture": texture_report}
    landmarks = {k: vertices[i] for k, i in deform_report.labels.items()}
    return Result(_textured_mesh(textured), cameras, s1, s2, landmarks, deform_report.head_frame, report,
                  sightings, photos)


def _describe_deformation(deformed) -> str:
    vertices, _, report, mouth = deformed
    c = report.cavity
    return (f"{len(vertices)} vertices; S2: {c.moved} moved, {c.inserted} inserted, "
            f"{c.n_points - c.moved - c.inserted} rejected"
            + (f"; mouth interior {mouth.vertices} vertices" if mouth else ""))


def _deviation(std: float) -> str:
    """' ± std' of an estimated focal length (Gauss-Newton), '' for one held."""
    return f" ± {std:.1f}" if np.isfinite(std) else ""


def _describe_tracks(tracks, image_size: tuple) -> str:
    s1 = sum(label is not None for label in tracks.labels)
    size = getattr(tracks.report.s2, "size", ()) if tracks.report else ()
    reduced = f" (tracked reduced to {size[0]}x{size[1]})" if size and max(size) < max(image_size) else ""
    return f"{s1} S1 labels, {len(tracks.labels) - s1} S2 tracks, {len(tracks.view)} sightings{reduced}"


def _check_labels(clicks: Features, source) -> None:
    """The deformation needs every band-boundary label (eye corners, nose tip, mouth corners);
    where the detector found them in no view (every photograph turned away from them), say
    how to get them."""
    needed = [label for labels in BAND_BOUNDARIES.values() for label in labels]
    missing = [label for label in needed if label not in clicks.points]
    if missing:
        advice = ("; the face detector found them in no view: add a photograph facing the camera, or click them "
                  "(features.json)" if clicks.detected() else "")
        raise InputError(source, f"too few labels: {', '.join(missing)} missing (needed: {', '.join(needed)})"
                                 + advice)


def _size(photos: dict[str, np.ndarray]) -> tuple[int, int]:
    h, w = next(iter(photos.values())).shape[:2]
    return w, h


def _points(calibration, tracks, size, params: ReconstructParams
            ) -> tuple[dict[str, np.ndarray], np.ndarray, Observations]:
    """S1 label -> (3,) triangulated from the calibrated cameras with the clicks' own
    threshold (`calib.labelled`; the clicks taken back through any lens distortion), S2
    (n, 3) from the calibration filtered by error, and the inlying sightings of those
    points as the photographs hold them (track: index into S1 then S2)."""
    X, err = calibration.points, calibration.point_errors
    seen = tracks.observations()
    names = [label for label in tracks.labels if label is not None]
    labelled = triangulate_labelled(calibration.K, calibration.R, calibration.t,
                                    seen.with_xy(calibration.undistort(seen.xy)), len(names), size, params.labelled)
    found = np.isfinite(labelled.points[:, 0])
    s1 = {label: labelled.points[i] for i, label in enumerate(names) if found[i]}
    unlabelled = np.arange(len(X)) >= len(names)
    keep = unlabelled & np.isfinite(X).all(axis=1) & (np.nan_to_num(err, nan=np.inf) <= params.max_point_error_px)
    inlying = seen.select(calibration.inliers)
    keep[keep] &= triangulation_angles(X, calibration.R, calibration.t, inlying)[keep] >= params.min_s2_angle_deg
    if len(s1) < 4:
        raise DegenerateInputError("features", f"only {len(s1)} labelled points were reconstructed; need 4")
    index = np.full(len(X), -1)
    index[np.flatnonzero(found)], index[keep] = np.arange(len(s1)), len(s1) + np.arange(int(keep.sum()))
    used = np.where(seen.track < len(names), labelled.inliers, calibration.inliers) & (index[seen.track] >= 0)
    return s1, X[keep], Observations(seen.view[used], index[seen.track[used]], seen.xy[used])


def _nose_tip_on_surface(s1, s2, cameras: Cameras, clicks: Features) -> tuple[dict, dict, list]:
    """S1 with a detected nose tip moved onto the S2 points (`landmarks.surface`), or with
    one that was not reconstructed (its sightings too far apart: the deformation needs it)
    found there; {label: distance moved} for a moved tip; warnings. A reconstructed
    clicked tip stays as triangulated."""
    centres = np.array([view.centre for view in cameras.views.values()])
    start = nose_tip_start(s1)
    if "nose_tip" not in s1 and start is not None:
        found, moved = nose_tip_on_points({**s1, "nose_tip": start}, s2, centres)
        if moved is None:
            return s1, {}, []
        return found, {}, ["the nose tip's sightings lay too far apart to reconstruct it; it was placed on the "
                           "face's points instead (the most forward ones between the eyes and the mouth)"]
    if "nose_tip" not in clicks.detected():
        return s1, {}, []
    placed, moved = nose_tip_on_points(s1, s2, centres)
    return placed, ({} if moved is None else {"nose_tip": moved}), []


def triangulation_angles(points: np.ndarray, R: np.ndarray, t: np.ndarray, sightings: Observations) -> np.ndarray:
    """(m,) degrees: for each point (m, 3) the angle between the rays to it from the
    first and the last of the views (in turning order) that see it in `sightings`; 0 for
    a point seen once or not at all."""
    centres = -np.einsum("vji,vj->vi", R, t)
    n = len(points)
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, -1)
    np.minimum.at(first, sightings.track, sightings.view)
    np.maximum.at(last, sightings.track, sightings.view)
    seen = (last > first) & np.isfinite(points).all(axis=1)
    a = points[seen] - centres[first[seen]]
    b = points[seen] - centres[last[seen]]
    cosine = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    angles = np.zeros(n)
    angles[seen] = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    return angles


def _deform(generic, s1, s2, params, mouth_interior: bool, detected: Collection[str]):
    mesh, report = deform(generic, s1, s2, params=params, free_labels=detected)
    mouth = None
    if mouth_interior:
        vertices = np.asarray(mesh.vertices)
        mesh, mouth = add_mouth_interior(mesh, {label: vertices[i] for label, i in report.labels.items()},
                                         load_mouth_interior())
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy(), report, mouth


def _texture(mesh, cameras, photos, head_frame, params):
    textured, report = cylindrical_texture(mesh, cameras, photos, head_frame, params)
    return _mesh_arrays(textured), report


def _mesh_arrays(mesh) -> dict:
    return {"vertices": np.asarray(mesh.vertices).copy(), "triangles": np.asarray(mesh.triangles).copy(),
            "uvs": np.asarray(mesh.triangle_uvs).copy(), "texture": np.asarray(mesh.textures[0]).copy(),
            "colors": np.asarray(mesh.vertex_colors).copy()}


def _textured_mesh(arrays: dict) -> o3d.geometry.TriangleMesh:
    mesh = make_mesh(arrays["vertices"], arrays["triangles"])
    mesh.triangle_uvs = o3d.utility.Vector2dVector(arrays["uvs"])
    mesh.textures = [o3d.geometry.Image(np.ascontiguousarray(arrays["texture"]))]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(arrays["triangles"]), np.int32))
    mesh.vertex_colors = o3d.utility.Vector3dVector(arrays["colors"])
    return mesh


def _fingerprint(photos: dict[str, np.ndarray], clicks: Features) -> str:
    digest = hashlib.sha256()
    for name in sorted(photos):
        digest.update(name.encode())
        digest.update(hashlib.sha256(photos[name].tobytes()).digest())
    for label in sorted(clicks.points):
        for view, xy in sorted(clicks.points[label].items()):
            digest.update(f"{label}{view}{xy[0]:.6f},{xy[1]:.6f}".encode())
    return digest.hexdigest()


class _StageRunner:
    """Runs stages in order with a progress line each; keeps their results in
    `cache_dir` and, with `resume`, reuses those whose inputs have not changed."""

    def __init__(self, cache_dir: Path | None, resume: bool, say, fingerprint: str):
        self.cache_dir, self.resume, self.say = cache_dir, resume, say
        self.key, self.timings = fingerprint, {}

    def __call__(self, name: str, depends, compute, describe):
        self.key = hashlib.sha256((self.key + name + repr(depends)).encode()).hexdigest()
        number = f"[{STAGES.index(name) + 1}/{len(STAGES)}] {name}"
        cached = self._load(name)
        if cached is not None:
            self.say(f"{number}: resumed from {self.cache_dir / (name + '.pkl')}")
            self.timings[name] = {"seconds": 0.0, "resumed": True}
            return cached
        self.say(f"{number} ...")
        start = time.perf_counter()
        value = compute()
        seconds = time.perf_counter() - start
        self.timings[name] = {"seconds": seconds, "resumed": False}
        self.say(f"{number}: {describe(value)} ({seconds:.1f} s)")
        self._store(name, value)
        return value

    def _load(self, name: str):
        path = None if self.cache_dir is None else self.cache_dir / f"{name}.pkl"
        if not (self.resume and path is not None and path.is_file()):
            return None
        try:
            key, value = pickle.loads(path.read_bytes())
        except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, ImportError):
            return None
        return value if key == self.key else None

    def _store(self, name: str, value) -> None:
        if self.cache_dir is None:
            return
        from .io import atomic_path
        with atomic_path(self.cache_dir / f"{name}.pkl") as tmp:
            tmp.write_bytes(pickle.dumps((self.key, value)))


def write_outputs(result: Result, out: Path, protect=(), snapshot_size: int = 480) -> dict[str, Path]:
    """Write every output of DESIGN.md into `out`, atomically, in the reconstruction's
    frame: head.obj (+ .mtl, _texture.png), head.ply, head.glb, cameras.json,
    points_s1.ply, points_s2.ply, landmarks.json (the labelled vertices), report.json,
    snapshots/ (front, three-quarter, profile, textured and plain, in the head frame),
    colmap/ (the calibration and the S1 and S2 tracks as a COLMAP text model), report.html
    (the browser report: 3D view, photo overlays, calibration, stages)."""
    from .evaluation.figures import view_row
    from .io import (Landmarks, jsonable, remove_stale_temporaries, write_cameras, write_image, write_json,
                     write_landmarks, write_mesh, write_point_cloud)
    out = Path(out)
    remove_stale_temporaries(out, OUTPUT_NAMES)
    remove_stale_temporaries(out / "snapshots", ("textured.png", "shape.png"))
    written = {"obj": write_mesh(out / "head.obj", result.mesh, protect),
               "ply": write_mesh(out / "head.ply", result.mesh, protect),
               "glb": write_mesh(out / "head.glb", result.mesh, protect),
               "cameras": write_cameras(out / "cameras.json", result.cameras, protect),
               "points_s1": write_point_cloud(out / "points_s1.ply", np.array(list(result.s1.values())), protect=protect),
               "points_s2": write_point_cloud(out / "points_s2.ply", result.s2.reshape(-1, 3), protect=protect),
               "landmarks": write_landmarks(out / "landmarks.json", Landmarks(result.landmarks, "reconstruction"), protect)}
    local = o3d.geometry.TriangleMesh(result.mesh)
    local.vertices = o3d.utility.Vector3dVector(result.head_frame.inverse().apply(np.asarray(result.mesh.vertices)))
    V = np.asarray(local.vertices)
    centre, radius = (V.min(0) + V.max(0)) / 2, float(np.linalg.norm(V.max(0) - V.min(0)) / 2)
    plain = o3d.geometry.TriangleMesh(local.vertices, local.triangles)
    for name, mesh in (("textured", local), ("shape", plain)):
        written[f"snapshot_{name}"] = write_image(out / "snapshots" / f"{name}.png",
                                                  view_row(mesh, centre, radius, snapshot_size), protect)
    written["report"] = write_json(out / "report.json", jsonable(result.report), protect)
    if result.sightings is not None:
        from .outputs.colmap_text import COLMAP_FILES, write_colmap_text
        remove_stale_temporaries(out / "colmap", COLMAP_FILES)
        points = np.vstack([np.array(list(result.s1.values())).reshape(-1, 3), result.s2.reshape(-1, 3)])
        for name, path in write_colmap_text(out / "colmap", result.cameras, points, result.sightings,
                                            len(result.s1), protect).items():
            written[f"colmap_{name}"] = path
    from .report import reconstruction_page, write_subject_report
    page = reconstruction_page(result, title=f"o3dface reconstruction: {out.resolve().name}")
    written["report_html"] = write_subject_report(out / "report.html", page, protect)
    return written
