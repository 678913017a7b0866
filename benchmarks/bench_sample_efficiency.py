"""Sample efficiency: how many training samples each learner needs for a given position error.

One run, the same data for every learner, on two robots:

- ``thesis6r``: the thesis's 6R arm (``thesis_arm(6)``, a = 200 mm, alpha = 90 deg), training angles
  uniform in Theta_intra(45 deg) (eq. 6.2), extrapolation test set Theta_extra(45 deg) (eq. 6.5);
- ``panda``: the Franka Panda from example-robot-data (7 dof, flange ``panda_link8``), training
  angles uniform in the box ``q_ready +- 30 deg`` and extrapolation test angles from the
  Theta_extra shell around it (one joint out to +-90 deg), kept inside the joint limits.

For joint noise 0 and 2 deg (Gaussian, on the training angles only, eq. 6.4) and a log grid of
training-set sizes, every learner is fitted and scored by the mean end-effector position error (mm)
on noise-free interpolation and extrapolation test sets. Learners:

- ``KBM LLMS``: ``KBM(dof, 3).fit(theta, x)`` (minimum norm below 3**dof samples);
- ``KBM ridge``: ridge in trigonometric coordinates, lambda chosen on a 20% validation split from
  ``{0, 1e-8, ..., 1e-2}`` (0 is plain LLMS);
- the baselines of :mod:`kbm_torch.baselines`: MLP (Adam, early stopping, a time budget per fit),
  exact GP (scikit-learn, ARD RBF + noise, marginal likelihood; only up to ``--gp-max`` samples, as it
  is O(n^3)), GMR (``gmr``, components chosen on validation data), PSOM+ (3 knots per joint,
  curvature penalty chosen on validation data), and DH calibration (least-squares identification of
  the DH parameters of the known chain, standard DH for the thesis arm and the Franka modified-DH
  table for the Panda, from nominal values with 5 mm / 1 deg errors).

Output: ``<out>.json`` (every number), ``<out>.md`` (tables: samples needed to reach 50 / 10 / 1 mm,
error at the largest size, training time) and ``<out>.png`` (error vs samples, log-log, one line per
learner). Timings are wall-clock on this machine, for comparison within the run only.

    python benchmarks/bench_sample_efficiency.py [--quick] [--robots thesis6r panda] [--out PREFIX]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _machine import cpu_name  # noqa: E402

from kbm_torch import KBM, UnderdeterminedWarning  # noqa: E402
from kbm_torch.baselines import PANDA_MODIFIED_DH, make_baseline, perturbed  # noqa: E402
from kbm_torch.data import joint_noise, sample_extra, sample_intra  # noqa: E402
from kbm_torch.robots import panda, thesis_arm  # noqa: E402
from kbm_torch.solvers import RankDeficientWarning  # noqa: E402

F64 = torch.float64
THRESHOLDS_MM = (50.0, 10.0, 1.0)
PANDA_READY = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)


# ----------------------------------------------------------------------------- setups
class Setup:
    """A robot with its training box and test sets."""

    def __init__(self, key, robot, centre, delta, limits=None):
        self.key, self.robot, self.dof = key, robot, robot.dof
        self.centre = torch.as_tensor(centre, dtype=F64)
        self.delta, self.limits = delta, limits

    def _inside(self, theta):
        if self.limits is None:
            return torch.ones(theta.shape[0], dtype=torch.bool)
        return ((theta >= self.limits[:, 0]) & (theta <= self.limits[:, 1])).all(dim=1)

    def _sample(self, sampler, n, gen):
        out, have = [], 0
        while have < n:  # rejection sampling against the joint limits
            theta = self.centre + sampler(2 * n, self.dof, self.delta, generator=gen, dtype=F64)
            theta = theta[self._inside(theta)]
            out.append(theta)
            have += theta.shape[0]
        return torch.cat(out)[:n]

    def train(self, n, gen):
        return self._sample(sample_intra, n, gen)

    def tests(self, n, gen):
        return {"interp": self._sample(sample_intra, n, gen), "extrap": self._sample(sample_extra, n, gen)}


def make_setup(key):
    if key == "thesis6r":
        return Setup(key, thesis_arm(6, dtype=F64), torch.zeros(6), math.radians(45))
    if key == "panda":
        robot = panda(dtype=F64)
        return Setup(key, robot, PANDA_READY, math.radians(30), limits=robot.joint_limits.to(F64))
    raise ValueError(f"unknown robot {key!r}; choose thesis6r or panda")


# ----------------------------------------------------------------------------- KBM learners
class KBMLearner:
    """A KBM behind the baselines' ``fit`` / ``predict`` interface."""

    def __init__(self, dof, ridge_grid=None):
        self.dof, self.ridge_grid = dof, ridge_grid
        self.name = "KBM ridge" if ridge_grid else "KBM LLMS"
        self.params_ = {}

    def fit(self, theta, x):
        start = time.perf_counter()
        with warnings.catch_warnings():  # below 3**dof samples: the minimum-norm solution, on purpose
            warnings.simplefilter("ignore", UnderdeterminedWarning)
            warnings.simplefilter("ignore", RankDeficientWarning)
            self.model = KBM(self.dof, 3, dtype=F64)
            if self.ridge_grid is None:
                self.model.fit(theta, x)
            else:
                self._fit_ridge(theta, x)
        self.fit_seconds_ = time.perf_counter() - start
        return self

    def _fit_ridge(self, theta, x):
        # One set of statistics for the training split, one solve per lambda, then the validation
        # statistics are merged in and the chosen lambda is solved on all samples.
        n_val = max(1, theta.shape[0] // 5)
        m = self.model.set_feature_map(theta)
        stats = m.fit_statistics(theta[n_val:], x[n_val:])
        best, best_err = None, float("inf")
        for lam in self.ridge_grid:
            m.fit_from_statistics(stats, ridge=lam)
            err = float((m.predict(theta[:n_val]) - x[:n_val]).pow(2).mean())
            if err < best_err:
                best, best_err = lam, err
        stats.merge(m.fit_statistics(theta[:n_val], x[:n_val]))
        m.fit_from_statistics(stats, ridge=best)
        self.params_ = {"ridge": best}

    def predict(self, theta):
        return self.model.predict(theta)


def learners(setup, args, noise_deg):
    """(label, factory, max samples) per learner for this robot."""
    out = [
        ("KBM LLMS", lambda: KBMLearner(setup.dof), None),
        ("KBM ridge", lambda: KBMLearner(setup.dof, (0.0, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)), None),
        ("MLP", lambda: make_baseline("mlp", time_limit=args.mlp_seconds), None),
        ("GP", lambda: make_baseline("gp", max_samples=args.gp_max), args.gp_max),
        ("GMR", lambda: make_baseline("gmr"), args.gmr_max),
        ("PSOM+", lambda: make_baseline("psom+"), None),
    ]
    out.append(("DH calibration", lambda: make_baseline("dh_calibration", nominal=dh_nominal(setup, args.seed)), None))
    return out


def dh_nominal(setup, seed):
    """Nominal DH parameters as a datasheet would give them: the truth with 5 mm / 1 deg errors
    (std) on every a, d, alpha and offset."""
    gen = torch.Generator().manual_seed(seed + 99)
    truth = setup.robot.dh if setup.key == "thesis6r" else PANDA_MODIFIED_DH
    return perturbed(dict(truth), 0.005, math.radians(1), generator=gen)


# ----------------------------------------------------------------------------- experiment
def mean_mm(pred, truth):
    return float((pred - truth).norm(dim=-1).mean() * 1000)


def run_cell(setup, noise_deg, sizes, args, log):
    gen = torch.Generator().manual_seed(args.seed)
    tests = setup.tests(args.test_samples, gen)
    truth = {k: setup.robot.position(v) for k, v in tests.items()}
    n_max = max(sizes)
    theta_all = setup.train(n_max, gen)
    noisy = joint_noise(theta_all, math.radians(noise_deg), generator=gen)
    x_all = setup.robot.position(noisy)
    noise_err = mean_mm(x_all, setup.robot.position(theta_all))
    rows = []
    for label, factory, cap in learners(setup, args, noise_deg):
        curve = []
        for n in sizes:
            if cap is not None and n > cap:
                continue
            learner = factory()
            try:
                learner.fit(theta_all[:n], x_all[:n])
            except (ValueError, RuntimeError) as err:  # e.g. too few samples for a learner's model selection
                log(f"  {setup.key} noise {noise_deg} {label} n={n}: skipped ({err})")
                continue
            errs = {k: mean_mm(learner.predict(v), truth[k]) for k, v in tests.items()}
            curve.append({"n": n, **errs, "fit_seconds": learner.fit_seconds_, "params": _plain(learner.params_)})
            log(
                f"  {setup.key} noise {noise_deg} {label:15s} n={n:6d}: interp {errs['interp']:9.3f} mm, "
                f"extrap {errs['extrap']:9.3f} mm, fit {learner.fit_seconds_:7.2f} s"
            )
        rows.append({"learner": label, "curve": curve})
    return {
        "robot": setup.key,
        "dof": setup.dof,
        "noise_deg": noise_deg,
        "noise_induced_mm": noise_err,
        "sizes": list(sizes),
        "learners": rows,
    }


def _plain(d):
    return {k: (v if isinstance(v, (int, float, str, bool, type(None))) else str(v)) for k, v in (d or {}).items()}


def samples_to_reach(curve, key, target):
    """Smallest tested n whose error is <= target and stays <= target for every larger tested n."""
    ok = None
    for point in reversed(curve):
        if point[key] <= target:
            ok = point["n"]
        else:
            break
    return ok


# ----------------------------------------------------------------------------- report
def tables(res) -> str:
    lines = []
    for cell in res["cells"]:
        lines.append(
            f"### {cell['robot']} ({cell['dof']} dof), joint noise {cell['noise_deg']} deg "
            f"(noise-induced error {cell['noise_induced_mm']:.1f} mm)\n"
        )
        head = "| learner | " + " | ".join(f"n for {t:g} mm interp / extrap" for t in THRESHOLDS_MM)
        lines.append(head + " | error at largest n, interp / extrap (mm) | fit time at largest n (s) |")
        lines.append("|---" * (len(THRESHOLDS_MM) + 3) + "|")
        for row in cell["learners"]:
            c = row["curve"]
            if not c:
                continue
            big = max(p["n"] for p in c)
            cells = []
            for t in THRESHOLDS_MM:
                need = [samples_to_reach(c, k, t) for k in ("interp", "extrap")]
                cells.append(" / ".join(str(v) if v else f">{big}" for v in need))
            last = c[-1]
            lines.append(
                f"| {row['learner']} | "
                + " | ".join(cells)
                + f" | {last['interp']:.3g} / {last['extrap']:.3g} (n={last['n']}) | {last['fit_seconds']:.2f} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    cells = res["cells"]
    fig, axes = plt.subplots(len(cells), 2, figsize=(11, 3.6 * len(cells)), squeeze=False)
    for r, cell in enumerate(cells):
        for c, key in enumerate(("interp", "extrap")):
            ax = axes[r][c]
            for row in cell["learners"]:
                pts = row["curve"]
                if pts:
                    ax.loglog([p["n"] for p in pts], [max(p[key], 1e-9) for p in pts], "o-", ms=3, label=row["learner"])
            if cell["noise_deg"] > 0:
                ax.axhline(cell["noise_induced_mm"], color="k", ls=":", lw=1, label="noise-induced error")
            ax.axvline(3 ** cell["dof"], color="grey", ls="--", lw=0.8)
            ax.set_title(
                f"{cell['robot']}, noise {cell['noise_deg']} deg, "
                + ("interpolation" if key == "interp" else "extrapolation"),
                fontsize=9,
            )
            ax.set_xlabel("training samples")
            ax.set_ylabel("mean position error (mm)")
            ax.grid(True, which="both", alpha=0.3)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[0][1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes and budgets (smoke run, ~1 min)")
    p.add_argument("--robots", nargs="+", default=["thesis6r", "panda"])
    p.add_argument("--noises", nargs="+", type=float, default=[0.0, 2.0], help="joint noise, degrees")
    p.add_argument("--out", default="benchmarks/results/bench_sample_efficiency")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mlp-seconds", type=float, default=None, help="time budget per MLP fit")
    p.add_argument("--gp-max", type=int, default=None, help="largest training set for the exact GP")
    p.add_argument("--gmr-max", type=int, default=None, help="largest training set for GMR")
    args = p.parse_args(argv)
    if args.quick:
        args.mlp_seconds = args.mlp_seconds or 2.0
        args.gp_max = args.gp_max or 300
        args.gmr_max = args.gmr_max or 800
        args.test_samples = 300
    else:
        args.mlp_seconds = args.mlp_seconds or 20.0
        args.gp_max = args.gp_max or 1000
        args.gmr_max = args.gmr_max or 4000
        args.test_samples = 2000
    sizes = {
        "thesis6r": [100, 729, 1500] if args.quick else [50, 100, 200, 400, 729, 1000, 1500, 2187, 4000, 8000],
        "panda": [200, 2187] if args.quick else [50, 100, 200, 400, 1000, 2187, 3000, 4500, 8000],
    }
    start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - start:7.1f} s] {msg}", flush=True)

    res = {
        "machine": {
            "cpu": cpu_name(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
        "cells": [],
    }
    for key in args.robots:
        setup = make_setup(key)
        for noise in args.noises:
            log(f"{key}: noise {noise} deg, sizes {sizes[key]}")
            res["cells"].append(run_cell(setup, noise, sizes[key], args, log))
    res["wall_seconds"] = time.perf_counter() - start
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    md = tables(res)
    with open(args.out + ".md", "w") as f:
        f.write(
            f"# Sample efficiency ({'quick' if args.quick else 'full'} run, {res['wall_seconds']:.0f} s, "
            f"{res['machine']['cpu']})\n\nGenerated by `python benchmarks/bench_sample_efficiency.py"
            f"{' --quick' if args.quick else ''}`. Entries: smallest tested training-set size from which the "
            "mean position error stays at or below the threshold (`>N`: not reached up to the largest size "
            "tested for that learner).\n\n" + md
        )
    print(md)
    try:
        plot(res, args.out + ".png")
    except ImportError:
        log("matplotlib not installed: no plot")
    log(f"wrote {args.out}.json / .md / .png")
    return res


if __name__ == "__main__":
    main()
