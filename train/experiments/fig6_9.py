"""Thesis Fig. 6.9: batch learning (LLMS) of the inverse dynamics of a 4-dof PUMA-560 (ch. 6.2.2).

- ``fig6_9a``: torque error against the number of training samples ``m``, 5 % torque noise;
- ``fig6_9b``: torque error against the torque noise level (0 to 5 %) for a few fixed ``m``.

Setup (thesis ch. 6.2.1-6.2.2):

- robot: ``puma560(dof=4)``, the first four joints of roboticstoolbox-python's PUMA-560 with its
  rigid-body dynamics (no friction, no motor inertia), ground truth ``robot.inverse_dynamics``;
- model: ``DBM(4)`` (thesis Table 3.1 basis, 1,831 parameters per torque), ``fit(method="lstsq")``;
- training inputs uniform in ``q in Theta_intra(45 deg)``, ``qd in [-0.25, 0.25]^4`` rad/s,
  ``qdd in [-1, 1]^4`` rad/s^2 (the thesis's ``T(m)``);
- torque noise: ``tau_i = f(q_i, qd_i, qdd_i) + N(0, sigma)`` with, per joint ``j``,
  ``sigma_j = level * range_j`` and ``range_j = max - min`` of the noise-free torque of joint ``j``
  over a fixed reference sample (10,000 draws of the training distribution, its own seed): the
  thesis's "standard deviation of 5 % of the expected value ranges of the individual joint torques";
- noise-free test sets of 2,000 samples per repetition: ``interpolation`` (the training
  distribution), ``extrapolation`` (eq. 6.5 applied to all three inputs with the training
  half-widths: one angle in ``45 < |q_i| <= 135 deg``, one velocity in ``0.25 < |qd_i| <= 0.75``,
  one acceleration in ``1 < |qdd_i| <= 3``, the other entries inside the training box: the thesis's
  ``Theta-dot_extra(0.25)`` and ``Theta-ddot_extra(1.0)``) and ``extrapolation_90`` (the thesis's
  literal ``Theta_extra(90 deg)`` for the angles: ``|q_j| <= 90 deg``, one ``90 < |q_i| <= 270 deg``;
  velocities and accelerations as in ``extrapolation``); as diagnostics, ``extrapolation_q_only`` (and
  ``_qd_only``, ``_qdd_only``): only that input from ``extrapolation``, the other two as in training;
- errors: RMS torque error in N m (pooled over the four joints and per joint) and the normalised
  MSE, ``nMSE_j = MSE_j / Var(tau_j)`` over the test set, averaged over the joints.

Everything is float64 on the CPU.
"""

from __future__ import annotations

import math
import time
import warnings
from functools import lru_cache

import torch

from kbm_torch import metrics
from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.solvers import RankDeficientWarning, UnderdeterminedWarning

from ._common import Progress, finish_axes, generator, mean_and_spread, pyplot, row, save_figure
from ._plots import COLORS

DOF = 4
DTYPE = torch.float64
Q_DEG, QD, QDD = 45.0, 0.25, 1.0  # training half-widths: rad (as deg), rad/s, rad/s^2
N_REFERENCE = 10_000  # draws that define each joint's torque range
TEST_SETS = ("interpolation", "extrapolation", "extrapolation_90")
# diagnostics: only one of q, qd, qdd in its eq. 6.5 shell, the other two as in training
PARTIAL_SETS = ("extrapolation_q_only", "extrapolation_qd_only", "extrapolation_qdd_only")
N_PARAMETERS = 1831  # DBM(4) per torque, thesis Table 3.1 (checked against DBM(4).n_parameters in run())

