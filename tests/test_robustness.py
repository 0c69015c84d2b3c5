"""Bad input through the command line: one clear line naming the file, exit code 2,
nothing written over and no partial output (the corpus in tests/data/bad/)."""
import shutil
from pathlib import Path

import pytest

from o3dface.capture.synth import SynthParams, ict_subject, make_dataset
from o3dface.cli import main

BAD = Path(__file__).parent / "data" / "bad"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("robust") / "ds"
    make_dataset(ict_subject(1), out, SynthParams(views=3, yaw_deg=20.0, size=(128, 128)))
    return out


def copy_of(dataset: Path, tmp_path: Path) -> Path:
    target = tmp_path / "photos"
    shutil.copytree(dataset, target)
    return target


def snapshot(folder: Path) -> dict:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def run_fails(capsys, argv, names: str, out: Path) -> str:
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("o3dface: error: ") and "Traceback" not in err
    assert names in err, err
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*")), "partial output left"
    return err


@pytest.mark.parametrize("bad, problem", [
    ("truncated.png", "truncated"), ("zero_bytes.png", "empty"),
    ("not_an_image.png", "not a decodable image"), ("wrong_size.png", "all views must have one size")])
def test_bad_image_is_named(capsys, dataset, tmp_path, bad, problem):
    photos = copy_of(dataset, tmp_path)
    shutil.copyfile(BAD / bad, photos / "images" / "view_01.png")
    before = snapshot(photos)
    err = run_fails(capsys, ["reconstruct", photos, "--out", tmp_path / "out"], "view_01.png", tmp_path / "out")
    assert problem in err
    assert snapshot(photos) == before


def test_missing_image_folder_is_named(capsys, tmp_path):
    run_fails(capsys, ["reconstruct", tmp_path / "nowhere", "--out", tmp_path / "out"], "nowhere", tmp_path / "out")


@pytest.mark.parametrize("bad, problem", [
    ("features_nan.json", "NaN"), ("features_unknown_label.json", "unknown label 'left_ear'"),
    ("features_outside.json", "outside"), ("features_one_view.json", "clicked in view_02.png only")])
def test_bad_features_file_is_named(capsys, dataset, tmp_path, bad, problem):
    err = run_fails(capsys, ["reconstruct", dataset, "--features", BAD / bad, "--out", tmp_path / "out"],
                    bad, tmp_path / "out")
    assert problem in err


def test_a_file_lacking_labels_is_completed_by_detection_and_checked(capsys, dataset, tmp_path):
    """Its one click (nose_tip at the image centre in every view) does not fit the
    detected eyes and mouth: the completed set is refused by the sanity check, in one
    line after the line saying which labels were detected."""
    pytest.importorskip("mediapipe")
    bad = BAD / "features_too_few_labels.json"
    assert main(["reconstruct", str(dataset), "--features", str(bad), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert any("lacks right_eye_outer" in line and "detected in the photographs" in line for line in lines)
    assert lines[-1].startswith(f"o3dface: error: {bad}: ") and "look swapped" in lines[-1]
    assert not any("Traceback" in line for line in lines)


@pytest.mark.parametrize("bad, problem", [
    ("mesh_degenerate_duplicate.ply", "degenerate"), ("mesh_nonmanifold_edge.ply", "non-manifold edges"),
    ("mesh_nan_vertex.ply", "non-finite")])
def test_bad_generic_mesh_is_named(capsys, dataset, tmp_path, bad, problem):
    err = run_fails(capsys, ["reconstruct", dataset, "--generic", BAD / bad, "--out", tmp_path / "out"],
                    bad, tmp_path / "out")
    assert problem in err


def test_bad_mesh_to_evaluate_is_named(capsys, dataset, tmp_path):
    run_fails(capsys, ["evaluate", BAD / "mesh_nan_vertex.ply", "--scan", dataset / "scan.ply",
                       "--landmarks", dataset / "landmarks.json", "--out", tmp_path / "out"],
              "mesh_nan_vertex.ply", tmp_path / "out")


def test_output_inside_the_input_folder_is_refused(capsys, dataset, tmp_path):
    photos = copy_of(dataset, tmp_path)
    before = snapshot(photos)
    assert main(["reconstruct", str(photos), "--out", str(photos / "result")]) == 2
    assert "refusing to write over the input" in capsys.readouterr().err
    assert snapshot(photos) == before


def test_views_that_do_not_overlap_are_refused(capsys, dataset, tmp_path):
    """The clicks are valid but the photographs share no content (unrelated textures)."""
    import cv2
    import numpy as np
    photos = copy_of(dataset, tmp_path)
    for i, image in enumerate(sorted((photos / "images").glob("*.png"))):
        noise = np.random.default_rng(i).random((128, 128, 3)) * 255
        cv2.imwrite(str(image), cv2.GaussianBlur(noise.astype(np.uint8), (0, 0), 2))
    assert main(["reconstruct", str(photos), "--out", str(tmp_path / "out")]) == 2
    *progress, error = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("[") for line in progress), "only progress lines before the error"
    # refused for too few points shared, or for too few views left once those unplaced go
    assert error.startswith("o3dface: error: ") and "Traceback" not in error
    assert "points" in error or "self-calibration needs at least 3" in error
    assert not list((tmp_path / "out").glob("head*")), "no model may be written"
