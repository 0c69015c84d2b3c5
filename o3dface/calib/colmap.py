"""The reference calibration: pycolmap (COLMAP's incremental structure from motion)
run on the same views, and its comparison with ours.

Two runs: `colmap_calibrate` is COLMAP's own pipeline on the images (SIFT on the CPU,
exhaustive matching with geometric verification, incremental mapping); and
`colmap_from_matches` feeds COLMAP's verification and mapper with our own
correspondences, so the two calibrations can be compared on identical input. Both use
one camera shared by all views (SIMPLE_PINHOLE: f, cx, cy; or SIMPLE_RADIAL: + k1) with
the principal point held at the image centre, the a priori assumption of the paper
(Section 2), unless `refine_principal_point`. `compare` aligns one calibration to another
by a similarity on the camera centres and reports focal, rotation and position
differences; ground truth is a `Cameras` too, so the same function gives errors.

Pixels: COLMAP puts pixel (i, j)'s centre at (i + 0.5, j + 0.5), we at (i, j) (DESIGN.md),
so keypoints get +0.5 on the way in and the principal point -0.5 on the way out. COLMAP's
`cam_from_world` is x_cam = R X + t in OpenCV axes, as ours. Everything COLMAP writes
(database, models) goes into a temporary folder that is always removed.
"""
from __future__ import annotations

import contextlib
import itertools
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from ..errors import DegenerateInputError, ImageError, InputError
from ..io import Cameras, View, read_images, refuse_overwrite
from ..transforms import Similarity, fit_similarity
from .observations import Observations

CAMERA_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL")
MIN_PAIR_INLIERS = 15  # COLMAP's default fewest inliers for a pair to enter the mapper


@dataclass(frozen=True)
class ColmapParams:
    """camera_model: one of CAMERA_MODELS, shared by all views; refine_principal_point:
    let bundle adjustment move (cx, cy) off the image centre; min_registered: fewest
    registered views accepted; max_features: SIFT keypoints kept per image; seed: of
    COLMAP's RANSAC and mapper; num_threads: -1 for all cores; quiet: keep COLMAP's
    log to errors."""
    camera_model: str = "SIMPLE_PINHOLE"
    refine_principal_point: bool = False
    min_registered: int = 3
    max_features: int = 8192
    seed: int = 0
    num_threads: int = -1
    quiet: bool = True

    def check(self) -> None:
        """Raise InputError naming the parameter that is out of range."""
        if self.camera_model not in CAMERA_MODELS:
            raise InputError("camera_model", f"must be one of {', '.join(CAMERA_MODELS)}, "
                                             f"got {self.camera_model!r}")
        if self.min_registered < 2:
            raise InputError("min_registered", f"must be at least 2, got {self.min_registered}")
        if self.max_features < 16:
            raise InputError("max_features", f"must be at least 16, got {self.max_features}")


@dataclass(frozen=True)
class ColmapResult:
    """cameras: the registered views (OpenCV axes, our pixel convention, COLMAP's
    arbitrary similarity frame), with `extra` holding method, reprojection RMSE, camera
    model and its raw parameters (COLMAP pixels; SIMPLE_RADIAL's k1 lives only there,
    K holds f and the principal point); points: (m, 3) 3D points in that frame
    (from our matches: one row per track, NaN where not triangulated); registered: views
    registered out of n_views; timings: seconds per phase."""
    cameras: Cameras
    points: np.ndarray
    registered: int
    n_views: int
    timings: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Comparison:
    """`ours` against `reference` on their common views, after mapping the reference
    into ours' frame by `similarity` (fitted on the camera centres).

    focal_diff_pct: 100 (f_ours - f_ref) / f_ref; rotation_diff_deg: (n,) per view,
    after alignment; relative_rotation_diff_deg: (n (n - 1) / 2,) of R_b R_aᵀ over view
    pairs (gauge free: no alignment involved); centre_rms: camera centres, ours' units;
    centre_rms_rel: the same over the RMS distance of ours' centres from their centroid;
    point_rms, point_rms_rel: the points likewise (NaN when not both given)."""
    views: tuple[str, ...]
    similarity: Similarity
    focal_diff_pct: float
    rotation_diff_deg: np.ndarray
    relative_rotation_diff_deg: np.ndarray
    centre_rms: float
    centre_rms_rel: float
    point_rms: float = float("nan")
    point_rms_rel: float = float("nan")

    def summary(self) -> dict:
        """The scalar figures, JSON-ready (max and median of the per-view arrays)."""
        finite = lambda x: None if not np.isfinite(x) else float(x)
        return {"views": len(self.views), "focal_diff_pct": float(self.focal_diff_pct),
                "rotation_diff_deg_max": float(self.rotation_diff_deg.max()),
                "rotation_diff_deg_median": float(np.median(self.rotation_diff_deg)),
                "relative_rotation_diff_deg_max": float(self.relative_rotation_diff_deg.max()),
                "centre_rms_rel": float(self.centre_rms_rel), "point_rms_rel": finite(self.point_rms_rel)}


