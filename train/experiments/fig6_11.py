"""Thesis Table 6.1 / Fig. 6.11-6.12: samples needed for given precisions with and without the
kinematics decomposition on the 8-dof arm (thesis ch. 6.3.1).

The arm is ``thesis_arm(8)`` (eq. 6.1 with eight joints, ``a_i = 200 mm``, ``alpha_i = 90 deg``),
noise-free, all angles in ``Theta_intra(45 deg)``. Learners:

- **KBM, decomposition**: ``ComposedKBM(8, (4, 4))`` by independent learning (Alg. 14/15) from the
  exploration sets (``n_per_part`` random configurations per part, the other joints at the reference
  0); ``2 n_per_part + 1`` poses (the reference pose is shared).
- **KBM, single**: ``KBM(8, 3)`` fitted (minimum norm below ``3^8 = 6561``) on ``n`` uniform samples.
- **PSOM, decomposition / single** (what the thesis used): ``make_baseline("psom+", n_knots=k, lam=0)``
  (a plain PSOM: Lagrange interpolation through a ``k``-knot lattice per joint) on the regular
  ``k``-grid over the box, ``2 k^4 + 1`` poses for the decomposition, ``k^8`` for a single network.

Errors are Euclidean end-effector position errors on noise-free test sets inside
(``Theta_intra(45 deg)``) and outside (``Theta_extra(45 deg)``, eq. 6.5) the training region. For each
precision the fewest samples of the sweep whose mean (or max) error is at or below it are reported,
and the thesis's ratio ``ln(n_s) / ln(n_d / 2)`` (and ``ln(n_s) / ln(n_d)``).
- **GMR, decomposition / single** (thesis Fig. 6.14 used GMR on a smaller arm; here the same 8-dof
  arm): ``make_baseline("gmr")`` (component count chosen on a validation split per size), random
  exploration / uniform samples as for the KBM.
"""

from __future__ import annotations

import math
import warnings

import torch

from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.metrics import position_error_mm
from kbm_torch.models import KBM
from kbm_torch.robots import thesis_arm
from kbm_torch.solvers import UnderdeterminedWarning

from ._common import DTYPE, Progress, finish_axes, generator, pyplot, quiet_fit, row, save_figure, summary

# Thesis Table 6.1 (PSOM; precision mm, n_s single, n_d decomposition, ln(n_s)/ln(n_d/2)) -- the one place.
THESIS_TABLE = [
    (1100, 1, 2, None),
    (760, 16, 10, 1.72),
    (520, 576, 32, 2.29),
    (390, 864, 40, 2.26),
    (270, 1296, 52, 2.2),
    (140, 2916, 105, 2.01),
    (40, 8748, 162, 2.07),
    (30, 11664, 225, 1.98),
    (20, 20736, 300, 1.98),
    (10, 36864, 400, 1.98),
    (4.2, 65536, 512, 2.00),
    (1.3, 200000, 945, 1.98),
    (0.3, 390625, 1250, 2.00),
]
THESIS = {
    "fig6_11": {
        "figure": "Table 6.1 / Fig. 6.11-6.12",
        "caption": "Experiments for learning the decomposition with PSOM and batch learning. Table 6.1: the ratio of "
        "the logarithms of the respective numbers of samples.",
        "quotes": [
            "a simulated robot with eight independent degrees of freedom is used. The partial kinematics are learned "
            "by PSOM models.",
            "Given that a single network requires ns = q^din samples to reach a given precision, a decomposition into "
            "m partial kinematics should require nd = m q^(din/m) samples ... the ratio between their logarithms has "
            "to be log ns / log nd ~ 2.",
            "It is obvious that the partial kinematics can be represented and learned with zero prediction error by "
            "KBM models as noise is neglected in these experiments.",
        ],
        "numbers": {
            "dof": 8,
            "delta_deg": 45.0,
            "splits": [4, 4],
            "log_ratio": 2.0,
            "table_6_1": [
                {"precision_mm": p, "n_single": s, "n_decomposed": d, "ratio": r} for p, s, d, r in THESIS_TABLE
            ],
        },
    },
}

