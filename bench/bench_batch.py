"""o3dface batch against the same subjects one after the other: 8 synthetic ICT
identities (9 views over +-40 degrees, 768x768, 0.5 px clicks, the pipeline's default
settings, no evaluation), reconstructed serially in this process (with its default
threads: OpenMP, BLAS and OpenCV as many as there are CPUs unless the environment says
otherwise), then by `run_batch` on a LocalCluster of 2 workers with 1 thread each
(OpenMP, BLAS and OpenCV held to 1), then by `run_batch` again over the finished batch
(every subject skipped). Then the same comparison as a user runs it, whole processes with
their start-up: `o3dface reconstruct` once a subject, one after the other, against one
`o3dface batch --workers 2`, in `ROUNDS` rounds that alternate which goes first (this
machine's speed drifts by 10-15 % between runs minutes apart: one pair is not a result),
each round's ratio and their median. Also: a LocalCluster's start-up and the scheduling
cost of one task (500 empty ones). The datasets are kept in bench/out/batch/ for re-runs.
"""
from __future__ import annotations

import os
import resource
import statistics
import shutil
import subprocess
import sys
import time
from pathlib import Path

from o3dface.batch import BatchParams, SubjectParams, read_subjects, run_batch
from o3dface.batch.state import fingerprint
from o3dface.batch.task import run_subject
from o3dface.capture.synth import SynthParams, load_subject, make_dataset

TITLE = "Batch: 8 ICT subjects, 768x768, serial vs LocalCluster(2 workers x 1 thread)"
# the eight identities of the first measurement, kept so that rounds compare
SEEDS = [int(s) for s in os.environ.get("O3DFACE_BENCH_BATCH_SEEDS", "1 2 4 6 7 8 9 10").split()]
ROUNDS = int(os.environ.get("O3DFACE_BENCH_BATCH_ROUNDS", "5"))
HERE = Path(__file__).resolve().parent / "out" / "batch"


def run() -> list[dict]:
    import cv2
    manifest = _datasets(SEEDS)
    threads = (f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, OpenCV {cv2.getNumThreads()} "
               f"threads, {os.cpu_count()} CPUs")
    for folder in ("serial", "batch"):
        shutil.rmtree(HERE / folder, ignore_errors=True)
    loads = [os.getloadavg()[0]]
    serial = _serial(manifest, HERE / "serial")
    loads.append(os.getloadavg()[0])
    first = run_batch(manifest, HERE / "batch", BatchParams(workers=2, threads_per_worker=1), progress=lambda m: None)
    loads.append(os.getloadavg()[0])
    again = run_batch(manifest, HERE / "batch", BatchParams(workers=2, threads_per_worker=1), progress=lambda m: None)
    rounds = [_cli_round(manifest, first_serial=k % 2 == 0) for k in range(ROUNDS)]
    failed = sum(r["status"] == "failed" for r in first.records)
    assert failed == serial["failed"] and all(r["status"] in ("skipped", "failed") for r in again.records)
    tasks = sum(r["seconds"] for r in first.records)
    batch_cpu = sum(r["cpu_seconds"] for r in first.records)
    start_up, per_task = _overheads()
    n = len(first.records)
    row = lambda case, seconds, **extra: {"case": case, "seconds": seconds, "per_subject_s": seconds / n,
                                          **{k: extra.get(k) for k in ("vs_serial", "cpu_per_subject_s",
                                                                      "cores_used", "load_before", "note")}}
    ratios = [serial_run["seconds"] / batch_run["seconds"] for serial_run, batch_run in rounds]
    as_processes = [
        line
        for k, (serial_run, batch_run) in enumerate(rounds, 1)
        for line in (
            row(f"round {k}: 8 x `o3dface reconstruct` processes", serial_run["seconds"], vs_serial=1.0,
                cpu_per_subject_s=serial_run["cpu"] / n, cores_used=serial_run["cpu"] / serial_run["seconds"],
                note=f"one after the other, start-up included; {serial_run['failed']} failed; "
                     f"{'first' if k % 2 else 'second'} in the round"),
            row(f"round {k}: `o3dface batch --workers 2` process", batch_run["seconds"],
                vs_serial=serial_run["seconds"] / batch_run["seconds"], cpu_per_subject_s=batch_run["cpu"] / n,
                cores_used=batch_run["cpu"] / batch_run["seconds"],
                note=f"start-up, cluster and summary included; exit {batch_run['returncode']}"))]
    return [
        row("serial, one process", serial["seconds"], vs_serial=1.0, cpu_per_subject_s=serial["cpu"] / n,
            cores_used=serial["cpu"] / serial["seconds"], load_before=loads[0], note=threads),
        row("batch, LocalCluster 2x1", first.seconds, vs_serial=serial["seconds"] / first.seconds,
            cpu_per_subject_s=batch_cpu / n, cores_used=batch_cpu / first.seconds, load_before=loads[1],
            note=f"{failed} failed both ways; task mean {tasks / n:.1f} s; overhead a task "
                 f"{(2 * first.seconds - tasks) / n:.2f} s (2 x wall - sum of tasks, / subjects)"),
        row("batch again (all finished)", again.seconds, vs_serial=serial["seconds"] / again.seconds,
            load_before=loads[2], note=f"{100 * again.seconds / first.seconds:.2f} % of the first batch"),
        *as_processes,
        row(f"processes, median of {len(rounds)} rounds", statistics.median(b["seconds"] for _, b in rounds),
            vs_serial=statistics.median(ratios),
            note=f"batch against serial processes, per round {', '.join(f'{r:.2f}' for r in ratios)}x"),
        row("LocalCluster(2) start-up", start_up, note="cluster and client, no task"),
        row("one empty task", per_task, note="500 tasks on 2 workers, per task"),
    ]