# ---------------------------------------------------------------- the two runs
def colmap_calibrate(image_dir: str | Path, views: list[str], *, params: ColmapParams = ColmapParams(),
                     work_dir: str | Path | None = None) -> ColmapResult:
    """COLMAP's own pipeline on the images `views` (file names) of `image_dir`.

    Raises ImageError for a missing, unreadable or mis-sized image, and
    DegenerateInputError naming the folder when COLMAP builds no model or registers
    fewer than `params.min_registered` views. timings: features, matching, mapping (s)."""
    params.check()
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise ImageError(image_dir, "image folder not found")
    if len(views) < 2:
        raise InputError("views", f"need at least two images, got {len(views)}")
    h, w = next(iter(read_images([image_dir / v for v in views]).values())).shape[:2]
    with _workspace(work_dir, image_dir, params) as work:
        db_path, timings, clock = work / "database.db", {}, time.perf_counter()
        pycolmap.extract_features(db_path, image_dir, image_names=list(views),
                                  camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=_reader_options(params),
                                  extraction_options=_extraction_options(params),
                                  device=pycolmap.Device.cpu)
        timings["features"], clock = time.perf_counter() - clock, time.perf_counter()
        pycolmap.match_exhaustive(db_path, verification_options=_verification_options(params),
                                  device=pycolmap.Device.cpu)
        timings["matching"], clock = time.perf_counter() - clock, time.perf_counter()
        model = _map(db_path, image_dir, work, params)
        timings["mapping"] = time.perf_counter() - clock
        diagnosis = _database_counts(db_path)
    model = _accept(model, len(views), params, image_dir, diagnosis)
    points = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)
    return ColmapResult(_to_cameras(model, (w, h), "pycolmap"), points,
                        model.num_reg_images(), len(views), timings)


def colmap_from_matches(observations: Observations, image_size: tuple[int, int], views: list[str], *,
                        params: ColmapParams = ColmapParams(),
                        work_dir: str | Path | None = None) -> ColmapResult:
    """COLMAP's geometric verification and incremental mapper fed with our tracks.

    observations: pixel sightings (ours), view index i naming `views[i]`; image_size
    (w, h). Every pair of views gets the matches of the tracks both see. points: (n_tracks,
    3), NaN for tracks COLMAP did not triangulate. timings: database, verification,
    mapping (s)."""
    params.check()
    if not isinstance(observations, Observations):
        raise InputError("observations", "expected an Observations (Observations.from_arrays)")
    if observations.n_views > len(views):
        raise InputError("views", f"{len(views)} names for {observations.n_views} views")
    if len(image_size) != 2 or min(image_size) < 1:
        raise InputError("image_size", f"must be (w, h) in pixels, got {image_size}")
    with _workspace(work_dir, None, params) as work:
        db_path, timings, clock = work / "database.db", {}, time.perf_counter()
        _write_database(db_path, observations, image_size, views, params)
        pairs = work / "pairs.txt"
        pairs.write_text("".join(f"{views[a]} {views[b]}\n"
                                 for a, b in itertools.combinations(range(len(views)), 2)))
        timings["database"], clock = time.perf_counter() - clock, time.perf_counter()
        pycolmap.verify_matches(db_path, pairs, options=_verification_options(params))
        timings["verification"], clock = time.perf_counter() - clock, time.perf_counter()
        (work / "images").mkdir()
        model = _map(db_path, work / "images", work, params)
        timings["mapping"] = time.perf_counter() - clock
        diagnosis = _database_counts(db_path)
    model = _accept(model, len(views), params, "observations", diagnosis)
    return ColmapResult(_to_cameras(model, tuple(image_size), "pycolmap-our-matches"),
                        _track_points(model, observations),
                        model.num_reg_images(), len(views), timings)


