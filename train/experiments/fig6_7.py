"""Thesis Fig. 6.7: partial least squares (PLS-1, ch. 6.1.4) against LLMS, Theta_intra(45 deg).

- ``fig6_7a``: sigma = 3 deg, error against m through 3^6 = 729 for LLMS, PLS-1 with e_max = 0 (equal
  to LLMS once m >= 729) and PLS-1 with the thesis's fixed e_max = 38 mm.
- ``fig6_7b``: PLS-1 with e_max taken from the data (the observed per-coordinate noise-induced
  error), error against sigma for several m; LLMS on the same data for comparison.

Units of e_max: the thesis's 38 mm is the *mean absolute* per-coordinate error; our PLS-1 stops on
the *RMS* training residual per output (kbm_torch/solvers/pls.py). Fig. 6.7a therefore converts
38 mm with the RMS / mean-absolute ratio of the per-coordinate noise-induced error measured on
reference data (and also runs 38 mm taken as an RMS, unconverted); Fig. 6.7b uses the observed
per-coordinate RMS noise-induced error of each training set, the thesis's quantity in our metric.
"""

from __future__ import annotations

from . import fig6_4
from ._common import Progress, finish_axes, generator, noise_summary, pyplot, row, save_figure, training_set
from ._learners import llms, per_coordinate_rms_noise, pls
from ._plots import COLORS, noise_line, noise_sweep_panels, rep_band
from ._sweeps import noise_sweep, sample_sweep

THESIS = {
    "fig6_7a": {
        "figure": "Fig. 6.7a",
        "caption": "Comparison of learning kinematics with standard LLMS and PLS-1 with e_max = 0 and e_max = 38 mm. A "
        "constant artificial noise of sigma = 3 deg is added to the joint angles.",
        "quotes": [
            "then using the threshold e_max = 38mm. This value is the observed prediction error for the individual "
            "coordinates of the end-effector and causes the algorithm to terminate after fewer steps preventing "
            "overfitting.",
            "As expected, the curves of the standard LLMS and the PLS-1 with e_max = 0 unite at 729 training samples.",
            "However, this does not happen to the second PLS-1 with a non-zero threshold. The algorithm efficiently "
            "models the noise and the prediction error decreases the more training data is processed.",
        ],
        "numbers": {"sigma_deg": 3.0, "delta_deg": 45.0, "e_max_mm": 38.0, "unite_at_m": 729},
    },
    "fig6_7b": {
        "figure": "Fig. 6.7b",
        "caption": "Analysis of extrapolation and interpolation of models learned with PLS-1 and a dynamic e_max "
        "extracted from the data.",
        "quotes": [
            "the mean prediction error for each coordinate of the end-effector is computed for each degree of noise. "
            "This value is then set used as e_max in the respective computation.",
            "It can be seen that the difference between the prediction errors of models learned with different "
            "numbers of training samples is very little. This shows that the PLS requires significantly less samples "
            "compared to the standard LLMS and proves its robustness to sensor noise.",
        ],
        "numbers": {"delta_deg": 45.0, "sigmas_deg": [0.5 * i for i in range(12)]},
    },
}

