"""One subject of a batch, as one Dask task: the existing pipeline (`reconstruct`,
`write_outputs`, and `evaluate` when the subject has a scan) into `OUT/<subject>/`.

The task reads the photographs itself (only paths travel through the scheduler), never
raises for the subject's own failure (bad input, a stage that gives up: the record says
at which stage, in one line), and reports what the worker process used: its peak
resident memory (getrusage: the process's peak so far, earlier tasks included), its CPU
seconds during the task (other tasks of a multi-threaded worker included) and how
many times the subject was started in this run (a worker lost mid-task makes Dask start
it again elsewhere). Each pipeline progress line is sent to the client as a Dask event.
"""
from __future__ import annotations

import os
import resource
import socket
import sys
import time
from pathlib import Path

from .inputs import Subject
from .state import write_record

EVENT_TOPIC = "o3dface-batch"
ATTEMPTS = ".batch"


def run_subject(subject: Subject, out: str | Path, run_id: str, subject_fingerprint: str,
                threads: int | None = None) -> dict:
    """Reconstruct `subject` into `out/<id>/`, write its record there last, and return it
    (plain JSON-ready values). `threads` bounds OpenCV's thread pool in this process
    (None: OpenCV's default; OpenMP and BLAS follow the process's environment, read
    when they load)."""
    if threads is not None:
        import cv2
        cv2.setNumThreads(threads)
    folder = Path(out) / subject.id
    start, cpu = time.perf_counter(), _cpu_seconds()
    progress = _Progress(subject.id)
    record = {"subject": subject.id, "status": "failed", "run": run_id, "fingerprint": subject_fingerprint,
              "worker": f"{socket.gethostname()}:{os.getpid()}", "attempts": _mark_attempt(folder, run_id)}
    try:
        record.update(_reconstruct(subject, folder, progress))
        record["status"] = "done"
    except Exception as error:  # the subject's failure is its record, never the batch's
        record.update(stage=progress.stage, error=one_line(error))
    record["seconds"], record["cpu_seconds"] = time.perf_counter() - start, _cpu_seconds() - cpu
    record["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    write_record(folder, record, subject.inputs())
    return record


def one_line(error: BaseException) -> str:
    """An exception as one line: an InputError's own message, else its type and message."""
    from ..errors import O3dfaceError
    text = str(error) if isinstance(error, O3dfaceError) else f"{type(error).__name__}: {error}"
    return " ".join(text.split()) or type(error).__name__


def _reconstruct(subject: Subject, folder: Path, progress: "_Progress") -> dict:
    """The pipeline on one subject; its figures for the summary."""
    from ..pipeline import OUTPUT_NAMES, reconstruct, write_outputs
    protect = subject.inputs()
    result = reconstruct(subject.images, subject.features, params=subject.params.reconstruct_params(),
                         cache_dir=folder / ".stages", resume=True, progress=progress)
    seconds = {name: t["seconds"] for name, t in result.report["stages"].items()}
    progress.stage = "outputs"
    clock = time.perf_counter()
    written = write_outputs(result, folder, protect, snapshot_size=subject.params.snapshot_size)
    seconds["outputs"] = time.perf_counter() - clock
    figures = {"s2_points": result.report["s2_points"], "focal_px": float(result.cameras.K[0, 0]),
               "reprojection_rmse_px": float(result.report["calibration_rmse_px"])}
    if subject.scan is not None:
        progress.stage = "evaluation"
        clock = time.perf_counter()
        evaluation, pictures = _evaluate(subject, result, folder / "evaluation", protect)
        seconds["evaluation"] = time.perf_counter() - clock
        written.update(pictures)
        figures.update(face_rms=evaluation.scan_to_model.rms,
                       **{f"table1_{region}": value for region, value in evaluation.table.items()})
    outputs = sorted({*OUTPUT_NAMES, *(str(Path(p).relative_to(folder)) for p in written.values())})
    return {**figures, **{f"seconds_{k}": v for k, v in seconds.items()}, "outputs": outputs}


def _evaluate(subject: Subject, result, out: Path, protect):
    """Table 1 and the face RMS against the subject's scan (o3dface.evaluation.scan, ICP-refined)."""
    from ..evaluation.scan import evaluate, write_evaluation
    from ..io import read_landmarks, read_mesh
    scan, truth = read_mesh(subject.scan), read_landmarks(subject.landmarks)
    evaluation = evaluate(result.mesh, result.landmarks, scan, truth.points, truth.head_height)
    return evaluation, write_evaluation(evaluation, result.mesh, scan, truth.points, out, protect)


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process so far (all its threads)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _mark_attempt(folder: Path, run_id: str) -> int:
    """Leave `folder/.batch/<run>.<host>.<pid>` and return how many this run has left
    (this one included); markers of earlier runs go."""
    marks = folder / ATTEMPTS
    marks.mkdir(parents=True, exist_ok=True)
    for old in marks.iterdir():
        if not old.name.startswith(f"{run_id}."):
            old.unlink(missing_ok=True)
    (marks / f"{run_id}.{socket.gethostname()}.{os.getpid()}").touch()
    return sum(1 for p in marks.iterdir() if p.name.startswith(f"{run_id}."))


class _Progress:
    """The pipeline's progress callback: follows its "[i/n] stage" lines to know the stage
    running (for a failure's record) and forwards each line to the client."""

    def __init__(self, subject_id: str):
        from ..pipeline import STAGES
        self.subject_id, self.stage = subject_id, "input"
        self._starts = {f"[{i}/{len(STAGES)}] {name}": name for i, name in enumerate(STAGES, 1)}

    def __call__(self, message: str) -> None:
        self.stage = next((name for prefix, name in self._starts.items() if message.startswith(prefix)), self.stage)
        try:
            from distributed import get_worker
            get_worker().log_event(EVENT_TOPIC, {"subject": self.subject_id, "message": message})
        except (ImportError, ValueError):  # not inside a Dask worker: a serial run
            print(f"[{self.subject_id}] {message}", file=sys.stderr, flush=True)
