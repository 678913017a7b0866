"""Robust fitting (issue 13): 1 % gross outliers (+10 m) against plain and robust learners on the thesis arm.

Run from the repository root::

    python benchmarks/bench_robust.py            # 6R thesis arm: batch 4 x 3^6 samples, NLMS 1e5 samples (~2 min, 2 cores)
    python benchmarks/bench_robust.py --quick    # 4R thesis arm, fewer samples (smoke run, seconds)
    python benchmarks/bench_robust.py --threads 1 --out /tmp/robust

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.

What is measured (float64, seeded):

- data: training angles uniform in ``+-45 deg`` per joint; targets ``thesis_arm(dof).position(theta + n)``
  with joint noise ``n ~ N(0, (2 deg)^2)`` per joint (thesis ch. 6), the model trained on the *commanded*
  ``theta``; outliers: a random 1 % of the samples get ``+10 m`` on x (``one``) or on all three
  coordinates (``all``); ``clean`` has none. Batch and incremental use separate sample sets.
- learners: batch ``fit`` (plain LLMS), ``fit(loss="huber")``, ``fit(loss="tukey")`` (IRLS, MAD threshold);
  incremental ``partial_fit(lr=0.5)`` (plain NLMS) and ``partial_fit(lr=0.5, loss="huber")`` (clipped
  NLMS, running-median scale), one pass over the samples in order from a zero model: 1e5 updates in
  full mode as in the issue, 3000 in quick mode.
- error: mean (and max) Euclidean distance of the prediction to the *noise-free* position on test angles
  uniform in ``+-45 deg``.
- targets: ``robust error with outliers / plain error on clean data <= 2`` for every robust learner and
  outlier mode (the denominator is the plain learner on the clean data, not the robust one).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import torch

from kbm_torch import KBM
from kbm_torch.robots import thesis_arm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import environment, log_checks, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "robust"
F64 = torch.float64
TARGET_RATIO = 2.0
MODES = ("clean", "one", "all")


def settings(quick: bool) -> dict:
    common = dict(train_deg=45.0, joint_noise_deg=2.0, outlier_fraction=0.01, outlier_m=10.0, lr=0.5)
    if quick:
        return dict(common, dof=4, batch_factor=4, n_incremental=3000, n_test=500)
    return dict(common, dof=6, batch_factor=4, n_incremental=100000, n_test=2000)


def uniform(n: int, dof: int, deg: float, gen: torch.Generator) -> torch.Tensor:
    return (2 * torch.rand(n, dof, generator=gen, dtype=F64) - 1) * math.radians(deg)


def make_data(arm, n: int, cfg: dict, gen: torch.Generator) -> dict:
    """Commanded angles, noisy targets and the three outlier variants (same samples, same noise)."""
    theta = uniform(n, arm.dof, cfg["train_deg"], gen)
    x = arm.position(theta + torch.randn(n, arm.dof, generator=gen, dtype=F64) * math.radians(cfg["joint_noise_deg"]))
    k = int(round(cfg["outlier_fraction"] * n))
    idx = torch.randperm(n, generator=gen)[:k]
    one, all_ = x.clone(), x.clone()
    one[idx, 0] += cfg["outlier_m"]
    all_[idx] += cfg["outlier_m"]
    return dict(theta=theta, targets=dict(clean=x, one=one, all=all_), n_outliers=k)


def _timed(fn):
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn()
    return out, time.perf_counter() - start, [f"{type(w.message).__name__}: {w.message}" for w in caught]


def err(model: KBM, test: torch.Tensor, truth: torch.Tensor) -> dict:
    with torch.no_grad():
        e = (model.predict(test) - truth).norm(dim=1)
    return dict(mean_m=float(e.mean()), max_m=float(e.max()))


def run(cfg: dict, gen: torch.Generator, log) -> dict:
    dof = cfg["dof"]
    arm = thesis_arm(dof, dtype=F64)
    test = uniform(cfg["n_test"], dof, cfg["train_deg"], gen)
    truth = arm.position(test)
    batch = make_data(arm, cfg["batch_factor"] * 3**dof, cfg, gen)
    inc = make_data(arm, cfg["n_incremental"], cfg, gen)
    learners = {
        "batch_plain": lambda t, x: KBM(dof, 3, dtype=F64).fit(t, x),
        "batch_huber": lambda t, x: KBM(dof, 3, dtype=F64).fit(t, x, loss="huber"),
        "batch_tukey": lambda t, x: KBM(dof, 3, dtype=F64).fit(t, x, loss="tukey"),
        "nlms_plain": lambda t, x: KBM(dof, 3, dtype=F64).partial_fit(t, x, lr=cfg["lr"]),
        "nlms_huber": lambda t, x: KBM(dof, 3, dtype=F64).partial_fit(t, x, lr=cfg["lr"], loss="huber"),
    }
    results = {}
    for name, fn in learners.items():
        data = batch if name.startswith("batch") else inc
        results[name] = {}
        for mode in MODES:
            model, secs, caught = _timed(lambda: fn(data["theta"], data["targets"][mode]))
            r = dict(err(model, test, truth), fit_s=secs, warnings=caught)
            info = model.fit_info_
            if getattr(info, "method", None) == "irls":
                r.update(
                    n_iter=info.n_iter,
                    converged=info.converged,
                    scale_m=info.scale,
                    threshold_m=info.threshold,
                    n_downweighted=info.n_downweighted,
                )
            if name == "nlms_huber":
                r.update(final_threshold_m=model.robust_scale_.threshold)
            results[name][mode] = r
            log(
                f"{name:12s} {mode:5s}: mean {r['mean_m'] * 1e3:9.3f} mm, max {r['max_m'] * 1e3:9.3f} mm ({secs:.1f} s)"
            )
    return dict(
        dof=dof,
        n_batch=batch["theta"].shape[0],
        n_incremental=inc["theta"].shape[0],
        n_outliers_batch=batch["n_outliers"],
        n_outliers_incremental=inc["n_outliers"],
        results=results,
    )


def checks(record: dict) -> list[dict]:
    res = record["run"]["results"]
    out = []
    for robust, plain in (("batch_huber", "batch_plain"), ("batch_tukey", "batch_plain"), ("nlms_huber", "nlms_plain")):
        clean = res[plain]["clean"]["mean_m"]
        for mode in ("one", "all"):
            ratio = res[robust][mode]["mean_m"] / clean
            out.append(
                dict(
                    target=f"{robust}, 1 % outliers (+10 m, {mode}): mean error <= {TARGET_RATIO:g} x {plain} clean",
                    measured=f"{res[robust][mode]['mean_m'] * 1e3:.3g} mm / {clean * 1e3:.3g} mm = {ratio:.3g}",
                    ratio=ratio,
                    ok=ratio <= TARGET_RATIO,
                )
            )
    return out


def markdown(record: dict) -> str:
    env, cfg, r = record["environment"], record["settings"], record["run"]
    cmd = (
        "python benchmarks/bench_robust.py"
        + (" --quick" if record["quick"] else "")
        + (f" --threads {record['threads_set']}" if record.get("threads_set") is not None else "")
    )
    lines = [
        "# Robust fitting: 1 % gross outliers, plain vs Huber / Tukey",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s (seed {record['seed']}), float64. Thesis arm {r['dof']}R; "
        f"training angles uniform in +-{cfg['train_deg']:g} deg, targets = true positions at the angles plus "
        f"N(0, ({cfg['joint_noise_deg']:g} deg)^2) joint noise, learned against the commanded angles. Outliers: "
        f"{cfg['outlier_fraction'] * 100:g} % of the samples +{cfg['outlier_m']:g} m on x (`one`) or on x, y, z (`all`). "
        f"Batch: {r['n_batch']} samples ({r['n_outliers_batch']} outliers); incremental: one NLMS pass (lr "
        f"{cfg['lr']:g}) over {r['n_incremental']} samples ({r['n_outliers_incremental']} outliers). Error: distance to the noise-free position on {cfg['n_test']} test angles "
        f"in +-{cfg['train_deg']:g} deg.",
        "",
        f"Machine: {env['cpu']}, {env['cores']} cores, torch threads {env['torch_num_threads']}; python {env['python']}, "
        f"torch {env['torch']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}"
        + (f", {len(env['package_dirty_files'])} uncommitted package files" if env["package_dirty_files"] else "")
        + ").",
        "",
        "| learner | data | mean err (mm) | max err (mm) | fit (s) | IRLS iter | downweighted | threshold (mm) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, per in r["results"].items():
        for mode, e in per.items():
            thr = e.get("threshold_m", e.get("final_threshold_m"))
            lines.append(
                f"| {name} | {mode} | {e['mean_m'] * 1e3:.4g} | {e['max_m'] * 1e3:.4g} | {e['fit_s']:.3g} | "
                f"{e.get('n_iter', '')} | {e.get('n_downweighted', '')} | "
                f"{'' if thr is None else f'{thr * 1e3:.3g}'} |"
            )
    warned = [f"{n} {m}: {w}" for n, per in r["results"].items() for m, e in per.items() for w in e["warnings"]]
    lines += ["", "Warnings during the fits: " + ("; ".join(warned) if warned else "none") + "."]
    lines += ["", "## Targets", ""]
    lines += [f"- **{'PASS' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}" for c in record["checks"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="4R thesis arm, fewer samples (smoke run)")
    p.add_argument(
        "--out",
        default=None,
        help="output prefix: PREFIX.json and PREFIX.md "
        "(default benchmarks/results/robust, or robust_quick with --quick)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = settings(args.quick)
    out = Path(args.out) if args.out else DEFAULT_OUT.with_name("robust_quick" if args.quick else "robust")
    out.parent.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    gen = torch.Generator().manual_seed(args.seed)
    start = time.perf_counter()
    record = dict(
        quick=args.quick,
        seed=args.seed,
        settings=cfg,
        threads_set=args.threads,
        environment=environment(),
        target_ratio=TARGET_RATIO,
        run=run(cfg, gen, log),
    )
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    json_path, md_path = write_record(record, out, markdown(record))
    log_checks(record["checks"], log, ok="PASS")
    log(f"wrote {json_path} and {md_path} ({record['total_s']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