SETTINGS = {
    "full": {
        "kbm_per_part": [20, 40, 60, 70, 78, 81, 90, 120],
        "kbm_single": [500, 1000, 2000, 4000, 6000, 6561, 13122],
        "psom_grid_dec": [2, 3, 4, 5],
        "psom_grid_single": [2, 3],
        "gmr_per_part": [200, 500, 1000, 2000],
        "gmr_single": [500, 1000, 4000],
        "n_test": 2000,
    },
    "quick": {
        "kbm_per_part": [40, 81, 90],
        "kbm_single": [1000, 6561],
        "psom_grid_dec": [2, 3, 4],
        "psom_grid_single": [2],
        "gmr_per_part": [200],
        "gmr_single": [],
        "n_test": 300,
    },
}
PRECISIONS_MM = (500.0, 100.0, 50.0, 10.0, 1.0, 0.1)
TEST_SETS = ("inside", "outside")
CURVES = ("KBM decomposition", "KBM single", "PSOM decomposition", "PSOM single", "GMR decomposition", "GMR single")
LEARNERS = ("KBM", "PSOM", "GMR")
SWEEPS = ("kbm_per_part", "kbm_single", "psom_grid_dec", "psom_grid_single", "gmr_per_part", "gmr_single")


def _arm():
    return thesis_arm(8, dtype=DTYPE)


def _psom(k: int):
    from kbm_torch.baselines import make_baseline

    return make_baseline("psom+", n_knots=k, lam=0.0)


def _gmr():
    from kbm_torch.baselines import make_baseline

    return make_baseline("gmr")


def _grid(k: int, dof: int, delta: float) -> torch.Tensor:
    """``(k**dof, dof)`` lattice over ``[-delta, delta]^dof``."""
    axis = torch.linspace(-delta, delta, k, dtype=DTYPE)
    return torch.cartesian_prod(*[axis] * dof)


