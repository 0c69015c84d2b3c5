"""Calibration against pycolmap on the same images: wall time and error against ground truth.

The sample subject, 9 views over +-40 degrees of yaw, 1024x1024, click noise 0.5 px, one
dataset per seed (`O3DFACE_BENCH_SEEDS` seeds, default 3). pycolmap runs its full
pipeline (SIFT features + exhaustive matching + incremental mapping, one shared
SIMPLE_PINHOLE camera, principal point at the image centre) with its RANSAC/mapper seed
set to the dataset's seed; the rendered images do not depend on the seed (only the
clicks do). Our calibration runs as `o3dface calibrate DIR --out cameras.json` (features
+ self-calibration) when that command exists; `speedup` is pycolmap's wall time over
ours. Errors: focal (%), worst per-view rotation after a similarity alignment on the
camera centres (degrees), both against the ground-truth cameras.
"""
from __future__ import annotations

import contextlib
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from o3dface.calib.colmap import ColmapParams, colmap_calibrate, compare
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.io import Cameras, read_cameras

TITLE = "Calibration vs pycolmap: sample subject, 9 views +-40 deg, 1024x1024, 0.5 px clicks"
SEEDS = int(os.environ.get("O3DFACE_BENCH_SEEDS", "3"))


def run() -> list[dict]:
    ours_available = _our_calibration_available()
    if not ours_available:
        print("our calibration is not available (no o3dface/features/points.py or no `o3dface calibrate` "
              "command): reporting pycolmap's figures alone")
    subject = load_subject("sample")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-calibration-") as tmp:
        for seed in range(SEEDS):
            dataset = Path(tmp) / f"seed_{seed}"
            make_dataset(subject, dataset, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5,
                                                       size=(1024, 1024), seed=seed))
            truth = read_cameras(dataset / "cameras.json")
            row = {"seed": seed, **_pycolmap_row(dataset, truth, seed)}
            if ours_available:
                row.update(_our_row(dataset, truth, row["pycolmap_s"], Path(tmp) / f"ours_{seed}.json"))
            rows.append(row)
    return rows + [_median_row(rows)]


def _pycolmap_row(dataset: Path, truth: Cameras, seed: int) -> dict:
    start = time.perf_counter()
    result = colmap_calibrate(dataset / "images", sorted(truth.views), params=ColmapParams(seed=seed))
    wall = time.perf_counter() - start
    errors = compare(truth, result.cameras)
    return {"pycolmap_s": wall, "features_s": result.timings["features"],
            "matching_s": result.timings["matching"], "mapping_s": result.timings["mapping"],
            "registered": f"{result.registered}/{result.n_views}", "points": len(result.points),
            "pycolmap_focal_err_pct": errors.focal_diff_pct,
            "pycolmap_rot_err_deg": float(errors.rotation_diff_deg.max()),
            "pycolmap_relrot_err_deg": float(errors.relative_rotation_diff_deg.max())}


def _our_row(dataset: Path, truth: Cameras, pycolmap_s: float, out: Path) -> dict:
    """Our calibration through its command; a failure is reported, never filled in."""
    from o3dface.cli import main
    stderr = io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stderr(stderr):
        code = main(["calibrate", str(dataset), "--out", str(out)])
    wall = time.perf_counter() - start
    if code != 0 or not out.is_file():
        print(f"our calibration failed on {dataset.name}: {stderr.getvalue().strip()[-300:]}")
        return {"ours_s": None, "ours_focal_err_pct": None, "ours_rot_err_deg": None, "speedup": None}
    errors = compare(truth, read_cameras(out))
    return {"ours_s": wall, "ours_focal_err_pct": errors.focal_diff_pct,
            "ours_rot_err_deg": float(errors.rotation_diff_deg.max()), "speedup": pycolmap_s / wall}


def _median_row(rows: list[dict]) -> dict:
    """Per numeric column, the median over the seeds (errors: the median of their sizes)."""
    median = {"seed": "median"}
    for key in list(rows[0])[1:]:
        values = [r[key] for r in rows if isinstance(r[key], (int, float))]
        median[key] = float(np.median(np.abs(values) if "err" in key else values)) if values else None
    return median


def _our_calibration_available() -> bool:
    """Our front end (o3dface/features/points.py) and the `o3dface calibrate` command both exist."""
    import argparse
    import importlib.util
    from o3dface.cli import build_parser
    if importlib.util.find_spec("o3dface.features.points") is None:
        return False
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return "calibrate" in commands.choices
