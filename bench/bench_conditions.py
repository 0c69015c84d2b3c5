"""The reconstruction under each capture condition alone, under the `photo` preset, and
under the preset less its expressions (`photo_still`) or less talking (`photo_blinking`),
with its EXIF focal length (`photo_exif`), and through a barrel lens with its distortion
estimated (`distortion_radial`).

For every condition, subject and seed: `o3dface synth` (9 views over +-40 degrees,
1024x1024, 0.5 px click noise) with that condition, then `reconstruct` from the images
and clicks; the model is aligned to the scan by a similarity on the camera centres alone
(no ICP) and measured as the face-region RMS, scan to model, in normalised units (head
height 2), with the focal error against the true K. A run that raises is a row too.

Environment: O3DFACE_BENCH_SUBJECTS (default "sample ict:1 ict:2 ict:3"),
O3DFACE_BENCH_SEEDS (default 2), O3DFACE_BENCH_CONDITIONS (names below; default all),
O3DFACE_BENCH_SIZE (default 1024), O3DFACE_BENCH_COLMAP=1 (pycolmap's focal error on the
same images beside ours).
"""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d

from o3dface.calib.stage import with_exif_focal
from o3dface.capture.conditions import conditions_from
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.evaluation.scan import face_cloud, face_region, normalisation, rigid_icp
from o3dface.filters.quality import make_mesh
from o3dface.filters.quality import measure as mesh_quality
from o3dface.io import Cameras, image_files, load_images, read_cameras, read_landmarks, read_mesh
from o3dface.landmarks.supply import s1_for_photos
from o3dface.pipeline import ReconstructParams, reconstruct
from o3dface.raycasting import float_tensor, mesh_scene
from o3dface.transforms import fit_similarity

TITLE = "Reconstruction under each capture condition (camera-aligned face RMS, focal error)"

# name -> (preset, the fields changed from it[, the radial distortion terms reconstruct estimates])
CONDITIONS: dict[str, tuple] = {name: ("plain", fields) for name, fields in {
    "plain": {},
    "lighting": {"lighting": True},
    "background": {"background": "clutter"},
    "sensor_noise": {"sensor_noise": 2.5},
    "jpeg": {"jpeg_quality": 85},
    "blur": {"defocus_px": 0.6, "motion_px": 1.0},
    "exposure_wb": {"exposure_stops": 0.15, "white_balance": 0.03},
    "distortion": {"distortion": (-0.05, 0.0)},
    "low_res_skin": {"texture_scale": 0.125},
    "expressions": {"expressions": ("talk", "blink")},
    "imperfect_turn": {"wobble_deg": 1.0, "sway": 0.01, "axis_drift_deg": 2.0},
    "click_outliers": {"click_outliers": 2},
    "shuffled_names": {"shuffle_names": True},
}.items()} | {
    "photo": ("photo", {}),
    # the preset less one of its parts: what each costs
    "photo_still": ("photo", {"expressions": ()}),
    "photo_blinking": ("photo", {"expressions": ("blink",)}),
    # the preset's JPEG files carrying the camera's focal length in their EXIF (`synth --exif`)
    "photo_exif": ("photo", {"exif": True}),
    # the barrel lens, reconstructed with its distortion estimated (`--radial 1`)
    "distortion_radial": ("plain", {"distortion": (-0.05, 0.0)}, 1),
}


def run() -> list[dict]:
    subjects = os.environ.get("O3DFACE_BENCH_SUBJECTS", "sample ict:1 ict:2 ict:3").split()
    seeds = range(int(os.environ.get("O3DFACE_BENCH_SEEDS", "2")))
    names = os.environ.get("O3DFACE_BENCH_CONDITIONS", " ".join(CONDITIONS)).split()
    side = int(os.environ.get("O3DFACE_BENCH_SIZE", "1024"))
    with_colmap = os.environ.get("O3DFACE_BENCH_COLMAP", "") == "1"
    rows = []
    for spec in subjects:
        subject = load_subject(spec)
        for name in names:
            preset, fields, *radial = CONDITIONS[name]
            capture = conditions_from(preset, **fields)
            for seed in seeds:
                params = SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(side, side), seed=seed, capture=capture)
                rows.append({"condition": name, "subject": spec, "seed": seed,
                             **measure(subject, params, *(radial or [0]), with_colmap=with_colmap)})
                print(rows[-1], flush=True)
    return rows


def measure(subject, params: SynthParams, radial_terms: int = 0, with_colmap: bool = False) -> dict:
    """Synthesise, reconstruct and measure one dataset; errors become the row's status.
    With `with_colmap`, pycolmap's focal error on the same images too (SIMPLE_RADIAL where
    the lens is estimated, else SIMPLE_PINHOLE)."""
    with tempfile.TemporaryDirectory(prefix="o3dface-bench-") as tmp:
        folder = Path(tmp) / "ds"
        make_dataset(subject, folder, params)
        row = measure_dataset(folder, radial_terms)
        if with_colmap:
            row["colmap_focal_err_pct"] = colmap_focal_error(folder, "SIMPLE_RADIAL" if radial_terms else "SIMPLE_PINHOLE")
        return row


def colmap_focal_error(folder: Path, camera_model: str = "SIMPLE_PINHOLE") -> float | None:
    """pycolmap's focal error (%) on the dataset's images, None when it fails."""
    from o3dface.calib.colmap import ColmapParams, colmap_calibrate, compare
    truth = read_cameras(folder / "cameras.json")
    try:
        result = colmap_calibrate(folder / "images", sorted(truth.views), params=ColmapParams(camera_model=camera_model))
    except Exception as e:  # pycolmap's failure is a figure here
        print(f"pycolmap failed on {folder}: {e}", flush=True)
        return None
    return float(abs(compare(truth, result.cameras).focal_diff_pct))