def _errors(predict, tests: dict) -> dict:
    return {t: summary(position_error_mm(predict(theta), x)) for t, (theta, x) in tests.items()}


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_11``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    robot, delta = _arm(), math.radians(num["delta_deg"])
    gen = generator(seed, "test")
    tests = {
        "inside": sample_intra(cfg["n_test"], 8, delta, generator=gen, dtype=DTYPE),
        "outside": sample_extra(cfg["n_test"], 8, delta, generator=gen, dtype=DTYPE),
    }
    tests = {t: (th, robot.position(th)) for t, th in tests.items()}
    total = sum(len(cfg[k]) for k in SWEEPS)
    progress = Progress(name, total)
    curves = {c: [] for c in CURVES}

    def record(curve, n, errs, **extra):
        curves[curve].append({"n_samples": int(n), **extra, **errs})
        progress.step(f"{curve}, {n} samples: mean error inside {errs['inside']['mean']:.3g} mm")

    for n in cfg["kbm_per_part"]:
        model = ComposedKBM(8, num["splits"], dtype=DTYPE)
        with warnings.catch_warnings():  # minimum-norm parts below 3^4 = 81 per part, on purpose
            warnings.simplefilter("ignore", UnderdeterminedWarning)
            model.fit_independent(robot, n, delta=delta, generator=generator(seed, "kbm-dec", n))
        record("KBM decomposition", model.fit_info_.n_samples, _errors(model.position, tests), n_per_part=n)
    for n in cfg["kbm_single"]:
        theta = sample_intra(n, 8, delta, generator=generator(seed, "kbm-single", n), dtype=DTYPE)
        model = KBM(8, 3, dtype=DTYPE)
        info = quiet_fit(model, theta, robot.position(theta))
        record("KBM single", n, _errors(model.predict, tests), fit_warnings=info["warnings"])
    for k in cfg["psom_grid_dec"]:
        model = ComposedKBM(8, num["splits"], submodel=lambda d, k=k: _psom(k), dtype=DTYPE)
        model.fit_independent(robot, grid=k, delta=delta)
        record("PSOM decomposition", model.fit_info_.n_samples, _errors(model.position, tests), knots_per_joint=k)
    for k in cfg["psom_grid_single"]:
        theta = _grid(k, 8, delta)
        model = _psom(k).fit(theta, robot.position(theta))
        record("PSOM single", theta.shape[0], _errors(model.predict, tests), knots_per_joint=k)
    for n in cfg["gmr_per_part"]:
        model = ComposedKBM(8, num["splits"], submodel=lambda d: _gmr(), dtype=DTYPE)
        model.fit_independent(robot, n, delta=delta, generator=generator(seed, "gmr-dec", n))
        record("GMR decomposition", model.fit_info_.n_samples, _errors(model.position, tests), n_per_part=n)
    for n in cfg["gmr_single"]:
        theta = sample_intra(n, 8, delta, generator=generator(seed, "gmr-single", n), dtype=DTYPE)
        model = _gmr().fit(theta, robot.position(theta))
        record("GMR single", n, _errors(model.predict, tests), n_components=model.params_.get("n_components"))
    needed = {stat: _needed(curves, stat) for stat in ("mean", "max")}
    setup = {
        "robot": "thesis_arm(8): a_i = 200 mm, d_i = 0, alpha_i = 90 deg (eq. 6.1 with 8 joints), noise-free",
        "region": f"Theta_intra({num['delta_deg']:g} deg) for training and the 'inside' test set, "
        f"Theta_extra({num['delta_deg']:g} deg) (eq. 6.5) for 'outside'",
        "decomposition": "ComposedKBM(8, (4, 4)).fit_independent: part 1 explores joints 1-4 with joints 5-8 at the "
        "reference 0, part 2 joints 5-8 with joints 1-4 at 0; the reference pose is shared (2 n + 1 poses)",
        "kbm_single": "KBM(8, 3).fit on n uniform samples (minimum-norm least squares below 3^8 = 6561)",
        "psom": "make_baseline('psom+', n_knots=k, lam=0): plain PSOM, Lagrange interpolation through the regular "
        "k-grid over the box (the thesis's regular sampling); single PSOM on the k^8 grid",
        "gmr": "make_baseline('gmr') (components chosen by validation per size), random exploration / uniform "
        "samples; the thesis's Fig. 6.14 used a smaller arm (100 mm links, Theta(22.5 deg))",
        "precisions_mm": list(PRECISIONS_MM),
        "n_test_per_set": cfg["n_test"],
        **{k: cfg[k] for k in SWEEPS},
    }
    return {"setup": setup, "results": {"curves": curves, "needed": needed}}


def _needed(curves: dict, stat: str) -> dict:
    """Per test set, learner and precision: the fewest samples of the sweep reaching it, and the ratios."""
    out = {}
    for t in TEST_SETS:
        per = {}
        for learner in LEARNERS:
            rows = []
            for p in PRECISIONS_MM:
                n = {
                    kind: min((c["n_samples"] for c in curves[f"{learner} {kind}"] if c[t][stat] <= p), default=None)
                    for kind in ("decomposition", "single")
                }
                ns, nd = n["single"], n["decomposition"]
                ratio = math.log(ns) / math.log(nd / 2) if ns and nd and nd > 2 else None
                ratio_plain = math.log(ns) / math.log(nd) if ns and nd and nd > 1 else None
                rows.append(
                    {
                        "precision_mm": p,
                        "n_single": ns,
                        "n_decomposed": nd,
                        "ratio_ln_ns_over_ln_half_nd": ratio,
                        "ratio_ln_ns_over_ln_nd": ratio_plain,
                    }
                )
            per[learner] = rows
        out[t] = per
    return out


