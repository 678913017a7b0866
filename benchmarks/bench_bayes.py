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

``--dof7`` runs only the scalable-evidence section (issue 17 item 4) and writes
``benchmarks/results/bench_bayes_dof7.json`` / ``.md``: ``KBM(7, 3).fit(method="bayes")`` with the
evidence maximised, on n = 2P = 4374 samples of the thesis 7R arm's positions (Theta_intra(45 deg),
0.1 mm Gaussian noise), against the floor measured in the same run (one Cholesky factorisation of a
P x P SPD matrix plus one B^T B of the n x P feature matrix); target <= 20 s (OK / MISS), and the old
implementation (L-BFGS through autograd, ``optimiser="lbfgs-autograd"``) against the new one at dof 6
as the baseline ratio.

    python benchmarks/bench_bayes.py --dof7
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


def _best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _arm_data(dof, n, seed=0, noise_m=1e-4):
    g = torch.Generator().manual_seed(seed)
    theta = sample_intra(n, dof, DELTA, generator=g, dtype=F64)
    x = thesis_arm(dof, dtype=F64).position(theta) + noise_m * torch.randn(n, 3, generator=g, dtype=F64)
    return theta, x


def dof7_evidence(log, target_s=20.0, one_thread=True):
    """KBM(7, 3).fit(method="bayes") against its floor (issue 17 item 4), and old vs new at dof 6."""
    from kbm_torch import basis
    from kbm_torch.solvers.bayes import fit_posterior

    out = {"threads": torch.get_num_threads(), "load_average_before": list(os.getloadavg())}
    dof, p = 7, 3**7
    n = 2 * p
    theta, x = _arm_data(dof, n)
    KBM(3, 3, dtype=F64).fit(*_arm_data(3, 60), method="bayes")  # warm-up (imports, first LAPACK calls)
    rows = basis.tensor_product_rows(basis.trig_features(theta))  # (n, P)
    spd = rows.T @ rows + torch.eye(p, dtype=F64)

    def floor():
        """One B^T B and one P x P Cholesky factorisation (best of 2 each), seconds."""
        gram_s = _best_of(lambda: rows.T @ rows, 2)
        chol_s = _best_of(lambda: torch.linalg.cholesky(spd), 2)
        return gram_s, chol_s

    def timed_fit(threads):
        """The fit between two measurements of the floor at the same thread count (the machine is shared:
        the ratio to the mean of the two is what the load changes least)."""
        saved = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            before = floor()
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                model = KBM(dof, 3, dtype=F64).fit(theta, x, method="bayes")
            seconds = time.perf_counter() - t0
            after = floor()
        finally:
            torch.set_num_threads(saved)
        info = model.fit_info_
        floor_s = 0.5 * (sum(before) + sum(after))
        log(
            f"  floor at {threads} thread(s): B^T B ({n} x {p}) {before[0]:.2f} / {after[0]:.2f} s + Cholesky "
            f"({p} x {p}) {before[1]:.2f} / {after[1]:.2f} s (before / after the fit)"
        )
        return {
            "threads": threads,
            "fit_s": seconds,
            "floor_before_s": {"gram": before[0], "chol": before[1]},
            "floor_after_s": {"gram": after[0], "chol": after[1]},
            "floor_s": floor_s,
            "ratio_to_floor": seconds / floor_s,
            "load_average": list(os.getloadavg()),
            "evaluations": len(info.history),
            "newton_steps": info.n_iter,
            "status": info.status.name,
            "warnings": [str(w.message)[:200] for w in caught],
            "log_evidence": float(info.log_evidence.sum()),
            "hyper": info.hyper.as_dict(),
        }

    fits = [timed_fit(out["threads"])]
    if one_thread and out["threads"] != 1:
        fits.append(timed_fit(1))
    for f in fits:
        f["target"] = "OK" if f["fit_s"] <= target_s else "MISS"
        log(
            f"  dof 7 bayes fit, {f['threads']} thread(s): {f['fit_s']:.1f} s = {f['ratio_to_floor']:.1f} x floor, "
            f"{f['evaluations']} evaluations / {f['newton_steps']} Newton steps, target <= {target_s:g} s: {f['target']}"
        )
    out.update(dof=dof, P=p, n=n, noise_m=1e-4, target_s=target_s)
    out["fits"] = fits

    # baseline: the old implementation (L-BFGS through autograd) against the new one, dof 6, same statistics
    theta6, x6 = _arm_data(6, 2 * 3**6)
    m6 = KBM(6, 3, dtype=F64).set_feature_map(theta6)
    stats6 = m6.trig_statistics(m6.fit_statistics(theta6, x6))
    base = {}
    saved = torch.get_num_threads()
    for name in ("lbfgs-autograd", "auto"):
        torch.set_num_threads(1)  # one thread: the least sensitive to the load of a shared machine
        t0 = time.perf_counter()
        try:
            _, _, hyper, info = fit_posterior(stats6, 6, optimiser=name)
        finally:
            torch.set_num_threads(saved)
        base[name] = {
            "fit_posterior_s": time.perf_counter() - t0,
            "evaluations": len(info.history),
            "log_evidence": float(info.log_evidence.sum()),
            "hyper": hyper.as_dict(),
        }
    old, new = base["lbfgs-autograd"], base["auto"]
    out["dof6_baseline"] = {
        "P": 3**6,
        "n": 2 * 3**6,
        "old": old,
        "new": new,
        "speedup": old["fit_posterior_s"] / new["fit_posterior_s"],
        "log_evidence_new_minus_old": new["log_evidence"] - old["log_evidence"],
        "max_log_hyper_difference": max(
            float(np.max(np.abs(np.log(new["hyper"][k]) - np.log(old["hyper"][k]))))
            for k in ("ratio", "scale", "noise")
        ),
    }
    b = out["dof6_baseline"]
    log(
        f"  dof 6 evidence optimisation + posterior: old (L-BFGS, autograd) {old['fit_posterior_s']:.2f} s / "
        f"{old['evaluations']} evaluations, new {new['fit_posterior_s']:.2f} s / {new['evaluations']}: "
        f"{b['speedup']:.1f}x; log evidence new - old {b['log_evidence_new_minus_old']:+.3f} nats"
    )
    out["load_average_after"] = list(os.getloadavg())
    return out


