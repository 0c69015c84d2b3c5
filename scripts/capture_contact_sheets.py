"""Contact sheets of the capture presets: every view of one synthetic dataset side by
side, turning order, for each preset (`o3dface synth --realism NAME`), into
assets/figures/capture_<preset>.png (the README shows them).

Run: .venv/bin/python scripts/capture_contact_sheets.py [--subject ict:2] [--views 9] [--size 512]
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from o3dface.capture.conditions import PRESETS
from o3dface.capture.synth import SynthParams, load_subject, make_dataset
from o3dface.evaluation.charts import tile_sheet
from o3dface.io import read_image

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subject", default="ict:2", help="subject (default: ict:2, which has expressions)")
    parser.add_argument("--views", type=int, default=9, help="views over +-40 degrees (default: 9)")
    parser.add_argument("--size", type=int, default=512, help="image side in pixels (default: 512)")
    parser.add_argument("--out", type=Path, default=REPO / "assets" / "figures", help="output folder")
    args = parser.parse_args()
    subject = load_subject(args.subject)
    for name, conditions in PRESETS.items():
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "ds"
            make_dataset(subject, folder, SynthParams(views=args.views, yaw_deg=40.0, size=(args.size, args.size),
                                                      capture=conditions))
            record = json.loads((folder / "synth.json").read_text())
            names = sorted(record["views"], key=lambda n: record["views"][n]["turn_index"])
            images = [read_image(folder / "images" / n) for n in names]
            path = tile_sheet(images, names, args.out / f"capture_{name}.png", tile=200, columns=min(len(names), 9))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
