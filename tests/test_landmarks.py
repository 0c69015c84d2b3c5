"""Landmarks without clicks (`o3dface.landmarks`): the detector's nine labels against the
exact landmark projections of a synthetic dataset, the sanity check on every normal
dataset and on swapped labels, features.json's source, and the cv2 in use."""
import importlib.metadata as metadata
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from o3dface.capture.synth import SynthParams, dataset_cameras, load_subject, make_dataset, visible_clicks
from o3dface.cli import main
from o3dface.errors import InputError, SchemaError
from o3dface.io import Features, read_cameras, read_features, read_image, read_landmarks, write_features
from o3dface.labels import LABELS
from o3dface.landmarks import check_s1, complete_features
from o3dface.raycasting import mesh_scene


def _projected(subject, params: SynthParams) -> Features:
    """The exact landmark projections a dataset of `params` would hold (no rendering)."""
    cameras = dataset_cameras(subject.landmarks, subject.scan, params)
    scene = mesh_scene(subject.mesh)
    points: dict = {label: {} for label in LABELS}
    for view in cameras.views:
        for label, xy in visible_clicks(subject.landmarks, cameras, view, scene).items():
            points[label][view] = xy
    return Features(params.size, {label: pv for label, pv in points.items() if len(pv) >= 2})


@pytest.fixture(scope="module")
def subjects():
    """The subjects; an ICT head's range-scanned surface (slow to compute) is only used
    here to frame the camera, and the whole head frames it as well."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("o3dface.capture.synth.range_scan_surface", lambda surface: surface)
        return {name: load_subject(name) for name in ("sample", "ict:1", "ict:2", "ict:3")}


def _swap(features: Features, a: str, b: str) -> Features:
    return Features(features.size, {**features.points, a: features.points[b], b: features.points[a]})


# ---------------------------------------------------------------- the installation
def test_cv2_is_opencv_python_headless_and_no_other_opencv_is_installed():
    import cv2
    files = metadata.distribution("opencv-python-headless").files
    owned = {str(Path(f.locate()).resolve()) for f in files if f.name == "__init__.py" and f.parent.name == "cv2"}
    assert str(Path(cv2.__file__).resolve()) in owned
    for other in ("opencv-contrib-python", "opencv-python", "opencv-contrib-python-headless"):
        with pytest.raises(metadata.PackageNotFoundError):
            metadata.distribution(other)


# ---------------------------------------------------------------- features.json's source
def test_features_source_round_trips_and_clicks_have_none(tmp_path):
    points = {"nose_tip": {"a.png": np.array([1.0, 2.0]), "b.png": np.array([3.0, 4.0])}}
    source = {"detector": "mediapipe.face_mesh", "version": "0.10.14"}
    write_features(tmp_path / "detected.json", Features((10, 10), points, source))
    write_features(tmp_path / "clicked.json", Features((10, 10), points))
    assert read_features(tmp_path / "detected.json").source == source
    assert read_features(tmp_path / "clicked.json").source is None
    assert "source" not in json.loads((tmp_path / "clicked.json").read_text())


def test_a_malformed_source_is_refused_naming_the_file(tmp_path):
    doc = {"image_size": [10, 10], "features": {"nose_tip": {"a.png": [1, 2], "b.png": [3, 4]}},
           "source": {"detector": "x"}}
    (tmp_path / "f.json").write_text(json.dumps(doc))
    with pytest.raises(SchemaError, match=r"f\.json: source"):
        read_features(tmp_path / "f.json")


def test_completion_takes_missing_labels_whole_and_keeps_the_clicked_ones():
    clicked = {label: {"a.png": np.array([i, 0.0]), "b.png": np.array([i, 1.0])} for i, label in enumerate(LABELS[:7])}
    detected = {label: {"a.png": np.array([50.0, i]), "b.png": np.array([60.0, i])} for i, label in enumerate(LABELS)}
    source = {"detector": "d", "version": "1"}
    completed, taken = complete_features(Features((99, 99), clicked), Features((99, 99), detected, source))
    assert taken == list(LABELS[7:])
    assert all(completed.points[l] is clicked[l] for l in LABELS[:7])
    assert all(completed.points[l] is detected[l] for l in LABELS[7:])
    assert completed.source == {**source, "labels": list(LABELS[7:])}


def test_a_detection_out_of_order_with_the_clicks_is_left_out_not_the_set_refused(subjects):
    """Seen from above a hidden chin is detected at the jaw's outline, which can lie above
    the clicked mouth corners: that detection goes, the clicks and the other views stay."""
    from o3dface.landmarks.supply import without_disordered
    clicks = _projected(subjects["sample"], SynthParams(views=5, yaw_deg=40, size=(1024, 1024)))
    chin = clicks.points["chin"]
    bad = sorted(chin)[0]
    mouth = clicks.points["mouth_right"][bad]
    detected = {**chin, bad: mouth - [0.0, 40.0]}  # above the mouth corner
    given = Features(clicks.size, {**{l: pv for l, pv in clicks.points.items() if l != "chin"}, "chin": detected},
                     {"detector": "d", "version": "1", "labels": ["chin"]})
    with pytest.raises(InputError, match="chin"):
        check_s1(given)
    kept, dropped = without_disordered(given, ["chin"])
    check_s1(kept)
    assert dropped == [("chin", bad)] and sorted(kept.points["chin"]) == sorted(v for v in chin if v != bad)
    assert all(sorted(kept.points[l]) == sorted(pv) and all(np.array_equal(kept.points[l][v], xy) for v, xy in pv.items())
               for l, pv in clicks.points.items() if l != "chin")


# ---------------------------------------------------------------- the sanity check
@pytest.mark.parametrize("name, yaw, pitch", [("sample", 40, 0), ("ict:1", 40, 0), ("ict:2", 40, 0), ("ict:3", 40, 0),
                                              ("sample", 60, 0), ("ict:1", 60, 0), ("ict:3", 60, 0),
                                              ("sample", 40, 20), ("ict:2", 40, 20)])
def test_every_normal_synthetic_dataset_passes_the_sanity_check(subjects, name, yaw, pitch):
    features = _projected(subjects[name], SynthParams(views=9, yaw_deg=yaw, pitch_deg=pitch, size=(1024, 1024)))
    check_s1(features, name)


@pytest.mark.parametrize("a, b", [("right_eye_outer", "left_eye_outer"), ("mouth_right", "mouth_left"),
                                  ("nose_tip", "chin"), ("right_eye_inner", "right_eye_outer")])
def test_swapped_labels_are_refused_naming_them(subjects, a, b):
    features = _projected(subjects["ict:2"], SynthParams(views=9, yaw_deg=40, size=(1024, 1024)))
    with pytest.raises(InputError, match=f"({a}|{b})"):
        check_s1(_swap(features, a, b), "features.json")


def test_reconstruct_refuses_swapped_eye_corners_before_calibration(subjects):
    from o3dface.pipeline import reconstruct
    features = _swap(_projected(subjects["sample"], SynthParams(views=9, size=(64, 64))),
                     "right_eye_outer", "left_eye_outer")
    images = {f"view_{i:02d}.png": np.zeros((64, 64, 3), np.uint8) for i in range(9)}
    with pytest.raises(InputError, match="right_eye_outer.*left_eye_outer"):
        reconstruct(images, features, progress=lambda m: None)


def test_a_3d_nose_tip_outside_the_eyes_to_mouth_span_a_face_keeps_is_refused_naming_the_labels(subjects):
    from o3dface.landmarks import check_s1_in_3d
    face = {label: np.asarray(xyz, float) for label, xyz in subjects["sample"].landmarks.points.items()}
    check_s1_in_3d(face)
    eyes = (face["right_eye_outer"] + face["left_eye_outer"]) / 2
    raised = {**face, **{k: eyes + 0.55 * (face[k] - eyes) for k in ("mouth_right", "mouth_left")}}  # mouth on the nostrils
    with pytest.raises(InputError, match=r"nose tip lies 1\.\d+ of the way.*mouth_right, mouth_left.*click"):
        check_s1_in_3d(raised, "found", detected=True)
    check_s1_in_3d({k: v for k, v in raised.items() if k != "nose_tip"})  # nothing to judge without the tip


# ---------------------------------------------------------------- the nose tip on the S2 points
def _face_with_a_nose(rng):
    """S1 of a face looking at +z, its mouth corners in front of its eyes as on a head
    (the eyes-mouth plane's normal 15° above +z), and S2 points on the z = 0 plane with a
    nose: a bump of height 2 whose apex is at (0, -1, 2)."""
    ahead = 4.0 * np.tan(np.radians(15.0))
    s1 = {"right_eye_outer": np.array([-2.0, 1.0, 0.0]), "left_eye_outer": np.array([2.0, 1.0, 0.0]),
          "mouth_right": np.array([-1.0, -3.0, ahead]), "mouth_left": np.array([1.0, -3.0, ahead])}
    xy = rng.uniform(-4, 4, (16000, 2))
    z = 2.0 * np.exp(-((xy[:, 0] ** 2 + (xy[:, 1] + 1) ** 2) / 0.5))
    return s1, np.column_stack([xy, z + rng.normal(0, 0.01, len(z))])


def test_a_detected_nose_tip_moves_to_the_most_forward_points_near_it():
    from o3dface.landmarks.surface import nose_tip_on_points
    s1, s2 = _face_with_a_nose(np.random.default_rng(0))
    off = {**s1, "nose_tip": np.array([0.3, -1.4, 3.5])}  # beside the apex and far in front of it
    for cameras_z in (10.0, -10.0):  # the face's direction comes from where the cameras are
        centres = np.array([[-5.0, 0.0, cameras_z], [5.0, 0.0, cameras_z]])
        surface, face = s2 * [1, 1, np.sign(cameras_z)], {k: v * [1, 1, np.sign(cameras_z)] for k, v in off.items()}
        placed, moved = nose_tip_on_points(face, surface, centres)
        assert np.linalg.norm(placed["nose_tip"] - [0.0, -1.0, 2.0 * np.sign(cameras_z)]) < 0.1
        assert moved == pytest.approx(np.linalg.norm(placed["nose_tip"] - face["nose_tip"]))
        assert all(np.array_equal(placed[k], face[k]) for k in s1)


def test_the_nose_tip_stays_without_points_near_it_or_a_label_the_face_s_direction_needs():
    from o3dface.landmarks.surface import nose_tip_on_points
    s1, s2 = _face_with_a_nose(np.random.default_rng(1))
    s1 = {**s1, "nose_tip": np.array([0.0, -1.0, 2.0])}
    far = s2[np.linalg.norm(s2[:, :2] - [0.0, -1.0], axis=1) > 2.0]
    centres = np.array([[0.0, 0.0, 10.0]])
    assert nose_tip_on_points(s1, far, centres) == (s1, None)
    without_mouth = {k: v for k, v in s1.items() if k != "mouth_left"}
    assert nose_tip_on_points(without_mouth, s2, centres) == (without_mouth, None)


def test_a_nose_tip_not_reconstructed_is_found_from_between_the_eyes_and_the_mouth():
    from o3dface.landmarks.surface import nose_tip_on_points, nose_tip_start
    s1, s2 = _face_with_a_nose(np.random.default_rng(2))
    start = nose_tip_start(s1)
    assert start is not None and nose_tip_start({k: v for k, v in s1.items() if k != "mouth_right"}) is None
    placed, _ = nose_tip_on_points({**s1, "nose_tip": start}, s2, np.array([[0.0, 0.0, 10.0]]))
    assert np.linalg.norm(placed["nose_tip"] - [0.0, -1.0, 2.0]) < 0.1


# ---------------------------------------------------------------- the detector
@pytest.fixture(scope="module")
def rendered_sample(tmp_path_factory, subjects):
    pytest.importorskip("mediapipe")
    out = tmp_path_factory.mktemp("landmarks") / "sample"
    make_dataset(subjects["sample"], out, SynthParams(views=5, yaw_deg=40, size=(1024, 1024)))
    return out


def test_landmarks_command_writes_checked_detections_near_the_true_landmarks(rendered_sample, tmp_path, capsys):
    from o3dface.landmarks.detect import detect_faces
    from o3dface.landmarks.refine import DEFINITIONS
    assert main(["landmarks", str(rendered_sample), "--out", str(tmp_path / "features.json")]) == 0
    found, truth = read_features(tmp_path / "features.json"), read_features(rendered_sample / "features.json")
    assert found.source["detector"] == "mediapipe.face_mesh" and found.source["version"] == "0.10.14"
    assert sorted(found.points) == sorted(LABELS)
    check_s1(found)
    images = {p.name: read_image(p) for p in sorted((rendered_sample / "images").glob("*.png"))}
    raw = detect_faces(images)

    def errors(position):
        return np.array([np.linalg.norm(position(label, view) - xy) for label, per_view in truth.points.items()
                         for view, xy in per_view.items() if view in found.points[label]])
    refined = errors(lambda label, view: found.points[label][view])
    detected = errors(lambda label, view: raw[view].xy[DEFINITIONS[label]])
    assert len(refined) >= 0.8 * sum(map(len, truth.points.values()))
    assert np.median(refined) <= np.median(detected) and np.median(refined) < 8.0


def test_a_view_missed_at_the_usual_confidence_is_searched_again(subjects, tmp_path):
    """ict:2 turned 40° (the last view of the standard capture): the face detector scores it
    below its usual 0.5; searched again at a lower confidence where the other view's head
    is, its face is found, turned the right way, with the labels near the true ones."""
    pytest.importorskip("mediapipe")
    from o3dface.landmarks import detect
    from o3dface.landmarks.refine import DEFINITIONS
    make_dataset(subjects["ict:2"], tmp_path, SynthParams(views=2, yaw_deg=40, size=(1024, 1024), noise_px=0))
    images = {p.name: read_image(p) for p in sorted((tmp_path / "images").glob("*.png"))}
    assert sorted(detect._detect(images, detect.CONFIDENCE)) == ["view_00.png"]
    found = detect.detect_faces(images)
    assert sorted(found) == ["view_00.png", "view_01.png"]
    turned, truth = found["view_01.png"], read_features(tmp_path / "features.json")
    errors = [np.linalg.norm(turned.xy[DEFINITIONS[label]] - per_view["view_01.png"])
              for label, per_view in truth.points.items() if "view_01.png" in per_view]
    assert np.median(errors) < 25.0 and abs(turned.yaw_deg - 40.0) < 10.0


def test_a_face_found_away_from_the_other_views_heads_is_not_taken():
    from o3dface.landmarks.detect import Detection, _where_the_head_is
    rng = np.random.default_rng(0)
    heads = [Detection(rng.uniform([400, 300], [600, 700], (478, 2)), np.zeros(478), 0.0) for _ in range(3)]
    assert _where_the_head_is(Detection(heads[0].xy + [30, -20], np.zeros(478), 0.0), heads)
    assert not _where_the_head_is(Detection(heads[0].xy + [300, 0], np.zeros(478), 0.0), heads)


@pytest.mark.parametrize("last_yaw, left_out", [(60.0, []), (35.0, ["view_08.png"]), (50.0, [])])
def test_an_end_view_found_turned_less_than_the_turn_puts_it_is_left_out(subjects, last_yaw, left_out):
    """Detections at the exact landmarks of 9 views over ±60° with their true yaws, the
    last view's yaw as the face mesh reports a bad fit (35°: 25° short of the turn's
    line) or a merely saturated one (50°): only the first is left out."""
    from o3dface.landmarks.detect import Detection
    from o3dface.landmarks.refine import DEFINITIONS, LandmarkParams, _turned_back
    params = SynthParams(views=9, yaw_deg=60, size=(1024, 1024))
    subject = subjects["sample"]
    cameras = dataset_cameras(subject.landmarks, subject.scan, params)
    yaws = dict(zip(sorted(cameras.views), np.linspace(-60, 60, 9)))
    yaws["view_08.png"] = last_yaw
    detections = {}
    for view, yaw in yaws.items():  # the face mesh places hidden points too
        xy = np.zeros((478, 2))
        xy[[DEFINITIONS[label] for label in LABELS]] = cameras.project(view, np.array([subject.landmarks.points[label]
                                                                                     for label in LABELS]))
        detections[view] = Detection(xy, np.zeros(478), float(yaw))
    assert _turned_back(detections, params.size, LandmarkParams()) == left_out


def test_a_face_fitted_less_turned_than_the_head_is_left_out_of_the_detections(subjects, tmp_path):
    """The sample turned to 60°: the face mesh fits a face turned 35°, its points 90-120 px
    off; that view is left out and what is kept lies near the true landmarks."""
    pytest.importorskip("mediapipe")
    from o3dface.landmarks import find_landmarks
    make_dataset(subjects["sample"], tmp_path, SynthParams(views=5, yaw_deg=60, size=(1024, 1024), noise_px=0))
    images = {p.name: read_image(p) for p in sorted((tmp_path / "images").glob("*.png"))}
    found, report = find_landmarks(images)
    assert report.turned_back == ["view_04.png"]
    truth = read_features(tmp_path / "features.json")
    errors = [np.linalg.norm(xy - truth.points[label][view]) for label, per_view in found.points.items()
              for view, xy in per_view.items() if view in truth.points.get(label, {})]
    assert all(view != "view_04.png" for per_view in found.points.values() for view in per_view)
    assert max(errors) < 40.0


def test_without_clicks_at_60_degrees_every_camera_written_turns_as_the_head_did(subjects, tmp_path, capsys):
    """ict:2 turned ±60° in 9 views, its landmarks detected: the last view's are found
    about 40 px off, its tracks are few and the calibration kept 1 of them, its camera
    turned 178° from its neighbour's. Such a view is left out (said on the console) and
    every camera written turns from its neighbour as the true ones do."""
    pytest.importorskip("mediapipe")
    make_dataset(subjects["ict:2"], tmp_path / "ds", SynthParams(views=9, yaw_deg=60, size=(1024, 1024), noise_px=0))
    assert main(["landmarks", str(tmp_path / "ds"), "--out", str(tmp_path / "found.json")]) == 0
    assert main(["calibrate", str(tmp_path / "ds"), "--features", str(tmp_path / "found.json"),
                 "--out", str(tmp_path / "cal" / "cameras.json")]) == 0
    truth, found = read_cameras(tmp_path / "ds" / "cameras.json"), read_cameras(tmp_path / "cal" / "cameras.json")
    views = sorted(found.views)
    assert len(views) >= 7
    for a, b in zip(views, views[1:]):
        true = truth.views[b].R @ truth.views[a].R.T
        estimated = found.views[b].R @ found.views[a].R.T
        assert np.degrees(np.arccos(np.clip((np.trace(true.T @ estimated) - 1) / 2, -1, 1))) < 1.0, (a, b)
    said = capsys.readouterr().err
    assert all(f"{view} left out" in said for view in set(truth.views) - set(views))
    assert all(f"{view} left out" in " ".join(found.extra["warnings"]) for view in set(truth.views) - set(views))


def test_reconstruct_refuses_landmarks_the_detector_shifted_onto_other_features(subjects, tmp_path, capsys):
    """ict:1's renders: the detector puts its eyes on the brows and its mouth on the nostrils in
    every view, which every check in the images passes; reconstructed, that head was garbage
    with exit code 0 (face RMS 0.03-0.04). In 3D the nose tip lies past the "mouth": refused."""
    pytest.importorskip("mediapipe")
    make_dataset(subjects["ict:1"], tmp_path / "ds", SynthParams(views=9, yaw_deg=40, size=(1024, 1024), noise_px=0))
    (tmp_path / "photos").mkdir()
    for image in (tmp_path / "ds" / "images").iterdir():
        (tmp_path / "photos" / image.name).symlink_to(image)
    assert main(["reconstruct", str(tmp_path / "photos"), "--out", str(tmp_path / "out")]) == 2
    said = capsys.readouterr().err
    assert "the nose tip lies" in said and "click the nine labels" in said
    assert not (tmp_path / "out" / "head.obj").exists()


def test_landmarks_command_starts_without_open3d(rendered_sample, tmp_path):
    """Finding landmarks needs no mesh: in a fresh interpreter `o3dface landmarks` never
    loads Open3D (about 1 s and 0.18 GB of its run)."""
    script = ("import sys\nfrom o3dface.cli import main\n"
              f"code = main(['landmarks', {str(rendered_sample)!r}, '--out', {str(tmp_path / 'f.json')!r}])\n"
              "print(code, 'open3d' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.stdout.split()[-2:] == ["0", "False"], done.stdout + done.stderr
    assert sorted(read_features(tmp_path / "f.json").points) == sorted(LABELS)


class _Captured(InputError):
    pass


def _capture_reconstruct(monkeypatch):
    """Replace the pipeline's reconstruction by one that keeps the S1 set it is given and stops."""
    seen = {}

    def reconstruct(images, features, *args, **kwargs):
        seen.update(images=images, features=features)
        raise _Captured("stopped", "before calibration")
    monkeypatch.setattr("o3dface.pipeline.reconstruct", reconstruct)
    return seen