# ---------------------------------------------------------------- comparison
def compare(reference: Cameras, ours: Cameras, *, reference_points: np.ndarray | None = None,
            ours_points: np.ndarray | None = None) -> Comparison:
    """How `ours` differs from `reference` (pass the ground truth as `reference` to get
    ours' errors). The reference is mapped into ours' frame by the similarity that best
    fits its camera centres onto ours (Umeyama). Points: (n, 3) arrays of equal shape
    are compared row by row (rows finite in both); otherwise each point of ours is
    compared with the nearest aligned reference point (a dense reference, such as the
    ground-truth scan's vertices, gives ours' distance to the surface). Raises DegenerateInputError when
    fewer than three views are common or their centres are collinear."""
    names = tuple(sorted(set(reference.views) & set(ours.views)))
    if len(names) < 3:
        raise DegenerateInputError("cameras", f"only {len(names)} view(s) in common; comparing "
                                              "needs three")
    R_ref = np.array([reference.views[n].R for n in names])
    R_ours = np.array([ours.views[n].R for n in names])
    C_ours = np.array([ours.views[n].centre for n in names])
    S = fit_similarity(np.array([reference.views[n].centre for n in names]), C_ours)
    spread = float(np.sqrt(((C_ours - C_ours.mean(axis=0)) ** 2).sum(axis=1).mean()))
    centre_rms = _rms(S.apply(np.array([reference.views[n].centre for n in names])) - C_ours)
    point_rms = _point_rms(S, reference_points, ours_points)
    return Comparison(
        names, S, 100.0 * (_focal(ours.K) - _focal(reference.K)) / _focal(reference.K),
        rotation_angle_deg(R_ref @ S.R.T, R_ours), _relative_rotation_diff_deg(R_ref, R_ours),
        centre_rms, centre_rms / spread, point_rms, point_rms / spread)


def rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(n,) angle in degrees of the rotation between each A_i and B_i, (n, 3, 3) each:
    atan2 of the sine (from the skew part of A_iᵀ B_i) and the cosine (from its trace),
    exact near zero where arccos of the trace alone loses half the digits."""
    M = np.einsum("nki,nkj->nij", A, B)
    skew = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
    cos = (np.trace(M, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arctan2(np.linalg.norm(skew, axis=1) / 2.0, cos))


def _relative_rotation_diff_deg(R_ref: np.ndarray, R_ours: np.ndarray) -> np.ndarray:
    a, b = np.triu_indices(len(R_ref), k=1)
    rel = lambda R: R[b] @ np.transpose(R[a], (0, 2, 1))
    return rotation_angle_deg(rel(R_ref), rel(R_ours))


def _point_rms(S: Similarity, reference_points, ours_points) -> float:
    if reference_points is None or ours_points is None:
        return float("nan")
    ref, mine = np.asarray(reference_points, float), np.asarray(ours_points, float)
    if ref.shape == mine.shape:
        both = np.isfinite(ref).all(axis=1) & np.isfinite(mine).all(axis=1)
        return _rms(S.apply(ref[both]) - mine[both]) if both.any() else float("nan")
    ref, mine = ref[np.isfinite(ref).all(axis=1)], mine[np.isfinite(mine).all(axis=1)]
    if not len(ref) or not len(mine):
        return float("nan")
    distance, _ = cKDTree(S.apply(ref)).query(mine, workers=-1)
    return float(np.sqrt(np.mean(distance ** 2)))


def _rms(d: np.ndarray) -> float:
    return float(np.sqrt((np.asarray(d) ** 2).sum(axis=1).mean()))


def _focal(K: np.ndarray) -> float:
    return float((K[0, 0] + K[1, 1]) / 2.0)


# ---------------------------------------------------------------- COLMAP plumbing
@contextlib.contextmanager
def _workspace(work_dir, image_dir: Path | None, params: ColmapParams):
    """A temporary folder (inside `work_dir` if given, never inside the image folder),
    removed on exit; COLMAP's log held to errors while in it if `params.quiet`."""
    if work_dir is not None:
        refuse_overwrite(Path(work_dir) / "colmap", () if image_dir is None else (image_dir,))
        Path(work_dir).mkdir(parents=True, exist_ok=True)
    level = pycolmap.logging.minloglevel
    with tempfile.TemporaryDirectory(prefix="o3dface-colmap-", dir=work_dir) as tmp:
        pycolmap.logging.minloglevel = 2 if params.quiet else level
        try:
            yield Path(tmp)
        finally:
            pycolmap.logging.minloglevel = level


def _reader_options(params: ColmapParams) -> pycolmap.ImageReaderOptions:
    options = pycolmap.ImageReaderOptions()
    options.camera_model = params.camera_model
    return options


def _extraction_options(params: ColmapParams) -> pycolmap.FeatureExtractionOptions:
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = params.num_threads
    options.sift.max_num_features = params.max_features
    return options


def _verification_options(params: ColmapParams) -> pycolmap.TwoViewGeometryOptions:
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = params.seed
    return options


