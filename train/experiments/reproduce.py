"""``kbm reproduce``: run the thesis's experiments (ch. 6; ``kbm reproduce --list``) from a source checkout.

    kbm reproduce --list                # names, expected run times (from the committed results)
    kbm reproduce fig6_3a [fig6_3b ...|all] [--quick] [--out train/results] [--seed 0]
    kbm reproduce fig6_3a --replot      # redraw the PNG from the JSON already in --out

(``python train/reproduce.py ...`` from a clone runs the same.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from . import DEFAULT_OUT, EXPERIMENTS, replot, run

# the committed results of the full runs (train/results/ of this checkout, wherever kbm runs from)
COMMITTED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")


def expected_seconds(name: str, results: str = COMMITTED) -> float | None:
    """Wall time of the full (not ``--quick``) run of ``name`` committed in ``<results>/<name>.json``,
    or ``None`` where there is no such file, it is a quick run, or it holds no ``wall_seconds``."""
    try:
        with open(os.path.join(results, f"{name}.json")) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    seconds = record.get("wall_seconds") if isinstance(record, dict) and not record.get("quick") else None
    return float(seconds) if isinstance(seconds, (int, float)) and not isinstance(seconds, bool) else None


def format_seconds(seconds: float | None) -> str:
    """``"5.5 s"``, ``"3.2 min"``, ``"1.4 h"``; ``"?"`` for ``None``."""
    if seconds is None:
        return "?"
    if seconds < 60:
        return f"{seconds:.1f} s"
    if seconds < 3600:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def list_experiments(results: str = COMMITTED) -> list[str]:
    """The lines of ``kbm reproduce --list``: a header, one line per experiment (name, expected run
    time, what it shows), a blank line and a note on where the run times come from."""
    width = max(map(len, EXPERIMENTS))
    times = {name: format_seconds(expected_seconds(name, results)) for name in EXPERIMENTS}
    tw = max(len("run time"), *map(len, times.values()))
    lines = [f"{'name':{width}s}  {'run time':>{tw}s}  what it shows"]
    lines += [f"{name:{width}s}  {times[name]:>{tw}s}  {text}" for name, (_, text) in EXPERIMENTS.items()]
    unknown = [name for name, t in times.items() if t == "?"]
    where = os.path.join("train", "results") if results == COMMITTED else results
    lines += [
        "",
        f"run time: the wall time of the full run committed in {where}/<name>.json "
        "(one torch thread on the machine that made it; --quick runs in seconds)"
        + (f"; ? where none is committed: {', '.join(unknown)}" if unknown else ""),
    ]
    return lines


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kbm reproduce",
        description="Reproduce the thesis's kinematics experiments (ch. 6.1): writes <out>/<name>.json and .png.",
    )
    p.add_argument("names", nargs="*", metavar="name", help="experiment name(s), or 'all' (see --list)")
    p.add_argument("--list", action="store_true", help="list the experiments with their expected run times and exit")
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
        print("\n".join(list_experiments()))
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
