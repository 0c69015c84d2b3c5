"""o3dface batch: subjects from folders and manifests, a broken subject recorded while the
others succeed, finished subjects skipped and changed ones redone, and a batch on a
separately started scheduler and workers that survives a worker killed mid-task.

One real batch (LocalCluster, two workers) reconstructs the sample subject's views at
768x768 (coarse generic, small texture). Later runs start from a copy of its output
folder, so the subjects they redo find their finished pipeline stages in `.stages/` (the
pipeline's own resume) and take seconds.
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from o3dface.batch import BatchParams, SubjectParams, read_subjects, run_batch
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.cli import main
from o3dface.errors import InputError
from o3dface.io import read_cameras, read_image

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--generic", "coarse", "--texture-size", "256", "--snapshot-size", "96"]
DEFAULTS = SubjectParams(generic="coarse", texture_size=256, snapshot_size=96)


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch-data") / "sample"
    make_dataset(load_subject("sample"), root, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(768, 768)))
    return root


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, dataset):
    """`o3dface batch` (its own LocalCluster) over a (with scan), b (without) and broken."""
    root = tmp_path_factory.mktemp("batch")
    source, out = root / "in", root / "out"
    shutil.copytree(dataset, source / "a")
    for name in ("images", "features.json"):
        (shutil.copytree if name == "images" else shutil.copy)(dataset / name, source / "b" / name)
    shutil.copytree(dataset / "images", source / "broken" / "images")
    (source / "broken" / "features.json").write_text('{"image_size": [768, 768], "features": {')
    run = subprocess.run([sys.executable, "-m", "o3dface", "batch", str(source), "--out", str(out),
                          "--workers", "2", *SMALL], capture_output=True, text=True, env=_env(), timeout=600)
    return source, out, run


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as local:
        yield local.scheduler_address


def _summary(out: Path) -> dict:
    return {r["subject"]: r for r in json.loads((out / "summary.json").read_text())["subjects"]}


def test_a_broken_subject_is_recorded_and_the_others_succeed(first_run, dataset):
    source, out, run = first_run
    assert run.returncode == 1, run.stderr[-2000:]
    records = _summary(out)
    assert [records[s]["status"] for s in ("a", "b", "broken")] == ["done", "done", "failed"]
    assert records["broken"]["stage"] == "input"
    assert str(source / "broken" / "features.json") in records["broken"]["error"]
    assert "not valid JSON" in records["broken"]["error"] and "\n" not in records["broken"]["error"]
    truth = read_cameras(dataset / "cameras.json").K[0, 0]
    for s in ("a", "b"):
        assert abs(records[s]["focal_px"] / truth - 1) < 0.03
        assert records[s]["s2_points"] > 100 and records[s]["reprojection_rmse_px"] < 1.0
        assert records[s]["peak_rss_mib"] > 100 and records[s]["attempts"] == 1
        assert (out / s / "head.glb").is_file() and (out / s / "batch.json").is_file()
    assert 0 < records["a"]["face_rms"] < 0.05 and all(records["a"][f"table1_{r}"] < 0.1 for r in ("eyes", "mouth", "cheeks"))
    assert "face_rms" not in records["b"] and not (out / "b" / "evaluation").exists()


def test_progress_is_shown_per_subject_and_overall(first_run):
    err = first_run[2].stderr
    assert "3 subjects: 0 finished before, 3 to do" in err
    for stage in ("[1/4] features:", "[2/4] calibration:", "[3/4] deformation:", "[4/4] texture:"):
        assert f"[a] {stage}" in err and f"[b] {stage}" in err
    assert re.search(r"\[a\] \[2/4\] calibration: K f=\d+\.\d ± \d+\.\d px \(from the self-calibration\)", err)
    assert "[3/3] " in err and "2/3 subjects reconstructed; failed: broken" in err
    assert "dashboard: " in err


def test_summary_files_hold_every_subject(first_run):
    _, out, run = first_run
    lines = (out / "summary.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert len(lines) == 4 and header[:2] == ["subject", "status"]
    rows = {line.split(",")[0]: dict(zip(header, line.split(","))) for line in lines[1:]}
    assert rows["a"]["status"] == "done" and float(rows["a"]["face_rms"]) == pytest.approx(_summary(out)["a"]["face_rms"], rel=1e-5)
    assert float(rows["b"]["seconds_features"]) > 0 and rows["b"]["face_rms"] == ""
    batch = json.loads((out / "summary.json").read_text())["batch"]
    assert (batch["done"], batch["skipped"], batch["failed"], batch["workers"]) == (2, 0, 1, 2)
    sheet = read_image(out / "contact_sheet.png")
    assert sheet.shape == (384, 384, 3)  # three tiles of 192 in a 2 x 2 grid
    assert sheet[192:, 192:].min() == 255 and np.all(sheet[220:370, 10:180] == 128)  # empty cell; broken is grey
    assert sheet[:192, :192].std() > 10  # a's head
    assert f"wrote {out / 'summary.csv'}" in run.stdout
    page = (out / "report.html").read_text()
    assert all(f'href="{name}/report.html"' in page for name in ("a", "b", "broken"))
    assert (out / "a" / "report.html").is_file()


def test_second_run_skips_finished_subjects_and_redoes_changed_ones(first_run, cluster, tmp_path):
    finished, source, out = first_run[1], tmp_path / "in", tmp_path / "out"
    shutil.copytree(first_run[0], source)
    shutil.copytree(finished, out)
    glb_time = (out / "a" / "head.glb").stat().st_mtime_ns
    again = run_batch(source, out, BatchParams(scheduler=cluster), DEFAULTS, progress=lambda m: None)
    assert [r["status"] for r in again.records] == ["skipped", "skipped", "failed"] and not again.ok
    assert (out / "a" / "head.glb").stat().st_mtime_ns == glb_time
    # b's clicks rewritten (new bytes, same clicks), a's head.glb lost as by a killed run: both redone
    features = json.loads((source / "b" / "features.json").read_text())
    (source / "b" / "features.json").write_text(json.dumps(features, indent=4))
    (out / "a" / "head.glb").unlink()
    redone = run_batch(source, out, BatchParams(scheduler=cluster), DEFAULTS, progress=lambda m: None)
    assert [r["status"] for r in redone.records] == ["done", "done", "failed"]
    assert (out / "a" / "head.glb").is_file() and _summary(out)["a"]["run"] != _summary(finished)["a"]["run"]
    assert json.loads((out / "b" / "report.json").read_text())["stages"]["features"]["resumed"]


def test_manifest_gives_each_subject_its_parameters(first_run, cluster, tmp_path):
    source, finished, _ = first_run
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    manifest = tmp_path / "subjects.csv"
    manifest.write_text("subject,images,features,scan,landmarks,texture_size\n"
                        f"a,{source / 'a'},,{source / 'a' / 'scan.ply'},{source / 'a' / 'landmarks.json'},\n"
                        f"b,{source / 'b' / 'images'},{source / 'b' / 'features.json'},,,128\n")
    result = run_batch(manifest, out, BatchParams(scheduler=cluster), DEFAULTS, progress=lambda m: None)
    assert [r["status"] for r in result.records] == ["skipped", "done"] and result.ok  # a: as from the folder
    assert read_image(out / "b" / "head_texture.png").shape[:2] == (128, 128)
    assert read_image(finished / "b" / "head_texture.png").shape[:2] == (256, 256)


def test_manifest_errors_name_the_file_and_subject(tmp_path):
    (tmp_path / "s").mkdir()
    cases = {"subject,images,colour\nx,s,red\n": "subject 1: unknown parameter 'colour'",
             "subject,images\nx,s\nx,s\n": "subject 'x' appears twice",
             "subject,images,scan\nx,s,scan.ply\n": "give both 'scan' and 'landmarks'",
             "subject,images,texture_size\nx,s,12.5\n": "texture_size: expected an integer",
             "subject,images,texture_size\nx,s,8\n": "texture_size: must be an integer between 16",
             "subject,images\n../up,s\n": "subject id '../up'",
             "subject,images,focal_px\nx,s,-3\n": "focal_px: must be a positive number",
             "subject,images,focal_px,fov_deg\nx,s,1600,50\n": "not both",
             "subject,images,radial_terms\nx,s,3\n": "radial_terms: must be 0, 1"}
    for text, message in cases.items():
        manifest = tmp_path / "m.csv"
        manifest.write_text(text)
        with pytest.raises(InputError) as error:
            read_subjects(manifest)
        assert str(manifest) in str(error.value) and message in str(error.value), str(error.value)
    (tmp_path / "m.json").write_text(json.dumps({"subjects": [{"subject": "x", "images": "s", "generic": "coarse"}]}))
    [subject] = read_subjects(tmp_path / "m.json")
    assert subject.params.generic == "coarse" and subject.images == tmp_path / "s"
    (tmp_path / "lens.json").write_text(json.dumps({"subjects": [{"subject": "x", "images": "s", "focal_px": 1650,
                                                                  "radial_terms": 1}]}))
    [subject] = read_subjects(tmp_path / "lens.json")
    calibration = subject.params.reconstruct_params().calibration  # the camera known, its lens estimated
    assert (calibration.focal_px, calibration.fov_deg, calibration.radial_terms) == (1650.0, None, 1)


def test_bad_batch_arguments_are_one_line_errors(tmp_path, capsys):
    for argv, named in ((["batch", str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")], "none.csv"),
                        (["batch", str(tmp_path), "--out", str(tmp_path / "o"), "--scheduler", "tcp://h:1",
                          "--workers", "2"], "--scheduler"),
                        (["batch", str(tmp_path), "--out", str(tmp_path / "o"), "--memory-limit", "lots"],
                         "--memory-limit")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("o3dface: error: ") and named in err[0], err
    assert not (tmp_path / "o").exists()


def test_the_batch_client_loads_neither_open3d_nor_scipy(first_run, tmp_path):
    """The client reads manifests, fingerprints inputs and writes the summary; the workers
    run the pipeline. Run again over finished subjects, in a fresh interpreter, it imports
    none of the pipeline's libraries (their 1.5 s would add to every batch's start)."""
    source, out = tmp_path / "in", tmp_path / "out"
    for name in ("a", "b"):
        shutil.copytree(first_run[0] / name, source / name)
        shutil.copytree(first_run[1] / name, out / name)
    script = ("import sys\nfrom o3dface.cli import main\n"
              f"code = main(['batch', {str(source)!r}, '--out', {str(out)!r}, *{SMALL!r}])\n"
              "print(code, 'open3d' in sys.modules, 'scipy' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=_env(), timeout=120)
    assert done.stdout.split()[-3:] == ["0", "False", "False"], done.stdout + done.stderr
    assert "2 finished before, 0 to do" in done.stderr


def test_batch_on_a_separate_scheduler_survives_a_killed_worker(first_run, dataset, tmp_path):
    """`dask scheduler` and two `dask worker` processes; the worker that starts a subject
    is killed mid-task; Dask runs the task again on the other and the batch completes."""
    source, out = tmp_path / "in", tmp_path / "out"
    for s in ("c1", "c2"):
        shutil.copytree(dataset / "images", source / s / "images")
        shutil.copy(dataset / "features.json", source / s)
        shutil.copytree(first_run[1] / "b" / ".stages", out / s / ".stages")
    scheduler_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    procs = [subprocess.Popen([*dask, "scheduler", "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(scheduler_file)], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait(lambda: scheduler_file.is_file() and json.loads(scheduler_file.read_text() or "{}").get("address"), 60)
        address = json.loads(scheduler_file.read_text())["address"]
        workers = [subprocess.Popen([*dask, "worker", address, "--nthreads", "1", "--no-nanny", "--memory-limit",
                                     "3GiB"], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                   for _ in range(2)]
        procs += workers
        batch = subprocess.Popen([sys.executable, "-m", "o3dface", "batch", str(source), "--out", str(out),
                                  "--scheduler", address, *SMALL], env=_env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        procs.append(batch)
        marks = lambda: [p for s in ("c1", "c2") for p in (out / s / ".batch").glob("*")]
        first = _wait(lambda: marks()[:1], 120)[0]
        subject, killed = first.parent.parent.name, int(first.name.rsplit(".", 1)[1])
        assert killed in [w.pid for w in workers]
        os.kill(killed, signal.SIGKILL)
        stdout, stderr = batch.communicate(timeout=240)
        assert batch.returncode == 0, stderr[-2000:]
        records = _summary(out)
        assert [records[s]["status"] for s in ("c1", "c2")] == ["done", "done"]
        assert records[subject]["attempts"] == 2 and records[subject]["worker"].rsplit(":", 1)[1] != str(killed)
        assert (out / subject / "head.obj").is_file()
    finally:
        for p in reversed(procs):
            p.kill()
            p.wait(timeout=30)


def _wait(condition, seconds: float):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"not within {seconds} s")
