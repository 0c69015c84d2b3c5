"""The heat map of the capture grid: face RMS (normalised units, shown x 1000) per capture
(rows) and subject (columns) from bench/results/grid.json (`python -m bench grid`), a
failed run grey with "x", into assets/figures/grid_rms.png (the README shows it). With
several seeds, a cell shows the seeds' worst.

Run: .venv/bin/python scripts/grid_figure.py [--results bench/results/grid.json] [--out assets/figures/grid_rms.png]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from o3dface.errors import InputError
from o3dface.evaluation.charts import table_heat_map

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=REPO / "bench" / "results" / "grid.json")
    parser.add_argument("--out", type=Path, default=REPO / "assets" / "figures" / "grid_rms.png")
    parser.add_argument("--vmax", type=float, default=0.012, help="RMS at the top of the colour scale")
    args = parser.parse_args()
    captures, subjects, rms = grid_table(args.results)
    short = [s.replace("ict:", "") for s in subjects]
    title = "face RMS x 1000 (head height 2); x: failed"
    print(table_heat_map(rms, captures, short, args.vmax, args.out, title))


def grid_table(path: Path) -> tuple[list[str], list[str], np.ndarray]:
    """Captures and subjects in the order of the rows, and the (captures, subjects) RMS
    (the seeds' worst; NaN where a run failed or is missing)."""
    try:
        rows = json.loads(path.read_text())["rows"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(path, f"not a benchmark result ({e})") from None
    captures = list(dict.fromkeys(r["capture"] for r in rows))
    subjects = list(dict.fromkeys(r["subject"] for r in rows))
    rms = np.full((len(captures), len(subjects)), -np.inf)
    for r in rows:
        i, j = captures.index(r["capture"]), subjects.index(r["subject"])
        rms[i, j] = max(rms[i, j], np.inf if r["rms"] is None else r["rms"])
    return captures, subjects, np.where(np.isfinite(rms), rms, np.nan)


if __name__ == "__main__":
    main()
