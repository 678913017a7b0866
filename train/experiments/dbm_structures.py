"""Beyond the thesis (issue 4, deliverable 6): three DBM structures on the Fig. 6.9a setup.

The thesis's DBM (ch. 3.2.2, Table 3.1) fits every torque on its own with the same basis; two
smaller models that are still exact for serial revolute chains:

- ``"full"``: ``DBM(4)``, thesis Table 3.1 basis, 1,831 parameters per torque (7,324 in all);
- ``"serial"``: ``DBM(4, structure="serial")``, the orders a serial chain implies for each
  ``M_ij`` and Christoffel symbol (:mod:`kbm_torch.models.dbm_structure`), 1,070 / 644 / 502 /
  450 parameters for torques 1-4;
- ``"lagrangian"``: ``LagrangianDBM(4)``, ``M(q)`` and ``V(q)`` learned once for all torques
  through the Euler-Lagrange equations (:mod:`kbm_torch.models.dbm_lagrangian`), 410 parameters
  shared by the four torques, so every sample gives four equations. Its equations are divided by
  each joint's torque standard deviation over the (noisy) training set (``torque_scale``), so the
  wrist's small torques count as much as the shoulder's.

Setup: that of :mod:`~train.experiments.fig6_9` (``fig6_9a``), reused through its public
functions: ``puma560(dof=4)``; training ``q in Theta_intra(45 deg)``, ``qd in [-0.25, 0.25]^4``,
``qdd in [-1, 1]^4``; torque noise ``N(0, (level * range_j)^2)`` with the per-joint torque ranges
of :func:`~train.experiments.fig6_9.torque_ranges`, levels 0 and 5 %; noise-free test sets of
2,000 samples (interpolation, extrapolation eq. 6.5 on q, qd, qdd, and the literal
``Theta_extra(90 deg)``); errors RMSE in N m (pooled over the joints) and nMSE (mean over joints).
The training inputs and noise draws use fig6_9's generator keys, so at the sample counts both runs
share, the full DBM's numbers here are those of ``fig6_9a`` (a cross-check in :func:`compare`).
Within one ``(m, repetition)`` all structures and both noise levels see the same inputs and the
same standard-normal noise vector. All fits are LLMS (streamed QR, minimum norm below the
interpolation threshold); ``m`` at which a structure is determined: the largest per-torque count
for the DBMs, ``ceil(410 / 4) = 103`` samples (410 torque equations) for the Lagrangian model.
Fit times are wall seconds of one ``fit`` on one thread (indicative only; the machine is shared).
"""

from __future__ import annotations

import math
import statistics
import time
import warnings

import torch

from kbm_torch.solvers import RankDeficientWarning, UnderdeterminedWarning

from . import fig6_9
from ._common import Progress, finish_axes, generator, mean_and_spread, pyplot, row, save_figure
from ._plots import COLORS

DOF = fig6_9.DOF
DTYPE = fig6_9.DTYPE
STRUCTURES = ("full", "serial", "lagrangian")
LABELS = {"full": "full DBM (Table 3.1)", "serial": "serial DBM", "lagrangian": "Lagrangian DBM"}
TEST_SETS = fig6_9.TEST_SETS
TABLE_DOFS = tuple(range(1, 8))
EXACT_NMSE = 1e-12  # noise-free "exact": nMSE below this on every test set

THESIS = {
    "dbm_structures": {
        "figure": "beyond the thesis (issue 4.6)",
        "caption": "Smaller exact DBM structures (serial-chain orders; one Lagrangian M(q), V(q) for all torques) against "
        "the thesis's Table 3.1 DBM on the Fig. 6.9a setup: torque error vs training samples, 0 % and 5 % noise.",
        "quotes": [
            "Table 3.1.: The number of model parameters of the KBM model when applied to the inverse dynamics in "
            "dependence of the number of degrees of freedom. (5, 34, 252, 1,831, 12,743, 85,104, 549,062, 3,444,061)",
            "The model has a significantly higher number of parameters and learning the inverse dynamics is slower "
            "compared to learning the FK",
        ],
        "numbers": {"table_3_1": [5, 34, 252, 1831, 12743, 85104, 549062]},
    },
}

