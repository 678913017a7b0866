"""Thesis Fig. 6.3: LLMS error against the number of noisy training samples (ch. 6.1.2).

- ``fig6_3a``: sigma = 3 deg, delta = 45 deg, m from 100 to 10^4 through 3^6 = 729; the error peaks
  at m = 729, where the minimum-norm / interpolating fit overfits the noise most (double descent).
- ``fig6_3b``: sigma = 2 deg, m >= 729; mean, median, std and IQR of the error; the noise-induced
  position error as the reference.
"""

from __future__ import annotations

from ._common import Progress, finish_axes, pyplot, row, save_figure
from ._learners import llms
from ._plots import noise_line, rep_band
from ._sweeps import sample_sweep

# The thesis's statements about these figures (ch. 6.1.2), quoted; the only hand-typed numbers.
THESIS = {
    "fig6_3a": {
        "figure": "Fig. 6.3a",
        "caption": "Learning with LLMS has a maximal prediction error for 3^din samples when overfitting is most "
        "severe. An artificial noise with standard deviation sigma = 3 deg is added to the joint angles.",
        "quotes": [
            "the prediction error of the learned model reaches its maximum for exactly 3^din samples, and reaches "
            "acceptable values for m > 3 * 3^din observations.",
            "At m = 729 = 3^6, the maximal prediction error due to overfitting can clearly be seen. For higher number "
            "values of m the interpolation and extrapolation error drops quickly and continuously.",
        ],
        "numbers": {"sigma_deg": 3.0, "delta_deg": 45.0, "n_test": 500, "peak_m": 729},
    },
    "fig6_3b": {
        "figure": "Fig. 6.3b",
        "caption": "Close up of learning the errors when learning kinematics with fixed artificial noise (sigma = 2 deg) "
        "and variable numbers of training samples. The bright and dark tinted regions indicate the standard "
        "deviation (std) and inter quartile ranges (iqr) respectively.",
        "quotes": [
            "The artificial noise in the joint angles results in a position error nu of 63.8 mm which is indicated in "
            "the image.",
            "already with 3 * 3^6 samples, the mean prediction error for the interpolation drops below the position "
            "error nu.",
            "the mean and median of the prediction error do not coincide. This means that the error is not normally "
            "distributed. Furthermore only few outliers with high prediction errors occur.",
        ],
        "numbers": {
            "sigma_deg": 2.0,
            "delta_deg": 45.0,
            "n_test": 3000,
            "noise_error_mm": 63.8,
            "below_noise_from_m": 2187,
        },
    },
}

SETTINGS = {
    "fig6_3a": {
        "full": {
            "ms": [
                100,
                150,
                200,
                300,
                400,
                500,
                600,
                650,
                700,
                729,
                760,
                800,
                900,
                1000,
                1200,
                1500,
                2000,
                3000,
                5000,
                7000,
                10000,
            ],
            "reps": 5,
            "n_test": 500,
        },
        "quick": {"ms": [400, 700, 729, 760, 1500], "reps": 2, "n_test": 200},
    },
    "fig6_3b": {
        "full": {
            "ms": [729, 800, 900, 1000, 1200, 1458, 1800, 2187, 2700, 3500, 4374, 6561, 8000, 10000],
            "reps": 3,
            "n_test": 3000,
        },
        "quick": {"ms": [729, 1000, 2187, 4374], "reps": 1, "n_test": 1000},
    },
}


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run one of ``fig6_3a`` / ``fig6_3b``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS[name]["quick" if quick else "full"]
    numbers = THESIS[name]["numbers"]
    setup = {
        "robot": "thesis_arm(6): a_i = 200 mm, d_i = 0, alpha_i = 90 deg (eq. 6.1)",
        "learner": "LLMS, KBM.fit(method='lstsq'); m < 729 gives the minimum-norm solution in the model's "
        "(preconditioned trigonometric) coordinates",
        "delta_deg": numbers["delta_deg"],
        "sigma_deg": numbers["sigma_deg"],
        "ms": cfg["ms"],
        "repetitions": cfg["reps"],
        "n_test_per_set_and_repetition": cfg["n_test"],
        "statistics": "pooled over the repetitions' test errors; bands in the plot: "
        + ("min-max of the repetition means" if name == "fig6_3a" else "mean +- std (light) and IQR (dark)"),
    }
    progress = Progress(name, len(cfg["ms"]))
    results = sample_sweep(
        {"LLMS": llms},
        cfg["ms"],
        delta_deg=numbers["delta_deg"],
        sigma_deg=numbers["sigma_deg"],
        reps=cfg["reps"],
        n_test=cfg["n_test"],
        seed=seed,
        progress=progress,
    )
    return {"setup": setup, "results": results}


