"""Subdivision IK (kbm_torch.ik.subdivision) against resolution, for dof 3..6.

Robot: the thesis arm (``kbm_torch.robots.thesis_arm(dof)``, a = 200 mm, alpha = 90 deg), its position
KBM fitted exactly (``init_from(arm.position)``). Targets: positions of random configurations
(seeded). Start box: the full circle ``[-pi, pi]`` per joint for dof <= 4, ``theta0 +- 0.5 rad``
around the target's own configuration for dof 5 and 6 (the solution set of a redundant arm is a
(dof - 3)-dimensional manifold: the number of boxes grows like ``resolution**-(dof - 3)``).
Tolerance 1 mm. Redundant arms merge solutions closer than the resolution (``merge_distance``).

Per (dof, resolution): median wall time over the targets, mean surviving boxes, refined solutions,
nets evaluated, levels. Baseline in the same run: on a PUMA-like 3R arm with a shoulder offset (four
position-IK solutions; ``from_dh(a=(0, 0.4, 0.35), alpha=(90, 0, 0) deg, d=(0.3, 0.12, 0))``, exact
position KBM), multi-start Levenberg-Marquardt (``kbm_torch.ik.solve_ik``, ``keep_going=True``) on the
same model from R random starts: how many of the solutions it reaches and its time; subdivision's
solutions are complete by construction (every solution lies in a surviving box).

    python benchmarks/bench_subdivision.py [--quick] [--threads N] [--out benchmarks/results/subdivision]

Writes ``<out>.json`` and ``<out>.md``; prints the tables.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import cpu_name  # noqa: E402

from kbm_torch import KBM  # noqa: E402
from kbm_torch.ik import IncompleteSubdivisionWarning, subdivision_ik  # noqa: E402
from kbm_torch.robots import from_dh, thesis_arm  # noqa: E402

F64 = torch.float64
TOLERANCE = 1e-3
FULL = {3: [0.2, 0.1, 0.05, 0.02, 0.01], 4: [0.4, 0.2, 0.1, 0.05], 5: [0.4, 0.2, 0.1], 6: [0.4, 0.2, 0.1]}
QUICK = {3: [0.1, 0.05], 4: [0.4, 0.2], 5: [0.4], 6: [0.4]}
HALF_BOX = {3: None, 4: None, 5: 0.5, 6: 0.5}  # None: the full circle


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "kbm_torch"], capture_output=True, text=True, check=True
        )
        return out.stdout.strip() + (" (uncommitted changes in kbm_torch)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def targets(dof: int, n: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(n, dof, generator=gen, dtype=F64) * 2 - 1) * 2.5


def sweep(resolutions: dict, n_targets: int, max_boxes: int) -> list[dict]:
    rows = []
    for dof, res_list in resolutions.items():
        arm = thesis_arm(dof, dtype=F64)
        model = KBM(dof, 3, dtype=F64).init_from(arm.position)
        thetas = targets(dof, n_targets, seed=dof)
        for res in res_list:
            times, boxes, sols, evals, levels, worst, truncated = [], [], [], [], [], 0.0, False
            for theta in thetas:
                x = arm.position(theta)
                half = HALF_BOX[dof]
                low, high = (None, None) if half is None else (theta - half, theta + half)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", IncompleteSubdivisionWarning)
                    r = subdivision_ik(
                        model,
                        x,
                        low=low,
                        high=high,
                        tolerance=TOLERANCE,
                        resolution=res,
                        max_boxes=max_boxes,
                        merge_distance=res if dof > 3 else None,
                    )
                times.append(r.time_s)
                boxes.append(r.boxes.shape[0])
                sols.append(r.solutions.shape[0])
                evals.append(r.n_evaluated)
                levels.append(r.n_levels)
                truncated |= r.truncated
                if r.solutions.shape[0]:
                    worst = max(worst, float((arm.position(r.solutions) - x).norm(dim=-1).max()))
            row = dict(
                dof=dof,
                resolution=res,
                box="full circle" if HALF_BOX[dof] is None else f"theta0 +- {HALF_BOX[dof]}",
                time_s_median=statistics.median(times),
                time_s_max=max(times),
                boxes=statistics.mean(boxes),
                solutions=statistics.mean(sols),
                nets_evaluated=statistics.mean(evals),
                levels=max(levels),
                max_robot_error_m=worst,
                truncated=truncated,
                targets=len(times),
            )
            rows.append(row)
            print(
                f"dof {dof}  res {res:<5}  {row['time_s_median']:8.3f} s  boxes {row['boxes']:9.1f}  "
                f"solutions {row['solutions']:8.1f}  nets {row['nets_evaluated']:10.1f}  levels {row['levels']:3d}"
                + ("  TRUNCATED" if truncated else ""),
                flush=True,
            )
    return rows


def puma_like():
    return from_dh([0.0, 0.4, 0.35], [math.pi / 2, 0.0, 0.0], [0.3, 0.12, 0.0], dtype=F64)


def baseline(n_targets: int, restarts_list, resolution: float) -> list[dict]:
    """Multi-start LM on the PUMA-like 3R model: how many of subdivision's solutions it reaches, time."""
    try:
        from kbm_torch.ik import solve_ik
    except ImportError as err:  # the LM solver is optional for this benchmark
        print(f"baseline skipped: {err}")
        return []
    arm = puma_like()
    model = KBM(3, 3, dtype=F64).init_from(arm.position)
    rows = []
    for k, theta in enumerate(targets(3, n_targets, seed=3)):
        x = arm.position(theta)
        sub = subdivision_ik(model, x, tolerance=TOLERANCE, resolution=resolution)
        for restarts in restarts_list:
            t0 = time.perf_counter()
            sol = solve_ik(
                model,
                x,
                restarts=restarts,
                keep_going=True,
                position_tolerance=1e-9,
                generator=torch.Generator().manual_seed(k),
            )
            dt = time.perf_counter() - t0
            found = 0
            for s in sub.solutions:  # which of subdivision's (complete) solutions the starts reached
                d = torch.atan2(torch.sin(sol.all_theta - s), torch.cos(sol.all_theta - s)).abs().amax(-1)
                found += bool(((d < 1e-4) & sol.all_converged).any())
            rows.append(
                dict(
                    target=k,
                    restarts=restarts,
                    lm_time_s=dt,
                    lm_found=found,
                    subdivision_solutions=sub.solutions.shape[0],
                    subdivision_time_s=sub.time_s,
                    resolution=resolution,
                )
            )
            print(
                f"target {k}  LM {restarts:4d} starts: {found}/{sub.solutions.shape[0]} solutions in {dt:.3f} s "
                f"(subdivision at {resolution} rad: {sub.time_s:.3f} s)",
                flush=True,
            )
    return rows


