"""Landmarks without clicks on the bundled sample (9 views over +-40 degrees, 1024x1024):
the detector alone per image, detection and refinement of the nine labels per image,
and the whole reconstruction from the photographs alone (`o3dface reconstruct DIR`
with no features.json: landmarks, features, calibration, deformation, texture, outputs)."""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.cli import main as cli
from o3dface.landmarks import find_landmarks
from o3dface.landmarks.detect import detect_faces
from o3dface.io import load_images

TITLE = "Landmarks without clicks: sample subject, 9 views +-40 deg, 1024x1024"
SIZE = int(os.environ.get("O3DFACE_BENCH_LANDMARKS_SIZE", "1024"))


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="bench-landmarks-") as tmp:
        data, out = Path(tmp) / "ds", Path(tmp) / "out"
        make_dataset(load_subject("sample"), data, SynthParams(views=9, yaw_deg=40.0, size=(SIZE, SIZE)))
        (data / "features.json").unlink()
        for name in ("cameras.json", "landmarks.json", "scan.ply"):  # the photographs alone
            shutil.move(data / name, Path(tmp) / name)
        photos = load_images(data / "images")
        detect_faces(photos)  # the first call loads the model
        clock = time.perf_counter()
        detect_faces(photos)
        detect = time.perf_counter() - clock
        clock = time.perf_counter()
        _, report = find_landmarks(photos)
        landmarks = time.perf_counter() - clock
        clock = time.perf_counter()
        code = cli(["reconstruct", str(data), "--out", str(out)])
        whole = time.perf_counter() - clock
    n = len(photos)
    return [{"step": "detector (face mesh, 478 points)", "seconds": detect, "ms_per_image": 1000 * detect / n},
            {"step": "nine landmarks (detect + refine)", "seconds": landmarks, "ms_per_image": 1000 * landmarks / n},
            {"step": f"reconstruct DIR without clicks (exit {code})", "seconds": whole,
             "ms_per_image": 1000 * whole / n}]
