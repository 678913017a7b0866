"""Thesis Fig. 6.8: incremental learning (delta rule / NLMS, ch. 6.1.5) adapting to a 200 mm tool.

The model starts as the "ideal" KBM of the tool-less arm (``init_from(thesis_arm(6).position)``:
the exact fit, which LLMS on noise-free data gives too) and sees samples of the arm with the tool,
``thesis_arm(6, tool=0.2)`` (last link a6 = 400 mm, eq. 6.6), with 2 deg joint noise, drawn from
Theta_intra(delta) for several delta. After given numbers of samples seen, the mean error is
measured on noise-free interpolation / extrapolation sets of the tool arm. The mini-batch variant
collects 27 samples and sweeps over them several times before taking the next 27.
"""

from __future__ import annotations

import torch

from ._common import (
    TEST_SETS,
    Progress,
    arm,
    evaluate,
    finish_axes,
    generator,
    mean_and_spread,
    noise_summary,
    pyplot,
    row,
    save_figure,
    test_sets,
    training_set,
)
from ._learners import new_model
from ._plots import COLORS

THESIS = {
    "fig6_8": {
        "figure": "Fig. 6.8",
        "caption": "Experiments with incremental learning of the KBM model. the adaptation to a tool of 200 mm length is "
        "simulated. Multiple models are learned and evaluated over differently restricted configuration spaces.",
        "quotes": [
            "The last arm element of the robot is therefore elongated by 200 mm ... a6 = 400 mm, d6 = 0 mm, and "
            "alpha6 = 90 deg. (6.6)",
            "For small values of delta, the prediction error drops in fact very fast and quickly reaches the position "
            "noise of 15 mm. Bigger values of delta lead to a much slower convergence and stagnate at a lower precision. "
            "On the other hand, the bigger the value of delta the stronger is the positive effect of the incremental "
            "learning on the extrapolation error.",
            "a small number of training samples (27 in this experiment) is collected and repeatedly processed by the "
            "incremental learning. ... This compromise between batch and incremental learning results in faster "
            "convergence.",
        ],
        "numbers": {"sigma_deg": 2.0, "tool_m": 0.2, "position_noise_mm": 15.0, "mini_batch": 27},
    },
}

BATCH = 27
SETTINGS = {
    # checkpoints: samples seen, multiples of the mini-batch size (27 * 2^k)
    "full": {
        "deltas": [10.0, 20.0, 45.0, 90.0],
        "checkpoints": [0] + [BATCH * 2**k for k in range(10)],
        "reps": 3,
        "n_test": 1000,
        "lr": 0.1,
        "passes": 10,
    },
    "quick": {
        "deltas": [10.0, 45.0],
        "checkpoints": [0] + [BATCH * 2**k for k in range(6)],
        "reps": 1,
        "n_test": 300,
        "lr": 0.1,
        "passes": 10,
    },
}
VARIANTS = ("single pass", "mini-batch")


def _ideal_model():
    """The exact KBM of the tool-less arm (the thesis's 'ideal' LLMS model from noise-free data)."""
    return new_model().init_from(arm(0.0).position)