THESIS = {
    "fig6_9a": {
        "figure": "Fig. 6.9a",
        "caption": "Experiments for batch learning of the inverse dynamics with the standard LLMS (error against the "
        "number of training samples, 5 % torque noise).",
        "quotes": [
            "the simulated robot has a reduced set of four controllable degrees of freedom (that is, the most distal "
            "joints are ignored)",
            "the artificial noise is now added to the output values in form of a normally distributed noise with zero "
            "mean a standard deviation of 5% of the expected value ranges of the individual joint torques.",
            "theta_i in Theta^4_intra(45 deg), theta-dot_i in [-0.25, 0.25]^4, theta-ddot_i in [-1, 1]^4",
            "After learning, the data is evaluated against equally created test data (2,000 samples) with the "
            "exception that no artificial sensor noise is added.",
            "They confirm that the noise is successfully absorbed when m exceeds three to four times the number of the "
            "model parameters (1,831, see Table. 3.1). For more redundant data, the prediction error falls below the "
            "sensor error induced by the artificial noise.",
        ],
        "numbers": {"noise_fraction": 0.05, "n_parameters": 1831, "n_test": 2000, "absorbed_from_factor": [3, 4]},
    },
    "fig6_9b": {
        "figure": "Fig. 6.9b",
        "caption": "Experiments for batch learning of the inverse dynamics with the standard LLMS (error against the "
        "torque noise, interpolation and extrapolation).",
        "quotes": [
            "The artificial noise added to the joint torques is constantly increased from 0% to 5% of the expected "
            "value ranges of the respective joint torques. In addition, the extrapolation error over joint "
            "configurations not observed during training is examined. The restricted configuration space used to "
            "evaluate the extrapolation is Theta^4_extra(90 deg).",
            "For the velocities and accelerations extrapolation sets are defined analogously to Eq. (6.5)",
            "for more than three times of the number of parameters the prediction of the model is more accurate than "
            "the sensors. Further, the extrapolation of the models allows then predictions for unexplored "
            "configurations with an acceptable error.",
        ],
        "numbers": {
            "noise_fractions": [0.0, 0.05],
            "n_parameters": 1831,
            "n_test": 2000,
            "more_accurate_from_factor": 3,
        },
    },
}

SETTINGS = {
    "fig6_9a": {
        # m around the interpolation threshold P = 1831 and up to 10 P
        "full": {
            "ms": [1000, 1500, 1831, 2200, 2747, 3662, 4578, 5493, 7324, 9155, 12817, 18310],
            "reps": 3,
            "n_test": 2000,
            "noise": 0.05,
        },
        "quick": {"ms": [1000, 1831, 3662, 7324], "reps": 1, "n_test": 500, "noise": 0.05},
    },
    "fig6_9b": {
        "full": {
            "noise": [0.0, 0.005, 0.01, 0.02, 0.03, 0.04, 0.05],
            "ms": [3662, 5493, 7324, 9155],
            "reps": 3,
            "n_test": 2000,
        },
        "quick": {"noise": [0.0, 0.01, 0.05], "ms": [5493], "reps": 1, "n_test": 500},
    },
}


# ---------------------------------------------------------------- setup
@lru_cache(maxsize=2)
def robot():
    """The thesis's 4-dof PUMA-560 with rigid-body dynamics, float64."""
    from kbm_torch.robots import puma560

    return puma560(dof=DOF, dtype=DTYPE)


def new_model():
    """A fresh ``DBM(4)`` (thesis Table 3.1 basis), float64."""
    from kbm_torch.models import DBM

    return DBM(DOF, dtype=DTYPE)


