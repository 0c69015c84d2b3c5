"""Synthetic subjects and rendered datasets with exact ground truth.

A subject is a textured head in the head frame (Y up, +Z out of the face) with its
ground-truth surface and landmarks: the bundled scan (`sample`), a folder of the same
layout, or a new person from the ICT identity modes (`ict:SEED`). A dataset shows the
head turning about the vertical axis in front of a fixed camera (the paper's
acquisition, Section 2): equivalently the camera orbits the fixed head, so the
cameras are written in the scan's frame and project the scan's points onto the images.
Views are ray cast (`render.raycast`): exact, deterministic and never stalls.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from ..errors import InputError, OutputError
from ..head import ASSETS
from ..io import (Cameras, Features, Landmarks, View, check_output_folder, jsonable, read_landmarks, read_mesh,
                  write_cameras, write_features, write_image, write_json, write_landmarks, write_mesh)
from ..labels import LABELS
from ..raycasting import first_hits, mesh_scene
from ..render import RenderParams, intrinsics, orbit_pose, raycast
from .background import cluttered_room
from .conditions import PLAIN, CaptureConditions
from .person import expression_weights, head_motion
from .sensor import draw_settings, photograph

SAMPLE_DIR = ASSETS / "sample" / "lee_perry_smith"
OUTPUT_NAMES = frozenset({"images", "cameras.json", "features.json", "landmarks.json", "scan.ply", "synth.json"})


@dataclass(frozen=True)
class Subject:
    """A head to photograph: `mesh` the textured surface the camera sees, `scan` the
    ground-truth surface (same frame), `landmarks` on it (with head_height), `sources`
    the files or folders it was read from (never overwritten). A subject that can change
    its expression has `blendshapes` (names, (k, n, 3) offsets of `mesh`'s vertices) and
    its labels' `landmark_vertices`."""
    name: str
    mesh: o3d.geometry.TriangleMesh
    scan: o3d.geometry.TriangleMesh
    landmarks: Landmarks
    sources: tuple[Path, ...] = ()
    blendshapes: tuple[tuple[str, ...], np.ndarray] | None = None
    landmark_vertices: dict[str, int] | None = None


@dataclass(frozen=True)
class SynthParams:
    """A dataset: `views` images with the head's yaw spread evenly over [-yaw_deg, +yaw_deg]
    (positive shows the subject's left side); the camera looks down from `pitch_deg`
    above; Gaussian click noise of `noise_px` pixels (std per coordinate) drawn with
    `seed`; `size` (w, h) pixels; a `focal_mm` lens (35 mm equivalent) with the head
    filling `fill` of the image height; `capture` the conditions of a real photograph
    (capture.conditions; exact unlit renders by default), drawn with `seed` too."""
    views: int = 9
    yaw_deg: float = 40.0
    pitch_deg: float = 0.0
    noise_px: float = 0.0
    size: tuple[int, int] = (640, 480)
    seed: int = 0
    focal_mm: float = 50.0
    fill: float = 0.6
    capture: CaptureConditions = PLAIN

    def check(self) -> None:
        """Raise InputError naming the option that is out of range."""
        if not 1 <= self.views <= 100:
            raise InputError("--views", f"must be between 1 and 100, got {self.views}")
        if not 0 <= self.yaw_deg <= 90:
            raise InputError("--yaw", f"must be between 0 and 90 degrees, got {self.yaw_deg:g}")
        if not -30 <= self.pitch_deg <= 30:
            raise InputError("--pitch", f"must be between -30 and 30 degrees, got {self.pitch_deg:g}")
        if not (0 <= self.noise_px <= 50 and np.isfinite(self.noise_px)):
            raise InputError("--noise", f"must be between 0 and 50 pixels, got {self.noise_px:g}")
        if min(self.size) < 16 or max(self.size) > 8192:
            raise InputError("--size", f"each side must be between 16 and 8192 pixels, got {self.size}")
        if not 0.1 <= self.fill <= 1.0 or self.focal_mm <= 0:
            raise InputError("fill/focal_mm", "fill must be in [0.1, 1] and focal_mm positive")
        self.capture.check()


# ---------------------------------------------------------------- subjects
def load_subject(spec: str) -> Subject:
    """`sample`, `ict:SEED` or the path of a folder with `head.obj` (textured),
    `landmarks.json` and optionally `scan.ply` (defaults to the head mesh)."""
    if spec == "sample":
        return subject_from_folder(SAMPLE_DIR, "sample")
    if spec.startswith("ict:"):
        try:
            seed = int(spec[4:])
        except ValueError:
            raise InputError("--subject", f"ict:SEED needs an integer seed, got {spec!r}") from None
        return ict_subject(seed)
    return subject_from_folder(Path(spec), spec)


def subject_from_folder(folder: Path, name: str) -> Subject:
    """A subject in the sample's layout: `head.obj` (+ material, texture), `landmarks.json`,
    optional `scan.ply`."""
    if not folder.is_dir():
        raise InputError(folder, "subject folder not found (expected head.obj and landmarks.json in it)")
    landmarks = read_landmarks(folder / "landmarks.json")
    missing = [label for label in LABELS if label not in landmarks.points]
    if missing:
        raise InputError(folder / "landmarks.json", f"missing labels: {', '.join(missing)}")
    mesh = read_mesh(folder / "head.obj")
    scan = read_mesh(folder / "scan.ply") if (folder / "scan.ply").is_file() else mesh
    if landmarks.head_height is None:
        top = np.asarray(scan.vertices)[:, 1].max()
        landmarks = Landmarks(landmarks.points, landmarks.units, float(top - landmarks.points["chin"][1]))
    return Subject(name, mesh, scan, landmarks, (folder.resolve(),))


# ---------------------------------------------------------------- datasets
def make_dataset(subject: Subject, out_dir: str | Path, params: SynthParams = SynthParams(),
                 progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Render `subject` as `params` asks and write the dataset (DESIGN.md) into `out_dir`:
    images/, cameras.json, features.json, landmarks.json, scan.ply (the reference
    view's shape: the view nearest the front) and synth.json (every condition, and
    what was drawn for each view). Returns {what: path}."""
    params.check()
    out, capture, protect = Path(out_dir), params.capture, subject.sources
    rng = np.random.default_rng(params.seed)
    noise = rng.normal(0.0, params.noise_px, size=(params.views, len(LABELS), 2))
    # the expressions draw from a stream of their own: a capture with and without them
    # turns, sways and is lit the same way, so that what they cost is measured alone
    room_rng, person_rng, shot_rng, click_rng, expression_rng = np.random.default_rng([params.seed, 1]).spawn(5)
    names = view_names(params, click_rng)
    prepare_output_folder(out, names)
    subject = with_texture_scale(subject, capture.texture_scale)
    weights = _expressions(subject, capture, params.views, expression_rng)
    yaws = _view_yaws(params)
    reference = int(np.argmin(np.abs(yaws)))
    scan, landmarks = _shape_truth(subject, None if weights is None else weights[reference])
    motion = head_motion(capture, params.views, landmarks.head_height, person_rng)
    cameras = dataset_cameras(landmarks, scan, params, names, motion[:2])
    room = cluttered_room(params.size, room_rng) if capture.background == "clutter" else None
    points: dict[str, dict[str, np.ndarray]] = {label: {} for label in LABELS}
    shots = {}
    for i, name in enumerate(names):
        mesh, seen_landmarks = (subject.mesh, landmarks) if weights is None else _shaped(subject, weights[i])
        view = cameras.views[name]
        rendering = raycast(mesh, cameras.K, view.R, view.t, RenderParams(params.size, lit=False), cameras.distortion)
        settings = draw_settings(capture, shot_rng)
        image = photograph(rendering, room, capture, settings, shot_rng)
        write_image(out / "images" / name, image, protect, jpeg_quality=capture.jpeg_quality or 95,
                    focal_35mm=focal_35mm(cameras) if capture.exif else None)
        clicks = visible_clicks(seen_landmarks, cameras, name, mesh_scene(mesh))
        for label, xy in clicks.items():
            points[label][name] = np.clip(xy + noise[i, LABELS.index(label)], -0.5, np.array(params.size) - 0.5)
        shots[name] = {"turn_index": i, "yaw_deg": float(yaws[i]), "exposure_gain": settings.gain,
                       "white_balance": settings.white_balance, "pitch_roll_deg": motion[2][i],
                       "translation": motion[1][i],
                       "expression": {} if weights is None else
                       {n: float(w) for n, w in zip(subject.blendshapes[0], weights[i]) if w > 0}}
        if progress:
            progress(f"view {i + 1}/{params.views} ({name}, yaw {shots[name]['yaw_deg']:+.1f} deg): "
                     f"{len(clicks)}/{len(LABELS)} labels visible")
    outliers = add_click_outliers(points, capture.click_outliers, click_rng, params.size)
    # a label seen in one view only cannot be triangulated: features.json leaves it out
    features = Features(params.size, {label: per_view for label, per_view in points.items() if len(per_view) >= 2})
    record = {"subject": subject.name, "params": {k: v for k, v in vars(params).items() if k != "capture"},
              "conditions": vars(capture), "reference_view": names[reference], "views": shots,
              "click_outliers": outliers, "expressions_applied": weights is not None,
              "background": "procedural room (o3dface.capture.background)" if room is not None else "white"}
    return {"images": out / "images",
            "cameras": write_cameras(out / "cameras.json", cameras, protect),
            "features": write_features(out / "features.json", features, protect),
            "landmarks": write_landmarks(out / "landmarks.json", landmarks, protect),
            "scan": write_mesh(out / "scan.ply", scan, protect),
            "synth": write_json(out / "synth.json", jsonable(record), protect)}


def view_names(params: SynthParams, rng: np.random.Generator) -> list[str]:
    """File names in turning order: view_XX, or camera-style IMG_NNNN numbered in a
    shuffled order (`capture.shuffle_names`); .jpg when JPEG is asked."""
    ext = params.capture.image_extension
    if not params.capture.shuffle_names:
        return [f"view_{i:02d}{ext}" for i in range(params.views)]
    first = int(rng.integers(1000, 9000 - params.views))
    return [f"IMG_{first + k:04d}{ext}" for k in rng.permutation(params.views)]


def add_click_outliers(points: dict[str, dict[str, np.ndarray]], count: int, rng: np.random.Generator,
                       size: tuple[int, int]) -> list[dict]:
    """Move `count` of the clicks 10-30 px off in random directions (as users misclick), in
    place; return what was moved."""
    clicks = [(label, view) for label, per_view in points.items() for view in sorted(per_view)]
    moved = []
    for k in rng.choice(len(clicks), size=min(count, len(clicks)), replace=False) if count else []:
        label, view = clicks[k]
        angle, distance = rng.uniform(0, 2 * np.pi), rng.uniform(10.0, 30.0)
        offset = distance * np.array([np.cos(angle), np.sin(angle)])
        points[label][view] = np.clip(points[label][view] + offset, -0.5, np.array(size) - 0.5)
        moved.append({"label": label, "view": view, "offset_px": offset})
    return moved


def with_texture_scale(subject: Subject, scale: float) -> Subject:
    """The subject with its texture's resolution reduced by `scale` (area-averaged, then
    brought back to size bilinearly: a low-resolution, blurry skin)."""
    if scale >= 1.0 or not subject.mesh.has_textures():
        return subject
    texture = np.asarray(subject.mesh.textures[0])
    h, w = texture.shape[:2]
    small = cv2.resize(texture, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    mesh = o3d.geometry.TriangleMesh(subject.mesh)
    mesh.textures = [o3d.geometry.Image(np.ascontiguousarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)))]
    return replace(subject, mesh=mesh)


def focal_35mm(cameras: Cameras) -> int:
    """The 35 mm equivalent focal length of `cameras` in whole millimetres, as EXIF holds
    it: the focal length over the image's diagonal, times the 43.27 mm diagonal of 35 mm film."""
    return int(round(cameras.K[0, 0] * np.hypot(36.0, 24.0) / np.hypot(*cameras.size)))


def _expressions(subject: Subject, capture: CaptureConditions, views: int, rng) -> np.ndarray | None:
    """(views, k) blendshape weights, or None when none are asked or the subject has none."""
    if not capture.expressions or subject.blendshapes is None:
        return None
    return expression_weights(capture, list(subject.blendshapes[0]), views, rng)


def _shaped(subject: Subject, weights: np.ndarray) -> tuple[o3d.geometry.TriangleMesh, Landmarks]:
    """The subject's mesh and landmarks with blendshape `weights` (k,) applied."""
    V = np.asarray(subject.mesh.vertices) + np.tensordot(weights, subject.blendshapes[1], axes=1)
    mesh = o3d.geometry.TriangleMesh(subject.mesh)
    mesh.vertices = o3d.utility.Vector3dVector(V)
    mesh.compute_vertex_normals()
    points = {label: V[i].copy() for label, i in subject.landmark_vertices.items()}
    top = float(np.asarray(subject.scan.vertices)[:, 1].max())
    return mesh, Landmarks(points, subject.landmarks.units, top - float(points["chin"][1]))


def _shape_truth(subject: Subject, weights: np.ndarray | None) -> tuple[o3d.geometry.TriangleMesh, Landmarks]:
    """The ground truth of the reference view: the subject's scan and landmarks, or, with
    an expression, the scan's facets on that shape (a scan's vertices are the head's:
    `range_scan_surface` keeps a subset) and its landmarks."""
    if weights is None:
        return subject.scan, subject.landmarks
    mesh, landmarks = _shaped(subject, weights)
    gap, index = cKDTree(np.asarray(subject.mesh.vertices)).query(np.asarray(subject.scan.vertices))
    if gap.max() > 1e-9 * landmarks.head_height:
        return range_scan_surface(mesh), landmarks
    scan = o3d.geometry.TriangleMesh(subject.scan)
    scan.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices)[index])
    scan.compute_vertex_normals()
    return scan, landmarks