def plot(record: dict, path: str) -> bool:
    """Write the figure (error vs samples, Fig. 6.11/6.12 in one); returns False without matplotlib."""
    plt = pyplot()
    if plt is None:
        return False
    curves = record["results"]["curves"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), sharey=True)
    styles = dict(
        zip(
            CURVES,
            (
                ("C0", "-", "o"),
                ("C0", "--", "s"),
                ("C1", "-", "o"),
                ("C1", "--", "s"),
                ("C2", "-", "o"),
                ("C2", "--", "s"),
            ),
        )
    )
    for ax, t in zip(axes, TEST_SETS):
        for c in CURVES:
            pts = curves.get(c, [])
            if not pts:
                continue
            color, ls, mk = styles[c]
            ax.plot(
                [p["n_samples"] for p in pts],
                [max(p[t]["mean"], 1e-9) for p in pts],
                color=color,
                ls=ls,
                marker=mk,
                ms=4,
                label=f"{c} (mean)",
            )
        table = record["thesis"]["numbers"]["table_6_1"]
        if t == "inside":
            ax.plot(
                [r["n_decomposed"] for r in table],
                [r["precision_mm"] for r in table],
                "k:",
                marker="x",
                ms=4,
                lw=0.8,
                label="thesis PSOM decomposition",
            )
            ax.plot(
                [r["n_single"] for r in table],
                [r["precision_mm"] for r in table],
                "k-.",
                marker="+",
                ms=4,
                lw=0.8,
                label="thesis single PSOM",
            )
        finish_axes(
            ax,
            xlabel="training samples (poses)",
            ylabel="mean position error [mm]",
            logx=True,
            title=f"8-dof arm, test {t} Theta(45 deg)",
        )
    fig.suptitle("Table 6.1 / Fig. 6.11-6.12 (ours): decomposition (4, 4) vs single model", fontsize=11)
    save_figure(fig, path)
    return True


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    res, num = record["results"], record["thesis"]["numbers"]
    need = res["needed"]["mean"]["inside"]
    rows = []
    for learner in (n for n in LEARNERS if n in need):
        ratios = [r["ratio_ln_ns_over_ln_half_nd"] for r in need[learner] if r["ratio_ln_ns_over_ln_half_nd"]]
        text = "; ".join(
            f"<= {r['precision_mm']:g} mm: n_s = {r['n_single'] or '> sweep'}, n_d = {r['n_decomposed'] or '> sweep'}"
            for r in need[learner]
        )
        ok = None if not ratios else all(1.5 <= q <= 2.5 for q in ratios)
        rows.append(
            row(
                f"{learner}: ln(n_single) / ln(n_decomposed / 2) ~ 2",
                f"~{num['log_ratio']:g} (Table 6.1: 1.98-2.29)",
                text + ("; ratios " + ", ".join(f"{q:.2f}" for q in ratios) if ratios else ""),
                ok,
                "mean error inside; fewest samples of our sweep reaching each precision; n/a when a "
                "single model reaches none within the sweep; decided as: every ratio in [1.5, 2.5]",
            )
        )
    dec = res["curves"]["KBM decomposition"]
    exact = [c for c in dec if c["inside"]["max"] < 1e-2 and c["outside"]["max"] < 1e-2]
    first = min((c["n_samples"] for c in exact), default=None)
    rows.append(
        row(
            "KBM sub-models learn the partial kinematics with zero error (noise-free)",
            "zero error",
            f"max error inside and outside < 0.01 mm from {first} poses (2 * 3^4 + 1 = 163)"
            if first
            else "never below 0.01 mm in the sweep",
            first is not None and first <= 163,
            "exact from 3^4 = 81 configurations per part; outside the region too (it is the kinematics itself)",
        )
    )
    psom = {c["n_samples"]: c["inside"]["mean"] for c in res["curves"]["PSOM decomposition"]}
    thesis_d = {r["n_decomposed"]: r["precision_mm"] for r in num["table_6_1"]}
    common = sorted(set(thesis_d) & {n - 1 for n in psom})
    rows.append(
        row(
            "PSOM decomposition: precision per sample count",
            ", ".join(f"{n}: {thesis_d[n]:g} mm" for n in common) or "-",
            ", ".join(f"{n + 1}: {psom[n + 1]:.3g} mm" for n in common) or "-",
            bool(common) and all(thesis_d[n] / 3 <= psom[n + 1] <= 3 * thesis_d[n] for n in common),
            "our counts include the shared reference pose (+1); decided as: within a factor 3 of the thesis",
        )
    )
    return rows
