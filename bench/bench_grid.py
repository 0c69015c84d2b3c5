"""The reconstruction over a grid of captures, one factor at a time around the standard
one (9 views over +-40 degrees, 1024x1024, 0.5 px click noise, camera at eye level):
image size, click noise (and a few gross misclicks), camera elevation, number of views
and their spread. Per capture, subject and seed: `o3dface synth`, `reconstruct` from the
images and clicks, and the camera-aligned face RMS and focal error of
`bench_conditions.measure_dataset` (a run that raises is a row too, its message the
status); for the subjects of O3DFACE_BENCH_COLMAP, pycolmap's focal error on the same
images. After the rows, a summary per capture against its goal (printed, and written to
bench/results/grid_summary.json): RMS median <= 0.006 and max <= 0.010 at 1024x1024 and
above with clicks within 2 px, max <= 0.010 for the harder captures; focal error median
<= 0.5 %.

Environment: O3DFACE_BENCH_SUBJECTS (default the sample and ict:100..119, identities no
setting was tuned on), O3DFACE_BENCH_SEEDS (default 1), O3DFACE_BENCH_CAPTURES (names
below; default all), O3DFACE_BENCH_COLMAP (subjects that also get a pycolmap run;
default none), O3DFACE_BENCH_WORKERS (processes, default 2). Datasets are kept in
bench/out/grid/ and reused; each row is also appended to bench/out/grid/rows.jsonl as it
comes (a run cut short keeps what it measured: `python -m bench.bench_grid` writes the
results from it).
"""
from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from bench.bench_conditions import colmap_focal_error, measure_dataset
from o3dface.capture.conditions import conditions_from
from o3dface.capture.synth import SynthParams, load_subject, make_dataset

TITLE = "Reconstruction over a grid of captures, one factor at a time (camera-aligned face RMS, focal error)"
HERE = Path(__file__).resolve().parent
OUT = HERE / "out" / "grid"
STANDARD = {"views": 9, "yaw_deg": 40.0, "size": (1024, 1024), "noise_px": 0.5, "pitch_deg": 0.0}
# name -> (changes to the standard capture, click outliers, goal: largest RMS median, largest RMS)
CAPTURES: dict[str, tuple[dict, int, tuple[float, float]]] = {
    "standard": ({}, 0, (0.006, 0.010)),
    "640x480": ({"size": (640, 480)}, 0, (0.010, 0.010)),
    "768x768": ({"size": (768, 768)}, 0, (0.010, 0.010)),
    "2048x2048": ({"size": (2048, 2048)}, 0, (0.006, 0.010)),
    "clicks_1px": ({"noise_px": 1.0}, 0, (0.006, 0.010)),
    "clicks_2px": ({"noise_px": 2.0}, 0, (0.006, 0.010)),
    "clicks_3px": ({"noise_px": 3.0}, 0, (0.010, 0.010)),
    "misclicks_3": ({}, 3, (0.006, 0.010)),
    "pitch_10": ({"pitch_deg": 10.0}, 0, (0.006, 0.010)),
    "pitch_20": ({"pitch_deg": 20.0}, 0, (0.010, 0.010)),
    "views_5x30": ({"views": 5, "yaw_deg": 30.0}, 0, (0.010, 0.010)),
    "views_7x25": ({"views": 7, "yaw_deg": 25.0}, 0, (0.006, 0.010)),
    "views_9x60": ({"yaw_deg": 60.0}, 0, (0.006, 0.010)),
}
FOCAL_GOAL_PCT = 0.5
DEFAULT_SUBJECTS = " ".join(["sample"] + [f"ict:{k}" for k in range(100, 120)])


def run() -> list[dict]:
    subjects = os.environ.get("O3DFACE_BENCH_SUBJECTS", DEFAULT_SUBJECTS).split()
    seeds = range(int(os.environ.get("O3DFACE_BENCH_SEEDS", "1")))
    names = os.environ.get("O3DFACE_BENCH_CAPTURES", " ".join(CAPTURES)).split()
    colmap = set(os.environ.get("O3DFACE_BENCH_COLMAP", "").split())
    jobs = [(name, spec, seed, spec in colmap) for name in names for spec in subjects for seed in seeds]
    jobs.sort(key=lambda job: -np.prod(capture_params(job[0], job[2]).size))  # the slowest first
    workers = int(os.environ.get("O3DFACE_BENCH_WORKERS", "2"))
    OUT.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool, open(OUT / "rows.jsonl", "a") as log:
        rows = []
        for done in as_completed([pool.submit(run_one, job) for job in jobs]):
            rows.append(done.result())
            print(rows[-1], flush=True)
            log.write(json.dumps(rows[-1]) + "\n")
            log.flush()
    return write_summary(rows, subjects)