def dataset_cameras(landmarks: Landmarks, scan: o3d.geometry.TriangleMesh, params: SynthParams,
                    names: list[str] | None = None, motion: tuple[np.ndarray, np.ndarray] | None = None) -> Cameras:
    """Ground-truth cameras in the scan frame: one K, and the camera orbiting the head
    about the vertical axis through the head's centre (the head turning the other way).
    `motion` (rotations (n, 3, 3), translations (n, 3), camera axes) moves the head about
    its centre in each view; the radial distortion asked for is written with them."""
    K, target, distance = framing(landmarks, scan, params)
    names = names or [f"view_{i:02d}.png" for i in range(params.views)]
    views = {}
    for i, yaw in enumerate(_view_yaws(params)):
        R, t = orbit_pose(target, distance, yaw, params.pitch_deg)
        if motion is not None:  # x_cam = Q (R (X - c)) + R c + t + d: the head turned by Q, moved by d
            Q, d = motion[0][i], motion[1][i]
            R, t = Q @ R, R @ target + t + d - Q @ R @ target
        views[names[i]] = View(R, t)
    k = params.capture.distortion
    extra = {"distortion": {"model": "radial", "k": list(k)}} if any(k) else {}
    return Cameras(tuple(params.size), K, views, extra)


def framing(landmarks: Landmarks, scan: o3d.geometry.TriangleMesh,
            params: SynthParams) -> tuple[np.ndarray, np.ndarray, float]:
    """The fixed camera: K (3, 3), the point it looks at (3,) (on the turning axis, halfway
    up the head, x and z at the centre of the head's bounding box above the chin) and its
    distance from it, so that the head height fills `params.fill` of the image height."""
    K = intrinsics(params.size, params.focal_mm)
    V = np.asarray(scan.vertices)
    chin_y = landmarks.points["chin"][1]
    head = V[V[:, 1] >= chin_y]
    lo, hi = head.min(axis=0), head.max(axis=0)
    target = np.array([(lo[0] + hi[0]) / 2, chin_y + landmarks.head_height / 2, (lo[2] + hi[2]) / 2])
    return K, target, float(K[1, 1] * landmarks.head_height / (params.fill * params.size[1]))


