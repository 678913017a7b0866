"""The main job: the thesis's 6R arm learned by a KBM from 3 * 3**6 samples, without and with joint noise, against an MLP and a GP.

Setup (thesis ch. 6.1.1): ``thesis_arm(6)`` (a = 200 mm, alpha = 90 deg), training angles uniform in
Theta_intra(45 deg) (eq. 6.2), noise-free test sets in Theta_intra(45 deg) (interpolation, "inside")
and Theta_extra(45 deg) (eq. 6.5, one joint in (45, 135] deg: extrapolation, "outside"). The same
training angles are used twice:

(a) noise-free: the positions measured exactly. The KBM fitted by least squares (LLMS, the thesis's
    learner) is exact, inside and outside the box, from all samples and from only the first
    3**6 = 729 (its number of control points); an MLP trained on the same samples is not.
(b) noisy: Gaussian joint noise (default 2 deg, eq. 6.4) on the angles the positions come from, while
    the learners see the commanded angles. LLMS now fits the noise; ridge in trigonometric
    coordinates and the Bayesian KBM (``fit(method="bayes")``: prior and noise chosen by the evidence)
    do not. They are compared with an MLP and an exact GP (GPyTorch, ARD RBF kernel) trained on the
    same samples, next to the position error that the joint noise itself causes.

Prints tables of the end-effector position errors in mm and, for ridge and the Bayesian KBM, whether
each beats the MLP and the GP inside and outside the box (decided from the printed means, whichever
way it comes out). Writes ``<out>.json`` with both cases and ``<out>.png`` (matplotlib, the ``plot``
extra): the error as one joint leaves the training box, one panel per case. The GP needs ``gpytorch``
(``pip install 'kbm_torch[gp]'``; without it the GP is skipped with a note). Runs on one thread, in
about 40 s of CPU time (up to 20 s of it the two MLPs' time budgets): under a minute on 2 CPU cores; no files
needed; needs no Lightning.

    kbm quickstart [--out out/quickstart] [--samples 2187] [--noise-deg 2] [--seed 0] [--mlp-seconds 10] [--no-gp] [--no-plot]

(``python train/quickstart.py`` from a clone runs the same.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import torch

from .baselines import MLPRegressor
from .data import joint_noise, sample_extra, sample_intra
from .metrics import error_summary, position_error_mm
from .models import KBM
from .robots import thesis_arm

DOF = 6
DELTA = math.radians(45)
N_CONTROL = 3**DOF  # control points of the 6R arm's KBM: the fewest samples it is determined by
N_TEST = 2000  # samples per test set
SWEEP_DEG = range(0, 181, 15)  # |theta| of the joint that leaves the box, for the plot
SWEEP_N = 250  # samples per sweep angle
NOISE_FREE, NOISY = "noise_free", "noisy"


def errors_mm(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    """Mean / RMS / max end-effector position error in mm of ``(n, 3)`` positions in metres."""
    return error_summary(position_error_mm(pred, truth))


def one_joint_sweep_sets(gen, n=SWEEP_N, angles_deg=SWEEP_DEG):
    """Test angles for the error as one joint leaves the training box: per angle ``phi``, ``n`` samples
    with the other joints uniform in Theta_intra(45 deg) and one random joint at +-phi (the thesis's
    Theta_extra, eq. 6.5, covers phi in (45, 135] deg). Returns ``[(phi, theta (n, 6)), ...]``."""
    out = []
    for phi in angles_deg:
        theta = sample_intra(n, DOF, DELTA, generator=gen, dtype=torch.float64)
        j = torch.randint(0, DOF, (n,), generator=gen)
        sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).double()
        theta[torch.arange(n), j] = sign * math.radians(phi)
        out.append((phi, theta))
    return out


def fmt(value_mm: float) -> str:
    """An error in mm as the tables print it (3 significant digits; the JSON holds the full value)."""
    return f"{value_mm:.3g}"


def _check_args(parser: argparse.ArgumentParser, args) -> None:
    """Refuse bad options before any work (``parser.error``: usage line, message, exit status 2)."""
    if args.samples < 1:
        parser.error(f"--samples must be a positive number of training samples, got {args.samples}")
    if not (math.isfinite(args.noise_deg) and args.noise_deg > 0):
        parser.error(
            f"--noise-deg must be a finite standard deviation > 0 (degrees; the noise-free case always runs), "
            f"got {args.noise_deg}"
        )
    if not (math.isfinite(args.mlp_seconds) and args.mlp_seconds > 0):
        parser.error(f"--mlp-seconds must be a positive time budget in seconds for the MLP, got {args.mlp_seconds}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kbm quickstart",
        description=(
            "The main job: the thesis's 6R arm learned by a KBM from noise-free and from noisy samples, "
            "against an MLP and a GP trained on the same samples. Prints tables, writes <out>.json and <out>.png."
        ),
    )
    p.add_argument(
        "--out",
        default=os.path.join("out", "quickstart"),
        help="output prefix: writes <out>.json and <out>.png (default out/quickstart)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=3 * N_CONTROL,
        help=f"training samples in the box |theta_j| <= 45 deg, used for both cases (default 3*3^6 = {3 * N_CONTROL})",
    )
    p.add_argument(
        "--noise-deg",
        type=float,
        default=2.0,
        help="standard deviation of the joint noise of the noisy case, degrees, > 0 (default 2)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the samples, the test sets, the MLP and the GP (default 0)"
    )
    p.add_argument(
        "--mlp-seconds",
        type=float,
        default=10.0,
        help="wall-clock budget of each of the two MLP fits, seconds (default 10; it stops earlier on early stopping)",
    )
    p.add_argument(
        "--no-gp",
        action="store_true",
        help="skip the GP baseline of the noisy case (needs gpytorch; about 10-15 s of the run)",
    )
    p.add_argument("--no-plot", action="store_true", help="write no plot (and no sweep data in the JSON)")
    return p


def _fit_all(learners: dict, test: dict, truth: dict, label: str) -> tuple[dict, dict]:
    """Fit each learner (``name -> () -> fitted model``; a learner that raises ImportError is skipped
    with a note) and evaluate it on the test sets. Returns (results, fitted models)."""
    results, models = {}, {}
    for name, make in learners.items():
        print(f"{label} fitting {name} ...", flush=True)
        t0 = time.perf_counter()
        try:
            model = make()
        except ImportError as err:  # an optional baseline (the GP needs gpytorch)
            print(f"{label} skipped {name}: {err}")
            results[name] = {"skipped": str(err)}
            continue
        fit_s = time.perf_counter() - t0
        models[name] = model
        results[name] = {"fit_seconds": fit_s, **{k: errors_mm(model.predict(v), truth[k]) for k, v in test.items()}}
        if isinstance(model, MLPRegressor):
            results[name]["epochs"] = model.epochs_run
        params = getattr(model, "params_", None)
        if name.startswith("GP") and params:
            results[name]["n_train"] = params["n_train"]
    return results, models


def _table(results: dict, noise_err: dict | None = None) -> list[str]:
    cols = ("fit [s]", "inside mean", "inside rms", "inside max", "outside mean", "outside rms", "outside max")
    header = f"{'learner':30s} " + " ".join(f"{c:>{max(len(c), 8)}s}" for c in cols)
    widths = [max(len(c), 8) for c in cols]
    lines = [header, "-" * len(header)]
    if noise_err is not None:
        cells = ["", fmt(noise_err["mean"]), fmt(noise_err["rms"]), fmt(noise_err["max"]), "", "", ""]
        lines.append(f"{'(the joint noise itself)':30s} " + " ".join(f"{c:>{w}s}" for c, w in zip(cells, widths)))
    for name, r in results.items():
        if "skipped" in r:
            lines.append(f"{name:30s} skipped (see above)")
            continue
        i, e = r["interpolation"], r["extrapolation"]
        cells = [f"{r['fit_seconds']:.2f}"] + [fmt(s[k]) for s in (i, e) for k in ("mean", "rms", "max")]
        lines.append(f"{name:30s} " + " ".join(f"{c:>{w}s}" for c, w in zip(cells, widths)))
    return lines


def verdicts(results: dict, kbms: list[str], baselines: list[str]) -> list[dict]:
    """For each KBM learner, baseline and test set: the two mean errors (mm) and whether the KBM's is lower."""
    out = []
    for kbm in kbms:
        for base in baselines:
            if "skipped" in results[base]:
                continue
            for region in ("interpolation", "extrapolation"):
                a, b = results[kbm][region]["mean"], results[base][region]["mean"]
                out.append(
                    {"kbm": kbm, "baseline": base, "test": region, "kbm_mm": a, "baseline_mm": b, "beats": a < b}
                )
    return out