SETTINGS = {
    "full": {
        "ms": [52, 103, 155, 206, 310, 410, 620, 820, 1070, 1400, 1831, 2747, 3662, 5493, 7324, 9155],
        "reps": 3,
        "n_test": 2000,
        "noise": [0.0, 0.05],
    },
    "quick": {"ms": [60, 206, 620, 2400], "reps": 1, "n_test": 300, "noise": [0.0, 0.05]},
}


# ---------------------------------------------------------------- structures
def new_model(structure: str):
    """A fresh float64 model of one structure (``"full"``, ``"serial"`` or ``"lagrangian"``) for 4 dof."""
    from kbm_torch.models import DBM, LagrangianDBM

    if structure == "lagrangian":
        return LagrangianDBM(DOF, dtype=DTYPE)
    if structure in ("full", "serial"):
        return DBM(DOF, structure=structure, dtype=DTYPE)
    raise ValueError(f"unknown structure {structure!r}; expected one of {', '.join(STRUCTURES)}")


def parameter_counts(dof: int, structure: str) -> dict:
    """Parameter counts of a structure, computed from the model layouts (no model is built).

    Returns:
        ``per_torque`` (list of ``dof`` ints; None for ``"lagrangian"``, whose parameters are shared),
        ``total`` (all torques) and ``samples_to_determine``: the fewest samples whose equations can
        fix every parameter (largest per-torque count; ``ceil(total / dof)`` for the Lagrangian model,
        each sample giving ``dof`` equations).
    """
    from kbm_torch.models.dbm_lagrangian import lagrangian_n_parameters
    from kbm_torch.models.dbm_structure import n_parameters

    if structure == "lagrangian":
        total = lagrangian_n_parameters(dof)
        return {"per_torque": None, "total": total, "samples_to_determine": math.ceil(total / dof)}
    if structure in ("full", "serial"):
        per = n_parameters(dof, structure)
        return {"per_torque": per, "total": sum(per), "samples_to_determine": max(per)}
    raise ValueError(f"unknown structure {structure!r}; expected one of {', '.join(STRUCTURES)}")


def parameter_table(dofs=TABLE_DOFS) -> list[dict]:
    """``[{"dof", "<structure>": parameter_counts(...)}]`` for each dof."""
    return [{"dof": d, **{s: parameter_counts(d, s) for s in STRUCTURES}} for d in dofs]


def fit(structure: str, q, qd, qdd, tau) -> tuple[object, dict]:
    """A fresh model of ``structure`` fitted by LLMS to ``(m, 4)`` samples; minimum-norm warnings recorded.

    Returns:
        the model and ``{"warnings": [...], "seconds": t}``.
    """
    model = new_model(structure)
    ours = (UnderdeterminedWarning, RankDeficientWarning)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        for cls in ours:
            warnings.simplefilter("always", cls)
        if structure == "lagrangian":
            model.fit(q, qd, qdd, tau, torque_scale=tau.std(dim=0))
        else:
            model.fit(q, qd, qdd, tau, method="lstsq")
    seconds = time.perf_counter() - t0
    for w in caught:
        if not issubclass(w.category, ours):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return model, {
        "warnings": sorted({w.category.__name__ for w in caught if issubclass(w.category, ours)}),
        "seconds": seconds,
    }


# ---------------------------------------------------------------- run
def _condition(m: int, rep: int, seed: int, levels, ranges: torch.Tensor, tests: dict) -> dict:
    """All structures and noise levels on one training draw: ``{structure: {level: {errors, fit_info}}}``."""
    gen = generator(seed, "dbm-train", m, rep)  # fig6_9's keys: the same data as fig6_9a
    q, qd, qdd = fig6_9.sample_states(m, "interpolation", gen)
    tau = fig6_9.torques(q, qd, qdd)
    z = torch.randn(tau.shape, generator=gen, dtype=DTYPE)  # (m, 4)
    out = {s: {} for s in STRUCTURES}
    for level in levels:
        noisy = tau + z * (level * ranges)  # (m, 4) N m
        for s in STRUCTURES:
            model, info = fit(s, q, qd, qdd, noisy)
            out[s][str(level)] = {"errors": fig6_9.evaluate(model, tests), "fit_info": info}
    return out


