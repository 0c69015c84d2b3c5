"""Fine deformation (`cavity.insert_points`) scaling with the number of S2 points and the
size of the generic mesh (Section 3.4 of the paper, Algorithms 1 and 2).

S2 points: uniform on the mesh's surface plus isotropic Gaussian noise of 0.1 mean edge
(seed 0); the labelled vertices are fixed, as `deform` runs it. Series:
- `points`: the dense generic (1,402 vertices), n = 1e2 .. `O3DFACE_BENCH_FINE_MAX_POINTS`
  (default 1e5) in steps of sqrt(10), the pipeline's parameters (`DeformParams().cavity`:
  r = 0.2 mean edge, tau = 2: most points are inserted, the rest move a vertex);
- `inserts`: the same with the filter's defaults (`CavityParams()`: r = 0.25, tau = 0.5:
  most points are inserted one by one), n up to `O3DFACE_BENCH_FINE_MAX_INSERTS`
  (default 1e4);
- `vertices`: 1e4 points on the dense generic midpoint-subdivided 0, 1, 2, ... times (same
  surface) while at most `O3DFACE_BENCH_FINE_MAX_VERTICES` vertices (default 1e5), the
  pipeline's parameters.
Each series ends with a `fit` row: the least-squares exponent of time against n (points
or vertices) on log-log axes, `exponent_ok` when <= 1.15; `rate_ok` when >= 20,000 points
are processed per second at 1e4 points. The wall time includes the filter's quality
reports of its input and output (measured when read, so not here: the fine step does not
read them). `seconds` is the best of 3 runs (of 1 or 2 when they take 5 s or more), the
machine being shared.
"""
from __future__ import annotations

import os
import time

import numpy as np

from o3dface.evaluation.scan import uniform_surface_points
from o3dface.filters.cavity import CavityParams, insert_points
from o3dface.filters.deform import DeformParams
from o3dface.filters.quality import edge_faces, make_mesh, mesh_arrays
from o3dface.head import load_generic

MAX_POINTS = int(float(os.environ.get("O3DFACE_BENCH_FINE_MAX_POINTS", "1e5")))
MAX_INSERTS = int(float(os.environ.get("O3DFACE_BENCH_FINE_MAX_INSERTS", "1e4")))
MAX_VERTICES = int(float(os.environ.get("O3DFACE_BENCH_FINE_MAX_VERTICES", "1e5")))
MESH_POINTS = 10_000
REPEATS, REPEAT_BELOW_SECONDS = 3, 5.0  # best of 3 runs, while they take under 5 s in all
NOISE_EDGES = 0.1
TITLE = ("Fine deformation scaling: insert_points on the dense generic, S2 on its surface "
         f"+ {NOISE_EDGES} edge noise")


def run() -> list[dict]:
    generic = load_generic("dense")
    fixed = np.array(sorted(generic.labels.values()))
    pipeline, filter_defaults = DeformParams().cavity, CavityParams()
    rows = []
    for series, params, largest in (("points", pipeline, MAX_POINTS), ("inserts", filter_defaults, MAX_INSERTS)):
        sizes = _sizes(100, largest)
        case = [_row(series, generic.mesh, n, params, fixed) for n in sizes]
        rows += case + [_fit(series, case, "points")]
    meshes, mesh = [], generic.mesh
    while len(mesh.vertices) <= MAX_VERTICES:
        meshes.append(mesh)
        mesh = mesh.subdivide_midpoint(1)
    case = [_row("vertices", m, MESH_POINTS, pipeline, fixed) for m in meshes]
    return rows + case + [_fit("vertices", case, "vertices")]


def _sizes(smallest: int, largest: int) -> list[int]:
    """smallest, ~sqrt(10) x smallest, ... up to largest (included)."""
    steps = int(np.floor(2 * np.log10(largest / smallest) + 1e-3))
    return [int(round(smallest * 10 ** (k / 2))) for k in range(steps + 1)]


def _row(series: str, mesh, n: int, params: CavityParams, fixed: np.ndarray) -> dict:
    vertices, triangles = mesh_arrays(mesh)
    edges = edge_faces(triangles)[0]
    edge = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
    rng = np.random.default_rng(0)
    points = uniform_surface_points(mesh, n, rng).astype(float) + rng.normal(0, NOISE_EDGES * edge, (n, 3))
    source = make_mesh(vertices, triangles)
    times = []
    while len(times) < REPEATS and sum(times) < REPEAT_BELOW_SECONDS:
        start = time.perf_counter()
        _, report = insert_points(source, points, params=params, fixed=fixed)
        times.append(time.perf_counter() - start)
    seconds = min(times)
    return {"series": series, "vertices": len(vertices), "points": n, "seconds": seconds,
            "us_per_point": 1e6 * seconds / n, "points_per_s": n / seconds, "moved": report.moved,
            "inserted": report.inserted, "rejected": n - report.moved - report.inserted,
            "exponent": None, "exponent_ok": None, "rate_ok": None}


def _fit(series: str, case: list[dict], against: str) -> dict:
    """The log-log least-squares slope of seconds against `against`, and the checks."""
    x = np.log([row[against] for row in case])
    y = np.log([row["seconds"] for row in case])
    exponent = float(np.polyfit(x, y, 1)[0]) if len(case) > 1 else None
    at_1e4 = [row["points_per_s"] for row in case if row["points"] == 10_000]
    rate_ok = bool(at_1e4[0] >= 20_000) if at_1e4 and against == "points" else None
    print(f"{series}: time ~ {against}^{exponent:.3f}" if exponent is not None else f"{series}: one size",
          f"(<= 1.15: {exponent is not None and exponent <= 1.15}); >= 20,000 points/s at 1e4 points: {rate_ok}")
    return {"series": series, "vertices": None, "points": None, "seconds": None, "us_per_point": None,
            "points_per_s": None, "moved": None, "inserted": None, "rejected": None,
            "exponent": exponent, "exponent_ok": exponent is not None and exponent <= 1.15,
            "rate_ok": rate_ok}
