"""The `o3dface` command: one small function per subcommand.

Errors from bad input (`InputError`) or unusable outputs (`OutputError`) print one line,
`o3dface: error: <message>`, and exit with code 2; no traceback.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import InputError, OutputError


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit code 2 like every input error."""

    def error(self, message: str):
        self.exit(2, f"o3dface: error: {message} (see {self.prog} --help)\n")


def main(argv: list[str] | None = None) -> int:
    """Run the command line `argv` (default: sys.argv[1:]); return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args) or 0
    except (InputError, OutputError) as e:
        print(f"o3dface: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a renderer that timed out or failed
        print(f"o3dface: error: {e}", file=sys.stderr)
        return 1


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="o3dface", description="Textured 3D heads from a few uncalibrated photographs.")
    commands = parser.add_subparsers(title="commands", required=True, metavar="COMMAND", parser_class=_Parser)
    for add in (add_demo, add_synth, add_render):
        add(commands)
    return parser


# ---------------------------------------------------------------- demo
def add_demo(commands) -> None:
    p = commands.add_parser("demo", help="the whole job on the bundled sample subject",
                            description="Render the bundled sample's views (9 over +-40 degrees, 1024x1024, "
                                        "0.5 px click noise) and snapshots of the subject into --out.")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default: demo_out)")
    p.add_argument("--size", default="1024x1024", help="image size WxH in pixels (default: 1024x1024)")
    p.set_defaults(run=run_demo)


def run_demo(args) -> int:
    from .render import SnapshotParams, snapshots
    from .synth import SynthParams, load_subject, make_dataset
    say = lambda m: print(m, file=sys.stderr, flush=True)
    subject = load_subject("sample")
    params = SynthParams(views=9, yaw_deg=40.0, noise_px=0.5, size=parse_size(args.size), seed=0)
    say(f"[1/2] rendering {params.views} views of {subject.name} into {args.out / 'dataset'}")
    written = make_dataset(subject, args.out / "dataset", params, progress=say)
    say("[2/2] snapshots of the subject")
    shots = snapshots(subject.mesh, args.out / "snapshots", SnapshotParams(size=(640, 640)))
    for what, path in written.items():
        print(f"{what}: {path}")
    for path in shots:
        print(f"snapshot: {path}")
    return 0


# ---------------------------------------------------------------- synth
def add_synth(commands) -> None:
    p = commands.add_parser("synth", help="render a synthetic dataset with ground truth",
                            description="Render a head turning about the vertical axis in front of a fixed "
                                        "camera; write images/view_XX.png, cameras.json, features.json, "
                                        "landmarks.json and scan.ply into --out.")
    p.add_argument("--subject", default="sample",
                   help="'sample' (bundled scan), 'ict:SEED' (a new ICT identity), or a folder with "
                        "head.obj, landmarks.json and optionally scan.ply (default: sample)")
    p.add_argument("--views", type=int, default=9, help="number of views (default: 9)")
    p.add_argument("--yaw", type=float, default=40.0, help="yaw spread evenly over [-DEG, +DEG] (default: 40)")
    p.add_argument("--pitch", type=float, default=0.0, help="camera elevation above the face, degrees (default: 0)")
    p.add_argument("--noise", type=float, default=0.0, help="click noise std in pixels (default: 0)")
    p.add_argument("--size", default="640x480", help="image size WxH in pixels (default: 640x480)")
    p.add_argument("--seed", type=int, default=0, help="seed of the click noise (default: 0)")
    p.add_argument("--out", required=True, type=Path, help="output folder (new, empty, or a previous synth output)")
    p.set_defaults(run=run_synth)


def run_synth(args) -> int:
    from .synth import SynthParams, load_subject, make_dataset
    params = SynthParams(views=args.views, yaw_deg=args.yaw, pitch_deg=args.pitch, noise_px=args.noise,
                         size=parse_size(args.size), seed=args.seed)
    params.check()
    subject = load_subject(args.subject)
    written = make_dataset(subject, args.out, params, progress=lambda m: print(m, file=sys.stderr, flush=True))
    for what, path in written.items():
        print(f"{what}: {path}")
    return 0


# ---------------------------------------------------------------- render
def add_render(commands) -> None:
    p = commands.add_parser("render", help="lit snapshots of a head mesh",
                            description="Render front, three-quarter and profile views of a mesh in the "
                                        "head frame (Y up, +Z out of the face) into --out as PNGs.")
    p.add_argument("mesh", type=Path, help="mesh file (OBJ with its material and texture, PLY, GLB, ...)")
    p.add_argument("--texture", type=Path, help="texture image to bind to the mesh's UVs")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--size", default="640x640", help="image size WxH in pixels (default: 640x640)")
    p.add_argument("--backend", choices=("auto", "offscreen", "raycast"), default="auto",
                   help="Open3D's offscreen renderer, ray casting, or offscreen with ray casting "
                        "when it times out (default: auto)")
    p.set_defaults(run=run_render)


def run_render(args) -> int:
    from .io import read_mesh
    from .render import SnapshotParams, snapshots
    params = SnapshotParams(size=parse_size(args.size), backend=args.backend)
    mesh = read_mesh(args.mesh, texture=args.texture)
    protect = tuple(p for p in (args.mesh, args.texture) if p is not None)
    for path in snapshots(mesh, args.out, params, protect=protect):
        print(path)
    return 0


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (w, h); InputError naming --size otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError("--size", f"expected WxH in pixels (e.g. 640x480), got {text!r}")
    w, h = (int(p) for p in parts)
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError("--size", f"each side must be between 16 and 8192 pixels, got {text!r}")
    return w, h
