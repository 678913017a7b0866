"""Thesis Fig. 6.4: LLMS error against the joint noise for several sample counts (ch. 6.1.2).

- ``fig6_4a``: Theta_intra(90 deg) / Theta_extra(90 deg).
- ``fig6_4b``: Theta_intra(45 deg) / Theta_extra(45 deg).

sigma in {0, 0.5, ..., 5.5} deg, m = 729 * {1.5, 2, 3, 5}; interpolation (solid) and extrapolation
(dashed) mean errors and the noise-induced position error, which is linear in sigma.
"""

from __future__ import annotations

from ._common import Progress, pyplot, row, save_figure
from ._learners import llms
from ._plots import noise_sweep_panels
from ._sweeps import noise_sweep

THESIS = {
    "fig6_4a": {
        "figure": "Fig. 6.4a",
        "caption": "The mean prediction errors for inter- and extrapolation are sufficiently low for well distributed "
        "samples (Theta^6(90 deg)).",
        "quotes": [
            "The first observation is that the position error due to the sensor noise in the joint angles is linear in "
            "the noise added to the joint angles.",
            "Second, the interpolation error again falls below the position error once a sufficient number 3 * 3^6 of "
            "training samples has been learned. It is important to note that this number remains constant for all "
            "tested degrees of angular noise.",
        ],
        "numbers": {"delta_deg": 90.0, "sigmas_deg": [0.5 * i for i in range(12)], "below_noise_from_m": 2187},
    },
    "fig6_4b": {
        "figure": "Fig. 6.4b",
        "caption": "If the configuration space is further restricted (Theta^6(45 deg)) the quality of the extrapolation "
        "greatly declines.",
        "quotes": [
            "The plot shows that the noise gains more influence such that less information can be extracted by "
            "learning. As a consequence, the quality of the extrapolation greatly degrades. The quality of the "
            "interpolation, however, remains mainly unaffected.",
        ],
        "numbers": {"delta_deg": 45.0, "sigmas_deg": [0.5 * i for i in range(12)], "below_noise_from_m": 2187},
    },
}

SAMPLE_FACTORS = (1.5, 2, 3, 5)  # m = factor * 3^6 (the thesis does not list its m; our choice)
SETTINGS = {
    "full": {
        "sigmas": [0.5 * i for i in range(12)],
        "ms": [round(f * 729) for f in SAMPLE_FACTORS],
        "reps": 3,
        "n_test": 2000,
    },
    "quick": {"sigmas": [0.0, 2.0, 4.0], "ms": [1094, 2187], "reps": 1, "n_test": 300},
}


def sweep_setup(cfg: dict, delta_deg: float, learner: str) -> dict:
    """The JSON ``setup`` of a noise sweep (shared with Fig. 6.6 and 6.7b)."""
    return {
        "robot": "thesis_arm(6): a_i = 200 mm, d_i = 0, alpha_i = 90 deg (eq. 6.1)",
        "learner": learner,
        "delta_deg": delta_deg,
        "sigmas_deg": cfg["sigmas"],
        "ms": cfg["ms"],
        "ms_choice": "m = 729 * {1.5, 2, 3, 5} (rounded); the thesis does not list its sample counts",
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
        "statistics": "per (sigma, m): pooled over the repetitions' test errors; noise-induced error pooled over "
        "all training sets of that sigma",
    }


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_4a`` or ``fig6_4b``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    delta = THESIS[name]["numbers"]["delta_deg"]
    progress = Progress(name, len(cfg["sigmas"]) * len(cfg["ms"]))
    results = noise_sweep(
        {"LLMS": llms},
        cfg["sigmas"],
        cfg["ms"],
        delta_deg=delta,
        reps=cfg["reps"],
        n_test=cfg["n_test"],
        seed=seed,
        progress=progress,
    )
    return {"setup": sweep_setup(cfg, delta, "LLMS, KBM.fit(method='lstsq')"), "results": results}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    delta = record["setup"]["delta_deg"]
    fig = noise_sweep_panels(
        plt,
        record["results"],
        {"LLMS": "LLMS (solid: interpolation, dashed: extrapolation)"},
        title=f"{record['figure']} (ours): Theta_intra / Theta_extra({delta:g} deg)",
    )
    save_figure(fig, path)
    return True


# ---------------------------------------------------------------- comparison (also used by Fig. 6.6, 6.7b)
def linearity(sigmas, values) -> tuple[float, float]:
    """Least-squares slope through the origin (mm/deg) and the largest relative deviation from it."""
    pairs = [(s, v) for s, v in zip(sigmas, values) if s > 0]
    slope = sum(s * v for s, v in pairs) / sum(s * s for s, _ in pairs)
    return slope, max(abs(v - slope * s) / (slope * s) for s, v in pairs)


