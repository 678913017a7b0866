"""The main job: learn the thesis's 6R arm from 3 * 3**6 noisy samples and compare with an MLP.

Setup (thesis ch. 6.1.1): ``thesis_arm(6)`` (a = 200 mm, alpha = 90 deg), training angles uniform in
Theta_intra(45 deg) (eq. 6.2), Gaussian joint noise of 2 deg on the training angles (eq. 6.4),
noise-free test sets in Theta_intra(45 deg) (interpolation) and Theta_extra(45 deg) (eq. 6.5,
extrapolation). Prints mean / RMS end-effector position errors in mm for

- the KBM fitted by LLMS (the thesis's learner), by ridge in trigonometric coordinates, and by PLS-1
  with e_max set to the observed per-coordinate noise,
- a small MLP (two hidden layers, Adam, early stopping) trained on the same samples,

next to the position error that the joint noise itself causes, and saves a plot of the error
against the distance from the training box (matplotlib, the ``plot`` extra, is imported only for
the plot). Runs in about a minute on 2 CPU cores; no files needed. Needs no Lightning.

    kbm quickstart [--out out/quickstart] [--samples 2187] [--noise-deg 2] [--seed 0] [--mlp-seconds 30] [--no-plot]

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
from .metrics import error_summary, position_error, position_error_mm
from .models import KBM
from .robots import thesis_arm

DOF = 6
DELTA = math.radians(45)


def errors_mm(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    """Mean / RMS / max end-effector position error in mm of ``(n, 3)`` positions in metres."""
    return error_summary(position_error_mm(pred, truth))


def one_joint_sweep(model, arm, gen, n=1500, angles_deg=range(0, 181, 5)):
    """Mean error when one joint leaves the training box: the others uniform in Theta_intra(45 deg),
    one random joint at +-phi (the thesis's Theta_extra, eq. 6.5, covers phi in (45, 135] deg)."""
    out = []
    for phi in angles_deg:
        theta = sample_intra(n, DOF, DELTA, generator=gen, dtype=torch.float64)
        j = torch.randint(0, DOF, (n,), generator=gen)
        sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).double()
        theta[torch.arange(n), j] = sign * math.radians(phi)
        out.append(float(position_error(model.predict(theta), arm.position(theta)).mean() * 1000))
    return list(angles_deg), out


