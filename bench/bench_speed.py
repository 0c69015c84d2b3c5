"""Speed as a user sees it: whole processes, start-up included, against pycolmap.

The sample subject over +-40 degrees of yaw at 9, 17 and 33 views, 1024x1024, 0.5 px
clicks; a plain render and a photo-like capture (a light fixed in the room, the room
behind the head, sensor noise 2 grey levels, JPEG q90). Per capture, rounds of, in turn:
`o3dface calibrate DIR`, pycolmap's whole run on the same images in a process of its
own (SIFT + exhaustive matching + incremental mapping, `calib.colmap.colmap_calibrate`)
and `o3dface reconstruct DIR`; `O3DFACE_BENCH_RUNS` rounds (default 3) at the fewest
views, `O3DFACE_BENCH_RUNS_MORE_VIEWS` (default 1) at the others;
`O3DFACE_BENCH_SPEED_VIEWS` and `O3DFACE_BENCH_SPEED_CAPTURES` choose them. Reported: the
median wall time of each, the peak resident memory of `reconstruct` (the child's
rusage), both calibrations' focal error against the ground truth, the features and
calibration stages' seconds from reconstruct's report.json; then the cost exponents
from the fewest to the most views (log t_n/t_m over log n/m) and `o3dface --help`'s
wall time. Datasets are kept in bench/out/speed/.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from o3dface.capture.conditions import CaptureConditions
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.io import read_cameras

TITLE = "Speed: whole processes on 2 cores, the sample at 9/17/33 views, 1024x1024, against pycolmap"
RUNS = int(os.environ.get("O3DFACE_BENCH_RUNS", "3"))
RUNS_MORE_VIEWS = int(os.environ.get("O3DFACE_BENCH_RUNS_MORE_VIEWS", "1"))
VIEWS = [int(v) for v in os.environ.get("O3DFACE_BENCH_SPEED_VIEWS", "9 17 33").split()]
CAPTURES = {name: conditions for name, conditions in {
    "plain": CaptureConditions(),
    "photo-like": CaptureConditions(lighting=True, background="clutter", sensor_noise=2.0, jpeg_quality=90),
}.items() if name in os.environ.get("O3DFACE_BENCH_SPEED_CAPTURES", "plain photo-like").split()}
HERE = Path(__file__).resolve().parent / "out" / "speed"
PYCOLMAP = ("import sys; from pathlib import Path; from o3dface.calib.colmap import colmap_calibrate; "
            "from o3dface.io import write_cameras; d = Path(sys.argv[1]); "
            "r = colmap_calibrate(d / 'images', sorted(p.name for p in (d / 'images').iterdir())); "
            "write_cameras(Path(sys.argv[2]), r.cameras)")


def run() -> list[dict]:
    rows = []
    for capture, conditions in CAPTURES.items():
        for views in VIEWS:
            runs = RUNS if views == min(VIEWS) else RUNS_MORE_VIEWS
            rows.append(_row(capture, views, _dataset(capture, views, conditions), runs))
    for capture in CAPTURES:
        rows += _exponents([r for r in rows if r["capture"] == capture])
    help_s = min(_timed([sys.executable, "-m", "o3dface", "--help"])[0] for _ in range(RUNS))
    rows.append({"capture": "o3dface --help", "views": None, "calibrate_s": help_s})
    keys = list(rows[0])
    return [{k: r.get(k) for k in keys} for r in rows]


def _dataset(capture: str, views: int, conditions: CaptureConditions) -> Path:
    folder = HERE / f"{capture}_{views}"
    if not (folder / "features.json").is_file():
        make_dataset(load_subject("sample"), folder, SynthParams(views=views, yaw_deg=40.0, noise_px=0.5,
                                                                 size=(1024, 1024), capture=conditions))
    return folder


def timed_rounds(folder: Path, out: Path, rounds: int) -> tuple[dict, int]:
    """`rounds` of `o3dface calibrate`, pycolmap's whole run and `o3dface reconstruct` on
    `folder`, in turn, writing into `out`: the median wall seconds of each (NaN where every
    run failed) and reconstruct's peak resident KiB."""
    runs = {"calibrate": [], "pycolmap": [], "reconstruct": []}
    peak = []
    for _ in range(rounds):
        runs["calibrate"].append(_timed([sys.executable, "-m", "o3dface", "calibrate", str(folder),
                                         "--out", str(out / "ours.json")])[0])
        runs["pycolmap"].append(_timed([sys.executable, "-c", PYCOLMAP, str(folder), str(out / "pycolmap.json")])[0])
        seconds, rss = _timed([sys.executable, "-m", "o3dface", "reconstruct", str(folder),
                               "--out", str(out / "reconstruction")])
        runs["reconstruct"].append(seconds)
        peak.append(rss)
    median = {k: float(np.median([v for v in values if v is not None] or [np.nan])) for k, values in runs.items()}
    return median, max(peak)


def _row(capture: str, views: int, folder: Path, rounds: int) -> dict:
    truth = read_cameras(folder / "cameras.json")
    out = HERE / "runs" / folder.name
    median, peak = timed_rounds(folder, out, rounds)
    stages = json.loads((out / "reconstruction" / "report.json").read_text())["stages"]
    return {"capture": capture, "views": views, "runs": rounds, "calibrate_s": median["calibrate"], "pycolmap_s": median["pycolmap"],
            "vs_pycolmap": median["calibrate"] / median["pycolmap"], "reconstruct_s": median["reconstruct"],
            "features_s": stages["features"]["seconds"], "calibration_s": stages["calibration"]["seconds"],
            "peak_gib": peak / 2**20,
            "focal_err_pct": _focal_error(out / "ours.json", truth),
            "pycolmap_focal_err_pct": _focal_error(out / "pycolmap.json", truth)}


def _timed(command: list[str]) -> tuple[float | None, int]:
    """Wall seconds (None when it failed) and peak resident KiB of one child process."""
    start = time.perf_counter()
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - start
    error = child.stderr.read().decode(errors="replace")
    child.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        print(f"failed: {' '.join(command[2:4])}: {error.strip()[-300:]}")
        return None, usage.ru_maxrss
    return seconds, usage.ru_maxrss


def _focal_error(path: Path, truth) -> float | None:
    if not path.is_file():
        return None
    return float(100 * abs(read_cameras(path).K[0, 0] / truth.K[0, 0] - 1))


def _exponents(rows: list[dict]) -> list[dict]:
    """Cost exponents from the fewest to the most views: log(t_n / t_m) / log(n / m)."""
    first, last = min(rows, key=lambda r: r["views"]), max(rows, key=lambda r: r["views"])
    if first is last:
        return []
    return [{"capture": f"{first['capture']}: exponent {first['views']}->{last['views']} views", "views": None,
             **cost_exponents(first, last, "views",
                              ("calibrate_s", "pycolmap_s", "reconstruct_s", "features_s", "calibration_s"))}]


def cost_exponents(first: dict, last: dict, over: str, keys) -> dict:
    """{key: log(last[key] / first[key]) / log(last[over] / first[over])} (None where a
    time is missing): how each cost grows with `over` (views, pixels)."""
    ratio = np.log(last[over] / first[over])
    return {key: float(np.log(last[key] / first[key]) / ratio) if last[key] and first[key] else None for key in keys}
