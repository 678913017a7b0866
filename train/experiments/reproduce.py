"""``kbm reproduce``: run the thesis's experiments (ch. 6; ``kbm reproduce --list``) from a source checkout.

    kbm reproduce --list
    kbm reproduce fig6_3a [fig6_3b ...|all] [--quick] [--out train/results] [--seed 0]
    kbm reproduce fig6_3a --replot      # redraw the PNG from the JSON already in --out

(``python train/reproduce.py ...`` from a clone runs the same.)
"""

from __future__ import annotations

import argparse
import sys

from . import DEFAULT_OUT, EXPERIMENTS, replot, run


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kbm reproduce",
        description="Reproduce the thesis's kinematics experiments (ch. 6.1): writes <out>/<name>.json and .png.",
    )
    p.add_argument("names", nargs="*", metavar="name", help="experiment name(s), or 'all' (see --list)")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    p.add_argument("--quick", action="store_true", help="a shrunken setting that runs in seconds (for tests)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--replot", action="store_true", help="redraw the PNG from the existing JSON in --out, run nothing")
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the experiments; returns the exit status."""
    p = _parser()
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.list:
        width = max(map(len, EXPERIMENTS))
        for name, (_, text) in EXPERIMENTS.items():
            print(f"{name:{width}s}  {text}")
        return 0
    if not args.names:
        p.error("name the experiment(s) to run, or 'all' (kbm reproduce --list shows them)")
    chosen = list(EXPERIMENTS) if args.names == ["all"] else args.names
    unknown = [n for n in chosen if n not in EXPERIMENTS]
    if unknown:
        p.error(f"unknown experiment(s) {', '.join(unknown)}; expected 'all' or any of: {', '.join(EXPERIMENTS)}")
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    if args.replot:
        for name in chosen:
            print(f"{name}: {replot(name, out=args.out)}")
        return 0
    for name in chosen:
        record = run(name, quick=args.quick, out=args.out, seed=args.seed)
        png = f" and {record['png']}" if record["png"] else " (no plot: matplotlib is not installed)"
        print(f"{name}: {args.out}/{name}.json{png} ({record['wall_seconds']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