def _aggregate(per_rep: list[dict]) -> dict:
    """Mean and spread over repetitions of each test set's RMSE and nMSE, per-joint means, fit times."""
    out = {}
    for t in TEST_SETS:
        errs = [r["errors"][t] for r in per_rep]
        out[t] = {
            "rmse": mean_and_spread([e["rmse"] for e in errs]),
            "nmse": mean_and_spread([e["nmse"] for e in errs]),
            "max_abs": max(e["max_abs"] for e in errs),
            "rmse_per_joint": [statistics.fmean(e["rmse_per_joint"][j] for e in errs) for j in range(DOF)],
            "nmse_per_joint": [statistics.fmean(e["nmse_per_joint"][j] for e in errs) for j in range(DOF)],
        }
    out["fit_seconds"] = [r["fit_info"]["seconds"] for r in per_rep]
    out["warnings"] = sorted({w for r in per_rep for w in r["fit_info"]["warnings"]})
    return out


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``dbm_structures``; returns ``{"setup": ..., "results": ...}``."""
    if name != "dbm_structures":
        raise ValueError(f"this module runs 'dbm_structures', got {name!r}")
    cfg = SETTINGS["quick" if quick else "full"]
    counts = {s: parameter_counts(DOF, s) for s in STRUCTURES}
    built = {s: new_model(s) for s in STRUCTURES}  # the layouts the counts come from are the models'
    if built["lagrangian"].n_parameters != counts["lagrangian"]["total"] or any(
        built[s].n_parameters_per_torque != counts[s]["per_torque"] for s in ("full", "serial")
    ):
        raise RuntimeError("parameter_counts disagrees with the models' own counts")
    ranges = fig6_9.torque_ranges(seed)  # (4,)
    tests = []
    for r in range(cfg["reps"]):
        sets = fig6_9.test_sets(cfg["n_test"], generator(seed, "dbm-test", r))
        tests.append({t: sets[t] for t in TEST_SETS})
    levels = cfg["noise"]
    progress = Progress(name, len(cfg["ms"]))
    curves = {s: {str(level): {} for level in levels} for s in STRUCTURES}
    for m in cfg["ms"]:
        per_rep = [_condition(m, r, seed, levels, ranges, tests[r]) for r in range(cfg["reps"])]
        for s in STRUCTURES:
            for level in levels:
                curves[s][str(level)][str(m)] = _aggregate([p[s][str(level)] for p in per_rep])
        top = str(max(levels))
        progress.step(
            f"m={m}, noise {100 * max(levels):g} %: interp. RMSE [N m] "
            + ", ".join(f"{s} {curves[s][top][str(m)]['interpolation']['rmse']['mean']:.3g}" for s in STRUCTURES)
        )
    noise = {str(level): {**fig6_9.noise_reference(level * ranges, tests[0]), "level": level} for level in levels}
    setup = {
        "robot": "puma560(dof=4), rigid-body dynamics only (as fig6_9a)",
        "structures": "; ".join(
            f"{s}: "
            + (
                f"{'/'.join(map(str, counts[s]['per_torque']))} parameters per torque, "
                if counts[s]["per_torque"]
                else "shared by all torques, "
            )
            + f"{counts[s]['total']} in all, determined from {counts[s]['samples_to_determine']} samples"
            for s in STRUCTURES
        ),
        "learners": "full, serial: DBM(4, structure=...).fit(method='lstsq'); lagrangian: LagrangianDBM(4).fit("
        "torque_scale = per-joint std of the noisy training torques); all LLMS by streamed QR, minimum norm when "
        "underdetermined",
        "training": f"as fig6_9a: q in Theta_intra({fig6_9.Q_DEG:g} deg), qd in [-{fig6_9.QD}, {fig6_9.QD}]^4 rad/s, "
        f"qdd in [-{fig6_9.QDD:g}, {fig6_9.QDD:g}]^4 rad/s^2; fig6_9's generator keys (same data as fig6_9a)",
        "noise": "tau + N(0, (level * range_j)^2), fig6_9.torque_ranges [N m]: "
        + ", ".join(f"{v:.3f}" for v in ranges),
        "noise_levels": levels,
        "common_random_numbers": "within one (m, repetition) every structure and noise level sees the same inputs and "
        "the same standard-normal noise vector",
        "test_sets": "noise-free, per repetition (fig6_9.test_sets): " + ", ".join(TEST_SETS),
        "ms": cfg["ms"],
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
        "errors": "RMSE in N m pooled over the 4 joints, nMSE = mean over joints of MSE_j / Var(tau_j); mean over "
        "repetitions (spread: min-max); torque equations = samples x 4",
        "fit_seconds": "wall time of one fit on one thread of a shared machine (indicative)",
    }
    results = {
        "dof": DOF,
        "ms": cfg["ms"],
        "noise_levels": levels,
        "parameters": counts,
        "parameter_table": parameter_table(),
        "torque_range_per_joint": [float(v) for v in ranges],
        "noise": noise,
        "curves": curves,
    }
    return {"setup": setup, "results": results}


# ---------------------------------------------------------------- derived numbers
def first_m_below(res: dict, structure: str, level: float, test: str = "interpolation") -> int | None:
    """The smallest m from which the mean RMSE on ``test`` stays below the torque noise RMS (None: never)."""
    ref = res["noise"][str(level)]["rms"]
    ms = res["ms"]
    vals = [res["curves"][structure][str(level)][str(m)][test]["rmse"]["mean"] for m in ms]
    return next((m for i, m in enumerate(ms) if all(v < ref for v in vals[i:])), None)


def first_m_exact(res: dict, structure: str) -> int | None:
    """The smallest m from which the noise-free fit has nMSE < ``EXACT_NMSE`` on every test set (None: never)."""
    ms = res["ms"]
    ok = [all(res["curves"][structure]["0.0"][str(m)][t]["nmse"]["max"] < EXACT_NMSE for t in TEST_SETS) for m in ms]
    return next((m for i, m in enumerate(ms) if all(ok[i:])), None)


def _rmse(res, s, level, m, t="interpolation"):
    return res["curves"][s][str(level)][str(m)][t]["rmse"]["mean"]


# ---------------------------------------------------------------- plot
_STYLE = {"interpolation": "-", "extrapolation": "--"}


def plot(record: dict, path: str) -> bool:
    """Error vs samples (and torque equations) at each noise level, fit times, and parameter counts vs dof."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    ms, levels, dof = res["ms"], res["noise_levels"], res["dof"]
    fig, axes = plt.subplots(len(levels), 3, figsize=(17, 4.6 * len(levels)), squeeze=False)
    color = dict(zip(STRUCTURES, COLORS))
    for i, level in enumerate(levels):
        for ax, stat in zip(axes[i][:2], ("rmse", "nmse")):
            for s in STRUCTURES:
                for t, ls in _STYLE.items():
                    pts = [res["curves"][s][str(level)][str(m)][t][stat] for m in ms]
                    if t == "interpolation":
                        ax.fill_between(
                            ms, [v["min"] for v in pts], [v["max"] for v in pts], color=color[s], alpha=0.12, lw=0
                        )
                    ax.plot(
                        ms,
                        [v["mean"] for v in pts],
                        color=color[s],
                        ls=ls,
                        marker=".",
                        lw=1.4,
                        label=f"{LABELS[s]}, {t[:6]}.",
                    )
                p = res["parameters"][s]
                ax.axvline(p["samples_to_determine"], color=color[s], ls=":", lw=1.2)
            if level > 0:
                ref = res["noise"][str(level)]["rms" if stat == "rmse" else "nmse_interpolation"]
                ax.axhline(ref, color="k", ls="-.", lw=1, label=f"torque noise ({ref:.3g})")
            top = ax.secondary_xaxis("top", functions=(lambda x: x * dof, lambda x: x / dof))
            top.set_xlabel(f"torque equations (samples x {dof})", fontsize=8)
            finish_axes(
                ax,
                xlabel="training samples m (dotted: samples that determine each structure)",
                logx=True,
                ylabel="RMS torque error [N m]" if stat == "rmse" else "nMSE (mean over joints)",
                title=f"{100 * level:g} % noise: {'RMSE' if stat == 'rmse' else 'nMSE'} (band: min-max of reps)",
                legend=(level == max(levels) and stat == "rmse"),
            )
    ax = axes[0][2]
    top = str(max(levels))
    for s in STRUCTURES:
        ax.plot(
            ms,
            [statistics.median(res["curves"][s][top][str(m)]["fit_seconds"]) for m in ms],
            color=color[s],
            marker=".",
            label=LABELS[s],
        )
    finish_axes(
        ax, xlabel="training samples m", ylabel="fit time [s] (median of reps, 1 thread)", logx=True, title="fit time"
    )
    ax = axes[-1][2] if len(levels) > 1 else None
    if ax is not None:
        table = res["parameter_table"]
        dofs = [r["dof"] for r in table]
        for s in STRUCTURES:
            ax.plot(dofs, [r[s]["total"] for r in table], color=color[s], marker="o", label=f"{LABELS[s]}, all torques")
            if s != "lagrangian":
                ax.plot(
                    dofs,
                    [r[s]["samples_to_determine"] for r in table],
                    color=color[s],
                    marker="x",
                    ls="--",
                    label=f"{LABELS[s]}, largest torque",
                )
        for r in table:
            if r["dof"] == dof:
                for s in STRUCTURES:
                    ax.annotate(
                        f"{r[s]['total']}",
                        (dof, r[s]["total"]),
                        fontsize=7,
                        color=color[s],
                        xytext=(4, -8),
                        textcoords="offset points",
                    )
        finish_axes(ax, xlabel="degrees of freedom", ylabel="parameters", title="parameter counts (computed)")
    fig.suptitle("DBM structures on the PUMA-560 (4 dof, Fig. 6.9a setup): full vs serial vs Lagrangian", fontsize=11)
    save_figure(fig, path)
    return True


