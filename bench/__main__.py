"""Run the benchmarks: `python -m bench [NAME ...]`.

Each module `bench/bench_NAME.py` has `TITLE` and `run() -> list[dict]` (one row a
case). The runner prints each as a table and writes it to `bench/results/NAME.json`.
"""
from __future__ import annotations

import importlib
import json
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    known = sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))
    if argv in (["-h"], ["--help"]):
        print(f"{__doc__}\nbenchmarks: {', '.join(known)}")
        return 0
    unknown = [name for name in argv if name not in known]
    if unknown:
        print(f"unknown benchmark {', '.join(unknown)}; the benchmarks are: {', '.join(known)}", file=sys.stderr)
        return 2
    for name in argv or known:
        module = importlib.import_module(f"bench.bench_{name}")
        start = time.perf_counter()
        rows = module.run()
        print(f"\n## {module.TITLE}  ({time.perf_counter() - start:.1f} s)")
        print(table(rows))
        out = HERE / "results" / f"{name}.json"
        out.parent.mkdir(exist_ok=True)
        doc = {"title": module.TITLE, "machine": machine(), "rows": rows}
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(out)
    return 0


def table(rows: list[dict]) -> str:
    """Rows of equal keys as an aligned text table; floats to 4 significant digits."""
    if not rows:
        return "(no rows)"
    keys = list(rows[0])
    cells = [[_cell(r.get(k)) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = lambda items: "  ".join(s.rjust(w) for s, w in zip(items, widths))
    return "\n".join([line(keys), line(["-" * w for w in widths]), *map(line, cells)])


def _cell(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def machine() -> dict:
    import os
    return {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()}


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
