"""Fetch the three.js files the browser report inlines from the npm registry (`npm pack
three@VERSION`) into o3dface/report/vendor/three/, with the package's LICENSE and a
VERSION file naming the version and each file's SHA-256.

    python scripts/vendor_three.py [--version 0.171.0]

The page build reads the committed copy; run this only to change the version.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

DESTINATION = Path(__file__).resolve().parents[1] / "o3dface" / "report" / "vendor" / "three"
FILES = {"build/three.core.min.js": "three.core.min.js", "build/three.module.min.js": "three.module.min.js",
         "examples/jsm/controls/OrbitControls.js": "OrbitControls.js", "LICENSE": "LICENSE"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", default="0.171.0", help="three's npm version (default: 0.171.0)")
    args = parser.parse_args(argv)
    npm = shutil.which("npm")
    if npm is None:
        print("vendor_three: npm is not installed", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="three-") as tmp:
        packed = subprocess.run([npm, "pack", f"three@{args.version}", "--silent"], cwd=tmp,
                                capture_output=True, text=True, check=True).stdout.split()[-1]
        with tarfile.open(Path(tmp) / packed) as archive:
            archive.extractall(tmp, members=[archive.getmember(f"package/{name}") for name in FILES],
                               filter="data")
        DESTINATION.mkdir(parents=True, exist_ok=True)
        lines = [f"three {args.version} (https://threejs.org, MIT licence: LICENSE), from the npm "
                 f"registry by `npm pack three@{args.version}` (scripts/vendor_three.py)."]
        for source, name in FILES.items():
            data = (Path(tmp) / "package" / source).read_bytes()
            (DESTINATION / name).write_bytes(data)
            lines.append(f"{hashlib.sha256(data).hexdigest()}  {name}  (package/{source})")
    (DESTINATION / "VERSION").write_text("\n".join(lines) + "\n")
    print(f"wrote {DESTINATION}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