def _learning_curve(base, ts, tests, checkpoints, *, lr: float, passes: int) -> dict:
    """NLMS from ``base`` over ``ts`` in batches of 27: errors at every checkpoint (samples seen)."""
    model = new_model()
    model.control_points.copy_(base.control_points)
    model.fitted.fill_(True)
    curve = {t: [] for t in TEST_SETS}
    seen = 0
    for target in checkpoints:
        while seen < target:
            model.partial_fit(ts.theta[seen : seen + BATCH], ts.x[seen : seen + BATCH], lr=lr, passes=passes)
            seen += BATCH
        for t, err in evaluate(model, tests).items():
            curve[t].append(float(err.mean()))
    return curve


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_8``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    base = _ideal_model()
    n_max = cfg["checkpoints"][-1]
    progress = Progress(name, len(cfg["deltas"]) * cfg["reps"])
    per_delta = {}
    for delta in cfg["deltas"]:
        runs = {v: {t: [] for t in TEST_SETS} for v in VARIANTS}
        noise = []
        for r in range(cfg["reps"]):
            ts = training_set(n_max, delta, num["sigma_deg"], generator(seed, "nlms", delta, r), tool=num["tool_m"])
            tests = test_sets(cfg["n_test"], delta, generator(seed, "nlms-test", delta, r), tool=num["tool_m"])
            noise.append(ts.noise)
            for variant, passes in zip(VARIANTS, (1, cfg["passes"])):
                curve = _learning_curve(base, ts, tests, cfg["checkpoints"], lr=cfg["lr"], passes=passes)
                for t in TEST_SETS:
                    runs[variant][t].append(curve[t])
            last = {v: runs[v]["interpolation"][-1][-1] for v in VARIANTS}
            progress.step(
                f"delta={delta:g} deg, rep {r + 1}/{cfg['reps']}: interp. error after {n_max} samples "
                + ", ".join(f"{v} {e:.1f} mm" for v, e in last.items())
            )
        per_delta[str(delta)] = {
            "noise": noise_summary(torch.cat(noise)),
            **{
                v: {
                    t: [mean_and_spread([c[k] for c in runs[v][t]]) for k in range(len(cfg["checkpoints"]))]
                    for t in TEST_SETS
                }
                for v in VARIANTS
            },
        }
    setup = {
        "robot": "thesis_arm(6, tool=0.2): a_1..a_5 = 200 mm, a_6 = 400 mm, d_i = 0, alpha_i = 90 deg (eq. 6.6)",
        "initial_model": "KBM.init_from(thesis_arm(6).position): the exact model of the tool-less arm (= LLMS on "
        "noise-free data)",
        "learner": f"NLMS, KBM.partial_fit(theta, x, lr={cfg['lr']}); samples in batches of {BATCH}",
        "lr_choice": "the thesis gives no rate for this figure; nu = 0.1 (ours) trades speed for noise averaging",
        "mini_batch": f"{BATCH} new samples, then passes={cfg['passes']} sweeps over them (our choice of passes)",
        "sigma_deg": num["sigma_deg"],
        "deltas_deg": cfg["deltas"],
        "checkpoints_samples_seen": cfg["checkpoints"],
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
    }
    return {
        "setup": setup,
        "results": {"checkpoints": cfg["checkpoints"], "deltas_deg": cfg["deltas"], "per_delta": per_delta},
    }


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    x = [max(c, 1) for c in res["checkpoints"]]  # 0 samples drawn at 1 on the log axis
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.6), sharey=True)
    for ax, t in zip(axes, TEST_SETS):
        for j, delta in enumerate(res["deltas_deg"]):
            d = res["per_delta"][str(delta)]
            color = COLORS[j % len(COLORS)]
            for variant, ls in zip(VARIANTS, ("-", ":")):
                ys = [p["mean"] for p in d[variant][t]]
                ax.plot(
                    x,
                    ys,
                    color=color,
                    ls=ls,
                    marker="." if ls == "-" else None,
                    lw=1.5,
                    label=f"delta={delta:g} deg, {variant}",
                )
            ax.axhline(d["noise"]["per_coordinate_mean_abs"], color=color, ls="-.", lw=0.8)
        ax.axhline(
            record["thesis"]["numbers"]["position_noise_mm"],
            color="k",
            ls="--",
            lw=0.8,
            label="thesis 'position noise' 15 mm",
        )
        ax.plot([], [], color="0.4", ls="-.", lw=0.8, label="noise-induced error per coordinate (ours, per delta)")
        finish_axes(
            ax,
            xlabel="samples seen (0 drawn at 1)",
            ylabel="mean position error [mm]",
            logx=True,
            title=f"{t} (noise-free test set, tool arm)",
            legend=False,
        )
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.suptitle(
        f"Fig. 6.8 (ours): NLMS (nu = {record['setup']['learner'].split('lr=')[1].split(')')[0]}) adapting "
        "the tool-less model to a 200 mm tool, sigma = 2 deg",
        fontsize=11,
    )
    save_figure(fig, path, rect=(0, 0.14, 1, 1))
    return True


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    res, num = record["results"], record["thesis"]["numbers"]
    deltas = res["deltas_deg"]
    pd = {d: res["per_delta"][str(d)] for d in deltas}
    end = lambda d, v="single pass", t="interpolation": pd[d][v][t][-1]["mean"]  # noqa: E731
    start = lambda d, t="interpolation": pd[d]["single pass"][t][0]["mean"]  # noqa: E731
    small = deltas[0]
    noise_pc = {d: pd[d]["noise"]["per_coordinate_mean_abs"] for d in deltas}
    n_max = res["checkpoints"][-1]
    rows = [
        row(
            "NLMS lowers the interpolation error for every delta",
            "drops",
            ", ".join(f"{d:g} deg: {start(d):.0f} -> {end(d):.1f} mm" for d in deltas),
            all(end(d) < 0.5 * start(d) for d in deltas),
            f"after {n_max} samples; decided as: at least halved",
        ),
        row(
            "position noise reached for small delta",
            f"{num['position_noise_mm']:g} mm",
            f"our noise-induced error per coordinate {noise_pc[small]:.1f} mm (Euclidean {pd[small]['noise']['mean']:.1f} mm) "
            f"at delta = {small:g} deg; interp. error after {n_max} samples: {end(small):.1f} mm",
            abs(noise_pc[small] - num["position_noise_mm"]) < 0.2 * num["position_noise_mm"],
            "the thesis's 15 mm noise does not come out of 2 deg joint noise (KBM_NOTES §5, >= 24 mm per coordinate); "
            f"the NLMS error itself is {'below' if end(small) < noise_pc[small] else 'above'} our per-coordinate noise",
        ),
        row(
            "bigger delta: lower final precision",
            "final error grows with delta",
            ", ".join(f"{d:g}: {end(d):.1f} +- {pd[d]['single pass']['interpolation'][-1]['std']:.1f}" for d in deltas)
            + " mm",
            all(end(a) < end(b) + max(_std(pd[a]), _std(pd[b])) for a, b in zip(deltas, deltas[1:])),
            "interp. error after the last checkpoint; decided as: non-decreasing within one std of the repetitions",
        ),
    ]
    reach = {d: _samples_to(pd[d]["single pass"]["interpolation"], res["checkpoints"], 0.25 * start(d)) for d in deltas}
    rows.append(
        row(
            "bigger delta: slower convergence",
            "slower",
            ", ".join(f"{d:g} deg: {reach[d] if reach[d] is not None else f'> {n_max}'}" for d in deltas) + " samples",
            all(
                (reach[b] is None) or (reach[a] is not None and reach[a] <= reach[b])
                for a, b in zip(deltas, deltas[1:])
            ),
            "samples seen until the interp. error first falls below 25 % of its start (50 mm)",
        )
    )
    gain = {d: 1 - end(d, t="extrapolation") / start(d, "extrapolation") for d in deltas}
    rows.append(
        row(
            "bigger delta: stronger improvement of the extrapolation",
            "grows with delta",
            ", ".join(f"{d:g}: {100 * gain[d]:.0f} %" for d in deltas) + " lower",
            all(gain[a] < gain[b] for a, b in zip(deltas, deltas[1:])),
            "relative reduction of the extrapolation error from the start; our Theta_extra(delta) (eq. 6.5) "
            "grows with delta, so a wider region is also tested farther out (up to 3 delta)",
        )
    )
    k = next(i for i, c in enumerate(res["checkpoints"]) if c > 0)
    early = {
        d: (pd[d]["mini-batch"]["interpolation"][k]["mean"], pd[d]["single pass"]["interpolation"][k]["mean"])
        for d in deltas
    }
    rows.append(
        row(
            f"mini-batch ({num['mini_batch']} samples, repeated passes) converges faster",
            "faster",
            f"interp. after {res['checkpoints'][k]} samples, mini-batch vs single pass: "
            + ", ".join(f"{d:g} deg {a:.0f} vs {b:.0f} mm" for d, (a, b) in early.items()),
            all(a < b for a, b in early.values()),
            "compared at the first checkpoint",
        )
    )
    return rows


def _std(d: dict) -> float:
    return d["single pass"]["interpolation"][-1]["std"]


def _samples_to(points: list, checkpoints: list, level: float):
    """The first checkpoint at which the mean error is below ``level`` (None if never)."""
    return next((c for c, p in zip(checkpoints, points) if p["mean"] < level), None)