def write_summary(rows: list[dict], subjects: list[str]) -> list[dict]:
    """The rows in grid order; their summary per capture printed and written to
    bench/results/grid_summary.json."""
    from bench.__main__ import machine, table
    order = {name: i for i, name in enumerate(CAPTURES)}
    rows = sorted(rows, key=lambda r: (order[r["capture"]], subjects.index(r["subject"]), r["seed"]))
    summary = summarise(rows)
    print("\n## Summary per capture\n" + table(summary))
    _write(HERE / "results" / "grid_summary.json", {"title": TITLE + ": summary", "machine": machine(), "rows": summary})
    return rows


def results_from_log() -> None:
    """bench/results/grid.json and grid_summary.json from bench/out/grid/rows.jsonl (a run
    cut short, or one spread over several processes); the last row of a case counts."""
    from bench.__main__ import machine
    rows = {}
    for line in (OUT / "rows.jsonl").read_text().splitlines():
        row = json.loads(line)
        rows[(row["capture"], row["subject"], row["seed"])] = row
    subjects = list(dict.fromkeys(DEFAULT_SUBJECTS.split() + [r["subject"] for r in rows.values()]))
    ordered = write_summary(list(rows.values()), subjects)
    _write(HERE / "results" / "grid.json", {"title": TITLE, "machine": machine(), "rows": ordered})


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(path)


def capture_params(name: str, seed: int) -> SynthParams:
    """The synth parameters of capture `name` (see CAPTURES) with `seed`."""
    changes, outliers, _ = CAPTURES[name]
    return SynthParams(**{**STANDARD, **changes}, seed=seed, capture=conditions_from(click_outliers=outliers))


def run_one(job: tuple[str, str, int, bool]) -> dict:
    """One row: synthesise (or reuse) the dataset, reconstruct and measure it."""
    name, spec, seed, with_colmap = job
    folder = OUT / name / f"{spec.replace(':', '')}_seed{seed}"
    if not (folder / "scan.ply").is_file():
        make_dataset(load_subject(spec), folder, capture_params(name, seed))
    row = {"capture": name, "subject": spec, "seed": seed, **measure_dataset(folder)}
    row["colmap_focal_err_pct"] = colmap_focal_error(folder) if with_colmap else None
    return row


def summarise(rows: list[dict]) -> list[dict]:
    """Per capture: runs, failures (first message), RMS and focal error median and max,
    S2 median, seconds median, pycolmap's focal error median and in how many of the runs
    it has ours is the larger, the largest RMS over the surface two views see and the
    RMS after the shape's own refit, median and max (in the runs that measured them), the
    worst radius-edge ratio of the meshes (where measured), and whether it meets its goal."""
    out = []
    for name, (_, _, (median_goal, max_goal)) in CAPTURES.items():
        mine = [r for r in rows if r["capture"] == name]
        if not mine:
            continue
        ok = [r for r in mine if r["status"] == "ok"]
        rms = np.array([r["rms"] for r in ok])
        focal = np.array([r["focal_err_pct"] for r in ok])
        colmap = [r["colmap_focal_err_pct"] for r in mine if r["colmap_focal_err_pct"] is not None]
        beside = [r for r in ok if r["colmap_focal_err_pct"] is not None]
        quality = [r["max_radius_edge"] for r in ok if r.get("max_radius_edge") is not None]
        seen = [r["rms_seen"] for r in ok if r.get("rms_seen") is not None]  # rows measured before it lack it
        refit = [r["rms_refit"] for r in ok if r.get("rms_refit") is not None]  # and before this
        stat = lambda values, f: float(f(values)) if len(values) else None
        meets = (len(ok) == len(mine) and float(np.median(rms)) <= median_goal and float(rms.max()) <= max_goal
                 and float(np.median(focal)) <= FOCAL_GOAL_PCT)
        failed = [r for r in mine if r["status"] != "ok"]
        out.append({"capture": name, "runs": len(mine), "failed": len(failed),
                    "rms_median": stat(rms, np.median), "rms_max": stat(rms, np.max),
                    "rms_seen_max": stat(seen, np.max), "rms_seen_runs": len(seen),
                    "rms_refit_median": stat(refit, np.median), "rms_refit_max": stat(refit, np.max),
                    "rms_refit_runs": len(refit),
                    "focal_median_pct": stat(focal, np.median), "focal_max_pct": stat(focal, np.max),
                    "colmap_focal_median_pct": stat(colmap, np.median),
                    "worse_than_colmap": f"{sum(r['focal_err_pct'] > r['colmap_focal_err_pct'] for r in beside)}/{len(beside)}",
                    "max_radius_edge": stat(quality, np.max), "s2_median": stat([r["s2"] for r in ok], np.median),
                    "seconds_median": stat([r["seconds"] for r in ok], np.median),
                    "goal": f"median<={median_goal:g}, max<={max_goal:g}", "meets": meets,
                    "first_failure": f"{failed[0]['subject']}: {failed[0]['status']}" if failed else ""})
    return out


if __name__ == "__main__":
    results_from_log()
