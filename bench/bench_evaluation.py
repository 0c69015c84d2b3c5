"""Distance evaluation against pymeshlab's Hausdorff sampling at equal sample counts.

The scan: the sample scan midpoint-subdivided `O3DFACE_BENCH_EVAL_SUBDIVISIONS` times
(default 3: 438,788 vertices, the first refinement of at least 300k, on the scan's own surface). The model:
the dense generic head deformed onto the sample (`experiment.run_trial`, 300 S2 points,
seed 0), in the scan's frame and units. Both one-way directions run at each count of
`O3DFACE_BENCH_EVAL_SAMPLES` (default 1e5, 1e6): ours is `evaluate.surface_distances`
(numpy area sampling + Open3D RaycastingScene.compute_distance), the reference is
`evaluate.reference_distances` (pymeshlab `get_hausdorff_distance`, face sampling). Each
wall time is the whole call (sampling, acceleration structure, queries), the least of
`O3DFACE_BENCH_EVAL_REPEATS` (default 3) runs, ours and the reference alternating, so
that load from other processes on the machine weighs on neither. `speedup` is the
reference's time over ours; `*_rel` are (ours - reference) / reference.
"""
from __future__ import annotations

import os
import time

from o3dface.capture.synth import load_subject
from o3dface.evaluation.experiment import run_trial
from o3dface.evaluation.scan import reference_distances, surface_distances
from o3dface.head import load_generic

SUBDIVISIONS = int(os.environ.get("O3DFACE_BENCH_EVAL_SUBDIVISIONS", "3"))
SAMPLES = [int(float(s)) for s in os.environ.get("O3DFACE_BENCH_EVAL_SAMPLES", "1e5,1e6").split(",")]
REPEATS = int(os.environ.get("O3DFACE_BENCH_EVAL_REPEATS", "3"))
TITLE = (f"Evaluation vs pymeshlab Hausdorff: sample scan subdivided x{SUBDIVISIONS} against the "
         "dense generic deformed onto it (scan units)")


def run() -> list[dict]:
    subject = load_subject("sample")
    scan = subject.scan.subdivide_midpoint(SUBDIVISIONS)
    model = run_trial(load_generic("dense"), subject, 300, seed=0).mesh
    print(f"scan {len(scan.vertices)} vertices / {len(scan.triangles)} triangles; "
          f"model {len(model.vertices)} vertices")
    surface_distances(model, scan, 1000)
    reference_distances(model, model, 1000)
    rows = []
    for samples in SAMPLES:
        for name, sampled, target in (("model->scan", model, scan), ("scan->model", scan, model)):
            rows.append(_row(name, sampled, target, samples))
    return rows


def _row(direction: str, sampled, target, samples: int) -> dict:
    ours_s, ref_s = float("inf"), float("inf")
    for _ in range(REPEATS):
        ours, seconds = _timed(surface_distances, sampled, target, samples, seed=0)
        ours_s = min(ours_s, seconds)
        theirs, seconds = _timed(reference_distances, sampled, target, samples)
        ref_s = min(ref_s, seconds)
    rel = lambda a, b: (a - b) / b
    return {"direction": direction, "samples": samples, "ours_s": ours_s, "pymeshlab_s": ref_s,
            "speedup": ref_s / ours_s, "speedup_ok": ref_s / ours_s >= 5.0,
            "ours_rms": ours.rms, "ref_rms": theirs.rms, "rms_rel": rel(ours.rms, theirs.rms),
            "ours_mean": ours.mean, "ref_mean": theirs.mean, "mean_rel": rel(ours.mean, theirs.mean),
            "ours_max": ours.max, "ref_max": theirs.max, "max_rel": rel(ours.max, theirs.max),
            "ref_count": theirs.count}


def _timed(function, *args, **kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - start
