"""The browser report of a real reconstruction: how long the page takes to build, how
large it is, and how long headless Chromium takes to open it from file:// and draw the
3D view (CPU WebGL, swiftshader).

The reconstruction: the sample subject, `O3DFACE_BENCH_REPORT_VIEWS` views (default 9)
over +-40 degrees at `O3DFACE_BENCH_REPORT_SIZE` (default 1024x1024), 0.5 px click noise,
the dense generic head. `page_s` is `report.reconstruction_page` (scene, photo overlays,
tables) and `html_s` `report.subject_html` (three.js linked and inlined), each the least
of 3 runs; `browser_s` one Chromium run until the page reports it is ready (NaN without
chromium).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.pipeline import reconstruct
from o3dface.report import reconstruction_page, subject_html

VIEWS = int(os.environ.get("O3DFACE_BENCH_REPORT_VIEWS", "9"))
SIZE = tuple(int(v) for v in os.environ.get("O3DFACE_BENCH_REPORT_SIZE", "1024x1024").split("x"))
TITLE = f"Browser report of the sample's reconstruction ({VIEWS} views, {SIZE[0]}x{SIZE[1]})"


def run() -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="o3dface-bench-report-") as tmp:
        data = Path(tmp) / "ds"
        make_dataset(load_subject("sample"), data, SynthParams(views=VIEWS, yaw_deg=40.0, noise_px=0.5, size=SIZE))
        result = reconstruct(data / "images", data / "features.json", progress=lambda message: None)
        page_s, page = _least(lambda: reconstruction_page(result))
        html_s, text = _least(lambda: subject_html(page))
        path = Path(tmp) / "report.html"
        path.write_text(text, encoding="utf-8")
        browser_s, state = _browser(path, Path(tmp) / "profile")
    return [{"views": VIEWS, "size": f"{SIZE[0]}x{SIZE[1]}", "page_s": page_s, "html_s": html_s,
             "page_mb": len(text.encode()) / 1e6, "browser_s": browser_s, "browser_state": state}]


def _least(job, repeats: int = 3):
    best, value = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        value = job()
        best = min(best, time.perf_counter() - start)
    return best, value


def _browser(path: Path, profile: Path) -> tuple[float, str]:
    chromium = shutil.which("chromium")
    if chromium is None:
        return float("nan"), "no chromium"
    start = time.perf_counter()
    done = subprocess.run([chromium, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                           "--window-size=1200,900", "--virtual-time-budget=5000", f"--user-data-dir={profile}",
                           "--dump-dom", path.as_uri()], capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - start
    state = "ready" if 'data-viewer="ready"' in done.stdout else "not ready"
    return seconds, state