def visible_clicks(landmarks: Landmarks, cameras: Cameras, view: str, scene: o3d.t.geometry.RaycastingScene,
                   tolerance: float = 0.02) -> dict[str, np.ndarray]:
    """label -> exact pixel (2,) of the landmarks `view` sees: in front of the camera,
    inside the image, and not behind the rendered surface. The depth test casts the ray
    of the landmark's own (sub-pixel) position into `scene`, the rendered mesh: a
    landmark is hidden when the surface there is nearer than it by more than `tolerance`
    x head height (a rounded pixel's depth would be off by the slope across a pixel)."""
    labels = [label for label in LABELS if label in landmarks.points]
    X = np.array([landmarks.points[label] for label in labels])
    v = cameras.views[view]
    pix = cameras.project(view, X)
    w, h = cameras.size
    inside = ((X @ v.R[2] + v.t[2]) > 0) & np.all((pix >= -0.5) & (pix <= [w - 0.5, h - 0.5]), axis=1)
    direction = X - v.centre
    rays = np.hstack([np.broadcast_to(v.centre, X.shape), direction]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # 1 at the landmark
    margin = tolerance * landmarks.head_height / np.linalg.norm(direction, axis=1)
    visible = inside & ~(t_hit < 1.0 - margin)
    return {label: pix[i] for i, label in enumerate(labels) if visible[i]}


def prepare_output_folder(out: Path, names: list[str]) -> None:
    """Refuse a path that is a file, or a non-empty folder that is not a previous synth
    output; in a previous output, remove the view images this run will not rewrite."""
    check_output_folder(out)
    if not out.exists():
        return
    entries = {p.name for p in out.iterdir()}
    if entries and not (entries <= OUTPUT_NAMES and (out / "cameras.json").is_file()):
        raise OutputError(f"{out}: folder is not empty and is not a synth output; refusing to write into it")
    for stale in (out / "images").glob("*"):
        if stale.is_file() and stale.name not in names:
            stale.unlink()


def _view_yaws(params: SynthParams) -> np.ndarray:
    return np.linspace(-params.yaw_deg, params.yaw_deg, params.views) if params.views > 1 else np.zeros(1)


# ---------------------------------------------------------------- ICT identities
ICT_DIR = ASSETS / "ict"
SKIN_LIGHT, SKIN_DARK = np.array([0.93, 0.76, 0.66]), np.array([0.40, 0.26, 0.19])
HAIR_DARK, HAIR_LIGHT = np.array([0.07, 0.05, 0.04]), np.array([0.50, 0.38, 0.24])
IRIS_COLOURS = np.array([[0.30, 0.18, 0.09], [0.45, 0.33, 0.16], [0.28, 0.42, 0.55], [0.40, 0.45, 0.45]])


@dataclass(frozen=True)
class IctParams:
    """An ICT identity: coefficients c_k ~ N(0, spread^2), clipped at 2.5 spread (a unit
    c_0 moves the head by 0.47 cm rms, c_39 by 0.02 cm); the skin texture's `texture_size`
    (w, h) for the whole UV atlas."""
    spread: float = 1.5
    texture_size: tuple[int, int] = (2048, 1024)


def ict_subject(seed: int, params: IctParams = IctParams()) -> Subject:
    """A new person from the ICT identity modes: head = generic + sum_k c_k delta_k, its eye
    and mouth openings capped, a procedural skin drawn with `seed`; units cm. Its scan is
    what a range scanner sees of it (`range_scan_surface`), as for the sample."""
    model = _ict_model()
    shape_rng, skin_rng = np.random.default_rng(seed).spawn(2)
    coeffs = np.clip(shape_rng.normal(0.0, params.spread, len(model["deltas"])), -2.5 * params.spread, 2.5 * params.spread)
    V = model["vertices"] + np.tensordot(coeffs, model["deltas"], axes=1)
    vertices, triangles, uvs = _cap_openings(V, model, params.texture_size)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    mesh.triangle_uvs = o3d.utility.Vector2dVector(uvs.reshape(-1, 2))
    mesh.textures = [o3d.geometry.Image(skin_texture(skin_rng, model, params.texture_size))]
    mesh.triangle_material_ids = o3d.utility.IntVector(np.zeros(len(triangles), np.int32))
    mesh.compute_vertex_normals()
    points = {label: V[index].copy() for label, index in model["labels"].items()}
    landmarks = Landmarks(points, "cm", float(V[:, 1].max() - points["chin"][1]))
    deltas = model["expression_deltas"]
    caps = np.stack([deltas[:, loop].mean(axis=1) for loop in model["caps"]], axis=1)  # the caps' centres follow their loops
    return Subject(f"ict:{seed}", mesh, range_scan_surface(mesh), landmarks, (ICT_DIR.resolve(),),
                   (model["expression_names"], np.concatenate([deltas, caps], axis=1)), dict(model["labels"]))


def range_scan_surface(surface: o3d.geometry.TriangleMesh, max_pitch_deg: float = 10.0,
                       n_yaw: int = 180, n_pitch: int = 7) -> o3d.geometry.TriangleMesh:
    """The part of the closed surface a cylindrical range scanner sees, as in the paper's
    Cyberware ground truth: facets that some ray from outside, within `max_pitch_deg` of
    horizontal, reaches. The eye sockets behind closed lids and the inside of the mouth
    and nostrils go (no photograph sees them either); so does whatever is left
    disconnected from the head."""
    V, F = np.asarray(surface.vertices), np.asarray(surface.triangles)
    yaw, pitch = np.meshgrid(np.radians(np.arange(n_yaw) * 360.0 / n_yaw),
                             np.radians(np.linspace(-max_pitch_deg, max_pitch_deg, n_pitch)))
    yaw, pitch = yaw.ravel(), pitch.ravel()
    directions = np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], 1)
    centroids = V[F].mean(axis=1)
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lift = 1e-4 * np.linalg.norm(np.ptp(V, axis=0))
    scene, seen = mesh_scene(surface), np.zeros(len(F), bool)
    for start in range(16):  # interleaved rounds of directions: most facets escape in the first
        unseen = np.flatnonzero(~seen)
        facet, ray = np.nonzero(normals[unseen] @ directions[start::16].T > 0.05)
        facet, ray = unseen[facet], start + 16 * ray
        escapes = np.isinf(first_hits(scene, centroids[facet] + lift * normals[facet], directions[ray]))
        seen[facet[escapes]] = True
    visible = o3d.geometry.TriangleMesh(surface)
    visible.remove_triangles_by_mask(~seen)
    while True:  # keep the head's component, and no vertex where two fans only touch
        component, sizes, _ = visible.cluster_connected_triangles()
        visible.remove_triangles_by_mask(np.asarray(component) != int(np.argmax(sizes)))
        pinched = np.asarray(visible.get_non_manifold_vertices())
        if len(pinched) == 0:
            break
        visible.remove_triangles_by_mask(np.isin(np.asarray(visible.triangles), pinched).any(axis=1))
    visible.remove_unreferenced_vertices()
    visible.compute_vertex_normals()
    return visible


