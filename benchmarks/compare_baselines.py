"""Every baseline against the KBM on the thesis's main task; prints a table and writes JSON.

Task (thesis ch. 6.1.1, as in :mod:`kbm_torch.quickstart`): ``thesis_arm(6)``, training angles uniform
in Theta_intra(45 deg) (eq. 6.2), Gaussian joint noise on the training angles (eq. 6.4, default
2 deg), noise-free test sets in Theta_intra(45 deg) (interpolation) and Theta_extra(45 deg)
(eq. 6.5, extrapolation); mean / RMS end-effector position error in mm and fit seconds.

The DH calibration is given nominal parameters that differ from the simulated arm by Gaussian
errors of ``--dh-error-mm`` (a, d) and ``--dh-error-deg`` (alpha, offset), as a datasheet would;
the row "(nominal DH, uncalibrated)" is that starting model.

    python benchmarks/compare_baselines.py [--samples 2187] [--noise-deg 2] [--seed 0]
        [--only gp,psom+] [--gp-restarts 2] [--mlp-seconds 60] [--out out/baselines_compare.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import torch

from kbm_torch.baselines import BASELINES, make_baseline, perturbed
from kbm_torch.data import joint_noise, sample_extra, sample_intra
from kbm_torch.metrics import error_summary, position_error_mm
from kbm_torch.models import KBM
from kbm_torch.robots import thesis_arm

DOF = 6
DELTA = math.radians(45)


def errors_mm(pred: torch.Tensor, truth: torch.Tensor) -> dict:
    """Mean / RMS / max end-effector position error in mm of ``(n, 3)`` positions in metres."""
    return error_summary(position_error_mm(pred, truth))


class _KBMAdapter:
    """A KBM fit as a Regressor (for the reference rows)."""

    def __init__(self, name: str, **fit_options):
        self.name, self.fit_options = name, fit_options

    def fit(self, theta, x):
        t0 = time.perf_counter()
        self.model = KBM(theta.shape[-1], x.shape[-1], dtype=theta.dtype).fit(theta, x, **self.fit_options)
        self.fit_seconds_ = time.perf_counter() - t0
        self.params_ = dict(self.fit_options)
        return self

    def predict(self, theta):
        return self.model.predict(theta)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python benchmarks/compare_baselines.py", description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=3 * 3**DOF)
    p.add_argument("--noise-deg", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-samples", type=int, default=5000)
    p.add_argument("--only", default=",".join(BASELINES), help="comma-separated baseline names")
    p.add_argument("--gp-restarts", type=int, default=2)
    p.add_argument("--mlp-seconds", type=float, default=60.0)
    p.add_argument("--dh-error-mm", type=float, default=5.0)
    p.add_argument("--dh-error-deg", type=float, default=1.0)
    p.add_argument("--no-kbm", action="store_true", help="skip the KBM reference rows")
    p.add_argument("--out", default="out/baselines_compare.json")
    args = p.parse_args(argv)

    gen = torch.Generator().manual_seed(args.seed)
    arm = thesis_arm(DOF, dtype=torch.float64)
    theta = sample_intra(args.samples, DOF, DELTA, generator=gen, dtype=torch.float64)
    x = arm.position(joint_noise(theta, math.radians(args.noise_deg), generator=gen))
    test = {
        "interpolation": sample_intra(args.test_samples, DOF, DELTA, generator=gen, dtype=torch.float64),
        "extrapolation": sample_extra(args.test_samples, DOF, DELTA, generator=gen, dtype=torch.float64),
    }
    truth = {k: arm.position(v) for k, v in test.items()}
    nominal = perturbed(
        arm.dh,
        args.dh_error_mm / 1000,
        math.radians(args.dh_error_deg),
        generator=torch.Generator().manual_seed(args.seed + 1),
    )

    options = {
        "mlp": dict(seed=args.seed, time_limit=args.mlp_seconds),
        "gp": dict(n_restarts_optimizer=args.gp_restarts, seed=args.seed),
        "gmr": dict(seed=args.seed),
        "psom+": dict(seed=args.seed),
        "dh_calibration": dict(nominal=nominal),
    }
    learners = {}
    if not args.no_kbm:
        learners["KBM LLMS"] = _KBMAdapter("kbm_llms")
        learners["KBM ridge (trig, 1e-4)"] = _KBMAdapter("kbm_ridge", ridge=1e-4)
    for name in [n.strip() for n in args.only.split(",") if n.strip()]:
        if name not in BASELINES:
            p.error(f"unknown baseline {name!r}; expected some of {sorted(BASELINES)}")
        learners[name] = make_baseline(name, **options[name])

    print(
        f"6R thesis arm, {args.samples} samples in Theta_intra(45 deg), joint noise {args.noise_deg} deg; "
        f"test: {args.test_samples} noise-free samples per set"
    )
    results = {}
    for label, model in learners.items():
        print(f"fitting {label} ...", flush=True)
        model.fit(theta, x)
        results[label] = {
            "fit_seconds": model.fit_seconds_,
            **{k: errors_mm(model.predict(v), truth[k]) for k, v in test.items()},
            "params": _short(model.params_),
        }
        if label == "dh_calibration":
            results["(nominal DH, uncalibrated)"] = {
                "fit_seconds": 0.0,
                **{k: errors_mm(model.nominal_positions(v), truth[k]) for k, v in test.items()},
            }

    header = f"{'learner':28s} {'fit [s]':>8s} {'interp mean':>12s} {'interp rms':>11s} {'extrap mean':>12s} {'extrap rms':>11s}"
    print("\nend-effector position error [mm] on noise-free test sets")
    print(header)
    print("-" * len(header))
    for label, r in results.items():
        i, e = r["interpolation"], r["extrapolation"]
        print(
            f"{label:28s} {r['fit_seconds']:8.2f} {i['mean']:12.2f} {i['rms']:11.2f} {e['mean']:12.2f} {e['rms']:11.2f}"
        )
    summary = {
        "setup": {
            "dof": DOF,
            "samples": args.samples,
            "noise_deg": args.noise_deg,
            "train_box_deg": 45,
            "seed": args.seed,
            "test_samples": args.test_samples,
            "dh_error_mm": args.dh_error_mm,
            "dh_error_deg": args.dh_error_deg,
            "torch_threads": torch.get_num_threads(),
        },
        "learners": results,
    }
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(summary, f, indent=2)
    print(f"numbers: {args.out}")
    return summary


def _short(params: dict) -> dict:
    """``params_`` without the long arrays (priors, singular values, knots)."""
    drop = {"priors", "knots_rad", "singular_values"}
    out = {}
    for k, v in params.items():
        if k in drop:
            continue
        if isinstance(v, dict):
            v = {kk: vv for kk, vv in v.items() if kk not in drop}
        out[k] = v
    return out


if __name__ == "__main__":
    main()