def main(argv=None) -> dict:
    """Run the main job on ``argv`` (default ``sys.argv[1:]``); returns what it writes to ``<out>.json``."""
    p = _parser()
    args = p.parse_args(argv)
    _check_args(p, args)
    # One intra-op thread (the previous setting is restored): the MLP's mini-batch steps are too small
    # for threads to help, and on a busy machine threads spinning for cores took twice the CPU time
    # of a single thread for the whole job (and cost the MLP most of its epochs within its budget).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads)


def _run(args) -> dict:
    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(args.seed)
    arm = thesis_arm(DOF, dtype=torch.float64)
    sigma = math.radians(args.noise_deg)
    theta = sample_intra(args.samples, DOF, DELTA, generator=gen, dtype=torch.float64)
    x_clean = arm.position(theta)
    noisy = joint_noise(theta, sigma, generator=gen)
    x_noisy = arm.position(noisy)  # what the robot's camera sees; theta is what its encoders report
    test = {
        "interpolation": sample_intra(N_TEST, DOF, DELTA, generator=gen, dtype=torch.float64),
        "extrapolation": sample_extra(N_TEST, DOF, DELTA, generator=gen, dtype=torch.float64),
    }
    truth = {k: arm.position(v) for k, v in test.items()}
    noise_err = errors_mm(x_clean, x_noisy)
    print(
        f"6R thesis arm (a = 200 mm, alpha = 90 deg), {args.samples} training samples in the box |theta_j| <= 45 deg\n"
        f"test: {N_TEST} noise-free samples inside the box, {N_TEST} with one joint at 45-135 deg (outside, eq. 6.5)"
    )

    def kbm():
        return KBM(DOF, 3, dtype=torch.float64)

    def mlp(x):
        return MLPRegressor(hidden=128, seed=args.seed, time_limit=args.mlp_seconds).fit(theta, x)

    # (a) noise-free
    clean = {"KBM LLMS (thesis)": lambda: kbm().fit(theta, x_clean)}
    if args.samples > N_CONTROL:
        clean[f"KBM LLMS, first {N_CONTROL} = 3^6"] = lambda: kbm().fit(theta[:N_CONTROL], x_clean[:N_CONTROL])
    clean["MLP 2x128"] = lambda: mlp(x_clean)
    res_a, models_a = _fit_all(clean, test, truth, "(a)")

    # (b) noisy
    def gp():
        from .baselines.gp_torch import TorchGPRegressor

        try:
            import gpytorch  # noqa: F401
        except ImportError as err:
            raise ImportError(f"it needs gpytorch: pip install 'kbm_torch[gp]' ({err})") from err

        return TorchGPRegressor(max_train=args.samples, seed=args.seed).fit(theta, x_noisy)

    learners = {
        "KBM LLMS (thesis)": lambda: kbm().fit(theta, x_noisy),
        "KBM ridge (trig, 1e-4)": lambda: kbm().fit(theta, x_noisy, ridge=1e-4),
        "KBM Bayes (evidence)": lambda: kbm().fit(theta, x_noisy, method="bayes"),
        "MLP 2x128": lambda: mlp(x_noisy),
    }
    if not args.no_gp:
        learners["GP (GPyTorch, ARD RBF)"] = gp
    res_b, models_b = _fit_all(learners, test, truth, "(b)")
    found = verdicts(
        res_b, ["KBM Bayes (evidence)", "KBM ridge (trig, 1e-4)"], [n for n in res_b if not n.startswith("KBM")]
    )

    print(f"\n(a) noise-free training samples: end-effector position error [mm], {args.samples} samples")
    print("\n".join(_table(res_a)))
    print(
        f"\n(b) training angles with {args.noise_deg:g} deg joint noise (test targets noise-free): "
        f"end-effector position error [mm], {args.samples} samples"
    )
    print("\n".join(_table(res_b, noise_err)))
    print("\nnoisy case, mean error inside / outside the box, KBM vs baseline [mm]:")
    for v in found:
        where = "inside " if v["test"] == "interpolation" else "outside"
        print(
            f"  {v['kbm']:24s} vs {v['baseline']:24s} {where} {fmt(v['kbm_mm']):>7s} vs {fmt(v['baseline_mm']):>7s}: "
            + ("beats it" if v["beats"] else "does NOT beat it")
        )

    summary = {
        "setup": {
            "dof": DOF,
            "samples": args.samples,
            "train_box_deg": 45,
            "test_samples": N_TEST,
            "seed": args.seed,
            "mlp_seconds": args.mlp_seconds,
            "torch_threads": torch.get_num_threads(),
        },
        NOISE_FREE: {"learners": res_a},
        NOISY: {"noise_deg": args.noise_deg, "noise_induced_error_mm": noise_err, "learners": res_b, "verdicts": found},
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    if not args.no_plot:
        sets = one_joint_sweep_sets(torch.Generator().manual_seed(args.seed + 1))
        angles = [phi for phi, _ in sets]
        for case, models in ((NOISE_FREE, models_a), (NOISY, models_b)):
            summary[case]["one_joint_sweep_mean_error_mm"] = {
                name: {str(phi): float(position_error_mm(m.predict(t), arm.position(t)).mean()) for phi, t in sets}
                for name, m in models.items()
            }
        if _plot(summary, angles, args, f"{args.out}.png"):
            print(f"\nplot: {args.out}.png")
    summary["wall_seconds"] = time.perf_counter() - t_start
    with open(f"{args.out}.json", "w") as f:
        json.dump(summary, f, indent=2)
    print(f"numbers: {args.out}.json  (total {summary['wall_seconds']:.0f} s)")
    return summary


def _plot(summary: dict, angles: list[int], args, path: str) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is an optional extra
        print("matplotlib not installed (pip install 'kbm_torch[plot]'): no plot")
        return False
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharex=True)
    titles = {
        NOISE_FREE: "(a) noise-free training samples",
        NOISY: f"(b) training samples with {args.noise_deg:g}° joint noise",
    }
    names = list(dict.fromkeys(n for c in (NOISE_FREE, NOISY) for n in summary[c]["one_joint_sweep_mean_error_mm"]))
    colour = {name: f"C{i}" for i, name in enumerate(names)}  # one colour per learner in both panels
    for ax, case in zip(axes, (NOISE_FREE, NOISY)):
        for name, curve in summary[case]["one_joint_sweep_mean_error_mm"].items():
            kbm = name.startswith("KBM")
            ax.plot(
                angles,
                [curve[str(a)] for a in angles],
                label=name,
                color=colour[name],
                lw=2 if kbm else 1.5,
                ls="-" if kbm else "--",
            )
        if case == NOISY:
            noise = summary[NOISY]["noise_induced_error_mm"]["mean"]
            ax.axhline(noise, color="k", lw=0.8, ls=":", label=f"error the joint noise itself causes ({noise:.1f} mm)")
        ax.axvspan(0, 45, color="0.85", zorder=0)
        ax.axvspan(45, 135, color="0.95", zorder=0)
        top = ax.get_xaxis_transform()
        ax.text(22.5, 0.97, "training\nbox", transform=top, ha="center", va="top", fontsize=8)
        ax.text(90, 0.97, "thesis test set outside\n(eq. 6.5)", transform=top, ha="center", va="top", fontsize=8)
        ax.set_yscale("log")
        ax.set_xlim(0, 180)
        ax.set_xlabel("|θ| of one joint [deg] (the other joints inside the box)")
        ax.set_title(titles[case])
        ax.legend(fontsize=8, loc="center right" if case != NOISY else "lower right")  # clear of the curves
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("mean end-effector position error [mm]")
    fig.suptitle(
        f"6R thesis arm learned from {args.samples} samples in the box |θ_j| ≤ 45°: "
        "mean error on noise-free test poses as one joint leaves the box"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


if __name__ == "__main__":
    main()
