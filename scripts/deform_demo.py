"""Deform the generic head onto points sampled from known surfaces and print Table 1.

For each target (`sample`, `ict:SEED`, or a subject folder; see `o3dface.capture.synth`), runs
`o3dface.evaluation.experiment.run_trial` for each `--s2` count and prints Table 1's depth errors
(eyes, mouth, cheeks) with the face-region RMS (normalised units, head height 2).

    .venv/bin/python scripts/deform_demo.py sample ict:0 ict:1 --s2 300 3000 --out /tmp/deformed
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from o3dface.capture.synth import load_subject
from o3dface.errors import InputError
from o3dface.evaluation.experiment import Trial, front_surface, run_trial
from o3dface.head import load_generic
from o3dface.io import write_mesh


def table(trials: list[Trial]) -> str:
    """Table 1's layout (mean |dz| per region) with the face RMS and the S2 counts."""
    head = (f"{'target':>10} {'S2':>5} {'eyes':>6} {'mouth':>6} {'cheeks':>6} {'RMS':>7} "
            f"{'RMSfull':>7} {'moved':>5} {'ins':>4} {'split':>5} {'rej':>4} {'maxRER':>6} "
            f"{'>sqrt2':>6} {'s':>5}")
    rows = [head]
    for t in trials:
        c, q = t.report.cavity, t.report.improve.quality_after
        rejected = c.n_points - c.moved - c.inserted
        full = f"{t.full.scan_to_model.rms:7.4f}" if t.full else f"{'-':>7}"
        rows.append(f"{t.target:>10} {t.n_s2:>5} {t.front.table['eyes']:6.4f} "
                    f"{t.front.table['mouth']:6.4f} {t.front.table['cheeks']:6.4f} "
                    f"{t.front.scan_to_model.rms:7.4f} {full} {c.moved:>5} {c.inserted:>4} "
                    f"{c.face_splits:>5} {rejected:>4} {q.max_radius_edge_ratio:6.3f} "
                    f"{100 * q.fraction_above_sqrt2:5.1f}% {t.report.seconds['total']:5.1f}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("targets", nargs="+", help="sample, ict:SEED or a subject folder")
    parser.add_argument("--generic", default="dense", help="generic head: coarse, dense or a mesh path")
    parser.add_argument("--s2", type=int, nargs="+", default=[300], help="S2 sizes to run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling and noise")
    parser.add_argument("--full", action="store_true", help="also measure against the whole target")
    parser.add_argument("--out", type=Path, help="folder for the deformed meshes (PLY)")
    args = parser.parse_args(argv)
    try:
        if any(n < 0 for n in args.s2):
            raise InputError("--s2", "sizes must be >= 0")
        generic = load_generic(args.generic)
        trials = []
        for spec in args.targets:
            subject = load_subject(spec)
            front = front_surface(subject.scan)
            for n in args.s2:
                trial = run_trial(generic, subject, n, args.seed, full=args.full, front=front)
                trials.append(trial)
                if args.out:
                    name = f"{spec.replace(':', '_').replace('/', '_')}_s2_{n}.ply"
                    write_mesh(args.out / name, trial.mesh)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(table(trials))
    return 0


if __name__ == "__main__":
    sys.exit(main())