SETTINGS = {
    "fig6_7a": {
        "full": {
            "ms": [200, 300, 400, 500, 600, 700, 729, 760, 900, 1200, 1600, 2187, 3000, 5000],
            "reps": 2,
            "n_test": 500,
            "n_reference": 20000,
        },
        "quick": {"ms": [500, 729, 1458], "reps": 1, "n_test": 200, "n_reference": 5000},
    },
    "fig6_7b": {
        "full": dict(fig6_4.SETTINGS["full"]),
        "quick": {"sigmas": [0.0, 2.0, 4.0], "ms": [1094, 2187], "reps": 1, "n_test": 300},
    },
}
PLS0, PLS38, PLS38_RMS = "PLS-1 e_max=0", "PLS-1 e_max=38 mm (mean abs.)", "PLS-1 e_max=38 mm as RMS"


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_7a`` or ``fig6_7b``; returns ``{"setup": ..., "results": ...}``."""
    return _run_a(quick, seed) if name == "fig6_7a" else _run_b(quick, seed)


def _run_a(quick: bool, seed: int) -> dict:
    cfg = SETTINGS["fig6_7a"]["quick" if quick else "full"]
    num = THESIS["fig6_7a"]["numbers"]
    # The thesis's 38 mm is a mean absolute per-coordinate error; convert it to the RMS our PLS-1 uses
    # with the ratio measured on reference data of the same setup.
    ref = noise_summary(
        training_set(
            cfg["n_reference"],
            num["delta_deg"],
            num["sigma_deg"],
            generator(seed, "reference", num["delta_deg"], num["sigma_deg"]),
        ).noise
    )
    ratio = ref["per_coordinate_rms"] / ref["per_coordinate_mean_abs"]
    e_max_rms_mm = num["e_max_mm"] * ratio
    learners = {
        "LLMS": llms,
        PLS0: pls(0.0),
        PLS38: pls(e_max_rms_mm / 1000.0),
        PLS38_RMS: pls(num["e_max_mm"] / 1000.0),
    }
    progress = Progress("fig6_7a", len(cfg["ms"]))
    progress.note(
        f"38 mm mean abs. per coordinate -> e_max {e_max_rms_mm:.1f} mm RMS (ratio {ratio:.4f}); "
        f"measured noise per coordinate: {ref['per_coordinate_mean_abs']:.1f} mm mean abs."
    )
    results = sample_sweep(
        learners,
        cfg["ms"],
        delta_deg=num["delta_deg"],
        sigma_deg=num["sigma_deg"],
        reps=cfg["reps"],
        n_test=cfg["n_test"],
        seed=seed,
        progress=progress,
    )
    results["reference_noise"] = ref
    setup = {
        "robot": "thesis_arm(6): a_i = 200 mm, d_i = 0, alpha_i = 90 deg (eq. 6.1)",
        "learners": {
            "LLMS": "KBM.fit(method='lstsq')",
            PLS0: "KBM.fit(method='pls', e_max=0): all components",
            PLS38: f"KBM.fit(method='pls', e_max={e_max_rms_mm:.2f} mm): the thesis's 38 mm mean absolute "
            f"per-coordinate error converted to our RMS stopping metric by the measured ratio {ratio:.4f}",
            PLS38_RMS: "KBM.fit(method='pls', e_max=38 mm) with 38 mm read as an RMS (unconverted, for comparison)",
        },
        "e_max_units": "ours: RMS training residual per output; thesis: mean absolute per-coordinate error",
        "e_max_rms_mm": e_max_rms_mm,
        "delta_deg": num["delta_deg"],
        "sigma_deg": num["sigma_deg"],
        "ms": cfg["ms"],
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
        "n_reference_noise_samples": cfg["n_reference"],
    }
    return {"setup": setup, "results": results}


def _run_b(quick: bool, seed: int) -> dict:
    cfg = SETTINGS["fig6_7b"]["quick" if quick else "full"]
    delta = THESIS["fig6_7b"]["numbers"]["delta_deg"]
    learners = {"PLS-1": pls(per_coordinate_rms_noise), "LLMS": llms}
    progress = Progress("fig6_7b", len(cfg["sigmas"]) * len(cfg["ms"]))
    results = noise_sweep(
        learners,
        cfg["sigmas"],
        cfg["ms"],
        delta_deg=delta,
        reps=cfg["reps"],
        n_test=cfg["n_test"],
        seed=seed,
        progress=progress,
    )
    setup = fig6_4.sweep_setup(cfg, delta, "PLS-1 with data-derived e_max; LLMS on the same data for comparison")
    setup["e_max"] = (
        "per training set: the observed per-coordinate noise-induced error ||f(theta + e) - f(theta)||, "
        "pooled over x, y, z, as an RMS (our PLS-1's stopping metric; the thesis uses the mean absolute "
        "value with its mean-absolute stopping rule); sigma = 0 gives e_max = 0, i.e. LLMS"
    )
    return {"setup": setup, "results": results}


# ---------------------------------------------------------------- plots
def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    if record["name"] == "fig6_7b":
        fig = noise_sweep_panels(
            plt,
            res,
            {
                "PLS-1": "PLS-1, e_max = observed noise error per coordinate",
                "LLMS": "LLMS on the same data (for comparison)",
            },
            title="Fig. 6.7b (ours): Theta_intra / Theta_extra(45 deg); solid: interp., dashed: extrap.",
        )
        save_figure(fig, path)
        return True
    ms = res["m"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    for ax, t in zip(axes, ("interpolation", "extrapolation")):
        for j, (key, curve) in enumerate(res["learners"].items()):
            label = key if key != PLS38 else f"{key} = {record['setup']['e_max_rms_mm']:.1f} mm RMS"
            rep_band(ax, ms, curve[t], color=COLORS[j])
            ax.plot(
                ms,
                curve[t]["mean"],
                color=COLORS[j],
                marker=".",
                lw=2.2 if j == 0 else 1.4,
                ls=(":" if key == PLS0 else "-"),
                label=label,
            )
        noise_line(ax, ms, res["noise"]["mean"], label=f"noise-induced error ({res['noise']['mean'][0]:.1f} mm)")
        ax.axvline(729, color="0.6", lw=0.8)
        finish_axes(
            ax,
            xlabel="training samples m",
            ylabel="mean position error [mm]",
            logx=True,
            sample_ticks=True,
            title=f"{t} (noise-free test set)",
        )
    fig.suptitle("Fig. 6.7a (ours): LLMS vs PLS-1, sigma = 3 deg, Theta_intra(45 deg)", fontsize=11)
    save_figure(fig, path)
    return True


# ---------------------------------------------------------------- comparison
def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others``: other records by name, for cross-figure claims)."""
    return _compare_a(record) if record["name"] == "fig6_7a" else _compare_b(record, others or {})