def read_obj_in_order(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A triangle OBJ -> vertices (n, 3), texture coordinates (k, 2) (OBJ's: v up), and per
    triangle vertex and UV indices (m, 3) each, 0-based, all in the file's order (Open3D's
    reader splits vertices at UV seams)."""
    lines = path.read_text().splitlines()
    V = np.array([l.split()[1:4] for l in lines if l.startswith("v ")], float)
    VT = np.array([l.split()[1:3] for l in lines if l.startswith("vt ")], float)
    corners = np.array([[c.split("/")[:2] for c in l.split()[1:4]] for l in lines if l.startswith("f ")], int)
    return V, VT, corners[..., 0] - 1, corners[..., 1] - 1


_ICT_CACHE: dict = {}


def _ict_model() -> dict:
    """The run-time ICT assets (read once): generic vertices, triangles, corner UVs
    (Open3D's: u in [0, 1], v from the top), identity deltas, caps, label vertices, masks."""
    if not _ICT_CACHE:
        required = ["generic_neutral_face_headneck.obj", "identity_modes.npz", "labels.json", "skin_masks.png",
                    "expressions.npz"]
        for name in required:
            if not (ICT_DIR / name).is_file():
                raise InputError(ICT_DIR / name, "ICT asset missing; rebuild with scripts/build_ict_assets.py")
        V, VT, Fv, Ft = read_obj_in_order(ICT_DIR / required[0])
        modes = np.load(ICT_DIR / required[1])
        masks = cv2.imread(str(ICT_DIR / required[3]), cv2.IMREAD_UNCHANGED)
        expressions = np.load(ICT_DIR / required[4])
        _ICT_CACHE.update(
            vertices=V, triangles=Fv, uvs=np.stack([VT[Ft, 0] / 2, 1 - VT[Ft, 1]], axis=-1),
            deltas=modes["deltas"].astype(np.float64), squares=modes["cap_squares"],
            caps=[modes["cap_right_eye"], modes["cap_left_eye"], modes["cap_mouth"]],
            labels=json.loads((ICT_DIR / required[2]).read_text())["vertex_indices"],
            masks=cv2.cvtColor(masks, cv2.COLOR_BGRA2RGBA).astype(np.float32) / 255.0,
            expression_names=tuple(str(n) for n in expressions["names"]),
            expression_deltas=expressions["deltas"].astype(np.float64))
    return _ICT_CACHE


def _cap_openings(V: np.ndarray, model: dict, texture_size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Close the eye and mouth openings with fans about their centroids: vertices (n + 3, 3),
    triangles (m + caps, 3), corner UVs (m + caps, 3, 2) mapping each cap frontally into
    its UV square (1.2 x the opening's width across)."""
    w, h = texture_size
    vertices, triangles, uvs = [V], [model["triangles"]], [model["uvs"]]
    for k, (loop, (u0, v0, side)) in enumerate(zip(model["caps"], model["squares"])):
        centre_index = len(V) + k
        vertices.append(V[loop].mean(axis=0, keepdims=True))
        triangles.append(np.column_stack([np.roll(loop, -1), loop, np.full(len(loop), centre_index)]))
        generic = model["vertices"][loop]
        offset = (generic - generic.mean(axis=0))[:, :2] / (1.2 * np.ptp(generic[:, 0]))  # in square sides
        centre_uv = np.array([u0 + side * h / w / 2, v0 + side / 2])
        ring = centre_uv + offset * [side * h / w, -side]
        uvs.append(np.stack([np.roll(ring, -1, axis=0), ring, np.broadcast_to(centre_uv, ring.shape)], axis=1))
    return np.vstack(vertices), np.vstack(triangles), np.concatenate(uvs)


def skin_texture(rng: np.random.Generator, model: dict, size: tuple[int, int]) -> np.ndarray:
    """A procedural albedo (h, w, 3) uint8 in the ICT UV atlas: a skin tone drawn from a
    light-to-dark range, low-contrast multiplicative noise at four scales (pores to
    blotches, 2-3.5 % each, like real skin's weak texture), redder cheeks and nose, lips,
    eyebrows and optional stubble from the baked masks, and eyes and mouth in the cap squares."""
    w, h = size
    lips, brows, beard, red = np.moveaxis(cv2.resize(model["masks"], (w, h), interpolation=cv2.INTER_LINEAR), -1, 0)
    tone = SKIN_LIGHT + rng.uniform() * (SKIN_DARK - SKIN_LIGHT)
    tone = tone * (1 + rng.normal(0.0, 0.03, 3))
    hair = np.minimum(HAIR_DARK + rng.uniform() ** 2 * (HAIR_LIGHT - HAIR_DARK), 0.45 * tone)
    detail = sum(a * _smooth_noise(rng, (h, w), s) for s, a in ((2, 0.035), (6, 0.025), (24, 0.02), (96, 0.025)))
    skin = tone * (1 + detail)[..., None]
    skin *= 1 - (rng.uniform(0.05, 0.15) * red)[..., None] * [0.0, 0.5, 0.6]
    lip_colour = tone * [0.86, 0.64, 0.64] * rng.uniform(0.85, 1.0)
    skin += 0.8 * lips[..., None] * (lip_colour * (1 + 0.5 * detail)[..., None] - skin)
    stubble = beard * max(0.0, rng.uniform(-0.6, 1.0)) * np.clip(0.5 + 0.5 * _smooth_noise(rng, (h, w), 1.5), 0, 1)
    streaks = np.clip(0.65 + 0.35 * _smooth_noise(rng, (h, w), (1.5, 10.0)), 0, 1)
    for alpha in (0.45 * stubble, brows * rng.uniform(0.6, 0.95) * streaks):
        skin += alpha[..., None] * (hair - skin)
    _paint_caps(skin, model["squares"], IRIS_COLOURS[rng.integers(len(IRIS_COLOURS))], tone)
    return np.rint(np.clip(skin, 0, 1) * 255).astype(np.uint8)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale) -> np.ndarray:
    """(h, w) noise of unit std, smooth over `scale` texels (one number, or (rows, columns))."""
    h, w = shape
    sy, sx = (scale, scale) if np.isscalar(scale) else scale
    coarse = rng.standard_normal((int(h / sy) + 2, int(w / sx) + 2)).astype(np.float32)
    fine = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return (fine - fine.mean()) / max(float(fine.std()), 1e-6)


def _paint_caps(texture: np.ndarray, squares: np.ndarray, iris: np.ndarray, tone: np.ndarray) -> None:
    """Paint the two eyes (sclera, iris, pupil, shaded under the upper lid) and the dark
    mouth into their UV squares of `texture` (h, w, 3), in place."""
    h, w = texture.shape[:2]
    for k, (u0, v0, side) in enumerate(squares):
        c0, r0, n = int(u0 * w), int(v0 * h), int(np.ceil(side * h)) + 2
        y, x = np.mgrid[0:n, 0:n]
        x, y = (x + 0.5 - n / 2) / (side * h), (y + 0.5 - n / 2) / (side * h)  # square sides, y down
        if k == 2:
            patch = np.broadcast_to(tone * [0.35, 0.15, 0.15], (n, n, 3))
        else:
            r = np.hypot(x, y)
            patch = np.where((r < 0.17)[..., None], iris * (0.8 + 0.4 * r / 0.17)[..., None], [0.85, 0.82, 0.78])
            patch = np.where((r < 0.07)[..., None], [0.03, 0.03, 0.03], patch)
            patch = patch * np.clip(0.75 + 1.5 * (y + 0.15), 0.75, 1.0)[..., None]
        texture[r0:r0 + n, c0:c0 + n] = patch