def sample_states(n: int, region: str, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Joint states of one of the experiment's regions.

    Args:
        n: number of samples.
        region: ``"interpolation"`` (the training distribution), ``"extrapolation"`` (eq. 6.5 on angles,
            velocities and accelerations with the training half-widths) or ``"extrapolation_90"``
            (angles in the literal ``Theta_extra(90 deg)``, velocities and accelerations as in
            ``"extrapolation"``); or a diagnostic ``"extrapolation_<q|qd|qdd>_only"``: that input as in
            ``"extrapolation"``, the other two as in training.
        gen: the generator to draw from.

    Returns:
        ``q (n, 4)`` rad, ``qd (n, 4)`` rad/s, ``qdd (n, 4)`` rad/s^2.
    """
    kw = dict(generator=gen, dtype=DTYPE)
    if region == "interpolation":
        return (
            sample_intra(n, DOF, math.radians(Q_DEG), **kw),
            sample_intra(n, DOF, QD, **kw),
            sample_intra(n, DOF, QDD, **kw),
        )
    if region in ("extrapolation", "extrapolation_90"):
        q_deg = Q_DEG if region == "extrapolation" else 90.0
        return (
            sample_extra(n, DOF, math.radians(q_deg), **kw),
            sample_extra(n, DOF, QD, **kw),
            sample_extra(n, DOF, QDD, **kw),
        )
    if region in PARTIAL_SETS:
        inside, outside = sample_states(n, "interpolation", gen), sample_states(n, "extrapolation", gen)
        which = PARTIAL_SETS.index(region)
        return tuple(outside[i] if i == which else inside[i] for i in range(3))
    raise ValueError(f"unknown region {region!r}; expected one of {', '.join(TEST_SETS + PARTIAL_SETS)}")


def torques(q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
    """Noise-free rigid-body torques ``(n, 4)`` in N m of the 4-dof PUMA-560."""
    return robot().inverse_dynamics(q, qd, qdd)


def torque_ranges(seed: int) -> torch.Tensor:
    """``(4,)`` ``max - min`` per joint of the noise-free torques over ``N_REFERENCE`` draws of the
    training distribution (the noise's "expected value range"), N m."""
    tau = torques(*sample_states(N_REFERENCE, "interpolation", generator(seed, "torque-range")))
    return tau.max(dim=0).values - tau.min(dim=0).values


def test_sets(n: int, gen: torch.Generator) -> dict:
    """Noise-free test sets ``{name: (q, qd, qdd, tau)}``, ``n`` samples each."""
    out = {}
    for name in TEST_SETS + PARTIAL_SETS:
        q, qd, qdd = sample_states(n, name, gen)
        out[name] = (q, qd, qdd, torques(q, qd, qdd))
    return out


# ---------------------------------------------------------------- metrics
def torque_errors(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    """Error statistics of ``(n, 4)`` predicted against ``(n, 4)`` true torques (N m).

    Returns:
        ``rmse`` (pooled over joints), ``rmse_per_joint``, ``mae``, ``max_abs``, ``nmse`` (the mean over
        joints of ``MSE_j / Var(truth_j)``) and ``nmse_per_joint``.
    """
    err = pred - truth  # (n, 4)
    mse = err.pow(2).mean(dim=0)  # (4,)
    nmse = metrics.nmse(pred, truth, correction=1)  # (4,) the sample variance of the true torques
    return {
        "rmse": float(mse.mean().sqrt()),
        "rmse_per_joint": [float(v) for v in mse.sqrt()],
        "mae": float(err.abs().mean()),
        "max_abs": float(err.abs().max()),
        "nmse": float(nmse.mean()),
        "nmse_per_joint": [float(v) for v in nmse],
    }


def noise_reference(sigma: torch.Tensor, tests: dict) -> dict:
    """The sensor error of ``(4,)`` noise stds: its RMS (pooled over joints, N m) and its nMSE on
    each test set (``mean_j sigma_j^2 / Var(tau_j)``)."""
    out = {"rms": float(sigma.pow(2).mean().sqrt()), "sigma_per_joint": [float(s) for s in sigma]}
    for name, (*_, tau) in tests.items():
        out[f"nmse_{name}"] = float((sigma.pow(2) / tau.var(dim=0)).mean())
    return out


# ---------------------------------------------------------------- fitting
def fit_llms(q, qd, qdd, tau) -> tuple[object, dict]:
    """A fresh ``DBM(4)`` fitted by LLMS; minimum-norm warnings (``m <= P``) are recorded, not raised.

    Returns:
        the model and ``{"warnings": [...], "seconds": t}``.
    """
    model = new_model()
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnderdeterminedWarning)
        warnings.simplefilter("always", RankDeficientWarning)
        model.fit(q, qd, qdd, tau, method="lstsq")
    ours = (UnderdeterminedWarning, RankDeficientWarning)
    for w in caught:
        if not issubclass(w.category, ours):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    kinds = sorted({w.category.__name__ for w in caught if issubclass(w.category, ours)})
    return model, {"warnings": kinds, "seconds": time.perf_counter() - t0}


def evaluate(model, tests: dict) -> dict:
    """``{test set: torque_errors}`` of ``model.predict`` on each noise-free test set."""
    return {name: torque_errors(model.predict(q, qd, qdd), tau) for name, (q, qd, qdd, tau) in tests.items()}


def _condition(m: int, level: float, rep: int, seed: int, sigma_unit: torch.Tensor, tests: dict) -> dict:
    """One fit: ``m`` training samples (rep ``rep``) with noise ``level * range``; its test errors.

    The inputs and the standard-normal noise draws depend on ``(m, rep)`` only, so a noise sweep
    scales the same noise vector (common random numbers across levels).
    """
    gen = generator(seed, "dbm-train", m, rep)
    q, qd, qdd = sample_states(m, "interpolation", gen)
    tau = torques(q, qd, qdd)
    z = torch.randn(tau.shape, generator=gen, dtype=DTYPE)  # (m, 4)
    noise = z * (level * sigma_unit)  # (m, 4) N m
    model, info = fit_llms(q, qd, qdd, tau + noise)
    errors = evaluate(model, tests)
    info["noise_rms_realised"] = float(noise.pow(2).mean().sqrt())
    return {"errors": errors, "fit_info": info}


def _aggregate(per_rep: list[dict]) -> dict:
    """Mean and spread over repetitions of each test set's ``rmse`` and ``nmse`` (and the per-joint RMSE means)."""
    out = {}
    for name in TEST_SETS + PARTIAL_SETS:
        errs = [r["errors"][name] for r in per_rep]
        out[name] = {
            "rmse": mean_and_spread([e["rmse"] for e in errs]),
            "nmse": mean_and_spread([e["nmse"] for e in errs]),
            "max_abs": max(e["max_abs"] for e in errs),
            "rmse_per_joint": [sum(e["rmse_per_joint"][j] for e in errs) / len(errs) for j in range(DOF)],
        }
    out["fit_info"] = [r["fit_info"] for r in per_rep]
    return out


# ---------------------------------------------------------------- run
def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_9a`` or ``fig6_9b``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS[name]["quick" if quick else "full"]
    n_params = new_model().n_parameters
    if n_params != N_PARAMETERS:
        raise RuntimeError(f"DBM(4) has {n_params} parameters per torque, expected {N_PARAMETERS} (thesis Table 3.1)")
    ranges = torque_ranges(seed)  # (4,)
    tests = [test_sets(cfg["n_test"], generator(seed, "dbm-test", r)) for r in range(cfg["reps"])]
    levels = [cfg["noise"]] if name == "fig6_9a" else cfg["noise"]
    progress = Progress(name, len(cfg["ms"]) * len(levels))
    curves: dict = {}
    for m in cfg["ms"]:
        for level in levels:
            per_rep = [_condition(m, level, r, seed, ranges, tests[r]) for r in range(cfg["reps"])]
            point = _aggregate(per_rep)
            curves.setdefault(str(m), []).append(point)
            progress.step(
                f"m={m}, noise {100 * level:g} %: RMSE interp/extrap/extrap90 [N m] "
                + "/".join(f"{point[t]['rmse']['mean']:.3g}" for t in TEST_SETS)
            )
    noise = {str(level): {**noise_reference(level * ranges, tests[0]), "level": level} for level in levels}
    setup = {
        "robot": "puma560(dof=4): roboticstoolbox-python's PUMA-560, first four joints, rigid-body dynamics only "
        "(no friction, no motor inertia); ground truth robot.inverse_dynamics",
        "learner": f"LLMS, DBM(4).fit(method='lstsq') (thesis Table 3.1 basis, {n_params} parameters per torque); "
        f"m < {n_params} gives the minimum-norm solution",
        "training": f"q uniform in Theta_intra({Q_DEG:g} deg), qd uniform in [-{QD}, {QD}]^4 rad/s, qdd uniform in "
        f"[-{QDD:g}, {QDD:g}]^4 rad/s^2",
        "noise": "tau + N(0, sigma_j^2) per joint, sigma_j = level * range_j, range_j = max - min of the noise-free "
        f"torque of joint j over {N_REFERENCE} draws of the training distribution; ranges [N m]: "
        + ", ".join(f"{v:.3f}" for v in ranges),
        "noise_levels": levels,
        "common_random_numbers": "within one (m, repetition) the inputs and the standard-normal noise draws are the "
        "same for every noise level (the noise vector is scaled)",
        "test_sets": "noise-free, per repetition: interpolation (the training distribution); extrapolation (eq. 6.5 on "
        "q, qd, qdd with half-widths 45 deg, 0.25 rad/s, 1 rad/s^2); extrapolation_90 (q in the literal "
        "Theta_extra(90 deg): |q_j| <= 90 deg, one 90 < |q_i| <= 270 deg; qd, qdd as in extrapolation); diagnostics "
        "extrapolation_<q|qd|qdd>_only: only that input as in extrapolation, the others as in training",
        "ms": cfg["ms"],
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
        "errors": "RMSE in N m pooled over the 4 joints (mean over repetitions; spread: min-max of the repetitions); "
        "nMSE = mean over joints of MSE_j / Var(tau_j) of the test set",
    }
    results = {
        "n_parameters": n_params,
        "ms": cfg["ms"],
        "noise_levels": levels,
        "torque_range_per_joint": [float(v) for v in ranges],
        "noise": noise,
        "curves": curves,
    }
    return {"setup": setup, "results": results}


# ---------------------------------------------------------------- plot
_STYLE = {"interpolation": "-", "extrapolation": "--", "extrapolation_90": ":"}


def plot(record: dict, path: str) -> bool:
    """Write the figure (RMSE in N m and nMSE); returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    if record["name"] == "fig6_9a":
        _plot_a(axes, res)
        title = f"Fig. 6.9a (ours): DBM(4) LLMS on the PUMA-560, {100 * res['noise_levels'][0]:g} % torque noise"
        rect = (0, 0, 1, 1)
    else:
        fig.set_size_inches(12, 5.8)
        _plot_b(axes, res)
        title = "Fig. 6.9b (ours): DBM(4) LLMS on the PUMA-560 against the torque noise"
        rect = (0, 0.05 + 0.022 * math.ceil(len(res["ms"]) * len(TEST_SETS) / 5), 1, 1)
    fig.suptitle(title, fontsize=11)
    save_figure(fig, path, rect=rect)
    return True


def _plot_a(axes, res: dict) -> None:
    ms, p = res["ms"], res["n_parameters"]
    noise = res["noise"][str(res["noise_levels"][0])]
    for ax, stat in zip(axes, ("rmse", "nmse")):
        for t, color in zip(TEST_SETS, COLORS):
            pts = [res["curves"][str(m)][0][t][stat] for m in ms]
            ax.fill_between(ms, [v["min"] for v in pts], [v["max"] for v in pts], color=color, alpha=0.15, lw=0)
            ax.plot(ms, [v["mean"] for v in pts], color=color, ls=_STYLE[t], marker=".", lw=1.5, label=t)
        ref = noise["rms"] if stat == "rmse" else noise["nmse_interpolation"]
        ax.axhline(ref, color="k", ls="-.", lw=1, label=f"torque noise ({ref:.3g})")
        for k in (1, 3, 4):
            ax.axvline(k * p, color="0.6", lw=0.8)
        finish_axes(
            ax,
            xlabel=f"training samples m (grey: 1, 3, 4 x {p})",
            logx=True,
            ylabel="RMS torque error [N m]" if stat == "rmse" else "nMSE (mean over joints)",
            title=f"{'RMSE' if stat == 'rmse' else 'nMSE'} on noise-free test sets (band: min-max of reps)",
        )


def _plot_b(axes, res: dict) -> None:
    levels = res["noise_levels"]
    keep = [i for i, v in enumerate(levels) if v > 0]  # noise 0: near machine precision, written in the panel
    xs = [100 * levels[i] for i in keep]
    for ax, stat in zip(axes, ("rmse", "nmse")):
        zero = []
        for j, m in enumerate(res["ms"]):
            pts = res["curves"][str(m)]
            for t in TEST_SETS:
                ax.plot(
                    xs,
                    [pts[i][t][stat]["mean"] for i in keep],
                    color=COLORS[j % len(COLORS)],
                    ls=_STYLE[t],
                    marker=".",
                    lw=1.4,
                    label=f"m={m}, {t}",
                )
                zero += [pts[i][t][stat]["max"] for i in range(len(levels)) if levels[i] == 0]
        key = "rms" if stat == "rmse" else "nmse_interpolation"
        ax.plot(xs, [res["noise"][str(levels[i])][key] for i in keep], color="k", ls="-.", lw=1.2, label="torque noise")
        if zero:
            ax.text(
                0.02,
                0.97,
                f"noise 0 (not drawn): {stat} <= {max(zero):.1g}",
                transform=ax.transAxes,
                fontsize=7,
                va="top",
            )
        finish_axes(
            ax,
            xlabel="torque noise [% of each joint's torque range]",
            ylabel="RMS torque error [N m]" if stat == "rmse" else "nMSE (mean over joints)",
            title=f"{'RMSE' if stat == 'rmse' else 'nMSE'} on noise-free test sets",
            legend=False,
        )
    handles, labels = axes[0].get_legend_handles_labels()
    axes[0].figure.legend(handles, labels, loc="lower center", ncol=5, fontsize=7)


# ---------------------------------------------------------------- comparison with the thesis
def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md: the thesis's claims next to what the JSON says (``others`` unused)."""
    return _compare_a(record) if record["name"] == "fig6_9a" else _compare_b(record)


def _first_m_below(ms, values, ref):
    """The smallest m from which every later value is below ``ref`` (None if the last is not)."""
    return next((m for i, m in enumerate(ms) if all(v < ref for v in values[i:])), None)


def _compare_a(record: dict) -> list[dict]:
    res = record["results"]
    ms, p = res["ms"], res["n_parameters"]
    noise = res["noise"][str(res["noise_levels"][0])]
    rmse = {t: [res["curves"][str(m)][0][t]["rmse"]["mean"] for m in ms] for t in TEST_SETS}
    first = _first_m_below(ms, rmse["interpolation"], noise["rms"])
    peak = ms[max(range(len(ms)), key=lambda i: rmse["interpolation"][i])]
    big = [m for m in ms if m > 4 * p]  # "more redundant" than the 3-4 P of the sentence before
    rows = [
        row(
            "noise absorbed (interp. RMSE below the torque noise) once m exceeds 3-4 x 1,831",
            "from m = 5,493-7,324",
            f"below from m = {first} ({first / p:.2f} x {p})" if first else f"not below up to m = {ms[-1]}",
            first is not None and first <= 4 * p,
            f"decided as: below the noise from m <= 4 x P on; torque noise RMS {noise['rms']:.3f} N m (5 % of the ranges, "
            "pooled over joints); interp. RMSE / noise "
            + ", ".join(
                f"{rmse['interpolation'][ms.index(k * p)] / noise['rms']:.2f} at {k} x P"
                for k in (2, 3, 4)
                if k * p in ms
            ),
        ),
        row(
            "for more redundant data the error falls below the sensor error",
            "below the noise",
            ", ".join(f"m = {m}: {rmse['interpolation'][ms.index(m)] / noise['rms']:.2f} x noise" for m in big)
            or f"no m > 4 x P in this run (largest {ms[-1]})",
            all(rmse["interpolation"][ms.index(m)] < noise["rms"] for m in big) if big else None,
            "ratio of the interp. RMSE to the noise RMS for every m > 4 x P",
        ),
        row(
            "LLMS error peaks at m = P (minimum-norm fit below)",
            "(not stated; as Fig. 6.3a)",
            f"argmax m = {peak} ({max(rmse['interpolation']):.3g} N m)",
            peak == p if p in ms else None,
            "the double-descent peak of the kinematics experiments, checked here for the DBM",
        ),
    ]
    return rows


def _compare_b(record: dict) -> list[dict]:
    res = record["results"]
    levels, ms, p = res["noise_levels"], res["ms"], res["n_parameters"]
    pos = [i for i, v in enumerate(levels) if v > 0]
    rows = []
    if 0.0 in levels:
        i0 = levels.index(0.0)
        worst = {t: max(res["curves"][str(m)][i0][t]["nmse"]["max"] for m in ms) for t in TEST_SETS}
        rmse0 = max(res["curves"][str(m)][i0][t]["max_abs"] for m in ms for t in TEST_SETS)
        rows.append(
            row(
                "noise-free: the DBM represents the rigid-body dynamics exactly",
                "(implied, ch. 3.2.2)",
                f"nMSE <= {max(worst.values()):.1e}, max |error| {rmse0:.1e} N m (all test sets)",
                max(worst.values()) < 1e-12,
                "decided as: nMSE < 1e-12 on every test set, extrapolation too",
            )
        )
    for m in ms:
        if m < 3 * p:
            continue
        ratio = [
            res["curves"][str(m)][i]["interpolation"]["rmse"]["mean"] / res["noise"][str(levels[i])]["rms"] for i in pos
        ]
        rows.append(
            row(
                f"m = {m} ({m / p:.1f} x P): more accurate than the sensors at every noise level",
                "below the noise for m > 3 x 1,831",
                f"interp. RMSE / noise RMS = {min(ratio):.2f} .. {max(ratio):.2f}",
                all(r < 1 for r in ratio),
            )
        )
    top = levels.index(max(levels))
    for t in ("extrapolation", "extrapolation_90"):
        ratio = {m: res["curves"][str(m)][top][t]["rmse"]["mean"] / res["noise"][str(levels[top])]["rms"] for m in ms}
        nmse = {m: res["curves"][str(m)][top][t]["nmse"]["mean"] for m in ms}
        m_big = ms[-1]
        rows.append(
            row(
                f"{t}: acceptable error",
                "acceptable",
                ", ".join(f"m = {m}: {ratio[m]:.2f} x noise (nMSE {nmse[m]:.1e})" for m in ms),
                ratio[m_big] < 1,
                f"at {100 * levels[top]:g} % noise; 'acceptable' read as: RMSE below the "
                f"torque noise RMS at the largest m ({m_big})",
            )
        )
    point = res["curves"][str(ms[-1])][top]
    if all(t in point for t in PARTIAL_SETS):
        rows.append(
            row(
                "which input's extrapolation costs most (diagnostic, beyond the thesis)",
                "-",
                ", ".join(f"{t.split('_')[1]} only: {point[t]['rmse']['mean']:.3g}" for t in PARTIAL_SETS)
                + f" N m (interp. {point['interpolation']['rmse']['mean']:.3g})",
                None,
                f"m = {ms[-1]}, {100 * levels[top]:g} % noise: one input in its eq. 6.5 shell, the others inside",
            )
        )
    lin = [res["curves"][str(ms[-1])][i]["interpolation"]["rmse"]["mean"] / levels[i] for i in pos]
    rows.append(
        row(
            "error grows linearly with the noise (LLMS is linear in the targets)",
            "(grows)",
            f"interp. RMSE / noise level at m = {ms[-1]}: {min(lin):.4g} .. {max(lin):.4g} N m",
            max(lin) < 1.01 * min(lin) if lin else None,
            "same inputs and noise draws at every level, so exactly proportional up to the noise-free error",
        )
    )
    return rows