def test_reconstruct_without_features_json_detects_the_landmarks_and_says_so(rendered_sample, tmp_path,
                                                                            monkeypatch, capsys):
    import shutil
    photos = tmp_path / "photos"
    shutil.copytree(rendered_sample / "images", photos)
    seen = _capture_reconstruct(monkeypatch)
    assert main(["reconstruct", str(photos), "--out", str(tmp_path / "out")]) == 2
    assert "no features.json" in capsys.readouterr().err
    assert seen["features"].source["detector"] == "mediapipe.face_mesh"
    assert sorted(seen["features"].points) == sorted(LABELS)


def test_a_complete_features_json_wins_over_detection(rendered_sample, tmp_path, monkeypatch, capsys):
    seen = _capture_reconstruct(monkeypatch)
    assert main(["reconstruct", str(rendered_sample), "--out", str(tmp_path / "out")]) == 2
    assert "[landmarks]" not in capsys.readouterr().err
    given = read_features(rendered_sample / "features.json")
    assert seen["features"].source is None
    assert {l: sorted(pv) for l, pv in seen["features"].points.items()} == {l: sorted(pv) for l, pv in given.points.items()}


def test_without_clicks_the_nose_tip_is_placed_on_the_face_nearer_the_truth(rendered_sample):
    """End to end from the photographs alone: the nose tip the deformation is given lies
    nearer the true one than the detections' triangulation (aligned by the cameras)."""
    from o3dface.landmarks import find_landmarks
    from o3dface.pipeline import reconstruct
    from o3dface.transforms import fit_similarity
    images = {p.name: read_image(p) for p in sorted((rendered_sample / "images").glob("*.png"))}
    detected, _ = find_landmarks(images)
    result = reconstruct(images, detected, progress=lambda m: None)
    moved = result.report["s1_on_surface"]["nose_tip"]
    truth, true_tip = read_cameras(rendered_sample / "cameras.json"), read_landmarks(rendered_sample / "landmarks.json")
    views = sorted(result.cameras.views)
    to_truth = fit_similarity(np.array([result.cameras.views[v].centre for v in views]),
                              np.array([truth.views[v].centre for v in views]))
    seen = detected.points["nose_tip"]
    rows = np.concatenate([[xy[0] * P[2] - P[0], xy[1] * P[2] - P[1]]
                           for v, xy in seen.items() for P in [result.cameras.projection(v)]])
    triangulated = np.linalg.svd(rows)[2][-1]
    triangulated = triangulated[:3] / triangulated[3]
    tip = true_tip.points["nose_tip"]
    error = lambda x: np.linalg.norm(to_truth.apply(x[None])[0] - tip) / true_tip.head_height
    assert moved > 0 and error(result.s1["nose_tip"]) < 0.02
    assert error(result.s1["nose_tip"]) < error(triangulated)
    # the detected labels' vertices are left to S2 after the springs: some move off their points
    assert sorted(result.report["deformation"]["free_labels"]) == sorted(detected.points)
    off = [np.linalg.norm(result.landmarks[label] - result.s1[label]) for label in result.s1]
    assert max(off) > 1e-3 * np.ptp(np.array(list(result.s1.values())), axis=0).max()

