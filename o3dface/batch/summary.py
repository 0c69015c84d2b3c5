"""The closing files of a batch: OUT/summary.csv and OUT/summary.json (one row a
subject: status, seconds per stage, S2 count, focal length, reprojection error, and the
face RMS and Table 1 where a scan was given) and OUT/contact_sheet.png (every head's
front snapshot, labelled, failed subjects as grey tiles naming the stage)."""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..io import jsonable, read_image, write_json, write_text

COLUMNS = ("subject", "status", "stage", "error", "seconds", "seconds_features", "seconds_calibration",
           "seconds_deformation", "seconds_texture", "seconds_outputs", "seconds_evaluation", "s2_points",
           "focal_px", "reprojection_rmse_px", "face_rms", "table1_eyes", "table1_mouth", "table1_cheeks",
           "attempts", "worker", "cpu_seconds", "peak_rss_mib", "run")


def write_summary(out: Path, records: list[dict], info: dict, protect=()) -> dict[str, Path]:
    """summary.csv, summary.json and contact_sheet.png in `out`; `info` describes the run
    (scheduler, workers, seconds). Returns name -> path."""
    out = Path(out)
    counts = {status: sum(r["status"] == status for r in records) for status in ("done", "skipped", "failed")}
    peaks = {}
    for r in records:
        if r.get("worker") and r.get("peak_rss_mib") is not None:
            peaks[r["worker"]] = max(peaks.get(r["worker"], 0.0), r["peak_rss_mib"])
    doc = {"batch": {**info, **counts, "worker_peak_rss_mib": peaks}, "subjects": records}
    written = {"csv": write_text(out / "summary.csv", summary_csv(records), protect),
               "json": write_json(out / "summary.json", jsonable(doc), protect),
               "contact_sheet": contact_sheet(out, records, out / "contact_sheet.png", protect=protect),
               "report": batch_report(out, records, protect)}
    return written


def batch_report(out: Path, records: list[dict], protect=()) -> Path:
    """OUT/report.html: a row per subject, its front snapshot linking to its own report."""
    from ..report.html import BatchRow, write_batch_report
    figures = ("status", "s2_points", "focal_px", "reprojection_rmse_px", "face_rms", "seconds")
    rows = []
    for r in records:
        snapshot = Path(out) / r["subject"] / "snapshots" / "textured.png"
        thumbnail = read_image(snapshot) if snapshot.is_file() else np.full((64, 64, 3), 128, np.uint8)
        rows.append(BatchRow(r["subject"], f"{r['subject']}/report.html", thumbnail[:, :thumbnail.shape[0]],
                             {k: r.get(k) for k in figures if r.get(k) is not None}))
    return write_batch_report(Path(out) / "report.html", rows, protect=protect)


def summary_csv(records: list[dict]) -> str:
    """The records as CSV text, COLUMNS in order; numbers to 6 significant digits."""
    text = io.StringIO()
    writer = csv.DictWriter(text, COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in records:
        writer.writerow({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in r.items()})
    return text.getvalue()


def contact_sheet(out: Path, records: list[dict], path: Path, tile: int = 192, protect=()) -> Path:
    """Each subject's front snapshot (OUT/<subject>/snapshots/textured.png, its first
    square) labelled with its id; a grey tile for a subject without one."""
    from ..evaluation.charts import tile_sheet
    tiles, labels = [], []
    for r in records:
        snapshot = Path(out) / r["subject"] / "snapshots" / "textured.png"
        if r["status"] != "failed" and snapshot.is_file():
            image = read_image(snapshot)
            tiles.append(image[:, :image.shape[0]])
            labels.append(r["subject"])
        else:
            tiles.append(np.full((tile, tile, 3), 128, np.uint8))
            labels.append(f"{r['subject']}: failed ({r.get('stage')})")
    return tile_sheet(tiles, labels, path, tile, protect)