def _datasets(seeds: list[int]) -> Path:
    """ict:SEED for each seed rendered into HERE/data (once) and a manifest of their images and clicks."""
    lines = ["subject,images,features"]
    for seed in seeds:
        folder = HERE / "data" / f"ict{seed}"
        if not (folder / "features.json").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            make_dataset(load_subject(f"ict:{seed}"), folder,
                         SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(768, 768)))
        lines.append(f"ict{seed},data/ict{seed}/images,data/ict{seed}/features.json")
    manifest = HERE / "subjects.csv"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


def _serial(manifest: Path, out: Path) -> dict:
    """The subjects one after the other in this process, through the batch's own task."""
    import cv2
    subjects = read_subjects(manifest, SubjectParams())
    cpu = resource.getrusage(resource.RUSAGE_SELF)
    start = time.perf_counter()
    failed = sum(run_subject(s, out, "serial", fingerprint(s))["status"] == "failed" for s in subjects)
    seconds = time.perf_counter() - start
    used = resource.getrusage(resource.RUSAGE_SELF)
    return {"seconds": seconds, "cpu": used.ru_utime - cpu.ru_utime + used.ru_stime - cpu.ru_stime,
            "cv_threads": cv2.getNumThreads(), "failed": failed}


def _cli(arguments: list[str]) -> dict:
    """One `o3dface` process: its wall-clock and CPU seconds (its children included) and exit code."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "o3dface", *arguments], cwd=HERE,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return {"seconds": seconds, "cpu": cpu, "returncode": done.returncode}


def _cli_round(manifest: Path, first_serial: bool) -> tuple[dict, dict]:
    """One round of the user's comparison, into fresh folders: (the serial processes, the batch process)."""
    for folder in ("cli_serial", "cli_batch"):
        shutil.rmtree(HERE / folder, ignore_errors=True)
    serial = lambda: _cli_serial(SEEDS, HERE / "cli_serial")
    batch = lambda: _cli(["batch", str(manifest), "--out", str(HERE / "cli_batch"), "--workers", "2"])
    if first_serial:
        done_serial = serial()
        return done_serial, batch()
    done_batch = batch()
    return serial(), done_batch


def _cli_serial(seeds: list[int], out: Path) -> dict:
    """`o3dface reconstruct` once a subject, one after the other, as a shell loop runs them."""
    runs = [_cli(["reconstruct", f"data/ict{seed}/images", "--features", f"data/ict{seed}/features.json",
                  "--out", str(out / f"ict{seed}")]) for seed in seeds]
    return {"seconds": sum(r["seconds"] for r in runs), "cpu": sum(r["cpu"] for r in runs),
            "failed": sum(r["returncode"] != 0 for r in runs)}


def _overheads() -> tuple[float, float]:
    """A LocalCluster(2 workers x 1 thread)'s start-up, and the seconds one empty task costs."""
    from distributed import Client, LocalCluster
    start = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        start_up = time.perf_counter() - start
        client.gather(client.map(abs, range(-20, 0)))  # warm
        clock = time.perf_counter()
        client.gather(client.map(abs, range(500)))
        per_task = (time.perf_counter() - clock) / 500
    return start_up, per_task
