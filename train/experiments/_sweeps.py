"""The two experiment shapes of thesis ch. 6.1: error against the number of training samples
(Fig. 6.3, 6.7a) and error against the joint noise for a few sample counts (Fig. 6.4, 6.6, 6.7b).

A *learner* is a callable ``learner(ts: TrainingSet) -> (model, info)``: it fits a fresh model to
the training set and returns it with a dict of JSON-able scalars (solver, components, iterations...).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ._common import TEST_SETS, Progress, evaluate, generator, noise_summary, summary, test_sets, training_set

Learner = Callable  # (TrainingSet) -> (model, dict)
CURVE_STATS = ("mean", "median", "std", "q25", "q75", "rms", "max")


def _empty_curves() -> dict:
    return {name: {**{s: [] for s in CURVE_STATS}, "rep_means": []} for name in TEST_SETS}


def _append_point(curves: dict, errors: dict) -> None:
    """Add one x value: ``errors[test set]`` is a list (over repetitions) of ``(n,)`` error tensors."""
    for name, per_rep in errors.items():
        pooled = summary(torch.cat(per_rep))
        for s in CURVE_STATS:
            curves[name][s].append(pooled[s])
        curves[name]["rep_means"].append([float(e.mean()) for e in per_rep])


def _fit_all(learners: dict, ts, tests: dict) -> dict:
    out = {}
    for lname, learner in learners.items():
        model, info = learner(ts)
        out[lname] = (evaluate(model, tests), info)
    return out


def sample_sweep(
    learners: dict[str, Learner],
    ms: list[int],
    *,
    delta_deg: float,
    sigma_deg: float,
    reps: int,
    n_test: int,
    seed: int,
    progress: Progress,
) -> dict:
    """Error against the number of samples ``m`` (fixed noise), ``reps`` training sets per ``m``.

    Each repetition has its own noise-free test sets of ``n_test`` samples (shared by all ``m``
    and learners); statistics are pooled over the repetitions' test errors.

    Returns:
        ``{"m": ms, "noise": {stat: [per m]}, "learners": {name: {"interpolation": {stat: [per m],
        "rep_means": [[per rep] per m]}, "extrapolation": ..., "fit_info": [[per rep] per m]}}}``.
    """
    tests = [test_sets(n_test, delta_deg, generator(seed, "test", delta_deg, r)) for r in range(reps)]
    curves = {name: {**_empty_curves(), "fit_info": []} for name in learners}
    noise_curve: dict = {}
    for m in ms:
        errors, infos, noise = _repetitions(learners, m, delta_deg, sigma_deg, tests, seed)
        for name in learners:
            _append_point(curves[name], errors[name])
            curves[name]["fit_info"].append(infos[name])
        for k, v in noise_summary(torch.cat(noise)).items():
            noise_curve.setdefault(k, []).append(v)
        brief = ", ".join(
            f"{n}: {curves[n]['interpolation']['mean'][-1]:.4g}/{curves[n]['extrapolation']['mean'][-1]:.4g}"
            for n in learners
        )
        progress.step(f"m={m}: mean error interp/extrap [mm] {brief}")
    return {"m": list(ms), "noise": noise_curve, "learners": curves}


def _repetitions(learners, m, delta_deg, sigma_deg, tests, seed):
    """Fit every learner on one training set per repetition (one per entry of ``tests``).

    Returns:
        ``errors {name: {test set: [per rep]}}``, ``infos {name: [per rep]}`` and the training sets'
        noise-induced errors ``[per rep]``.
    """
    errors = {name: {t: [] for t in TEST_SETS} for name in learners}
    infos = {name: [] for name in learners}
    noise = []
    for r, test in enumerate(tests):
        ts = training_set(m, delta_deg, sigma_deg, generator(seed, "train", delta_deg, sigma_deg, m, r))
        noise.append(ts.noise)
        for name, (errs, info) in _fit_all(learners, ts, test).items():
            for t in TEST_SETS:
                errors[name][t].append(errs[t])
            infos[name].append(info)
    return errors, infos, noise


def noise_sweep(
    learners: dict[str, Learner],
    sigmas_deg: list[float],
    ms: list[int],
    *,
    delta_deg: float,
    reps: int,
    n_test: int,
    seed: int,
    progress: Progress,
) -> dict:
    """Error against the joint noise ``sigma`` for each sample count in ``ms``.

    Returns:
        ``{"sigma_deg": sigmas, "m": ms, "noise": {stat: [per sigma]}, "learners": {name: {str(m):
        {"interpolation": {stat: [per sigma], ...}, "extrapolation": ..., "fit_info": [[per rep] per
        sigma]}}}}``; the noise statistics pool the training sets of every ``m`` and repetition.
    """
    tests = [test_sets(n_test, delta_deg, generator(seed, "test", delta_deg, r)) for r in range(reps)]
    curves = {name: {str(m): {**_empty_curves(), "fit_info": []} for m in ms} for name in learners}
    noise_curve: dict = {}
    for sigma in sigmas_deg:
        noise = []
        for m in ms:
            errors, infos, rep_noise = _repetitions(learners, m, delta_deg, sigma, tests, seed)
            noise += rep_noise
            for name in learners:
                _append_point(curves[name][str(m)], errors[name])
                curves[name][str(m)]["fit_info"].append(infos[name])
            brief = ", ".join(
                f"{n}: {curves[n][str(m)]['interpolation']['mean'][-1]:.4g}/{curves[n][str(m)]['extrapolation']['mean'][-1]:.4g}"
                for n in learners
            )
            progress.step(f"sigma={sigma:g} deg, m={m}: mean error interp/extrap [mm] {brief}")
        for k, v in noise_summary(torch.cat(noise)).items():
            noise_curve.setdefault(k, []).append(v)
    return {"sigma_deg": list(sigmas_deg), "m": list(ms), "noise": noise_curve, "learners": curves}
