"""Which variant, route and prior for a few hundred real measurements: numbers for the docs' guidance.

A Panda (modified DH) as datasheet model, and the "real" Panda: the same table with DH errors
(1 mm lengths, 0.3 deg angles, seeded) plus 0.3 mm measurement noise. From ``n`` measurements in a
sub-range of the joints (+-60 % of each range around its centre), every learner starts from the
nominal model; errors are the mean and max distance [mm] to the noise-free positions on 500 held-out
poses inside that range and 500 outside it (the rest of the joint ranges).

Rows:
- nominal: the datasheet model alone;
- NLMS (``init_from(nominal)``, then ``partial_fit`` sweeps) for the Bézier variant (default
  alpha = pi/4) and the spline variant: the thesis's incremental learner on sparse data;
- kernel Bayes with ``prior_mean=nominal`` (the route a fit of ``n < 3**7`` samples takes);
- the same without a prior (from scratch).

Run: ``python benchmarks/bench_sparse_variants.py [--quick]``; writes
``benchmarks/results/sparse_variants.{json,md}``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import torch

from kbm_torch import KBM
from kbm_torch.baselines.calibration import perturbed
from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
from kbm_torch.robots import from_dh, panda

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import REPO, cpu_name, git, write_record  # noqa: E402

F64 = torch.float64


def _robot(dh: dict):
    keys = ("a", "alpha", "d", "offset")
    return from_dh(
        *(torch.as_tensor(dh[k], dtype=F64) for k in keys),
        convention="modified",
        tool=list(PANDA_MODIFIED_DH["tool"]),
        dtype=F64,
    )


def _box(limits: torch.Tensor, fraction: float):
    centre, half = limits.mean(1), (limits[:, 1] - limits[:, 0]) / 2
    return centre - fraction * half, centre + fraction * half


def _sample(n, low, high, gen):
    return low + (high - low) * torch.rand(n, low.numel(), generator=gen, dtype=F64)


def _outside(n, limits, low, high, gen):
    """Poses with at least one joint outside ``[low, high]`` (inside the joint limits)."""
    out = []
    while sum(t.shape[0] for t in out) < n:
        t = _sample(4 * n, limits[:, 0], limits[:, 1], gen)
        keep = ((t < low) | (t > high)).any(1)
        out.append(t[keep])
    return torch.cat(out)[:n]


def _errors(pred, true):
    d = (pred - true).norm(dim=-1) * 1e3
    return {"mean_mm": float(d.mean()), "max_mm": float(d.max())}


def run(sizes, passes, seed=0):
    gen = torch.Generator().manual_seed(seed)
    nominal = _robot(PANDA_MODIFIED_DH)
    real = _robot(perturbed(PANDA_MODIFIED_DH, 1e-3, math.radians(0.3), generator=gen))
    limits = panda(dtype=F64).joint_limits.double()
    low, high = _box(limits, 0.6)
    inside = _sample(500, low, high, gen)
    outside = _outside(500, limits, low, high, gen)
    truth = {"inside": real.position(inside), "outside": real.position(outside)}
    rows = []

    def record(name, n, model_fn, fit_s):
        row = {"learner": name, "n": n, "fit_s": fit_s}
        for where, t in (("inside", inside), ("outside", outside)):
            row[where] = _errors(model_fn(t), truth[where])
        rows.append(row)
        print(
            f"{name:34s} n={n:5d} fit {fit_s:6.2f} s  inside mean {row['inside']['mean_mm']:7.2f} max "
            f"{row['inside']['max_mm']:7.2f}  outside mean {row['outside']['mean_mm']:7.2f} max {row['outside']['max_mm']:7.2f} mm",
            flush=True,
        )

    for n in sizes:
        theta = _sample(n, low, high, gen)
        x = real.position(theta) + 3e-4 * torch.randn(n, 3, generator=gen, dtype=F64)
        if n == sizes[0]:
            record("nominal", 0, nominal.position, 0.0)
        for variant in ("bezier", "spline"):
            t0 = time.perf_counter()
            m = KBM(7, 3, variant=variant, dtype=F64).init_from(nominal.position)
            for _ in range(passes):
                m.partial_fit(theta, x, lr=0.5)
            record(f"NLMS from nominal, {variant}, {passes} sweeps", n, m.predict, time.perf_counter() - t0)
        for name, prior in (("kernel Bayes, prior = nominal", nominal), ("kernel Bayes, no prior", None)):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ConvergenceWarning is recorded in the status
                m = KBM(7, 3, dtype=F64).fit(theta, x, method="bayes", prior_mean=prior)
            record(f"{name} ({m.fit_info_.route})", n, m.predict, time.perf_counter() - t0)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one size (50), one sweep")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "sparse_variants"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    sizes, passes = ((50,), 1) if args.quick else ((100, 300, 1000), 5)
    t0 = time.perf_counter()
    rows = run(sizes, passes)
    record = {
        "benchmark": "sparse_variants",
        "machine": {"cpu": cpu_name(), "threads": torch.get_num_threads()},
        "git": git("rev-parse", "--short", "HEAD"),
        "wall_seconds": time.perf_counter() - t0,
        "rows": rows,
    }
    lines = [
        "# Sparse real data: variant, route and prior (Panda, DH errors 1 mm / 0.3 deg, noise 0.3 mm)",
        "",
        f"`python benchmarks/bench_sparse_variants.py` at {record['git']}, {record['machine']['cpu']}.",
        "",
        "| learner | n | fit [s] | inside mean [mm] | inside max [mm] | outside mean [mm] | outside max [mm] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['learner']} | {r['n']} | {r['fit_s']:.2f} | {r['inside']['mean_mm']:.2f} | {r['inside']['max_mm']:.2f} "
            f"| {r['outside']['mean_mm']:.2f} | {r['outside']['max_mm']:.2f} |"
        )
    write_record(record, Path(args.out), "\n".join(lines) + "\n")
    return record


if __name__ == "__main__":
    main()