def first_m_below_noise(result: dict, learner: str, test: str = "interpolation") -> dict:
    """Per sigma > 0: the smallest m of the grid from which the mean error stays below the noise error."""
    out = {}
    for i, s in enumerate(result["sigma_deg"]):
        if s == 0:
            continue
        nu = result["noise"]["mean"][i]
        below = [result["learners"][learner][str(m)][test]["mean"][i] < nu for m in result["m"]]
        out[s] = next((m for j, m in enumerate(result["m"]) if all(below[j:])), None)
    return out


def zero_noise_error(result: dict, learner: str) -> float | None:
    """The largest mean error at sigma = 0 (mm), over m and both test sets; None without sigma = 0."""
    if 0.0 not in result["sigma_deg"]:
        return None
    i = result["sigma_deg"].index(0.0)
    return max(
        result["learners"][learner][str(m)][t]["mean"][i]
        for m in result["m"]
        for t in ("interpolation", "extrapolation")
    )


def ratio_to_noise(result: dict, learner: str, m: int, test: str) -> list[float]:
    """Mean error / noise-induced error per sigma > 0 at sample count m."""
    c = result["learners"][learner][str(m)][test]["mean"]
    return [c[i] / result["noise"]["mean"][i] for i, s in enumerate(result["sigma_deg"]) if s > 0]


def noise_rows(result: dict) -> list[dict]:
    """The noise-induced error is linear in sigma (with a slope we report)."""
    slope, dev = linearity(result["sigma_deg"], result["noise"]["mean"])
    return [
        row(
            "noise-induced position error is linear in sigma",
            "linear",
            f"slope {slope:.2f} mm/deg, max deviation from the line {100 * dev:.1f} %",
            dev < 0.05,
            "decided as: within 5 % of a line through the origin",
        )
    ]


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others``: the other records by name, for cross-figure claims)."""
    res = record["results"]
    rows = noise_rows(res)
    firsts = first_m_below_noise(res, "LLMS")
    target = record["thesis"]["numbers"]["below_noise_from_m"]
    text = ", ".join(f"{s:g} deg: {m}" for s, m in firsts.items())
    rows.append(
        row(
            "interp. mean falls below the noise error from m = 3 * 3^6, for every sigma",
            f"m = {target}",
            f"first m of {res['m']} (per sigma): {text}",
            all(m is not None and m <= target for m in firsts.values()) and target in res["m"],
        )
    )
    rows.append(
        row(
            "... and that m does not depend on sigma",
            "constant",
            f"{len(set(firsts.values()))} distinct value(s)",
            len(set(firsts.values())) == 1,
        )
    )
    zero = zero_noise_error(res, "LLMS")
    if zero is not None:
        rows.append(
            row(
                "zero noise: LLMS is exact",
                "zero error (ch. 6.1.3 on Fig. 6.6c)",
                f"max mean error {zero:.2g} mm",
                zero < 1e-3,
            )
        )
    m_ref = 2187 if 2187 in res["m"] else res["m"][-1]
    extra = ratio_to_noise(res, "LLMS", m_ref, "extrapolation")
    inter = ratio_to_noise(res, "LLMS", m_ref, "interpolation")
    if record["name"] == "fig6_4a":
        rows.append(
            row(
                "inter- and extrapolation errors sufficiently low (delta = 90 deg)",
                "(no number given)",
                f"m = {m_ref}: interp. / noise = {min(inter):.2f}..{max(inter):.2f}, extrap. / noise = "
                f"{min(extra):.2f}..{max(extra):.2f}",
                None,
                "vague claim; the ratios are for judgement",
            )
        )
    else:
        rows.append(
            row(
                "extrapolation greatly degrades (delta = 45 deg)",
                "extrap. >> noise error",
                f"m = {m_ref}: extrap. / noise = {min(extra):.2f}..{max(extra):.2f}",
                min(extra) > 2,
                "decided as: extrapolation error above twice the noise error",
            )
        )
        a = (others or {}).get("fig6_4a")
        if a is not None and m_ref in a["results"]["m"]:
            inter_a = ratio_to_noise(a["results"], "LLMS", m_ref, "interpolation")
            extra_a = ratio_to_noise(a["results"], "LLMS", m_ref, "extrapolation")
            mean = lambda v: sum(v) / len(v)  # noqa: E731
            rows.append(
                row(
                    "vs delta = 90 deg: interpolation mainly unaffected, extrapolation much worse",
                    "interp. ~same, extrap. >>",
                    f"m = {m_ref}, mean over sigma of error / noise: interp. {mean(inter_a):.2f} (90) -> "
                    f"{mean(inter):.2f} (45), extrap. {mean(extra_a):.2f} -> {mean(extra):.2f}",
                    abs(mean(inter) / mean(inter_a) - 1) < 0.5 and mean(extra) > 2 * mean(extra_a),
                    "decided as: interp. ratio within 50 %, extrap. ratio more than doubles",
                )
            )
    return rows
