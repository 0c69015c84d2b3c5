"""A view that shows the head as its neighbour does (a photograph copied, a burst of a
head held still) is left out before the calibration, whose system its depthless tracks
made singular; views a usual turn apart are all kept, and video frames are thinned.
`repeated_views` is checked on the exact projections of a bumpy half-sphere, then
`reconstruct` on a rendered capture with a copied photograph."""
import cv2
import numpy as np

from o3dface.calib.stage import repeated_views
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.features.points import Tracks
from o3dface.io import read_cameras, read_features, write_features
from o3dface.pipeline import ReconstructParams, reconstruct
from o3dface.texture import TextureParams

FOCAL, SIZE = 1673.0, (1024, 1024)


def _tracks(yaws_deg, names, noise_px=0.05, seed=0) -> Tracks:
    """Every point of a bumpy half-sphere (radius 0.1, 0.6 away) seen by cameras turned
    `yaws_deg` about its centre, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    theta, phi = rng.uniform(-1.2, 1.2, 400), rng.uniform(-0.9, 0.9, 400)
    radius = 0.1 * (1 + 0.05 * np.sin(5 * theta) * np.cos(4 * phi))
    points = radius[:, None] * np.stack([np.sin(theta) * np.cos(phi), np.sin(phi), -np.cos(theta) * np.cos(phi)], 1)
    xy, view, track = [], [], []
    for v, yaw in enumerate(np.radians(yaws_deg)):
        R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        camera = points @ R.T + [0, 0, 0.6]
        xy.append(FOCAL * camera[:, :2] / camera[:, 2:] + 511.5 + rng.normal(0, noise_px, (len(points), 2)))
        view.append(np.full(len(points), v))
        track.append(np.arange(len(points)))
    return Tracks(np.concatenate(view), np.concatenate(track), np.vstack(xy), [None] * len(points), list(names))


def test_a_photograph_taken_twice_is_named_and_its_original_kept():
    tracks = _tracks([-10, 0, 0, 10], ["a.jpg", "b copy.jpg", "b.jpg", "c.jpg"])
    repeated = repeated_views(tracks, SIZE)
    assert list(repeated) == ["b copy.jpg"]
    assert repeated["b copy.jpg"].startswith("shows the head as b.jpg does")


def test_views_a_usual_turn_apart_are_all_kept():
    for step in (2.5, 10.0):  # 33 views over ±40°, 9 views over ±40°
        yaws = np.arange(-40, 40 + 1e-9, step)
        assert repeated_views(_tracks(yaws, [f"v{i:02d}.png" for i in range(len(yaws))]), SIZE) == {}


def test_video_frames_are_thinned_to_views_with_parallax_between_them():
    """Frames 0.1° apart: every kept frame at least SAME_POSE_PX of parallax from the one
    kept before it (this half-sphere, deeper than a face, reaches it at about 0.35°; a
    face at about 1°)."""
    yaws = np.arange(0, 10 + 1e-9, 0.1)
    names = [f"frame_{i:03d}.png" for i in range(len(yaws))]
    repeated = repeated_views(_tracks(yaws, names), SIZE)
    kept = np.array([yaw for yaw, name in zip(yaws, names) if name not in repeated])
    assert names[0] not in repeated and 15 <= len(kept) <= 40  # measured: 26, 0.4° apart
    assert np.diff(kept).min() >= 0.3


def test_reconstruct_leaves_out_a_photograph_copied_with_its_clicks(tmp_path):
    """Five views of the sample with view_02.png saved again with sensor noise as
    "view_02 (1).png", clicked where view_02.png is (the turn's middle, which the tracks
    are seeded from): it failed with "the focal length is undetermined (±inf %)"; now the
    copy is left out, said, and the five views calibrated."""
    make_dataset(load_subject("sample"), tmp_path, SynthParams(views=5, yaw_deg=30.0, noise_px=0.5, size=(768, 768)))
    image = cv2.imread(str(tmp_path / "images" / "view_02.png")).astype(float)
    noisy = image + np.random.default_rng(0).normal(0, 2.0, image.shape)
    cv2.imwrite(str(tmp_path / "images" / "view_02 (1).png"), np.clip(noisy, 0, 255).astype(np.uint8))
    clicks = read_features(tmp_path / "features.json")
    for per_view in clicks.points.values():
        per_view["view_02 (1).png"] = per_view["view_02.png"]
    write_features(tmp_path / "copied.json", clicks)
    messages = []
    result = reconstruct(tmp_path / "images", tmp_path / "copied.json", progress=messages.append,
                         params=ReconstructParams(generic="coarse", texture=TextureParams(size=128)))
    truth = read_cameras(tmp_path / "cameras.json")
    assert sorted(result.cameras.views) == sorted(truth.views)
    assert any(m.startswith("warning: view_02 (1).png left out: it shows the head as view_02.png does")
               for m in messages)
    assert result.report["warnings"][0].startswith("view_02 (1).png left out")
    assert abs(result.cameras.K[0, 0] / truth.K[0, 0] - 1) < 0.01
