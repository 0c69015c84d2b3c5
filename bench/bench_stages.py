"""Stage timings of the reconstruction on the bundled sample (9 views over +-40 degrees,
1024x1024, 0.5 px clicks, dense generic): features, calibration, deformation (each
step), texture, evaluation; the process's peak resident memory (resource.getrusage;
tracemalloc would slow the Python-heavy stages and distort their times)."""
from __future__ import annotations

import os
import resource
import tempfile
import time
from pathlib import Path

from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.evaluation.scan import EvaluationParams, evaluate
from o3dface.io import read_landmarks, read_mesh
from o3dface.pipeline import reconstruct, write_outputs

TITLE = "Stage timings: sample subject, 9 views +-40 deg, 1024x1024, dense generic"
SIZE = int(os.environ.get("O3DFACE_BENCH_STAGES_SIZE", "1024"))


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="bench-stages-") as tmp:
        data, out = Path(tmp) / "ds", Path(tmp) / "out"
        make_dataset(load_subject("sample"), data, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=(SIZE, SIZE)))
        start = time.perf_counter()
        result = reconstruct(data / "images", data / "features.json", "dense", progress=lambda m: None)
        clock = time.perf_counter()
        write_outputs(result, out)
        outputs = time.perf_counter() - clock
        clock = time.perf_counter()
        lm = read_landmarks(data / "landmarks.json")
        measured = evaluate(read_mesh(out / "head.ply"), result.landmarks, read_mesh(data / "scan.ply"),
                            lm.points, lm.head_height, EvaluationParams())
        evaluation = time.perf_counter() - clock
        total = time.perf_counter() - start
    stages = {name: t["seconds"] for name, t in result.report["stages"].items()}
    steps = {f"deformation.{k}": v for k, v in result.report["deformation"]["seconds"].items() if k != "total"}
    rows = [{"stage": k, "seconds": float(v), "share": float(v) / total} for k, v in {**stages, **steps}.items()]
    rows += [{"stage": "outputs (files, snapshots)", "seconds": outputs, "share": outputs / total},
             {"stage": "evaluation", "seconds": evaluation, "share": evaluation / total},
             {"stage": "total", "seconds": total, "share": 1.0}]
    print(f"peak resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB; "
          f"face RMS (ICP-refined) {measured.scan_to_model.rms:.4f}")
    return rows