def _check_args(parser: argparse.ArgumentParser, args) -> None:
    """Refuse bad options before any work (``parser.error``: usage line, message, exit status 2)."""
    if args.samples < 1:
        parser.error(f"--samples must be a positive number of training samples, got {args.samples}")
    if not (math.isfinite(args.noise_deg) and args.noise_deg >= 0):
        parser.error(f"--noise-deg must be a finite standard deviation >= 0 (degrees), got {args.noise_deg}")
    if not (math.isfinite(args.mlp_seconds) and args.mlp_seconds > 0):
        parser.error(f"--mlp-seconds must be a positive time budget in seconds for the MLP, got {args.mlp_seconds}")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="kbm quickstart", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/quickstart", help="output prefix for .json and .png")
    p.add_argument("--samples", type=int, default=3 * 3**DOF)
    p.add_argument("--noise-deg", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mlp-seconds", type=float, default=30.0, help="time budget of the MLP")
    p.add_argument("--no-plot", action="store_true")
    args = p.parse_args(argv)
    _check_args(p, args)

    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(args.seed)
    arm = thesis_arm(DOF, dtype=torch.float64)
    sigma = math.radians(args.noise_deg)
    theta = sample_intra(args.samples, DOF, DELTA, generator=gen, dtype=torch.float64)
    noisy = joint_noise(theta, sigma, generator=gen)
    x = arm.position(noisy)  # what the robot's camera sees; theta is what its encoders report
    test = {
        "interpolation": sample_intra(5000, DOF, DELTA, generator=gen, dtype=torch.float64),
        "extrapolation": sample_extra(5000, DOF, DELTA, generator=gen, dtype=torch.float64),
    }
    truth = {k: arm.position(v) for k, v in test.items()}
    noise_err = errors_mm(arm.position(theta), x)
    per_coord_noise = float((arm.position(theta) - x).abs().mean())  # metres, for PLS-1's e_max
    print(f"6R thesis arm, {args.samples} samples in Theta_intra(45 deg), joint noise {args.noise_deg} deg")
    print(f"position error caused by the noise itself: mean {noise_err['mean']:.1f} mm, rms {noise_err['rms']:.1f} mm")

    learners = {
        "KBM LLMS": lambda: KBM(DOF, 3, dtype=torch.float64).fit(theta, x),
        "KBM ridge (trig, 1e-4)": lambda: KBM(DOF, 3, dtype=torch.float64).fit(theta, x, ridge=1e-4),
        "KBM PLS-1 (e_max = noise)": lambda: KBM(DOF, 3, dtype=torch.float64).fit(
            theta, x, method="pls", e_max=per_coord_noise
        ),
        "MLP 2x128": lambda: MLPRegressor(hidden=128, seed=args.seed, time_limit=args.mlp_seconds).fit(theta, x),
    }
    results, models = {}, {}
    for name, make in learners.items():
        print(f"fitting {name} ...", flush=True)
        t0 = time.perf_counter()
        model = make()
        fit_s = time.perf_counter() - t0
        models[name] = model
        results[name] = {"fit_seconds": fit_s, **{k: errors_mm(model.predict(v), truth[k]) for k, v in test.items()}}
        if isinstance(model, MLPRegressor):
            results[name]["epochs"] = model.epochs_run

    header = f"{'learner':28s} {'fit [s]':>8s} {'interp mean':>12s} {'interp rms':>11s} {'extrap mean':>12s} {'extrap rms':>11s}"
    print("\nend-effector position error [mm] on noise-free test sets")
    print(header)
    print("-" * len(header))
    print(f"{'(joint noise itself)':28s} {'':>8s} {noise_err['mean']:12.1f} {noise_err['rms']:11.1f}")
    for name, r in results.items():
        i, e = r["interpolation"], r["extrapolation"]
        print(
            f"{name:28s} {r['fit_seconds']:8.2f} {i['mean']:12.1f} {i['rms']:11.1f} {e['mean']:12.1f} {e['rms']:11.1f}"
        )

    summary = {
        "setup": {
            "dof": DOF,
            "samples": args.samples,
            "noise_deg": args.noise_deg,
            "train_box_deg": 45,
            "seed": args.seed,
        },
        "noise_induced_error_mm": noise_err,
        "learners": results,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    if not args.no_plot:
        sweeps = {
            name: one_joint_sweep(m, arm, torch.Generator().manual_seed(args.seed + 1)) for name, m in models.items()
        }
        summary["one_joint_sweep_mean_error_mm"] = {k: dict(zip(*v)) for k, v in sweeps.items()}
        _plot(sweeps, noise_err["mean"], args, f"{args.out}.png")
        print(f"\nplot: {args.out}.png")
    with open(f"{args.out}.json", "w") as f:
        json.dump(summary, f, indent=2)
    print(f"numbers: {args.out}.json  (total {time.perf_counter() - t_start:.0f} s)")
    return summary


def _plot(sweeps, noise_mm, args, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is an optional extra
        print("matplotlib not installed (pip install 'kbm_torch[plot]'): no plot")
        return
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, (w, e) in sweeps.items():
        ax.plot(w, e, label=name, lw=2 if name.startswith("KBM") else 1.5, ls="-" if name.startswith("KBM") else "--")
    ax.axvspan(0, 45, color="0.9", label="training box |theta_j| <= 45 deg")
    ax.axvspan(45, 135, color="0.96", label="thesis extrapolation set (eq. 6.5)")
    ax.axhline(noise_mm, color="k", lw=0.8, ls=":", label=f"error caused by {args.noise_deg:g} deg joint noise")
    ax.set_yscale("log")
    ax.set_xlabel("|theta| of one joint [deg] (the other joints inside the training box)")
    ax.set_ylabel("mean position error [mm]")
    ax.set_title(f"6R arm learned from {args.samples} noisy samples (noise-free test)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
