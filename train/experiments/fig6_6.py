"""Thesis Fig. 6.6: the symmetry-constrained nonlinear fit (ch. 4.4, 6.1.3) against the joint noise.

- ``fig6_6a``: Theta_intra(90 deg), initialised with LLMS, weight nu = 1.0;
- ``fig6_6b``: Theta_intra(45 deg), initialised with LLMS, nu = 0.5;
- ``fig6_6c``: Theta_intra(45 deg), linear initialisation (Alg. 8), nu = 0.1.

``KBM.fit(method="symmetry", symmetry_weight=nu, init=..., max_iter=150)`` (150 iterations as in the
thesis), with plain LLMS on the same data for comparison. One symmetry fit takes about 25 s
on one core when it runs all 150 iterations, so the full setting has one repetition per (sigma, m)
on the grid of Fig. 6.4.
"""

from __future__ import annotations

from . import fig6_4
from ._common import Progress, pyplot, row, save_figure
from ._learners import llms, symmetry
from ._plots import noise_sweep_panels
from ._sweeps import noise_sweep

_COMMON_QUOTE = (
    "The optimization is an iterative method. The maximal number of iterations is an additional hyper "
    "parameter and is set to a relative small limit of 150 iterations to speed up the evaluation."
)
THESIS = {
    "fig6_6a": {
        "figure": "Fig. 6.6a",
        "caption": "Optimization of a model learned with the standard LLMS when training data is well distributed "
        "Theta^6(90 deg) and the weighting factor is nu = 1.0.",
        "quotes": [
            _COMMON_QUOTE,
            "As the initialization already has a good quality, the optimization is able to greatly improve the "
            "prediction. It is now even possible that the extrapolation error falls below the position noise.",
            "nu has was set to a value of 1.0 (that is, that both optimizations are equally weighted) and has no "
            "critical influence on the result.",
        ],
        "numbers": {"delta_deg": 90.0, "init": "lstsq", "weight": 1.0, "max_iter": 150},
    },
    "fig6_6b": {
        "figure": "Fig. 6.6b",
        "caption": "Same as above when the data lies closer together (Theta^6(45 deg)). The weighting factor has to be "
        "reduced to nu = 0.5 to achieve the better results.",
        "quotes": [
            _COMMON_QUOTE,
            "This time, however, the model is degenerated because of the higher influence of the sensor noise and the "
            "algorithm does not converge to a valid solution within the maximal number of iterations as shown in "
            "Figure 6.6b.",
        ],
        "numbers": {"delta_deg": 45.0, "init": "lstsq", "weight": 0.5, "max_iter": 150},
    },
    "fig6_6c": {
        "figure": "Fig. 6.6c",
        "caption": "Starting with a linear initialization leads to much better results for Theta^6(45 deg). The "
        "weighting factor is nu = 0.1.",
        "quotes": [
            _COMMON_QUOTE,
            "This experiment gives the best results in this setup. For zero noise, the prediction error is not zero as "
            "in the previous experiments with the KBM as the linear initialization differs greatly from the perfect "
            "model created with zero noise and learning has to converge to the LLMS solution.",
            "the learning proved to be very tolerant to sensor noise and the prediction error grows so slowly that it "
            "quickly falls significantly below the position noise (even for the extrapolation).",
        ],
        "numbers": {"delta_deg": 45.0, "init": "linear", "weight": 0.1, "max_iter": 150},
    },
}

SETTINGS = {
    "full": {**fig6_4.SETTINGS["full"], "reps": 1, "max_iter": 150},
    # a few iterations only: the quick run checks the plumbing and the direction of the effects
    "quick": {"sigmas": [0.0, 3.0], "ms": [1458], "reps": 1, "n_test": 300, "max_iter": 8},
}
SYM = "symmetry"


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_6a`` / ``fig6_6b`` / ``fig6_6c``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    num = THESIS[name]["numbers"]
    learners = {SYM: symmetry(weight=num["weight"], init=num["init"], max_iter=cfg["max_iter"]), "LLMS": llms}
    progress = Progress(name, len(cfg["sigmas"]) * len(cfg["ms"]))
    results = noise_sweep(
        learners,
        cfg["sigmas"],
        cfg["ms"],
        delta_deg=num["delta_deg"],
        reps=cfg["reps"],
        n_test=cfg["n_test"],
        seed=seed,
        progress=progress,
    )
    setup = fig6_4.sweep_setup(
        cfg,
        num["delta_deg"],
        f"KBM.fit(method='symmetry', symmetry_weight={num['weight']}, "
        f"init={num['init']!r}, max_iter={cfg['max_iter']}); LLMS on the same data for comparison",
    )
    setup["repetitions_choice"] = (
        "one training set per (sigma, m): a symmetry fit of 150 iterations takes ~25 s on one core"
    )
    return {"setup": setup, "results": results}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    num = record["thesis"]["numbers"]
    fig = noise_sweep_panels(
        plt,
        record["results"],
        {
            SYM: f"symmetry fit (init {num['init']}, nu = {num['weight']:g}, {record['setup']['learner'].split('max_iter=')[1].split(')')[0]} iterations)",
            "LLMS": "LLMS on the same data (for comparison)",
        },
        title=f"{record['figure']} (ours): Theta_intra / Theta_extra({num['delta_deg']:g} deg); solid: interp., dashed: extrap.",
    )
    save_figure(fig, path)
    return True


