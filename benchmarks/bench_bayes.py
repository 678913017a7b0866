"""Bayesian KBM against exact GP regression, plus RLS latency and active exploration.

One run, same data for every learner (thesis 6R arm, a = 200 mm, training angles uniform in
Theta_intra(45 deg), Gaussian joint noise on the training angles, noise-free test sets in
Theta_intra(45 deg) and Theta_extra(45 deg), eq. 6.2 / 6.5):

1. samples x noise grid: mean position error inside / outside the box, fit and predict time, and the
   fraction of noisy held-out observations inside the 95% predictive interval, for
   - KBM bayes: ``fit(method="bayes")``, hyperparameters by maximising the evidence,
   - KBM ridge 1e-4: ``fit(ridge=1e-4)`` (hand-chosen, KBM_NOTES §2),
   - KBM ridge (validation): ridge chosen on a 20% validation split from a grid, refit on all,
   - KBM PLS-1: ``e_max`` = mean per-coordinate position error the noise causes (thesis ch. 6.1.4),
   - GP: scikit-learn exact GP, ARD RBF * constant + white noise, hyperparameters by marginal
     likelihood (L-BFGS-B, the library's default optimiser), targets normalised.
2. RLS: latency of one ``partial_fit(..., method="rls")`` sample for dof 3..6.
3. Active exploration: error vs number of samples when the next configurations come from
   :func:`kbm_torch.active.propose_next` vs uniformly at random (same fixed hyperparameters).

    python benchmarks/bench_bayes.py [--quick] [--out benchmarks/results/bench_bayes]

Writes ``<out>.json``, ``<out>.md`` (tables) and ``<out>.png``; prints progress and the tables.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
import warnings

import numpy as np
import torch

from kbm_torch import KBM, UnderdeterminedWarning
from kbm_torch.active import propose_next
from kbm_torch.data import joint_noise, sample_extra, sample_intra, sample_uniform
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import BayesHyper

F64 = torch.float64
DOF = 6
DELTA = math.radians(45)


def mean_mm(pred, truth):
    return float((pred - truth).norm(dim=-1).mean() * 1000)


def coverage(mean, std, obs):
    return float(((obs - mean).abs() <= 1.96 * std).double().mean())


class GP:
    """scikit-learn exact GP with an ARD RBF kernel and white noise (one kernel for the 3 outputs)."""

    def __init__(self, dof):
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(dof), (1e-2, 1e3)) + WhiteKernel(1e-3, (1e-10, 1e0))
        self.gp = GaussianProcessRegressor(kernel=kernel, normalize_y=True, n_restarts_optimizer=0, random_state=0)

    def fit(self, theta, x):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning at bounds (e.g. noise -> 1e-10 for noiseless data)
            self.gp.fit(theta.numpy(), x.numpy())
        return self

    def predict(self, theta, return_std=False):
        mu, sd = self.gp.predict(theta.numpy(), return_std=True)
        mu = torch.from_numpy(np.asarray(mu)).to(F64)
        sd = torch.from_numpy(np.asarray(sd)).to(F64)
        if sd.ndim == 1:
            sd = sd[:, None].expand_as(mu)
        return (mu, sd) if return_std else mu


def ridge_by_validation(theta, x, grid=(1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)):
    n_val = max(1, theta.shape[0] // 5)
    best, best_err = grid[0], float("inf")
    for lam in grid:
        m = KBM(DOF, 3, dtype=F64).fit(theta[n_val:], x[n_val:], ridge=lam)
        err = float((m.predict(theta[:n_val]) - x[:n_val]).pow(2).mean())
        if err < best_err:
            best, best_err = lam, err
    return KBM(DOF, 3, dtype=F64).fit(theta, x, ridge=best), best


def grid_experiment(sizes, noises, with_gp, gp_max, log):
    arm = thesis_arm(DOF, dtype=F64)
    g = torch.Generator().manual_seed(0)
    intra = sample_intra(2000, DOF, DELTA, generator=g, dtype=F64)
    extra = sample_extra(2000, DOF, DELTA, generator=g, dtype=F64)
    truth = {"intra": arm.position(intra), "extra": arm.position(extra)}
    rows = []
    for noise_deg in noises:
        sigma = math.radians(noise_deg)
        obs = {k: arm.position(joint_noise(t, sigma, generator=g)) for k, t in (("intra", intra), ("extra", extra))}
        for m in sizes:
            theta = sample_intra(m, DOF, DELTA, generator=g, dtype=F64)
            x = arm.position(joint_noise(theta, sigma, generator=g))
            e_max = float((arm.position(theta) - x).abs().mean())
            learners = {
                "KBM bayes": lambda: KBM(DOF, 3, dtype=F64).fit(theta, x, method="bayes"),
                "KBM ridge 1e-4": lambda: KBM(DOF, 3, dtype=F64).fit(theta, x, ridge=1e-4),
                "KBM ridge (validation)": lambda: ridge_by_validation(theta, x),
                "KBM PLS-1": lambda: KBM(DOF, 3, dtype=F64).fit(theta, x, method="pls", e_max=e_max),
            }
            if with_gp and m <= gp_max:
                learners["GP (sklearn, ARD RBF)"] = lambda: GP(DOF).fit(theta, x)
            for name, make in learners.items():
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UnderdeterminedWarning)
                    model = make()
                fit_s = time.perf_counter() - t0
                extra_info = {}
                if isinstance(model, tuple):
                    model, lam = model
                    extra_info["ridge"] = lam
                row = {"learner": name, "noise_deg": noise_deg, "samples": m, "fit_s": fit_s, **extra_info}
                t0 = time.perf_counter()
                preds = {k: model.predict(t) for k, t in (("intra", intra), ("extra", extra))}
                row["predict_s_4000"] = time.perf_counter() - t0
                for k in preds:
                    row[f"err_{k}_mm"] = mean_mm(preds[k], truth[k])
                if name == "KBM bayes" or name.startswith("GP"):
                    for k, t in (("intra", intra), ("extra", extra)):
                        mu, sd = model.predict(t, return_std=True)
                        row[f"coverage95_{k}"] = coverage(mu, sd, obs[k])
                if name == "KBM bayes":
                    row["log_evidence"] = float(model.fit_info_.log_evidence.sum())
                    row["hyper"] = model.fit_info_.hyper.as_dict()
                rows.append(row)
                log(
                    f"  noise {noise_deg} deg, m={m:5d}, {name:24s} fit {fit_s:7.2f} s  "
                    f"intra {row['err_intra_mm']:9.3g} mm  extra {row['err_extra_mm']:9.3g} mm"
                    + (
                        f"  cov95 {row['coverage95_intra']:.3f}/{row['coverage95_extra']:.3f}"
                        if "coverage95_intra" in row
                        else ""
                    )
                )
    return rows


def rls_latency(dofs, calls):
    out = []
    for dof in dofs:
        arm = thesis_arm(dof, dtype=F64)
        g = torch.Generator().manual_seed(dof)
        theta = sample_intra(calls + 10, dof, DELTA, generator=g, dtype=F64)
        x = arm.position(theta)
        hyper = BayesHyper(
            torch.ones(dof, dtype=F64), torch.full((3,), 0.01, dtype=F64), torch.full((3,), 0.01, dtype=F64)
        )
        model = KBM(dof, 3, dtype=F64).set_prior(hyper)
        for i in range(5):  # warm-up
            model.partial_fit(theta[i], x[i], method="rls")
        times = []
        for i in range(10, 10 + calls):
            t0 = time.perf_counter()
            model.partial_fit(theta[i], x[i], method="rls")
            times.append(time.perf_counter() - t0)
        times = np.array(times) * 1e6
        out.append(
            {"dof": dof, "P": 3**dof, "median_us": float(np.median(times)), "p99_us": float(np.percentile(times, 99))}
        )
    return out


def active_vs_uniform(batch, rounds, log):
    """Same fixed hyperparameters (evidence on a pilot set) for both strategies; posterior by RLS."""
    arm = thesis_arm(DOF, dtype=F64)
    width = math.radians(60)
    sigma = math.radians(1)
    g = torch.Generator().manual_seed(7)
    low, high = torch.full((DOF,), -width, dtype=F64), torch.full((DOF,), width, dtype=F64)
    pilot = sample_uniform(3**DOF, low, high, generator=g, dtype=F64)
    hyper = (
        KBM(DOF, 3, dtype=F64)
        .fit(pilot, arm.position(joint_noise(pilot, sigma, generator=g)), method="bayes")
        .fit_info_.hyper
    )
    test = sample_uniform(3000, low, high, generator=g, dtype=F64)
    truth = arm.position(test)
    curves = {}
    for strategy in ("uniform", "active"):
        sg = torch.Generator().manual_seed(8)
        model = KBM(DOF, 3, dtype=F64).set_prior(hyper)
        seen, curve = 0, []
        for r in range(rounds):
            if strategy == "active" and r > 0:
                theta = propose_next(model, batch, low, high, n_candidates=3000, generator=sg)
            else:
                theta = sample_uniform(batch, low, high, generator=sg, dtype=F64)
            model.partial_fit(theta, arm.position(joint_noise(theta, sigma, generator=sg)), method="rls")
            seen += batch
            curve.append((seen, mean_mm(model.predict(test), truth)))
        curves[strategy] = curve
        log(
            f"  {strategy:8s}: "
            + ", ".join(f"{n}: {e:.1f}" for n, e in curve[:: max(1, rounds // 6)])
            + " (samples: mm)"
        )
    return {"box_deg": 60, "noise_deg": 1, "batch": batch, "hyper": hyper.as_dict(), "curves": curves}


def samples_to_reach(curve, target):
    for n, e in curve:
        if e <= target:
            return n
    return None


def tables(res) -> str:
    lines = ["## 1. Bayesian KBM vs GP (6R arm, Theta_intra(45 deg) training box)", ""]
    lines.append(
        "| noise [deg] | samples | learner | fit [s] | predict 4000 [s] | interp [mm] | extrap [mm] | 95% coverage in / out |"
    )
    lines.append("|---|---|---|---|---|---|---|---|")
    for r in res["grid"]:
        cov = f"{r['coverage95_intra']:.3f} / {r['coverage95_extra']:.3f}" if "coverage95_intra" in r else ""
        name = r["learner"] + (f" (lambda={r['ridge']:g})" if "ridge" in r else "")
        lines.append(
            f"| {r['noise_deg']} | {r['samples']} | {name} | {r['fit_s']:.2f} | {r['predict_s_4000']:.3f} | "
            f"{r['err_intra_mm']:.3g} | {r['err_extra_mm']:.3g} | {cov} |"
        )
    lines += [
        "",
        "### Evidence-chosen hyperparameters of the Bayesian KBM (largest training set)",
        "",
        "| noise [deg] | samples | log evidence | noise std per output [mm] | ratios r_j (joint 1..6) |",
        "|---|---|---|---|---|",
    ]
    m_max = max(r["samples"] for r in res["grid"])
    for r in res["grid"]:
        if r["learner"] == "KBM bayes" and r["samples"] == m_max:
            h = r["hyper"]
            lines.append(
                f"| {r['noise_deg']} | {r['samples']} | {r['log_evidence']:.1f} | "
                + ", ".join(f"{1000 * v:.3g}" for v in h["noise"])
                + " | "
                + ", ".join(f"{v:.3g}" for v in h["ratio"])
                + " |"
            )
    lines += [
        "",
        "## 2. RLS update latency (one sample, 3 outputs)",
        "",
        "| dof | P | median [us] | p99 [us] |",
        "|---|---|---|---|",
    ]
    for r in res["rls"]:
        lines.append(f"| {r['dof']} | {r['P']} | {r['median_us']:.0f} | {r['p99_us']:.0f} |")
    a = res["active"]
    lines += [
        "",
        f"## 3. Active exploration vs uniform sampling (box +-{a['box_deg']} deg, noise {a['noise_deg']} deg, batches of {a['batch']})",
        "",
    ]
    targets = (100.0, 50.0, 20.0, 10.0, 5.0, 2.0)
    lines.append("| target [mm] | samples, uniform | samples, active |")
    lines.append("|---|---|---|")
    for t in targets:
        u, v = (samples_to_reach(a["curves"][k], t) for k in ("uniform", "active"))
        lines.append(f"| {t:g} | {u or 'not reached'} | {v or 'not reached'} |")
    n_last = a["curves"]["uniform"][-1][0]
    lines.append(
        f"| error after {n_last} samples [mm] | {a['curves']['uniform'][-1][1]:.1f} | {a['curves']['active'][-1][1]:.1f} |"
    )
    return "\n".join(lines) + "\n"


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    grid = res["grid"]
    noises = sorted({r["noise_deg"] for r in grid})
    noise_show = 2 if 2 in noises else noises[-1]
    learners = list(dict.fromkeys(r["learner"] for r in grid))
    for i, name in enumerate(learners):
        rs = [r for r in grid if r["learner"] == name and r["noise_deg"] == noise_show]
        ms = [r["samples"] for r in rs]
        c = f"C{i}"
        axes[0].plot(ms, [r["err_intra_mm"] for r in rs], "-o", color=c, label=f"{name} (interp)")
        axes[0].plot(ms, [r["err_extra_mm"] for r in rs], "--s", color=c, label=f"{name} (extrap)")
        m_max = max(r["samples"] for r in grid if r["learner"] == name)
        rn = [r for r in grid if r["learner"] == name and r["samples"] == m_max]
        axes[1].plot(
            [r["noise_deg"] for r in rn], [r["err_extra_mm"] for r in rn], "--s", color=c, label=f"{name}, m={m_max}"
        )
        axes[1].plot([r["noise_deg"] for r in rn], [r["err_intra_mm"] for r in rn], "-o", color=c)
    axes[0].set(
        xscale="log",
        yscale="log",
        xlabel="training samples",
        ylabel="mean position error [mm]",
        title=f"joint noise {noise_show} deg (solid: inside, dashed: outside the box)",
    )
    axes[1].set(
        yscale="log",
        xlabel="joint noise [deg]",
        ylabel="mean position error [mm]",
        title="largest sample count per learner",
    )
    axes[0].legend(fontsize=6)
    axes[1].legend(fontsize=6)
    for strategy, curve in res["active"]["curves"].items():
        axes[2].plot([n for n, _ in curve], [e for _, e in curve], "-o", ms=3, label=strategy)
    axes[2].set(
        yscale="log",
        xlabel="samples observed",
        ylabel="mean position error [mm]",
        title="Bayesian KBM: active exploration vs uniform",
    )
    axes[2].legend()
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small grid (a smoke run)")
    p.add_argument("--no-gp", action="store_true", help="skip the GP (scikit-learn not installed)")
    p.add_argument("--gp-max", type=int, default=2187, help="largest training set for the GP")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_bayes"))
    p.add_argument("--tables-from", metavar="JSON", help="only re-render the tables and plot from a results file")
    args = p.parse_args(argv)
    start = time.perf_counter()
    if args.tables_from:
        res = json.load(open(args.tables_from))
        base = os.path.splitext(args.tables_from)[0]
        _write_report(res, base)
        return res

    def log(msg):
        print(f"[{time.perf_counter() - start:7.1f} s] {msg}", flush=True)

    if args.quick:
        sizes, noises, rls_dofs, calls, batch, rounds = [100, 300], [0, 2], [3, 4], 20, 30, 4
    else:
        sizes, noises, rls_dofs, calls, batch, rounds = [100, 300, 729, 2187], [0, 1, 2, 3], [3, 4, 5, 6], 200, 50, 20
    with_gp = not args.no_gp
    if with_gp:
        try:
            import sklearn  # noqa: F401
        except ImportError:
            print("scikit-learn not installed: GP skipped (pip install scikit-learn)")
            with_gp = False
    res = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(),
        },
        "setup": {"dof": DOF, "train_box_deg": 45, "sizes": sizes, "noises_deg": noises, "quick": args.quick},
    }
    log("1. samples x noise grid")
    res["grid"] = grid_experiment(sizes, noises, with_gp, args.gp_max, log)
    log("2. RLS latency")
    res["rls"] = rls_latency(rls_dofs, calls)
    log("3. active exploration vs uniform")
    res["active"] = active_vs_uniform(batch, rounds, log)
    res["total_s"] = time.perf_counter() - start
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    _write_report(res, args.out)
    log(f"done; results in {args.out}.json / .md")
    return res


def _write_report(res, base):
    text = tables(res)
    quick = " --quick" if res["setup"].get("quick") else ""
    with open(base + ".md", "w") as f:
        f.write(
            f"# Bayesian KBM benchmark\n\nGenerated by `python benchmarks/bench_bayes.py{quick}` "
            f"({res.get('total_s', 0):.0f} s; {res['machine']}); numbers from {os.path.basename(base)}.json.\n\n" + text
        )
    print("\n" + text)
    try:
        plot(res, base + ".png")
        print(f"plot: {base}.png")
    except ImportError:
        print("matplotlib not installed: no plot")


if __name__ == "__main__":
    main()