def _compare_a(record: dict) -> list[dict]:
    res, num = record["results"], record["thesis"]["numbers"]
    ms, L = res["m"], res["learners"]
    ref = res["reference_noise"]
    rows = [
        row(
            "observed per-coordinate noise error (sigma = 3 deg)",
            f"{num['e_max_mm']:g} mm",
            f"{ref['per_coordinate_mean_abs']:.1f} mm mean abs. ({ref['per_coordinate_rms']:.1f} mm RMS)",
            abs(ref["per_coordinate_mean_abs"] - num["e_max_mm"]) < 0.05 * num["e_max_mm"],
            f"our PLS-1 stops on the RMS: e_max = {record['setup']['e_max_rms_mm']:.1f} mm RMS is the thesis's 38 mm",
        )
    ]
    gaps = []
    for i, m in enumerate(ms):
        if m >= num["unite_at_m"]:
            for t in ("interpolation", "extrapolation"):
                a, b = L["LLMS"][t]["mean"][i], L[PLS0][t]["mean"][i]
                gaps.append((abs(a - b) / a, m))
    worst = max(gaps) if gaps else (float("nan"), None)
    rows.append(
        row(
            "LLMS and PLS-1 (e_max = 0) unite from m = 729",
            "equal for m >= 729",
            f"largest relative gap of the mean errors at m >= 729: {100 * worst[0]:.2g} % (m = {worst[1]})",
            bool(gaps) and worst[0] < 0.01,
            "decided as: within 1 %",
        )
    )
    below = [
        abs(L["LLMS"]["interpolation"]["mean"][i] - L[PLS0]["interpolation"]["mean"][i])
        / L["LLMS"]["interpolation"]["mean"][i]
        for i, m in enumerate(ms)
        if m < num["unite_at_m"]
    ]
    if below:
        rows.append(
            row(
                "... and differ below 729 (both minimum-norm, in different coordinates)",
                "separate curves",
                f"relative gap of the interp. means at m < 729: {100 * min(below):.2g} .. {100 * max(below):.2g} %",
                min(below) > 0.01,
                "decided as: more than 1 % apart at every m < 729",
            )
        )
    if 729 in ms:
        i = ms.index(729)
        y = L[PLS38]["interpolation"]["mean"]
        llms_peak, pls_at = L["LLMS"]["interpolation"]["mean"][i], y[i]
        local_peak = 0 < i < len(ms) - 1 and y[i] > y[i - 1] and y[i] > y[i + 1]
        rows.append(
            row(
                "PLS-1 with e_max = 38 mm does not overfit at m = 729",
                "no peak",
                f"interp. at m = 729: PLS-1 {pls_at:.1f} mm vs LLMS {llms_peak:.3g} mm; "
                f"{'a' if local_peak else 'no'} local maximum of PLS-1 at 729",
                pls_at < 0.1 * llms_peak and not local_peak,
                "decided as: no local maximum, and < 10 % of LLMS",
            )
        )
    else:
        rows.append(
            row("PLS-1 with e_max = 38 mm does not overfit at m = 729", "no peak", f"grid {ms} has no m = 729", None)
        )
    ys = L[PLS38]["interpolation"]["mean"]
    drops = sum(b < a for a, b in zip(ys, ys[1:]))
    rows.append(
        row(
            "PLS-1 (38 mm) error decreases the more data is processed",
            "decreasing in m",
            f"{drops} of {len(ys) - 1} steps decrease; {ys[0]:.1f} -> {ys[-1]:.1f} mm",
            drops >= len(ys) - 1 - len(ys) // 5 if len(ys) > 1 else None,
            "decided as: at most one in five steps increases",
        )
    )
    comps = [sum(info["mean_components"] for info in per_m) / len(per_m) for per_m in L[PLS38]["fit_info"]]
    rows.append(
        row(
            "e_max = 38 mm terminates after fewer steps",
            "< 3^6 = 729 components",
            f"mean components per output: {min(comps):.0f} .. {max(comps):.0f}",
            max(comps) < 729,
        )
    )
    return rows


