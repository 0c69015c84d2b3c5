"""Self-calibration end to end on a small rendered dataset with a known camera: the
sample subject, 9 views over ±40° of yaw, 640x640, 0.5 px click noise (seed 0), with the
reconstruction's feature parameters. The renders are near-affine (a 50 mm lens), so the
focal length is weakly determined at this size (measured: 1.0-1.5% over seeds); smaller
configurations are refused rather than calibrated wrongly."""
from __future__ import annotations

import contextlib
import io
import subprocess
import sys

import numpy as np
import pytest

from o3dface.calib.calibrate import calibrate
from o3dface.calib.observations import Observations
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.errors import DegenerateInputError
from o3dface.features.points import build_tracks
from o3dface.io import read_cameras, read_features, read_images
from o3dface.pipeline import ReconstructParams


@pytest.fixture(scope="module")
def render(tmp_path_factory):
    folder = tmp_path_factory.mktemp("render")
    params = SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(640, 640), seed=0)
    with contextlib.redirect_stdout(io.StringIO()):
        make_dataset(load_subject("sample"), folder, params)
    truth = read_cameras(folder / "cameras.json")
    photos = read_images(sorted((folder / "images").glob("*.png")))
    clicks = read_features(folder / "features.json", image_size=tuple(truth.size), views=list(photos))
    tracks = build_tracks(photos, clicks, ReconstructParams().features)
    return truth, tracks, calibrate(tracks.observations(), tuple(truth.size), params=ReconstructParams().calibration), folder


def _relative_rotation_errors(truth, R, views):
    R_true = np.array([truth.views[v].R for v in views])
    rel_true = np.einsum("bij,akj->abik", R_true, R_true)
    rel_est = np.einsum("bij,akj->abik", R, R)
    cos = (np.einsum("abji,abji->ab", rel_true, rel_est) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))[np.triu_indices(len(views), 1)]


def test_every_view_is_calibrated_with_the_focal_within_three_percent(render):
    truth, tracks, calibration, _ = render
    assert len(calibration.R) == len(truth.views) == 9
    assert np.isfinite(calibration.R).all() and np.isfinite(calibration.t).all()
    assert abs(calibration.K[0, 0] / truth.K[0, 0] - 1) < 0.03
    np.testing.assert_allclose(calibration.K[:2, 2], truth.K[:2, 2], atol=1e-9)


def test_relative_rotations_are_within_one_degree(render):
    truth, tracks, calibration, _ = render
    assert np.median(_relative_rotation_errors(truth, calibration.R, tracks.views)) < 1.0


def test_reprojection_rmse_is_below_one_pixel_for_s1_and_overall(render):
    _, tracks, calibration, _ = render
    n_s1 = sum(label is not None for label in tracks.labels)
    assert calibration.rmse < 1.0
    assert np.sqrt(np.nanmean(calibration.point_errors[:n_s1] ** 2)) < 1.0
    assert np.isfinite(calibration.points[n_s1:, 0]).sum() >= 100


def test_a_view_sharing_too_few_points_is_refused(render):
    truth, tracks, _, _ = render
    obs = tracks.observations()
    last = obs.view.max()
    keep = (obs.view != last) | (obs.track < 4)
    with pytest.raises(DegenerateInputError, match="fewer than 6"):
        calibrate(obs.select(keep), tuple(truth.size))


def test_shuffled_sightings_are_refused_not_calibrated(render):
    truth, tracks, _, _ = render
    obs = tracks.observations()
    rng = np.random.default_rng(0)
    scrambled = Observations(obs.view, obs.track, rng.permutation(obs.xy))
    with pytest.raises(DegenerateInputError):
        calibrate(scrambled, tuple(truth.size))


def test_calibrate_command_writes_the_cameras_and_their_uncertainty(render, tmp_path, capsys):
    from o3dface.cli import main
    truth, _, calibration, folder = render
    assert main(["calibrate", str(folder), "--free-principal-point", "--out", str(tmp_path / "cameras.json")]) == 0
    written = read_cameras(tmp_path / "cameras.json")
    assert set(written.views) == set(truth.views)
    assert abs(written.K[0, 0] / truth.K[0, 0] - 1) < 0.03
    std = written.extra["intrinsic_std_px"]
    assert std["cy"] > 10 * std["cx"], "yaw-only motion leaves the principal point's height undetermined"
    assert (tmp_path / "points.ply").is_file() and "reprojection RMSE" in capsys.readouterr().out


def test_calibrate_command_starts_without_open3d_and_writes_the_points(render, tmp_path):
    """`o3dface calibrate` needs no mesh: in a fresh interpreter it never loads Open3D (about
    0.8 s of its start and 0.17 GiB), and points.ply, written without it, reads back in
    Open3D as the calibration's points (to the run-to-run scatter of the threaded tracking,
    about 2e-5 here)."""
    import open3d as o3d
    from o3dface.calib.stage import calibrate_tracks
    truth, tracks, _, folder = render
    calibration = calibrate_tracks(tracks, tuple(truth.size), ReconstructParams().calibration)
    script = ("import sys\nfrom o3dface.cli import main\n"
              f"code = main(['calibrate', {str(folder)!r}, '--out', {str(tmp_path / 'cameras.json')!r}])\n"
              "print(code, 'open3d' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.stdout.split()[-2:] == ["0", "False"], done.stdout + done.stderr
    written = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "points.ply")).points)
    expected = calibration.points[np.isfinite(calibration.points).all(axis=1)]
    assert written.shape == expected.shape
    np.testing.assert_allclose(written, expected, atol=1e-3)  # the tracking's threads sum in any order


def test_detected_labels_calibrate_nothing_and_bad_ones_do_no_harm(render):
    """Three labels moved 80-120 px in four views, as the face detector misplaces a face it
    fits badly: held out as detected, the calibration is the one of the other tracks (the
    same cameras, their sightings the only inliers) and the focal length stays within 1 %."""
    from dataclasses import replace
    from o3dface.calib.stage import calibrate_tracks
    truth, tracks, _, _ = render
    rng = np.random.default_rng(4)
    moved = tracks.xy.copy()
    label_index = {label: i for i, label in enumerate(tracks.labels) if label is not None}
    for label in ("nose_tip", "mouth_left", "chin"):
        for view in range(4):
            hit = (tracks.track == label_index[label]) & (tracks.view == view)
            moved[hit] += rng.uniform(80, 120) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
    bad = replace(tracks, xy=moved)
    params = ReconstructParams().calibration
    held = calibrate_tracks(bad, tuple(truth.size), params, detected=[label for label in tracks.labels if label])
    observations = bad.observations()
    s1 = observations.track < len(label_index)
    alone = calibrate(observations.select(~s1), tuple(truth.size), params=params, suspect=bad.expression_tracks())
    assert not held.inliers[s1].any() and np.array_equal(held.inliers[~s1], alone.inliers)
    np.testing.assert_allclose(held.K, alone.K)
    assert abs(held.K[0, 0] / truth.K[0, 0] - 1) < 0.01


def test_the_labels_a_detector_found_are_told_from_clicked_ones():
    from o3dface.io import Features
    points = {"nose_tip": {"a.png": np.zeros(2)}, "chin": {"a.png": np.zeros(2)}}
    assert Features((4, 4), points).detected() == []
    assert Features((4, 4), points, {"detector": "d", "version": "1"}).detected() == ["nose_tip", "chin"]
    assert Features((4, 4), points, {"detector": "d", "version": "1", "labels": ["chin"]}).detected() == ["chin"]
