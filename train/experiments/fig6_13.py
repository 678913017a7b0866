"""Thesis Fig. 6.13: the hyper-redundant 12-dof arm learned by a triple decomposition (4, 4, 4)
(thesis ch. 6.3.1, Alg. 13).

The arm is ``thesis_arm(12)`` (eq. 6.1 with twelve joints), noise-free, angles in
``Theta_intra(45 deg)``. The decomposition ``ComposedKBM(12, (4, 4, 4))`` is learned independently
from the exploration sets (``3 n_per_part + 1`` poses: per part its four joints vary, the others
stay at the reference 0), with KBM parts (random exploration) and with plain PSOM parts
(``make_baseline("psom+", n_knots=k, lam=0)`` on the regular ``k``-grid, ``3 k^4 + 1`` poses).

A single KBM is not fitted: ``KBM(12, 3)`` has ``3^12 = 531441`` control points per output and its
normal matrix alone would be ``531441^2`` float64 numbers (about 2.3 TB). As the single-network
reference we fit a single PSOM on the ``2^12 = 4096``-node grid (the smallest lattice, 2 knots per
joint) and report at which decomposition size that precision is reached.
"""

from __future__ import annotations

import math
import warnings

from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import UnderdeterminedWarning

from ._common import DTYPE, Progress, finish_axes, generator, pyplot, row, save_figure
from .fig6_11 import _errors, _grid, _psom