def _compare_b(record: dict, others: dict) -> list[dict]:
    res = record["results"]
    rows = fig6_4.noise_rows(res)
    spread = []
    for i, s in enumerate(res["sigma_deg"]):
        if s > 0:
            vals = [res["learners"]["PLS-1"][str(m)]["interpolation"]["mean"][i] for m in res["m"]]
            spread.append(max(vals) / min(vals))
    rows.append(
        row(
            "PLS-1: little difference between sample counts",
            "very little",
            f"interp. max/min over m = {res['m']}: {min(spread):.2f} .. {max(spread):.2f} (per sigma > 0)",
            max(spread) < 1.5,
            "decided as: within a factor 1.5",
        )
    )
    m0 = res["m"][0]
    pls_r = fig6_4.ratio_to_noise(res, "PLS-1", m0, "interpolation")
    llms_r = fig6_4.ratio_to_noise(res, "LLMS", m0, "interpolation")
    rows.append(
        row(
            f"PLS-1 needs fewer samples than LLMS (m = {m0})",
            "PLS-1 better",
            f"interp. / noise at m = {m0}: PLS-1 {min(pls_r):.2f}..{max(pls_r):.2f}, LLMS {min(llms_r):.2f}..{max(llms_r):.2f}",
            max(pls_r) < min(llms_r),
        )
    )
    above = [s for s, r in zip([s for s in res["sigma_deg"] if s > 0], pls_r) if r >= 1]
    rows.append(
        row(
            "PLS-1 robust to sensor noise: interp. below the noise error",
            "below",
            f"interp. / noise at m = {m0}: {min(pls_r):.2f}..{max(pls_r):.2f}; below at {len(pls_r) - len(above)} "
            f"of {len(pls_r)} sigma > 0" + (f" (not at {', '.join(f'{s:g}' for s in above)} deg)" if above else ""),
            not above,
            "decided at the smallest m, every sigma > 0",
        )
    )
    sym = others.get("fig6_6c")
    if sym is not None and sym["results"]["m"] == res["m"] and sym["results"]["sigma_deg"] == res["sigma_deg"]:
        key = next(k for k in sym["results"]["learners"] if k != "LLMS")
        mean_of = lambda r, k: [
            sum(r["learners"][k][str(m)]["interpolation"]["mean"][i] for m in r["m"]) / len(r["m"])  # noqa: E731
            for i, s in enumerate(r["sigma_deg"])
            if s > 0
        ]
        p, q = mean_of(res, "PLS-1"), mean_of(sym["results"], key)
        better = sum(b < a for a, b in zip(p, q))
        rows.append(
            row(
                "symmetry optimisation (Fig. 6.6c) slightly better than PLS-1 in Theta_intra(45 deg)",
                "slightly better",
                f"symmetry below PLS-1 at {better} of {len(p)} sigma > 0 (interp., mean over m)",
                better > len(p) / 2,
            )
        )
    return rows
