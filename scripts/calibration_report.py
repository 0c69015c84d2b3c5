"""Self-calibration against ground truth on rendered datasets (Section 2 of the paper).

For each subject and seed: render a dataset (`o3dface synth`) into a temporary folder,
build the tracks (S1 refined clicks, S2 matches) and calibrate, then print the focal
error (%), the median relative-rotation error over all view pairs (degrees, gauge
free), the S1 reprojection RMSE (px), the number of reconstructed S2 points, the wall
time (features + calibration, seconds); then the median and maximum per subject. A failed calibration is
printed with its error and counted as a failure, never filled in.

    python scripts/calibration_report.py --subjects sample ict:1 --seeds 10
"""
from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from o3dface.calib.calibrate import calibrate
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.cli import parse_size
from o3dface.errors import InputError
from o3dface.features.points import build_tracks
from o3dface.io import read_cameras, read_features, read_images
from o3dface.pipeline import ReconstructParams

COLUMNS = ("seed", "focal_err_pct", "rot_err_deg", "s1_rmse_px", "s2_points", "time_s")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        size = parse_size(args.size)
    except InputError as error:
        print(f"calibration_report: error: {error}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="calibration-report-") as tmp:
        for spec in args.subjects:
            subject = load_subject(spec)
            print(f"\n{spec}: {args.views} views ±{args.yaw:g}°, {size[0]}x{size[1]}, "
                  f"click noise {args.noise:g} px, S2 by {args.s2}" + (f" (span {args.span})" if args.s2 == "match" else ""))
            print("  ".join(f"{c:>13}" for c in COLUMNS))
            rows = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                folder = Path(tmp) / f"{spec.replace(':', '_')}_{seed}"
                params = SynthParams(views=args.views, yaw_deg=args.yaw, noise_px=args.noise,
                                     size=size, seed=seed)
                with contextlib.redirect_stdout(io.StringIO()):
                    make_dataset(subject, folder, params)
                rows.append(_row(folder, seed, args.s2, args.span))
            _print_summary(rows)
    return 0


def _row(folder: Path, seed: int, s2: str, span: int) -> dict:
    """One calibration against the dataset's ground truth (or its failure)."""
    truth = read_cameras(folder / "cameras.json")
    photos = read_images(sorted((folder / "images").glob("*.png")))
    clicks = read_features(folder / "features.json", image_size=tuple(truth.size), views=list(photos))
    start = time.perf_counter()
    try:
        features = ReconstructParams().features
        tracks = build_tracks(photos, clicks, replace(features, s2=s2, matches=replace(features.matches, span=span)))
        n_s1 = sum(label is not None for label in tracks.labels)
        calibration = calibrate(tracks.observations(), tuple(truth.size))
    except InputError as error:
        print(f"{seed:>13}  FAILED after {time.perf_counter() - start:.1f} s: {error}")
        return {"seed": seed, "failed": True}
    row = {"seed": seed, **_errors(truth, calibration, tracks.views),
           "s1_rmse_px": float(np.sqrt(np.nanmean(calibration.point_errors[:n_s1] ** 2))),
           "s2_points": int(np.isfinite(calibration.points[n_s1:, 0]).sum()),
           "time_s": time.perf_counter() - start, "failed": False}
    print("  ".join(_cell(row[c]) for c in COLUMNS))
    return row


def _errors(truth, calibration, views: list) -> dict:
    """Focal error (%) and median relative-rotation error (degrees) over view pairs."""
    f_true = truth.K[0, 0]
    R_true = np.array([truth.views[v].R for v in views])
    rel_true = np.einsum("bij,akj->abik", R_true, R_true)
    rel_est = np.einsum("bij,akj->abik", calibration.R, calibration.R)
    cos = (np.einsum("abji,abji->ab", rel_true, rel_est) - 1) / 2
    angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))[np.triu_indices(len(views), 1)]
    return {"focal_err_pct": 100 * abs(calibration.K[0, 0] - f_true) / f_true,
            "rot_err_deg": float(np.median(angles))}


def _print_summary(rows: list) -> None:
    good = [r for r in rows if not r["failed"]]
    print(f"{'failed':>13}  {len(rows) - len(good)}/{len(rows)}")
    if not good:
        return
    for name, reduce in (("median", np.median), ("max", np.max)):
        values = [reduce([r[c] for r in good]) for c in COLUMNS[1:]]
        print(f"{name:>13}  " + "  ".join(_cell(v) for v in values))


def _cell(value) -> str:
    return f"{value:>13d}" if isinstance(value, (int, np.integer)) else f"{value:>13.3f}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--subjects", nargs="+", default=["sample"], help="'sample' or 'ict:SEED' (default: sample)")
    p.add_argument("--seeds", type=int, default=10, help="datasets per subject (default: 10)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default: 0)")
    p.add_argument("--views", type=int, default=9, help="views per dataset (default: 9)")
    p.add_argument("--yaw", type=float, default=40.0, help="yaw spread ±DEG (default: 40)")
    p.add_argument("--size", default="1024x1024", help="image size WxH (default: 1024x1024)")
    p.add_argument("--noise", type=float, default=0.5, help="click noise std, px (default: 0.5)")
    p.add_argument("--s2", choices=("track", "match"), default="track",
                   help="S2 from corners followed across views or matched pairwise (default: track)")
    p.add_argument("--span", type=int, default=1, help="S2 matching: view i with i+1..i+SPAN (default: 1)")
    return p


if __name__ == "__main__":
    sys.exit(main())
