"""A reconstruction result with a known answer, built in seconds: the sample subject's
textured head as the model, `synth`'s ground-truth cameras and rendered photos, its
landmarks as S1 and surface points seen from every view as S2, each sighting the exact
projection of its point."""
from pathlib import Path

import numpy as np

from o3dface.calib.observations import Observations
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.io import read_cameras, read_image
from o3dface.pipeline import Result
from o3dface.raycasting import first_hits, mesh_scene
from o3dface.transforms import Similarity

PARAMS = SynthParams(views=5, yaw_deg=30.0, size=(320, 240))


def synthetic_result(folder: Path, n_s2: int = 150, seed: int = 0) -> Result:
    """The Result, with its dataset written into `folder` (images/, cameras.json, ...)."""
    subject = load_subject("sample")
    make_dataset(subject, folder, PARAMS)
    cameras = read_cameras(folder / "cameras.json")
    V = np.asarray(subject.mesh.vertices)
    rng = np.random.default_rng(seed)
    s2 = _seen_by_all(subject.mesh, cameras, V[rng.choice(len(V), 20 * n_s2, replace=False)])[:n_s2]
    s1 = dict(subject.landmarks.points)
    points = np.vstack([np.array(list(s1.values())), s2])
    names = list(cameras.views)
    view = np.repeat(np.arange(len(names)), len(points))
    track = np.tile(np.arange(len(points)), len(names))
    xy = np.vstack([cameras.project(name, points) for name in names])
    photos = {name: read_image(folder / "images" / name) for name in names}
    report = {"stages": {"features": {"seconds": 1.5, "resumed": False}, "calibration": {"seconds": 0.5, "resumed": False}},
              "calibration_rmse_px": 0.0, "s1_points": len(s1), "s2_points": len(s2)}
    return Result(subject.mesh, cameras, s1, s2, s1, Similarity.identity(), report,
                  Observations(view, track, xy), photos)


def _seen_by_all(mesh, cameras, points: np.ndarray) -> np.ndarray:
    """The points (n, 3) that no part of the mesh hides from any camera."""
    scene = mesh_scene(mesh)
    visible = np.ones(len(points), bool)
    for view in cameras.views.values():
        to_point = points - view.centre
        distance = np.linalg.norm(to_point, axis=1)
        hit = first_hits(scene, np.broadcast_to(view.centre, points.shape), to_point / distance[:, None])
        visible &= hit >= distance * (1 - 1e-4)
    return points[visible]
