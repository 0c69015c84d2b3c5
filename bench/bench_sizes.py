"""Speed and accuracy by image size, as a user sees it: whole processes against pycolmap.

The sample over +-40 degrees of yaw, 9 views, 0.5 px clicks, plain renders at 1024x1024,
2048x1536 and a phone's 4000x3000 (`O3DFACE_BENCH_SIZES` chooses them). Per size,
`O3DFACE_BENCH_RUNS` rounds (default 2) of, in turn, `o3dface calibrate DIR`, pycolmap's
whole run on the same images and `o3dface reconstruct DIR` (as `bench_speed` runs them).
Reported: median wall times, the ratio to pycolmap, reconstruct's peak resident memory
and features stage, the S2 tracks, both focal errors and the face RMS against the scan
(aligned by the camera centres); then the cost exponents over the pixels from the
smallest size to the largest (log t_n/t_m over log pixels_n/pixels_m). Datasets are kept
in bench/out/sizes/.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from bench.bench_conditions import camera_aligned_face_errors
from bench.bench_speed import _focal_error, cost_exponents, timed_rounds
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.io import read_cameras, read_landmarks, read_mesh

TITLE = "Image size: whole processes on 2 cores, the sample at 9 views, 1024x1024 to 4000x3000, against pycolmap"
RUNS = int(os.environ.get("O3DFACE_BENCH_RUNS", "2"))
SIZES = [tuple(int(n) for n in s.split("x")) for s in
         os.environ.get("O3DFACE_BENCH_SIZES", "1024x1024 2048x1536 4000x3000").split()]
HERE = Path(__file__).resolve().parent / "out" / "sizes"


def run() -> list[dict]:
    rows = [_row(size, _dataset(size)) for size in SIZES]
    return rows + _exponents(rows)


def _dataset(size: tuple[int, int]) -> Path:
    folder = HERE / f"sample_9_{size[0]}x{size[1]}"
    if not (folder / "features.json").is_file():
        make_dataset(load_subject("sample"), folder, SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=size))
    return folder


def _row(size: tuple[int, int], folder: Path) -> dict:
    truth = read_cameras(folder / "cameras.json")
    out = HERE / "runs" / folder.name
    median, peak = timed_rounds(folder, out, RUNS)
    recon = out / "reconstruction"
    report = json.loads((recon / "report.json").read_text())
    rms = camera_aligned_face_errors(read_mesh(recon / "head.ply"), read_cameras(recon / "cameras.json"), truth,
                                     read_mesh(folder / "scan.ply"), read_landmarks(folder / "landmarks.json"),
                                     samples=50_000)["rms"]
    return {"size": f"{size[0]}x{size[1]}", "megapixels": size[0] * size[1] / 1e6, "runs": RUNS,
            "calibrate_s": median["calibrate"], "pycolmap_s": median["pycolmap"],
            "vs_pycolmap": median["calibrate"] / median["pycolmap"], "reconstruct_s": median["reconstruct"],
            "features_s": report["stages"]["features"]["seconds"], "peak_gib": peak / 2**20,
            "s2_tracks": report["s2_points"], "face_rms": rms,
            "focal_err_pct": _focal_error(out / "ours.json", truth),
            "pycolmap_focal_err_pct": _focal_error(out / "pycolmap.json", truth)}


def _exponents(rows: list[dict]) -> list[dict]:
    """Cost exponents over the pixels, smallest size to largest."""
    first, last = rows[0], rows[-1]
    if first is last:
        return []
    return [{"size": f"exponent {first['size']}->{last['size']}",
             **cost_exponents(first, last, "megapixels", ("calibrate_s", "pycolmap_s", "reconstruct_s", "features_s"))}]