def markdown(meta: dict, rows: list[dict], base: list[dict]) -> str:
    lines = [
        "# Subdivision IK against resolution",
        "",
        f"Machine: {meta['cpu']}, torch {meta['torch']} ({meta['threads']} threads), commit {meta['commit']}. "
        f"Thesis arm, exact position KBM, tolerance {TOLERANCE * 1000:g} mm, {meta['targets']} target(s) per row; "
        "time is the median over targets (whole call: subdivision, refinement, merging).",
        "",
        "| dof | start box | resolution (rad) | time (s) | boxes | solutions | nets evaluated | levels "
        "| max error on robot (m) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['dof']} | {r['box']} | {r['resolution']} | {r['time_s_median']:.3f} | {r['boxes']:.1f} | "
            f"{r['solutions']:.1f} | {r['nets_evaluated']:.0f} | {r['levels']} | {r['max_robot_error_m']:.1e} |"
            + (" truncated" if r["truncated"] else "")
        )
    if base:
        lines += [
            "",
            "Baseline, same run: PUMA-like 3R (4 solutions), exact position KBM, full circle; multi-start LM "
            "(`solve_ik`, `keep_going=True`, random starts) on the same model against subdivision.",
            "",
            "| target | LM starts | LM time (s) | solutions LM found | subdivision solutions (complete) "
            "| subdivision time (s) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for b in base:
            lines.append(
                f"| {b['target']} | {b['restarts']} | {b['lm_time_s']:.3f} | {b['lm_found']} | "
                f"{b['subdivision_solutions']} | {b['subdivision_time_s']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="coarse resolutions, one target (< 30 s)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--max-boxes", type=int, default=400_000)
    parser.add_argument("--out", default="benchmarks/results/subdivision", help="path without extension")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    n_targets = 1 if args.quick else 3
    t0 = time.perf_counter()
    rows = sweep(QUICK if args.quick else FULL, n_targets, args.max_boxes)
    base = baseline(n_targets, (4, 16) if args.quick else (4, 8, 16, 64), 0.05)
    meta = dict(
        cpu=cpu_name(),
        python=platform.python_version(),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        commit=git_commit(),
        quick=args.quick,
        targets=n_targets,
        tolerance_m=TOLERANCE,
        total_s=time.perf_counter() - t0,
    )
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(dict(meta=meta, sweep=rows, baseline=base), f, indent=2)
    text = markdown(meta, rows, base)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    print()
    print(text)
    print(f"total {meta['total_s']:.1f} s; wrote {args.out}.json and {args.out}.md")


if __name__ == "__main__":
    main()
