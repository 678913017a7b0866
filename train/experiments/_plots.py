"""Plot pieces shared by the figures (matplotlib is imported by the caller via ``_common.pyplot``)."""

from __future__ import annotations

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def line_pair(ax, x, curves: dict, *, color, label: str, stat: str = "mean", marker: str = ".") -> None:
    """Interpolation (solid) and extrapolation (dashed) curves of one statistic."""
    ax.plot(
        x, curves["interpolation"][stat], color=color, ls="-", marker=marker, ms=4, lw=1.4, label=f"{label}, interp."
    )
    ax.plot(
        x, curves["extrapolation"][stat], color=color, ls="--", marker=marker, ms=4, lw=1.4, label=f"{label}, extrap."
    )


def rep_band(ax, x, curve: dict, *, color, alpha: float = 0.15) -> None:
    """Shade the range (min to max) of the per-repetition means."""
    lows = [min(v) for v in curve["rep_means"]]
    highs = [max(v) for v in curve["rep_means"]]
    if any(len(v) > 1 for v in curve["rep_means"]):
        ax.fill_between(x, lows, highs, color=color, alpha=alpha, lw=0)


def noise_line(ax, x, values, *, label: str = "noise-induced error (mean)") -> None:
    """The position error caused by the joint noise itself, as a black dotted reference."""
    ax.plot(x, values, color="k", ls=":", lw=1.5, label=label)


def noise_sweep_panels(plt, result: dict, learners: dict, *, title: str):
    """One panel per learner: mean error against sigma for each sample count (interp. solid,
    extrap. dashed) and the noise-induced error, log error axis. ``learners``: {key in result:
    panel title}. sigma = 0 is left out of the lines (exact fits, ~1e-9 mm, would dominate a log
    axis) and its largest error is written in the panel instead."""
    n = len(learners)
    fig, axes = plt.subplots(1, n, figsize=(6.4 * n, 4.6), sharey=True, squeeze=False)
    sig = result["sigma_deg"]
    keep = [i for i, s in enumerate(sig) if s > 0]
    xs = [sig[i] for i in keep]
    for ax, (key, panel) in zip(axes[0], learners.items()):
        zero = []
        for j, m in enumerate(result["m"]):
            curves = result["learners"][key][str(m)]
            shown = {t: {"mean": [curves[t]["mean"][i] for i in keep]} for t in ("interpolation", "extrapolation")}
            line_pair(ax, xs, shown, color=COLORS[j % len(COLORS)], label=f"m={m}")
            zero += [
                curves[t]["mean"][i] for t in ("interpolation", "extrapolation") for i, s in enumerate(sig) if s == 0
            ]
        noise_line(ax, xs, [result["noise"]["mean"][i] for i in keep])
        if zero:
            ax.text(
                0.02,
                0.97,
                f"sigma = 0 (not drawn): mean errors <= {max(zero):.1g} mm",
                transform=ax.transAxes,
                fontsize=7,
                va="top",
            )
        ax.set_yscale("log")
        ax.set_xlabel("joint noise sigma [deg]")
        ax.set_title(panel, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, ncol=2, loc="lower right")
    axes[0][0].set_ylabel("mean position error [mm]")
    fig.suptitle(title, fontsize=11)
    return fig
