"""Detected landmarks against the exact ones, and the head from them against the head
from clicks, on datasets written by `o3dface synth --noise 0` (their features.json holds
the true landmark projections).

Per dataset and label: the median and maximum distance (px) from the truth of the
detector's point (`raw`) and of the refined landmark (`refined`), over the views where
both exist, and how many true sightings were found. Then how consistent the detector's
478 points are across views: each triangulated (DLT) with the true cameras, the median
and 90th percentile of its reprojection errors (px), the test of whether they could
serve as extra labelled correspondences beside S2's sub-pixel tracks. --write OUT keeps each dataset's
detected features.json as OUT/<name>/features.json.

    python scripts/landmark_accuracy.py data/sample data/ict1 data/ict2 data/ict3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from o3dface.io import read_cameras, read_features, write_features
from o3dface.labels import LABELS
from o3dface.landmarks import find_landmarks
from o3dface.landmarks.detect import detect_faces
from o3dface.landmarks.refine import DEFINITIONS
from o3dface.io import load_images


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="+", type=Path, help="synth outputs written with --noise 0")
    parser.add_argument("--write", type=Path, help="folder to write each dataset's detected features.json into")
    args = parser.parse_args(argv)
    print(f"{'dataset':<10} {'label':<16} {'found':>7} {'raw med':>8} {'raw max':>8} {'ref med':>8} {'ref max':>8}")
    for folder in args.datasets:
        photos = load_images(folder / "images")
        truth = read_features(folder / "features.json")
        found, _ = find_landmarks(photos)
        raw = detect_faces(photos)
        if args.write:
            write_features(args.write / folder.name / "features.json", found)
        every_raw, every_refined = [], []
        for label in LABELS:
            pairs = [(xy, found.points[label][v], raw[v].xy[DEFINITIONS[label]])
                     for v, xy in truth.points.get(label, {}).items() if v in found.points.get(label, {})]
            if not pairs:
                print(f"{folder.name:<10} {label:<16} {0:>3}/{len(truth.points.get(label, {})):<3}")
                continue
            true_xy, refined, detected = (np.array(a) for a in zip(*pairs))
            e_raw, e_ref = (np.linalg.norm(p - true_xy, axis=1) for p in (detected, refined))
            every_raw.append(e_raw)
            every_refined.append(e_ref)
            print(f"{folder.name:<10} {label:<16} {len(pairs):>3}/{len(truth.points[label]):<3} "
                  f"{np.median(e_raw):8.1f} {e_raw.max():8.1f} {np.median(e_ref):8.1f} {e_ref.max():8.1f}")
        e_raw, e_ref = np.concatenate(every_raw), np.concatenate(every_refined)
        print(f"{folder.name:<10} {'all':<16} {len(e_ref):>7} {np.median(e_raw):8.1f} {e_raw.max():8.1f} "
              f"{np.median(e_ref):8.1f} {e_ref.max():8.1f}")
        spread = _reprojection_errors(raw, read_cameras(folder / "cameras.json"))
        print(f"{folder.name:<10} all 478 detector points triangulated with the true cameras: reprojection "
              f"median {np.median(spread):.2f} px, 90th percentile {np.percentile(spread, 90):.2f} px")
    return 0


def _reprojection_errors(detections: dict, cameras) -> np.ndarray:
    """(views, 478) reprojection errors of every detector point triangulated (DLT) in the views with a face."""
    views = sorted(detections)
    P = np.array([cameras.projection(v) for v in views])              # (V, 3, 4)
    xy = np.array([detections[v].xy for v in views])                  # (V, n, 2)
    rows = np.concatenate([xy[..., :1] * P[:, None, 2] - P[:, None, 0],
                           xy[..., 1:] * P[:, None, 2] - P[:, None, 1]])  # (2V, n, 4)
    X = np.linalg.svd(np.moveaxis(rows, 1, 0))[2][:, -1]
    X = np.hstack([X[:, :3] / X[:, 3:], np.ones((len(X), 1))])
    projected = np.einsum("vij,nj->vni", P, X)
    return np.linalg.norm(projected[..., :2] / projected[..., 2:] - xy, axis=2)


if __name__ == "__main__":
    sys.exit(main())