def plot(record: dict, path: str) -> bool:
    """Write the figure; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    if record["name"] == "fig6_3b":
        _plot_b(plt, record, path)
        return True
    res = record["results"]
    ms, curves = res["m"], res["learners"]["LLMS"]
    fig, ax = plt.subplots(figsize=(7.2, 4.6))
    for t, color, ls in (("interpolation", "tab:blue", "-"), ("extrapolation", "tab:red", "--")):
        rep_band(ax, ms, curves[t], color=color)
        ax.plot(
            ms,
            curves[t]["mean"],
            color=color,
            ls=ls,
            marker=".",
            lw=1.6,
            label=f"LLMS {t} (mean; band: min-max of reps)",
        )
    noise_line(ax, ms, res["noise"]["mean"], label=f"noise-induced error ({res['noise']['mean'][0]:.1f} mm)")
    ax.axvline(729, color="0.6", lw=0.8)
    finish_axes(
        ax,
        xlabel="training samples m",
        ylabel="mean position error [mm]",
        logx=True,
        sample_ticks=True,
        title=f"Fig. 6.3a (ours): LLMS, sigma = {record['setup']['sigma_deg']:g} deg, Theta_intra(45 deg)",
    )
    save_figure(fig, path)
    return True


def _plot_b(plt, record: dict, path: str) -> None:
    """The thesis's close-up: linear error axis; mean, median, std (light) and IQR (dark) bands."""
    res = record["results"]
    ms, curves = res["m"], res["learners"]["LLMS"]
    nu = res["noise"]["mean"]
    thesis_nu = record["thesis"]["numbers"]["noise_error_mm"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    for ax, t, color in zip(axes, ("interpolation", "extrapolation"), ("tab:blue", "tab:red")):
        c = curves[t]
        low = [max(m - s, 0.0) for m, s in zip(c["mean"], c["std"])]
        high = [m + s for m, s in zip(c["mean"], c["std"])]
        ax.fill_between(ms, low, high, color=color, alpha=0.12, lw=0, label="mean +- std")
        ax.fill_between(ms, c["q25"], c["q75"], color=color, alpha=0.35, lw=0, label="IQR")
        ax.plot(ms, c["mean"], color=color, lw=1.6, marker=".", label="mean")
        ax.plot(ms, c["median"], color=color, lw=1.2, ls="--", label="median")
        ax.axhline(thesis_nu, color="0.5", ls="-.", lw=1, label=f"thesis nu = {thesis_nu} mm")
        noise_line(ax, ms, nu, label=f"noise-induced error, ours ({sum(nu) / len(nu):.1f} mm)")
        tail = [q for m, q in zip(ms, c["q75"]) if m >= 3 * 729] or c["q75"]
        top = 6 * max(nu) if t == "interpolation" else 1.6 * max(tail)
        finish_axes(
            ax,
            xlabel="training samples m",
            ylabel="position error [mm]",
            logx=True,
            sample_ticks=True,
            logy=False,
            title=f"{t} (noise-free test set)",
        )
        ax.set_ylim(0, top)
    fig.suptitle(
        f"Fig. 6.3b (ours): LLMS, sigma = {record['setup']['sigma_deg']:g} deg, Theta_intra(45 deg)", fontsize=11
    )
    save_figure(fig, path)


def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md: the thesis's claims next to what the JSON says (``others`` unused)."""
    return _compare_a(record) if record["name"] == "fig6_3a" else _compare_b(record)


def _argmax(xs, ys):
    return xs[max(range(len(ys)), key=lambda i: ys[i])]


def _compare_a(record: dict) -> list[dict]:
    res = record["results"]
    ms, c = res["m"], res["learners"]["LLMS"]
    rows = []
    for t in ("interpolation", "extrapolation"):
        peak = _argmax(ms, c[t]["mean"])
        top = max(c[t]["mean"])
        rows.append(
            row(f"{t} error peaks at m = 3^6 = 729", "peak at 729", f"argmax m = {peak} ({top:.3g} mm)", peak == 729)
        )
    after = [i for i, m in enumerate(ms) if m >= 729]
    for t in ("interpolation", "extrapolation"):
        ys = [c[t]["mean"][i] for i in after]
        drops = sum(b < a for a, b in zip(ys, ys[1:]))
        rows.append(
            row(
                f"{t} error drops continuously for m > 729",
                "monotone decrease",
                f"{drops} of {len(ys) - 1} steps decrease; {ys[0]:.3g} -> {ys[-1]:.3g} mm (m = {ms[after[-1]]})",
                drops == len(ys) - 1,
            )
        )
    acceptable = [m for m, e in zip(ms, c["interpolation"]["mean"]) if m > 3 * 729]
    noise = res["noise"]["mean"][0]
    if acceptable:
        i = ms.index(acceptable[0])
        rows.append(
            row(
                "acceptable error for m > 3 * 3^6",
                "(no number given)",
                f"interp. mean {c['interpolation']['mean'][i]:.1f} mm at m = {ms[i]}; noise-induced error "
                f"{noise:.1f} mm",
                c["interpolation"]["mean"][i] < noise,
                "'acceptable' read as: below the noise-induced error",
            )
        )
    return rows


def _compare_b(record: dict) -> list[dict]:
    res, thesis = record["results"], record["thesis"]["numbers"]
    ms, c = res["m"], res["learners"]["LLMS"]
    noise = res["noise"]
    nu_mean = sum(noise["mean"]) / len(noise["mean"])
    nu_rms = sum(noise["rms"]) / len(noise["rms"])
    rows = [
        row(
            "noise-induced position error nu (2 deg joint noise)",
            f"{thesis['noise_error_mm']} mm",
            f"{nu_mean:.1f} mm mean, {nu_rms:.1f} mm RMS",
            abs(nu_mean - thesis["noise_error_mm"]) < 0.05 * thesis["noise_error_mm"],
            "we measure less than the thesis (KBM_NOTES §5): with 2 deg the quoted 63.8 mm is not reached; "
            "the rows below use our nu",
        )
    ]
    interp = c["interpolation"]["mean"]
    first = next((m for i, m in enumerate(ms) if all(v < nu_mean for v in interp[i:])), None)
    at = ms.index(2187) if 2187 in ms else None
    if at is not None:
        rows.append(
            row(
                "interp. mean below nu from 3 * 3^6 = 2187 samples",
                "from m = 2187",
                f"at m = 2187: {interp[at]:.1f} mm vs nu {nu_mean:.1f} mm; below from m = {first}",
                interp[at] < nu_mean and first is not None and first <= 2187,
            )
        )
        rows.append(
            row(
                "... against the thesis's nu = 63.8 mm",
                "from m = 2187",
                f"at m = 2187: {interp[at]:.1f} mm",
                interp[at] < thesis["noise_error_mm"],
            )
        )
    ratio = [mean / med for mean, med in zip(interp, c["interpolation"]["median"])]
    rows.append(
        row(
            "mean and median do not coincide (error not normal)",
            "mean != median",
            f"interp. mean / median = {min(ratio):.2f} .. {max(ratio):.2f}",
            min(ratio) > 1.05,
            "decided as: mean exceeds the median by > 5 % at every m",
        )
    )
    return rows