def dof7_table(res) -> str:
    r = res["dof7"]
    lines = [
        "## Scalable Bayesian evidence: dof 7 (issue 17 item 4)",
        "",
        f'KBM(7, 3).fit(method="bayes") with the evidence maximised, n = {r["n"]} samples (2P, P = {r["P"]}) of '
        f"the thesis 7R arm (Theta_intra(45 deg), {1000 * r['noise_m']:g} mm noise). Floor measured in the same run "
        f"just before and after each fit at its thread count: one B^T B of the {r['n']} x {r['P']} features plus one "
        f"{r['P']} x {r['P']} Cholesky factorisation (mean of the two). The machine is shared (load average "
        "before / after the section: "
        + " / ".join(", ".join(f"{v:.1f}" for v in r[k]) for k in ("load_average_before", "load_average_after"))
        + f" on {os.cpu_count()} cores): the ratio to the floor is the number the load changes least.",
        "",
        "| threads | fit [s] | floor [s] | x floor | evaluations | Newton steps | status | load (1 min) | target <= 20 s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in r["fits"]:
        lines.append(
            f"| {f['threads']} | {f['fit_s']:.1f} | {f['floor_s']:.2f} | {f['ratio_to_floor']:.1f} | "
            f"{f['evaluations']} | {f['newton_steps']} | {f['status']} | {f['load_average'][0]:.1f} | "
            f"{f['target']} ({f['fit_s'] / r['target_s']:.2f} of it) |"
        )
    b = r["dof6_baseline"]
    lines += [
        "",
        f"Baseline, dof 6 (P = {b['P']}, n = {b['n']}), evidence optimisation + posterior on the same statistics, "
        "one thread: "
        f"old (L-BFGS through autograd) {b['old']['fit_posterior_s']:.2f} s / {b['old']['evaluations']} evaluations, "
        f"new {b['new']['fit_posterior_s']:.2f} s / {b['new']['evaluations']}: {b['speedup']:.1f}x; "
        f"log evidence new - old {b['log_evidence_new_minus_old']:+.3f} nats, largest difference of the "
        f"log-hyperparameters {b['max_log_hyper_difference']:.3f}.",
        "",
    ]
    return "\n".join(lines)


def main_dof7(out):
    start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - start:7.1f} s] {msg}", flush=True)

    res = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
        },
    }
    log("scalable evidence: dof 7 bayes fit against its floor")
    res["dof7"] = dof7_evidence(log)
    res["total_s"] = time.perf_counter() - start
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out + ".json", "w") as f:
        json.dump(res, f, indent=1)
    text = dof7_table(res)
    with open(out + ".md", "w") as f:
        f.write(
            f"# Bayesian KBM benchmark: dof 7 evidence\n\nGenerated by `python benchmarks/bench_bayes.py --dof7` "
            f"({res['total_s']:.0f} s; {res['machine']}); numbers from {os.path.basename(out)}.json.\n\n" + text
        )
    print("\n" + text)
    log(f"done; results in {out}.json / .md")
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="small grid (a smoke run)")
    p.add_argument("--no-gp", action="store_true", help="skip the GP (scikit-learn not installed)")
    p.add_argument("--gp-max", type=int, default=2187, help="largest training set for the GP")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_bayes"))
    p.add_argument("--tables-from", metavar="JSON", help="only re-render the tables and plot from a results file")
    p.add_argument(
        "--dof7",
        action="store_true",
        help="only the scalable-evidence section: dof 7 bayes fit against its floor (results/bench_bayes_dof7.*)",
    )
    args = p.parse_args(argv)
    if args.dof7:
        results = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
        default = os.path.join(results, "bench_bayes")
        return main_dof7(os.path.join(results, "bench_bayes_dof7") if args.out == default else args.out)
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