# ---------------------------------------------------------------- claims
def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md: our claims about the structures, decided from the JSON."""
    res = record["results"]
    ms, levels, dof = res["ms"], res["noise_levels"], res["dof"]
    counts = res["parameters"]
    noisy = max(levels)
    rows = []
    table = res["parameter_table"]
    thesis_counts = THESIS["dbm_structures"]["numbers"]["table_3_1"]
    full_per = [r["full"]["per_torque"][0] for r in table]
    rows.append(
        row(
            "parameter counts, dof 1..7 (per torque for the DBMs' largest torque / all torques)",
            "Table 3.1: " + ", ".join(f"{v:,}" for v in thesis_counts),
            "; ".join(
                f"dof {r['dof']}: full {r['full']['samples_to_determine']:,}/{r['full']['total']:,}, serial "
                f"{r['serial']['samples_to_determine']:,}/{r['serial']['total']:,}, Lagrangian {r['lagrangian']['total']:,}"
                for r in table
            ),
            full_per == thesis_counts[: len(full_per)],
            "decided as: the full structure's per-torque count equals Table 3.1 at every dof; the smaller counts are "
            "computed from the same layouts",
        )
    )
    rows.append(
        row(
            f"parameters at dof {dof}",
            "1,831 per torque",
            "; ".join(
                f"{s}: "
                + (
                    "/".join(map(str, counts[s]["per_torque"])) + " per torque, "
                    if counts[s]["per_torque"]
                    else "shared, "
                )
                + f"{counts[s]['total']} in all"
                for s in STRUCTURES
            ),
            None,
            f"the Lagrangian model has {counts['full']['total'] / counts['lagrangian']['total']:.1f}x fewer parameters "
            "than the full DBM in all",
        )
    )
    if 0.0 in levels:
        exact = {s: first_m_exact(res, s) for s in STRUCTURES}
        worst = {
            s: max(
                res["curves"][s]["0.0"][str(m)][t]["nmse"]["max"]
                for m in ms
                if m >= 2 * counts[s]["samples_to_determine"]
                for t in TEST_SETS
            )
            if any(m >= 2 * counts[s]["samples_to_determine"] for m in ms)
            else None
            for s in STRUCTURES
        }
        ok = all(w is not None and w < EXACT_NMSE for w in worst.values())
        rows.append(
            row(
                "noise-free: all three structures are exact (extrapolation too)",
                "(the full DBM: implied, ch. 3.2.2)",
                "; ".join(
                    f"{s}: nMSE <= {worst[s]:.1e} for m >= 2 x {counts[s]['samples_to_determine']}, exact from m = "
                    f"{exact[s]}"
                    if worst[s] is not None
                    else f"{s}: no m >= 2 x determined"
                    for s in STRUCTURES
                ),
                ok if all(w is not None for w in worst.values()) else None,
                f"decided as: nMSE < {EXACT_NMSE:g} on every test set at every m >= 2 x the samples that determine the "
                "structure",
            )
        )
    if noisy > 0:
        ref = res["noise"][str(noisy)]["rms"]
        below = {s: first_m_below(res, s, noisy) for s in STRUCTURES}
        big = float("inf")
        text = "; ".join(
            f"{s}: "
            + (
                f"m = {below[s]} ({below[s] * dof} equations, {below[s] / counts[s]['samples_to_determine']:.1f}"
                f" x determined)"
                if below[s]
                else f"not by m = {ms[-1]}"
            )
            for s in STRUCTURES
        )
        for s, other in (("lagrangian", "full"), ("serial", "full"), ("lagrangian", "serial")):
            ok = below[s] is not None and (below[s] or big) < (below[other] or big)
            rows.append(
                row(
                    f"{100 * noisy:g} % noise: {s} gets below the noise with fewer samples than {other}",
                    "-",
                    text
                    if s == "lagrangian" and other == "full"
                    else f"{s} m = {below[s]}, {other} m = {below[other]}",
                    ok,
                    f"interp. RMSE below the noise RMS {ref:.3f} N m from that m on (None: not within the grid)",
                )
            )
        worse = {}
        for a, b in (("lagrangian", "serial"), ("serial", "full")):
            worse[(a, b)] = [m for m in ms if _rmse(res, a, noisy, m) > _rmse(res, b, noisy, m)]
        rows.append(
            row(
                f"{100 * noisy:g} % noise, equal m: Lagrangian <= serial <= full at every m (interp.)",
                "-",
                "; ".join(f"{a} worse than {b} at m = {w if w else 'none'}" for (a, b), w in worse.items()),
                not any(worse.values()),
                "mean interp. RMSE over the repetitions",
            )
        )
        for m in [
            m for m in (counts["full"]["samples_to_determine"], 2 * counts["full"]["samples_to_determine"]) if m in ms
        ] + [ms[-1]]:
            r = {s: _rmse(res, s, noisy, m) for s in STRUCTURES}
            rows.append(
                row(
                    f"{100 * noisy:g} % noise, m = {m}: errors (interp. / extrap. / extrap. 90 deg) in N m",
                    "-",
                    "; ".join(
                        f"{s} " + " / ".join(f"{_rmse(res, s, noisy, m, t):.3g}" for t in TEST_SETS) for s in STRUCTURES
                    ),
                    None,
                    f"full / Lagrangian interp. RMSE ratio {r['full'] / r['lagrangian']:.2f}, serial / Lagrangian "
                    f"{r['serial'] / r['lagrangian']:.2f}; noise RMS {ref:.3f} N m",
                )
            )
        big_ms = [m for m in ms if m >= 2 * counts["full"]["samples_to_determine"]]
        if big_ms:
            gain = [_rmse(res, "full", noisy, m) / _rmse(res, "lagrangian", noisy, m) for m in big_ms]
            # least squares: prediction MSE ~ sigma^2 P / (equations per parameter set); the full DBM fits
            # each torque from m equations with P_full parameters, the Lagrangian model all from dof * m
            asymptote = math.sqrt(counts["full"]["samples_to_determine"] * dof / counts["lagrangian"]["total"])
            rows.append(
                row(
                    "the Lagrangian model's advantage over the full DBM shrinks as m grows (m >= 2 x 1,831)",
                    "-",
                    "full / Lagrangian interp. RMSE: " + ", ".join(f"{g:.1f} at m = {m}" for g, m in zip(gain, big_ms)),
                    all(a > b for a, b in zip(gain, gain[1:])),
                    f"decided as: the ratio falls at every step; least-squares variance alone would give "
                    f"sqrt(1831 x {dof} / {counts['lagrangian']['total']}) = {asymptote:.1f} for large m",
                )
            )
        small = [
            m
            for m in ms
            if m < counts["full"]["samples_to_determine"]
            and _rmse(res, "lagrangian", noisy, m) > min(_rmse(res, s, noisy, m) for s in ("full", "serial"))
        ]
        rows.append(
            row(
                "where the smaller models do not help (1): below its own threshold a structure's minimum-norm fit is worse",
                "-",
                f"Lagrangian worse than a DBM at m = {small or 'none'}; serial worse than full at m = "
                f"{worse[('serial', 'full')] or 'none'}; every structure's interp. RMSE peaks at its threshold: "
                + ", ".join(f"{s} at m = {max(ms, key=lambda m: _rmse(res, s, noisy, m))}" for s in STRUCTURES),
                None,
                "the double-descent peak sits at each structure's own parameter count (serial: a peak per torque, "
                f"{'/'.join(map(str, counts['serial']['per_torque']))}); at those m "
                + (
                    "neither DBM is"
                    if all(
                        _rmse(res, s, noisy, m) > ref
                        for m in set(small) | set(worse[("serial", "full")])
                        for s in ("full", "serial")
                    )
                    else "a DBM is sometimes"
                )
                + " below the noise",
            )
        )
        far = {s: _rmse(res, s, noisy, ms[-1], "extrapolation_90") / ref for s in STRUCTURES}
        near = {s: _rmse(res, s, noisy, ms[-1], "extrapolation") / ref for s in STRUCTURES}
        rows.append(
            row(
                f"where the smaller models do not help (2): extrapolation stays above the noise at m = {ms[-1]}",
                "-",
                "extrap. / extrap. 90 deg RMSE in noise RMS: "
                + "; ".join(f"{s} {near[s]:.2g} / {far[s]:.2g}" for s in STRUCTURES),
                all(v > 1 for v in far.values()) and all(v > 1 for v in near.values()),
                "decided as: every structure's extrapolation RMSE above the torque noise RMS; noise-free all three "
                "extrapolate exactly (row above), so this is the noise amplified outside the training box",
            )
        )
        last = res["curves"]
        joints = [
            [last[s][str(noisy)][str(ms[-1])]["interpolation"]["nmse_per_joint"][j] for j in range(dof)]
            for s in ("lagrangian", "full")
        ]
        rows.append(
            row(
                f"shared parameters do not hurt any joint: Lagrangian per-joint nMSE <= full's at m = {ms[-1]}",
                "-",
                "per joint Lagrangian / full nMSE: " + ", ".join(f"{a / b:.2f}" for a, b in zip(*joints)),
                all(a <= b for a, b in zip(*joints)),
                f"{100 * noisy:g} % noise, interpolation",
            )
        )
        t_last = {s: statistics.median(last[s][str(noisy)][str(ms[-1])]["fit_seconds"]) for s in STRUCTURES}
        rows.append(
            row(
                f"fit time at m = {ms[-1]}: Lagrangian < serial < full",
                "(thesis: learning the dynamics is slow)",
                ", ".join(f"{s} {t_last[s]:.2f} s" for s in STRUCTURES),
                t_last["lagrangian"] < t_last["serial"] < t_last["full"],
                f"full / Lagrangian time {t_last['full'] / t_last['lagrangian']:.1f}x for "
                f"{counts['full']['total'] / counts['lagrangian']['total']:.1f}x the parameters (the Lagrangian rows carry "
                "derivatives of the basis and dof equations per sample); median of the repetitions, one thread, shared "
                "machine: indicative",
            )
        )
        ref_rec = (others or {}).get("fig6_9a")
        shared = [
            m
            for m in ms
            if ref_rec and str(m) in ref_rec["results"]["curves"] and ref_rec["results"]["noise_levels"] == [noisy]
        ]
        if (
            shared
            and ref_rec["setup"].get("repetitions") == record["setup"]["repetitions"]
            and ref_rec["setup"].get("n_test_per_set_and_repetition")
            == record["setup"]["n_test_per_set_and_repetition"]
        ):
            dev = max(
                abs(
                    _rmse(res, "full", noisy, m)
                    / ref_rec["results"]["curves"][str(m)][0]["interpolation"]["rmse"]["mean"]
                    - 1
                )
                for m in shared
            )
            rows.append(
                row(
                    "cross-check: the full DBM here reproduces fig6_9a at the shared m (same data)",
                    "-",
                    f"largest relative deviation of the interp. RMSE {dev:.1e} at m = {', '.join(map(str, shared))}",
                    dev < 1e-6,
                    "same generator keys, so the same training and test data",
                )
            )
    return rows