def _map(db_path: Path, image_dir: Path, work: Path, params: ColmapParams):
    """The largest model of COLMAP's incremental mapping, or None if it built none."""
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = params.seed
    options.num_threads = params.num_threads
    options.ba_refine_principal_point = params.refine_principal_point
    options.extract_colors = False
    (work / "sparse").mkdir()
    models = pycolmap.incremental_mapping(db_path, image_dir, work / "sparse", options=options)
    return max(models.values(), key=lambda m: m.num_reg_images(), default=None)


def _database_counts(db_path: Path) -> str:
    """Keypoints and verified pairs (with COLMAP's 15 inliers or more) in the database,
    to explain a failed run."""
    db = pycolmap.Database.open(db_path)
    try:
        _, inliers = db.read_two_view_geometry_num_inliers()
        verified = int(np.sum(np.asarray(inliers, int) >= MIN_PAIR_INLIERS))
        return (f"{db.num_keypoints()} keypoints in {db.num_images()} images, "
                f"{verified} image pairs with {MIN_PAIR_INLIERS}+ verified matches")
    finally:
        db.close()


def _accept(model, n_views: int, params: ColmapParams, source, diagnosis: str):
    """`model` if it registers enough views, else a DegenerateInputError naming `source`."""
    registered = 0 if model is None else model.num_reg_images()
    if registered < min(params.min_registered, n_views):
        what = "built no model" if model is None else f"registered only {registered} of {n_views} views"
        raise DegenerateInputError(source, f"pycolmap {what} ({diagnosis}): the views do not "
                                           "overlap enough, or show too little texture")
    return model


def _to_cameras(model, image_size: tuple[int, int], method: str) -> Cameras:
    """A COLMAP model -> Cameras in our pixel convention (principal point - 0.5)."""
    camera = next(iter(model.cameras.values()))
    f, cx, cy = camera.params[:3]
    K = np.array([[f, 0.0, cx - 0.5], [0.0, f, cy - 0.5], [0.0, 0.0, 1.0]])
    views = {}
    for image in model.images.values():
        if image.has_pose:
            M = image.cam_from_world().matrix()
            views[image.name] = View(M[:, :3].copy(), M[:, 3].copy())
    extra = {"method": method, "reprojection_rmse_px": float(model.compute_mean_reprojection_error()),
             "colmap": {"camera_model": camera.model_name, "params": [float(p) for p in camera.params]}}
    return Cameras(tuple(image_size), K, views, extra)


def _write_database(db_path: Path, obs: Observations, image_size, views, params) -> None:
    """COLMAP's database for our tracks: one camera, a rig with it as reference sensor, a
    frame and an image per view, keypoints (view i's sightings in order, +0.5 px) and, per
    pair of views, the matches of the tracks both see."""
    w, h = image_size
    keypoint_of = np.full((len(views), obs.n_tracks), -1, np.int64)
    db = pycolmap.Database.open(db_path)
    try:
        camera = pycolmap.Camera.create_from_model_name(1, params.camera_model, 1.2 * max(w, h), w, h)
        camera_id = db.write_camera(camera, use_camera_id=True)
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(sensor)
        rig_id = db.write_rig(rig, use_rig_id=True)
        for i, name in enumerate(views):
            frame = pycolmap.Frame(frame_id=i + 1, rig_id=rig_id)
            frame.add_data_id(pycolmap.data_t(sensor, i + 1))
            db.write_frame(frame, use_frame_id=True)
            image = pycolmap.Image(name=name, camera_id=camera_id, image_id=i + 1)
            image.frame_id = i + 1
            db.write_image(image, use_image_id=True)
            rows = np.flatnonzero(obs.view == i)
            keypoint_of[i, obs.track[rows]] = np.arange(len(rows))
            db.write_keypoints(i + 1, (obs.xy[rows] + 0.5).astype(np.float32).reshape(-1, 2))
        for a, b in itertools.combinations(range(len(views)), 2):
            both = (keypoint_of[a] >= 0) & (keypoint_of[b] >= 0)
            db.write_matches(a + 1, b + 1, np.stack([keypoint_of[a, both], keypoint_of[b, both]], 1)
                             .astype(np.uint32).reshape(-1, 2))
    finally:
        db.close()


def _track_points(model, obs: Observations) -> np.ndarray:
    """(n_tracks, 3) COLMAP's 3D point of each of our tracks, NaN where none: keypoint k
    of image i + 1 is the k-th sighting of view i (as `_write_database` wrote them)."""
    points = np.full((obs.n_tracks, 3), np.nan)
    tracks_of_view = [obs.track[obs.view == i] for i in range(obs.n_views)]
    for point in model.points3D.values():
        element = point.track.elements[0]
        points[tracks_of_view[element.image_id - 1][element.point2D_idx]] = point.xyz
    return points