DOF = 12
THESIS = {
    "fig6_13": {
        "figure": "Fig. 6.13",
        "caption": "Experiment with a hyper redundant robot with twelve degrees of freedom. The error bars indicate "
        "the standard deviation of the prediction error.",
        "quotes": [
            "a hyper redundant robot with twelve independent degrees of freedom is learned with a recursive "
            "decomposition. The decomposition is applied such that three partial kinematics of equal length can be "
            "learned efficiently",
            "The same precision obtained by a single network after learning 1 * 10^6 samples is reached with the "
            "triple decomposition already after 110 examples",
        ],
        "numbers": {
            "dof": DOF,
            "splits": [4, 4, 4],
            "delta_deg": 45.0,
            "n_decomposed": 110,
            "n_single": 1_000_000,
            "kbm_single_parameters": 3**DOF,
        },
    },
}
SETTINGS = {
    "full": {
        "kbm_per_part": [20, 40, 60, 78, 81, 90],
        "psom_grid_dec": [2, 3, 4, 5],
        "psom_grid_single": [2],
        "n_test": 2000,
    },
    "quick": {"kbm_per_part": [40, 81], "psom_grid_dec": [2, 3], "psom_grid_single": [], "n_test": 300},
}
CURVES = ("KBM decomposition", "PSOM decomposition", "PSOM single")
TEST_SETS = ("inside", "outside")


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_13``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    robot, delta = thesis_arm(DOF, dtype=DTYPE), math.radians(num["delta_deg"])
    gen = generator(seed, "test")
    tests = {
        "inside": sample_intra(cfg["n_test"], DOF, delta, generator=gen, dtype=DTYPE),
        "outside": sample_extra(cfg["n_test"], DOF, delta, generator=gen, dtype=DTYPE),
    }
    tests = {t: (th, robot.position(th)) for t, th in tests.items()}
    progress = Progress(name, sum(len(cfg[k]) for k in ("kbm_per_part", "psom_grid_dec", "psom_grid_single")))
    curves = {c: [] for c in CURVES}

    def record(curve, n, errs, **extra):
        curves[curve].append({"n_samples": int(n), **extra, **errs})
        progress.step(f"{curve}, {n} samples: mean error inside {errs['inside']['mean']:.3g} mm")

    for n in cfg["kbm_per_part"]:
        model = ComposedKBM(DOF, num["splits"], dtype=DTYPE)
        with warnings.catch_warnings():  # minimum-norm parts below 3^4 = 81 per part, on purpose
            warnings.simplefilter("ignore", UnderdeterminedWarning)
            model.fit_independent(robot, n, delta=delta, generator=generator(seed, "kbm-dec", n))
        record("KBM decomposition", model.fit_info_.n_samples, _errors(model.position, tests), n_per_part=n)
    for k in cfg["psom_grid_dec"]:
        model = ComposedKBM(DOF, num["splits"], submodel=lambda d, k=k: _psom(k), dtype=DTYPE)
        model.fit_independent(robot, grid=k, delta=delta)
        record("PSOM decomposition", model.fit_info_.n_samples, _errors(model.position, tests), knots_per_joint=k)
    for k in cfg["psom_grid_single"]:
        theta = _grid(k, DOF, delta)
        model = _psom(k).fit(theta, robot.position(theta))
        record("PSOM single", theta.shape[0], _errors(model.predict, tests), knots_per_joint=k)
    setup = {
        "robot": "thesis_arm(12): a_i = 200 mm, d_i = 0, alpha_i = 90 deg (eq. 6.1 with 12 joints), noise-free",
        "region": f"Theta_intra({num['delta_deg']:g} deg) for training and 'inside', Theta_extra (eq. 6.5) 'outside'",
        "decomposition": "ComposedKBM(12, (4, 4, 4)).fit_independent (3 n + 1 poses, the reference pose shared)",
        "psom": "make_baseline('psom+', n_knots=k, lam=0): plain PSOM on the regular k-grid (3 k^4 + 1 poses)",
        "single_kbm": f"not fitted: KBM(12, 3) has 3^12 = {3**DOF} control points per output; its normal matrix "
        f"would hold {3**DOF}^2 float64 = {(3**DOF) ** 2 * 8 / 1e12:.1f} TB",
        "single_psom": "PSOM on the 2^12 = 4096-node grid, the smallest single lattice",
        "n_test_per_set": cfg["n_test"],
        **{k: cfg[k] for k in ("kbm_per_part", "psom_grid_dec", "psom_grid_single")},
    }
    return {"setup": setup, "results": {"curves": curves}}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False without matplotlib."""
    plt = pyplot()
    if plt is None:
        return False
    curves, num = record["results"]["curves"], record["thesis"]["numbers"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    styles = dict(zip(CURVES, (("C0", "-", "o"), ("C1", "-", "o"), ("C1", "none", "s"))))
    for ax, t in zip(axes, TEST_SETS):
        for c in CURVES:
            pts = curves[c]
            color, ls, mk = styles[c]
            ax.errorbar(
                [p["n_samples"] for p in pts],
                [max(p[t]["mean"], 1e-9) for p in pts],
                yerr=[min(p[t]["std"], 0.9 * max(p[t]["mean"], 1e-9)) for p in pts],
                color=color,
                ls=ls,
                marker=mk,
                ms=4,
                capsize=2,
                label=f"{c} (mean +- std)",
            )
        ax.axvline(num["n_decomposed"], color="k", ls=":", lw=0.8, label=f"thesis: {num['n_decomposed']} samples")
        finish_axes(
            ax,
            xlabel="training samples (poses)",
            ylabel="mean position error [mm]",
            logx=True,
            title=f"12-dof arm, test {t} Theta(45 deg)",
        )
    fig.suptitle(
        "Fig. 6.13 (ours): triple decomposition (4, 4, 4); a single KBM(12, 3) needs 3^12 = 531441 "
        "samples (not fitted)",
        fontsize=10,
    )
    save_figure(fig, path)
    return True


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    curves, num = record["results"]["curves"], record["thesis"]["numbers"]
    dec = curves["KBM decomposition"]
    exact = min((c["n_samples"] for c in dec if c["inside"]["max"] < 1e-2 and c["outside"]["max"] < 1e-2), default=None)
    rows = [
        row(
            "triple KBM decomposition learns the 12-dof kinematics",
            f"{num['n_decomposed']} samples (PSOM) vs {num['n_single']:.0e} for a single network",
            f"max error inside and outside < 0.01 mm from {exact} poses (3 * 3^4 + 1 = 244); a single KBM needs "
            f"3^12 = {num['kbm_single_parameters']} (not fitted)"
            if exact
            else "never below 0.01 mm in the sweep",
            exact is not None and exact <= 3 * 81 + 1,
            "KBM parts are exact from 3^4 = 81 configurations each; ln(3^12) / ln(3^4) = "
            f"{math.log(3**DOF) / math.log(81):.2f} (= 3, the number of parts)",
        )
    ]
    single = curves["PSOM single"]
    if single:
        s = single[-1]
        reach = min(
            (c["n_samples"] for c in curves["PSOM decomposition"] if c["inside"]["mean"] <= s["inside"]["mean"]),
            default=None,
        )
        rows.append(
            row(
                "decomposition reaches a single PSOM's precision from far fewer samples",
                f"{num['n_decomposed']} vs {num['n_single']:.0e}",
                f"single PSOM, {s['n_samples']} samples: {s['inside']['mean']:.3g} mm; PSOM decomposition "
                f"reaches it with {reach if reach else '> sweep'} samples",
                None if reach is None else reach < s["n_samples"] / 10,
                "mean error inside; decided as: at least 10x fewer samples",
            )
        )
    return rows