def measure_dataset(folder: Path, radial_terms: int = 0) -> dict:
    """Reconstruct a synthetic dataset (`o3dface synth`'s folder) as `o3dface reconstruct`
    does (a label no view's clicks hold is detected: `landmarks.supply`; the EXIF focal
    length read; `radial_terms` as `--radial`) and measure it against its ground truth; a run that raises gives its
    error as the row's status."""
    start = time.perf_counter()
    try:
        photos = load_images(folder / "images")
        clicks = s1_for_photos(photos, folder / "features.json", folder, lambda m: None)
        defaults = ReconstructParams()
        calibration = with_exif_focal(replace(defaults.calibration, radial_terms=radial_terms),
                                      image_files(folder / "images"))
        params = replace(defaults, calibration=calibration)
        result = reconstruct(photos, clicks, params=params, progress=lambda m: None)
    except Exception as e:  # a failure is a result here
        return {"status": f"{type(e).__name__}: {e}"[:160], "rms": None, "rms_seen": None, "unseen_share": None,
                "unseen_fraction": None, "rms_refit": None, "refit_deg": None, "refit_shift": None,
                "focal_err_pct": None, "s2": None, "seconds": time.perf_counter() - start, "max_radius_edge": None}
    seconds = time.perf_counter() - start
    truth = read_cameras(folder / "cameras.json")
    errors = camera_aligned_face_errors(result.mesh, result.cameras, truth, read_mesh(folder / "scan.ply"),
                                        read_landmarks(folder / "landmarks.json"))
    focal = float(100 * abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1))
    return {"status": "ok", **errors, "focal_err_pct": focal, "s2": len(result.s2), "seconds": seconds,
            "max_radius_edge": mesh_quality(result.mesh).max_radius_edge_ratio}


def camera_aligned_face_errors(model: o3d.geometry.TriangleMesh, estimated: Cameras, truth: Cameras,
                               scan: o3d.geometry.TriangleMesh, landmarks, samples: int = 200_000) -> dict:
    """Face-region RMS, scan to model, normalised, after a similarity that maps the
    estimated camera centres onto the true ones (no ICP: the calibration's error counts)
    ("rms"); the RMS over the scan's face samples that two true views or more see
    ("rms_seen": what the photographs show), the share of the squared error on the
    samples fewer see ("unseen_share": inside parted lips, behind the nose's wings) and
    the share of the samples they are ("unseen_fraction"). A sample is seen from a
    camera when the ray from its centre first meets the scan there (within 0.1 % of the
    distance). Then what the cameras' alignment adds: the face samples fitted to the
    aligned model by a rigid point-to-plane ICP, the RMS after it ("rms_refit": the
    shape's own error), its rotation ("refit_deg") and how far it moves the face's centre
    ("refit_shift", normalised)."""
    views = sorted(set(estimated.views) & set(truth.views))
    similarity = fit_similarity(np.array([estimated.views[v].centre for v in views]),
                                np.array([truth.views[v].centre for v in views]))
    points = {k: np.asarray(v, float) for k, v in landmarks.points.items()}
    norm = normalisation(scan, points, landmarks.head_height)
    centre, radius = face_region(points, 1.1)
    face = np.asarray(face_cloud(scan, centre, radius, samples, seed=0).points)
    aligned = make_mesh(similarity.apply(np.asarray(model.vertices)), np.asarray(model.triangles))
    model_scene = mesh_scene(aligned)
    squared = (model_scene.compute_distance(float_tensor(face)).numpy() * norm) ** 2
    refit = _refit(face, aligned, 0.05 / norm)
    moved = face @ refit[:3, :3].T + refit[:3, 3]
    scan_scene, seen = mesh_scene(scan), np.zeros(len(face), int)
    for view in truth.views.values():
        towards = face - view.centre
        distance = np.linalg.norm(towards, axis=1)
        rays = np.hstack([np.broadcast_to(view.centre, face.shape), towards / distance[:, None]])
        first = scan_scene.cast_rays(float_tensor(rays))["t_hit"].numpy()
        seen += np.abs(first - distance) <= 1e-3 * distance
    shown = seen >= 2
    return {"rms": float(np.sqrt(squared.mean())),
            "rms_seen": float(np.sqrt(squared[shown].mean())) if shown.any() else None,
            "unseen_share": float(squared[~shown].sum() / max(squared.sum(), 1e-30)),
            "unseen_fraction": float(np.mean(~shown)),
            "rms_refit": float(np.sqrt(np.mean((model_scene.compute_distance(float_tensor(moved)).numpy() * norm) ** 2))),
            "refit_deg": float(np.degrees(np.arccos(np.clip((np.trace(refit[:3, :3]) - 1) / 2, -1.0, 1.0)))),
            "refit_shift": float(np.linalg.norm(refit[:3, :3] @ centre + refit[:3, 3] - centre) * norm)}


def _refit(points: np.ndarray, mesh: o3d.geometry.TriangleMesh, max_distance: float) -> np.ndarray:
    """4x4 rigid transform taking `points` onto `mesh`'s vertices (`rigid_icp`)."""
    target = o3d.geometry.PointCloud(mesh.vertices)
    target.normals = o3d.utility.Vector3dVector(np.asarray(mesh.compute_vertex_normals().vertex_normals))
    return rigid_icp(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), target, max_distance, 50)