def _pairs(res: dict, test: str):
    """(symmetry, LLMS) mean errors for every (sigma > 0, m)."""
    return [
        (res["learners"][SYM][str(m)][test]["mean"][i], res["learners"]["LLMS"][str(m)][test]["mean"][i])
        for i, s in enumerate(res["sigma_deg"])
        if s > 0
        for m in res["m"]
    ]


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others``: other records by name, for cross-figure claims)."""
    res, name = record["results"], record["name"]
    rows = fig6_4.noise_rows(res)
    infos = [i for m in res["m"] for per_sigma in res["learners"][SYM][str(m)]["fit_info"] for i in per_sigma]
    converged = sum(bool(i.get("converged")) for i in infos)
    iters = [i.get("iterations", -1) for i in infos]
    it_text = f"{converged} of {len(infos)} fits converged; iterations {min(iters)} .. {max(iters)}"
    for test in ("interpolation", "extrapolation"):
        pairs = _pairs(res, test)
        better = sum(a < b for a, b in pairs)
        ratio = [a / b for a, b in pairs]
        ours = (
            f"better at {better} of {len(pairs)} (sigma > 0, m); symmetry / LLMS = {min(ratio):.2f} .. {max(ratio):.2f}"
        )
        if name != "fig6_6b":
            rows.append(row(f"symmetry fit improves on LLMS ({test})", "greatly improves", ours, better == len(pairs)))
        else:
            rows.append(
                row(
                    f"LLMS start degenerates: no valid solution ({test})",
                    "degenerate",
                    ours,
                    better <= len(pairs) / 2,
                    "decided as: not better than LLMS at most (sigma, m)",
                )
            )
    below = [
        (res["learners"][SYM][str(m)]["extrapolation"]["mean"][i], res["noise"]["mean"][i], m, s)
        for i, s in enumerate(res["sigma_deg"])
        if s > 0
        for m in res["m"]
    ]
    n_below = sum(e < nu for e, nu, _, _ in below)
    if name == "fig6_6a":
        rows.append(
            row(
                "extrapolation error can fall below the position noise",
                "possible",
                f"below at {n_below} of {len(below)} (sigma > 0, m)",
                n_below > 0,
            )
        )
    elif name == "fig6_6b":
        rows.append(
            row("does not converge within the iteration limit", "not converged", it_text, converged < len(infos))
        )
    else:
        zero = fig6_4.zero_noise_error(res, SYM)
        if zero is not None:
            i0 = res["sigma_deg"].index(0.0)
            interp0 = max(res["learners"][SYM][str(m)]["interpolation"]["mean"][i0] for m in res["m"])
            rows.append(
                row(
                    "zero noise: error not zero (linear start, 150 iterations)",
                    "not zero",
                    f"interp. mean at sigma = 0: up to {interp0:.3g} mm (LLMS: exact)",
                    interp0 > 1e-3,
                )
            )
        inter = [
            (res["learners"][SYM][str(m)]["interpolation"]["mean"][i], res["noise"]["mean"][i])
            for i, s in enumerate(res["sigma_deg"])
            if s > 0
            for m in res["m"]
        ]
        rows.append(
            row(
                "interpolation well below the position noise",
                "significantly below",
                f"below at {sum(e < nu for e, nu in inter)} of {len(inter)}; error / noise = "
                f"{min(e / nu for e, nu in inter):.2f} .. {max(e / nu for e, nu in inter):.2f}",
                all(e < 0.8 * nu for e, nu in inter),
                "decided as: below 80 % of the noise error everywhere",
            )
        )
        rows.append(
            row(
                "... even the extrapolation",
                "below the noise",
                f"below at {n_below} of {len(below)} (sigma > 0, m)",
                n_below == len(below),
            )
        )
        b = (others or {}).get("fig6_6b")
        if b is not None and b["results"]["m"] == res["m"] and b["results"]["sigma_deg"] == res["sigma_deg"]:
            mine = [e for e, _ in _pairs(res, "interpolation")]
            theirs = [e for e, _ in _pairs(b["results"], "interpolation")]
            better = sum(x < y for x, y in zip(mine, theirs))
            rows.append(
                row(
                    "linear init gives better results than LLMS init (Fig. 6.6b)",
                    "much better",
                    f"interp. better at {better} of {len(mine)} (sigma > 0, m)",
                    better == len(mine),
                )
            )
    if name != "fig6_6b":
        rows.append(row("iterations used", f"at most {record['thesis']['numbers']['max_iter']}", it_text, None))
    return rows
