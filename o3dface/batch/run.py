"""A batch on Dask: one task a subject (`task.run_subject`), on a LocalCluster of worker
processes by default (the pipeline holds the GIL, so threads would not run it in
parallel) or on any running scheduler. Finished subjects are skipped before anything is
started; a worker lost mid-task makes Dask start its task again elsewhere (up to the
scheduler's `allowed-failures`, 3 by default); each subject's progress and the overall
count are printed as they come; OUT/summary.csv, summary.json and contact_sheet.png
close the run.

On a cluster, every worker needs o3dface installed and must see INPUT and OUT at the
same paths as the client (a shared file system): the tasks read and write them there.
"""
from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import InputError
from ..io import refuse_overwrite
from .inputs import Subject, SubjectParams, read_subjects
from .state import fingerprint, finished
from .summary import write_summary
from .task import EVENT_TOPIC, one_line, run_subject

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class BatchParams:
    """Where the tasks run. scheduler: the address of a running Dask scheduler
    ("tcp://host:8786"); None starts a LocalCluster of `workers` processes (default: the
    CPUs / threads_per_worker) with `threads_per_worker` threads each, every worker's
    memory bounded by `memory_limit` ("auto": the machine's memory shared equally, or a
    size such as "4GiB"; a worker past it is restarted and its task tried again).
    OpenMP, BLAS and OpenCV run one thread per task."""
    scheduler: str | None = None
    workers: int | None = None
    threads_per_worker: int = 1
    memory_limit: str = "auto"
    connect_timeout_s: float = 30.0

    def __post_init__(self):
        if self.scheduler is not None and (self.workers is not None or self.threads_per_worker != 1):
            raise InputError("--scheduler", "a running scheduler has its own workers: give no --workers "
                                            "or --threads-per-worker with it")
        if self.workers is not None and not (isinstance(self.workers, int) and 1 <= self.workers <= 1024):
            raise InputError("--workers", f"must be between 1 and 1024, got {self.workers!r}")
        if not (isinstance(self.threads_per_worker, int) and 1 <= self.threads_per_worker <= 256):
            raise InputError("--threads-per-worker", f"must be between 1 and 256, got {self.threads_per_worker!r}")
        if self.memory_limit != "auto":
            from dask.utils import parse_bytes
            try:
                parse_bytes(self.memory_limit)
            except (ValueError, TypeError):
                raise InputError("--memory-limit", f"expected 'auto' or a size such as 4GiB, got "
                                                   f"{self.memory_limit!r}") from None

    def local_workers(self) -> int:
        return self.workers or max(1, (os.cpu_count() or 1) // self.threads_per_worker)


@dataclass(frozen=True)
class BatchResult:
    """One record a subject, in the input's order (status "done", "skipped" or
    "failed"), the summary files written, and the run's wall-clock seconds."""
    records: list[dict]
    written: dict[str, Path]
    seconds: float

    @property
    def ok(self) -> bool:
        return all(r["status"] != "failed" for r in self.records)


def run_batch(source: str | Path, out: str | Path, params: BatchParams = BatchParams(),
              defaults: SubjectParams = SubjectParams(),
              progress: Callable[[str], None] | None = None) -> BatchResult:
    """Reconstruct every subject of `source` (a folder of subject folders or a CSV/JSON
    manifest, see `inputs`) into `out/<subject>/`, skipping those finished with the same
    inputs and parameters; `defaults` are the settings of subjects that give none."""
    say = progress or (lambda message: print(message, file=sys.stderr, flush=True))
    start = time.perf_counter()
    subjects, out = read_subjects(source, defaults), Path(out)
    for subject in subjects:
        refuse_overwrite(out / subject.id, (Path(source), *subject.inputs()))
    run_id = f"{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
    records, pending = {}, []
    for subject in subjects:
        subject_fingerprint = fingerprint(subject)
        record = finished(out / subject.id, subject_fingerprint)
        if record is None:
            pending.append((subject, subject_fingerprint))
        else:
            records[subject.id] = {**record, "status": "skipped"}
    say(f"{len(subjects)} subjects: {len(records)} finished before, {len(pending)} to do")
    info = {"run": run_id, "source": str(source), "subjects": len(subjects)}
    if pending:
        with _client(params, say) as client:
            info.update(_describe(client, say))
            records.update(_compute(client, pending, out, run_id, say))
    ordered = [records[s.id] for s in subjects]
    info["seconds"] = time.perf_counter() - start
    written = write_summary(out, ordered, info, protect=(Path(source),))
    failed = [r["subject"] for r in ordered if r["status"] == "failed"]
    say(f"{len(ordered) - len(failed)}/{len(ordered)} subjects reconstructed"
        + (f"; failed: {', '.join(failed)}" if failed else "") + f" ({info['seconds']:.1f} s)")
    return BatchResult(ordered, written, info["seconds"])


def _compute(client, pending: list[tuple[Subject, str]], out: Path, run_id: str, say) -> dict[str, dict]:
    """Submit one task a subject and gather the records as they finish."""
    from distributed import as_completed
    client.subscribe_topic(EVENT_TOPIC, lambda event: say(f"  [{event[1]['subject']}] {event[1]['message']}"))
    futures = {client.submit(run_subject, subject, str(out), run_id, subject_fingerprint, 1,
                             key=f"o3dface-{subject.id}-{run_id}", pure=False): (subject, subject_fingerprint)
               for subject, subject_fingerprint in pending}
    records, failed, start = {}, 0, time.perf_counter()
    for done, future in enumerate(as_completed(futures), 1):
        subject, subject_fingerprint = futures[future]
        try:
            record = future.result()
        except Exception as error:  # the task never returned: its workers were lost, or it could not start
            record = {"subject": subject.id, "status": "failed", "stage": "worker", "error": one_line(error),
                      "run": run_id, "fingerprint": subject_fingerprint}
        records[subject.id] = record
        failed += record["status"] == "failed"
        say(f"[{done}/{len(futures)}] {subject.id}: {_outcome(record)}; {failed} failed so far, "
            f"{time.perf_counter() - start:.0f} s")
    client.unsubscribe_topic(EVENT_TOPIC)
    return records


def _outcome(record: dict) -> str:
    if record["status"] == "failed":
        return f"failed at {record.get('stage')}: {record.get('error')}"
    return (f"done in {record['seconds']:.1f} s (f {record['focal_px']:.1f} px, {record['s2_points']} S2 points, "
            f"RMSE {record['reprojection_rmse_px']:.2f} px, worker peak {record['peak_rss_mib']:.0f} MiB)")


@contextlib.contextmanager
def _client(params: BatchParams, say):
    """A Dask client: of the scheduler at `params.scheduler`, or of a new LocalCluster."""
    import dask
    from distributed import Client, LocalCluster
    if params.scheduler is not None:
        try:
            client = Client(params.scheduler, timeout=params.connect_timeout_s)
        except (OSError, TimeoutError, ValueError) as error:
            raise InputError("--scheduler", f"cannot reach {params.scheduler}: {one_line(error)}") from None
        with client:
            try:
                client.wait_for_workers(1, timeout=params.connect_timeout_s)
            except TimeoutError:
                raise InputError("--scheduler", f"{params.scheduler} has no worker after "
                                                f"{params.connect_timeout_s:g} s") from None
            yield client
        return
    # Dask's nanny gives its workers MALLOC_TRIM_THRESHOLD_=65536; glibc then stops adapting
    # its mmap threshold and maps and unmaps the pipeline's large numpy temporaries each time:
    # 1.57 M page faults a subject instead of 35 k, 7.7 s of system time instead of 0.6 s,
    # +44 % wall time (measured on ict:2, 768x768). The workers keep glibc's default.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}), \
            LocalCluster(n_workers=params.local_workers(), threads_per_worker=params.threads_per_worker,
                         processes=True, memory_limit=params.memory_limit, dashboard_address=":0",
                         env={name: "1" for name in THREAD_VARIABLES}) as cluster, Client(cluster) as client:
        yield client


def _describe(client, say) -> dict:
    """Print and return the scheduler, its workers, their memory limits and the dashboard."""
    info = client.scheduler_info()
    workers = list(info.get("workers", {}).values())
    limits = sorted({w.get("memory_limit") or 0 for w in workers})
    threads = sum(w.get("nthreads", 0) for w in workers)
    say(f"scheduler {info.get('address')}: {len(workers)} workers, {threads} threads, memory limit "
        f"{', '.join(f'{m / 2 ** 30:.1f} GiB' for m in limits) or 'none'} a worker")
    if importlib.util.find_spec("bokeh") is None:  # distributed names a dashboard it cannot draw without it
        say("dashboard: none (bokeh is not installed; `pip install bokeh` beside the scheduler for one)")
    elif "dashboard" in info.get("services", {}):
        say(f"dashboard: {client.dashboard_link}")
    else:
        say("dashboard: none (the scheduler serves none)")
    return {"scheduler": info.get("address"), "workers": len(workers), "threads": threads,
            "memory_limit_bytes": limits}
