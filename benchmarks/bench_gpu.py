"""Throughput and latency of kbm_torch on one device (a GPU, or the CPU): predict against
pytorch-kinematics FK, big fits, NLMS / RLS updates, batched IK and DBM predict.

Run from the repository root::

    python benchmarks/bench_gpu.py --device cuda           # full run on the first GPU
    python benchmarks/bench_gpu.py --device cpu --quick    # small sizes, well under a minute (smoke run)
    python benchmarks/bench_gpu.py --device cuda --out /tmp/gpu_h100

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.
Results: ``PREFIX.json`` and ``PREFIX.md`` (default ``benchmarks/results/gpu_<device type>``, ``_quick``
appended with ``--quick``), with the device's name (``torch.cuda.get_device_name`` or the CPU model).
Every baseline is measured in the same run, on the same device, dtype and data as the number it is
compared with. Timings: median (and min / max) of ``repeats`` calls after one warm-up call, each call
bracketed by ``torch.cuda.synchronize`` on CUDA (wall time of the whole call, Python included).

Sections:

1. ``predict``: the Franka Panda (``kbm_torch.robots.panda``, 7 joints). A ``KBM(7, 12)`` fitted
   exactly to the rows of ``[R | p]`` against ``robot.chain.forward_kinematics(theta).get_matrix()``
   (pytorch-kinematics, the chain moved to the same device and dtype) on the same N configurations
   uniform inside the joint limits, float32 and float64. ``ratio`` = time(KBM) / time(pk); target < 1.
   ``max_abs_error`` = largest difference between the KBM's 12 outputs and pk's matrix entries over the
   whole batch (pk's URDF origins are float32-rounded, ~2e-8 m, so float64 agrees to ~1e-7, not 1e-12).
2. ``fit``: ``KBM(dof, 3).fit(theta, x)`` of the thesis arm (``thesis_arm(dof)``, positions) on N samples
   uniform on the circle (default 1e6 at dof 6 and 7; the fit accumulates in float64 whatever the model
   dtype), with the held-out maximum error (exact fit: ~1e-9 m in float64).
3. ``incremental``: latency of one ``partial_fit`` call on one sample, NLMS (``lr=0.5``) and RLS
   (``method="rls"`` after ``set_prior``), per call synchronised: median and 99th percentile (µs).
4. ``ik``: ``kbm_torch.ik.solve_ik`` on the exact Panda ``KBM(7, 12)`` and on the ``Robot``, against
   ``pytorch_kinematics.PseudoInverseIK`` on the robot's chain, float64, on the same reachable targets,
   the same R starts per target and at most ``max_iter`` iterations; success = < 1 mm and < 1 deg on the
   true robot. ``ratio`` = time / PseudoInverseIK's time.
5. ``dbm``: ``DBM(dof)`` of the Panda's first ``dof`` joints fitted exactly (``method="lstsq"``, 3 P
   samples) to Pinocchio's rigid-body torques (q within +-45 deg, qd +-0.25 rad/s, qdd +-1 rad/s^2, the
   thesis's ranges); predict throughput at N samples, float32 and float64, against Pinocchio's RNEA
   (``robot.inverse_dynamics``, a CPU loop over samples; timed on ``pinocchio_samples`` samples and given
   per sample). Needs Pinocchio (the ``dynamics`` extra); without it the section records why it is missing.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

import kbm_torch
from kbm_torch import DBM, KBM
from kbm_torch.ik import solve_ik
from kbm_torch.robots import panda, thesis_arm
from kbm_torch.solvers import BayesHyper
from kbm_torch.transforms import pose_error

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_name, git, log_checks, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results"
DTYPES = {"float32": torch.float32, "float64": torch.float64}
SUCCESS_POSITION_M, SUCCESS_ROTATION_DEG = 1e-3, 1.0  # IK success on the true robot
SOLVER_POSITION_TOL, SOLVER_ROTATION_TOL = 1e-4, math.radians(0.1)
DBM_RANGES = (math.pi / 4, 0.25, 1.0)  # |q|, |qd|, |qdd| bounds of the DBM samples
PREDICT_RATIO_TARGET = 1.0


def settings(quick: bool, device: torch.device) -> dict:
    if quick:
        return dict(
            predict_sizes=[1_000, 10_000],
            fit_dofs=[4, 5],
            fit_samples=5_000,
            fit_repeats=1,
            incremental_dofs=[4, 5],
            incremental_calls=20,
            ik_targets=20,
            ik_restarts=2,
            ik_max_iter=50,
            ik_fit_samples=3**7 + 500,
            dbm_dof=3,
            dbm_sizes=[1_000, 10_000],
            pinocchio_samples=200,
            repeats=2,
        )
    big = device.type == "cuda"  # 1e7 configurations (pk: ~1.3 GB per float64 frame) only on a GPU
    return dict(
        predict_sizes=[100_000, 1_000_000, 10_000_000] if big else [100_000, 1_000_000],
        fit_dofs=[6, 7],
        fit_samples=1_000_000,
        fit_repeats=3,
        incremental_dofs=[6, 7],
        incremental_calls=200,
        ik_targets=1000,
        ik_restarts=8,
        ik_max_iter=100,
        ik_fit_samples=2 * 3**7,
        dbm_dof=4,
        dbm_sizes=[100_000, 1_000_000, 10_000_000] if big else [100_000, 1_000_000],
        pinocchio_samples=2000,
        repeats=5,
    )


# ---------------------------------------------------------------------------- timing helpers
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, repeats: int) -> tuple[dict, object]:
    """``{"median", "min", "max", "all"}`` seconds of ``repeats`` synchronised calls after a warm-up, and
    the last call's result."""
    out = fn()  # warm-up: kernels compiled / cached, allocator primed
    sync(device)
    times = []
    for _ in range(max(1, repeats)):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return dict(median=statistics.median(times), min=min(times), max=max(times), all=times), out


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))]


def uniform_in_limits(lim: torch.Tensor, shape, gen: torch.Generator, dtype, device) -> torch.Tensor:
    """``(*shape, dof)`` uniform inside ``lim``, drawn on the CPU in float64 (same draw on every device)."""
    lo, hi = lim[:, 0].cpu().double(), lim[:, 1].cpu().double()
    u = torch.rand(*shape, lim.shape[0], generator=gen, dtype=torch.float64)
    return (lo + u * (hi - lo)).to(dtype=dtype, device=device)


def pose_features(robot, theta: torch.Tensor) -> torch.Tensor:
    """Rows of ``[R | p]`` (12 features) of the robot's own (float64-exact) forward kinematics."""
    return robot.pose(theta)[..., :3, :].reshape(*theta.shape[:-1], 12)


def free_memory(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()


# ---------------------------------------------------------------------------- sections
def predict_row(name: str, model: KBM, chain, theta: torch.Tensor, cfg: dict, device: torch.device) -> dict:
    """KBM predict against pk FK on the same ``theta`` (their outputs are freed on return)."""
    n = theta.shape[0]
    t_pk, m_pk = timed(lambda: chain.forward_kinematics(theta).get_matrix(), device, cfg["repeats"])
    t_kbm, out = timed(lambda: model.predict(theta), device, cfg["repeats"])
    return dict(
        dtype=name,
        n=n,
        kbm_s=t_kbm,
        pk_s=t_pk,
        kbm_per_s=n / t_kbm["median"],
        pk_per_s=n / t_pk["median"],
        ratio=t_kbm["median"] / t_pk["median"],
        max_abs_error=float((out - m_pk[:, :3, :].reshape(n, 12)).abs().max()),
    )


def bench_predict(cfg, device, gen, log) -> list[dict]:
    robot64 = panda(dtype=torch.float64, device=device)
    lim = robot64.joint_limits
    theta_fit = uniform_in_limits(lim, (3 * 3**7,), gen, torch.float64, device)
    features = pose_features(robot64, theta_fit)
    rows = []
    for name, dtype in DTYPES.items():
        robot = panda(dtype=dtype, device=device)
        chain = robot.chain  # the pytorch-kinematics chain, .to(dtype=dtype, device=device)
        model = KBM(7, 12, joint_limits=lim, dtype=dtype, device=device).fit(theta_fit.to(dtype), features.to(dtype))
        for n in cfg["predict_sizes"]:
            rows.append(predict_row(name, model, chain, uniform_in_limits(lim, (n,), gen, dtype, device), cfg, device))
            r = rows[-1]
            log(
                f"  predict {name} n={n:.0e}: KBM {r['kbm_s']['median'] * 1e3:.3g} ms, pk {r['pk_s']['median'] * 1e3:.3g} "
                f"ms, ratio {r['ratio']:.3g}, max |KBM - pk| {r['max_abs_error']:.2g}"
            )
            free_memory(device)
    return rows


def bench_fit(cfg, device, gen, log) -> list[dict]:
    rows = []
    for dof in cfg["fit_dofs"]:
        arm = thesis_arm(dof, dtype=torch.float64, device=device)
        lim = torch.tensor([[-math.pi, math.pi]] * dof, dtype=torch.float64)
        theta = uniform_in_limits(lim, (cfg["fit_samples"],), gen, torch.float64, device)
        x = arm.position(theta)
        held = uniform_in_limits(lim, (10_000,), gen, torch.float64, device)
        for name, dtype in DTYPES.items():
            t, xt = theta.to(dtype), x.to(dtype)
            t_fit, model = timed(lambda: KBM(dof, 3, dtype=dtype, device=device).fit(t, xt), device, cfg["fit_repeats"])
            err = float((model.predict(held.to(dtype)).double() - arm.position(held)).abs().max())
            rows.append(
                dict(
                    dof=dof,
                    dtype=name,
                    n=cfg["fit_samples"],
                    n_parameters=3**dof,
                    fit_s=t_fit,
                    samples_per_s=cfg["fit_samples"] / t_fit["median"],
                    heldout_max_error_m=err,
                )
            )
            log(
                f"  fit dof {dof} {name} n={cfg['fit_samples']:.0e}: {t_fit['median']:.3g} s, held-out max err {err:.2g} m"
            )
        free_memory(device)
    return rows


def _latencies(fn, samples, device) -> list[float]:
    fn(*samples[0])  # warm-up
    sync(device)
    out = []
    for theta_i, x_i in samples[1:]:
        sync(device)
        t0 = time.perf_counter()
        fn(theta_i, x_i)
        sync(device)
        out.append(time.perf_counter() - t0)
    return out


def bench_incremental(cfg, device, gen, log) -> list[dict]:
    rows = []
    calls = cfg["incremental_calls"]
    for dof in cfg["incremental_dofs"]:
        arm = thesis_arm(dof, dtype=torch.float64, device=device)
        lim = torch.tensor([[-math.pi, math.pi]] * dof, dtype=torch.float64)
        for name, dtype in DTYPES.items():
            theta = uniform_in_limits(lim, (calls + 1,), gen, dtype, device)
            x = arm.position(theta.double()).to(dtype)
            samples = [(theta[i], x[i]) for i in range(calls + 1)]
            model = KBM(dof, 3, dtype=dtype, device=device).init_from(lambda t: arm.position(t.double()).to(dtype))
            nlms = _latencies(lambda t, y: model.partial_fit(t, y, lr=0.5), samples, device)
            hyper = BayesHyper(
                torch.ones(dof, dtype=torch.float64),
                torch.ones(3, dtype=torch.float64),
                torch.full((3,), 1e-3, dtype=torch.float64),
            )
            model.set_prior(hyper.to(device=device))
            rls = _latencies(lambda t, y: model.partial_fit(t, y, method="rls"), samples, device)
            for method, lat in (("nlms", nlms), ("rls", rls)):
                us = [s * 1e6 for s in lat]
                rows.append(
                    dict(
                        dof=dof,
                        dtype=name,
                        method=method,
                        calls=len(us),
                        median_us=statistics.median(us),
                        p99_us=percentile(us, 99),
                        max_us=max(us),
                    )
                )
                log(
                    f"  partial_fit {method} dof {dof} {name}: median {rows[-1]['median_us']:.3g} us, "
                    f"p99 {rows[-1]['p99_us']:.3g} us"
                )
            free_memory(device)
    return rows


def bench_ik(cfg, device, gen, log) -> dict:
    import pytorch_kinematics as pk

    robot = panda(dtype=torch.float64, device=device)
    lim = robot.joint_limits
    theta_fit = uniform_in_limits(lim, (cfg["ik_fit_samples"],), gen, torch.float64, device)
    model = KBM(7, 12, joint_limits=lim, dtype=torch.float64, device=device).fit(
        theta_fit, pose_features(robot, theta_fit)
    )
    n, r = cfg["ik_targets"], cfg["ik_restarts"]
    targets = robot.pose(uniform_in_limits(lim, (n,), gen, torch.float64, device))
    starts = uniform_in_limits(lim, (n, r), gen, torch.float64, device)

    def ours(m):
        return lambda: (
            solve_ik(
                m,
                targets,
                seeds=starts,
                restarts=0,
                max_iter=cfg["ik_max_iter"],
                position_tolerance=SOLVER_POSITION_TOL,
                rotation_tolerance=SOLVER_ROTATION_TOL,
            ).theta
        )

    pk_solver = pk.PseudoInverseIK(
        robot.chain,
        max_iterations=cfg["ik_max_iter"],
        num_retries=r,
        joint_limits=lim,
        early_stopping_any_converged=True,
        pos_tolerance=SOLVER_POSITION_TOL,
        rot_tolerance=SOLVER_ROTATION_TOL,
        lr=1.0,
    )
    pk_solver.initial_config = starts  # the same starts as solve_ik's seeds, (N, R, dof)

    def pk_ik():
        sol = pk_solver.solve(pk.Transform3d(matrix=targets))
        # per target the retry the solver itself ranks best: a converged one, else the smallest error
        score = (~sol.converged).to(sol.err_pos.dtype) * 1e6 + sol.err_pos + 0.2 * sol.err_rot
        return sol.solutions[torch.arange(n, device=targets.device), score.argmin(dim=1)]

    rows = []
    for name, fn in (("PseudoInverseIK", pk_ik), ("solve_ik Robot", ours(robot)), ("solve_ik KBM(7, 12)", ours(model))):
        t, theta = timed(fn, device, cfg["repeats"])
        pe, re = pose_error(robot.pose(theta), targets)
        ok = (pe < SUCCESS_POSITION_M) & (re < math.radians(SUCCESS_ROTATION_DEG))
        rows.append(dict(solver=name, time_s=t, success_true=float(ok.double().mean()), n_success=int(ok.sum())))
    for row in rows:
        row["ratio"] = row["time_s"]["median"] / rows[0]["time_s"]["median"]
        log(
            f"  IK {row['solver']}: {row['time_s']['median']:.3g} s, success {row['success_true']:.1%}, "
            f"ratio {row['ratio']:.3g}"
        )
    return dict(n_targets=n, restarts=r, max_iter=cfg["ik_max_iter"], fit_samples=cfg["ik_fit_samples"], rows=rows)


def bench_dbm(cfg, device, gen, log) -> dict:
    try:
        import pinocchio  # noqa: F401
    except ImportError as err:
        return dict(skipped=f"needs Pinocchio (pip install 'kbm_torch[dynamics]'): {err}")
    dof = cfg["dbm_dof"]
    robot = panda(end_link=f"panda_link{dof}", dtype=torch.float64)  # Pinocchio works on the CPU
    bound = torch.tensor(DBM_RANGES, dtype=torch.float64)[:, None, None]

    def draw(n):
        return tuple(bound * (2 * torch.rand(3, n, dof, generator=gen, dtype=torch.float64) - 1))

    n_fit = 3 * DBM(dof).n_parameters
    fit_in, held_in = draw(n_fit), draw(2000)
    tau_fit, tau_held = robot.inverse_dynamics(*fit_in), robot.inverse_dynamics(*held_in)
    pin_in = draw(cfg["pinocchio_samples"])
    t_pin, _ = timed(lambda: robot.inverse_dynamics(*pin_in), torch.device("cpu"), 1)
    pin_per_sample = t_pin["median"] / cfg["pinocchio_samples"]
    rows, fits = [], []
    for name, dtype in DTYPES.items():
        on = lambda ts: tuple(t.to(dtype=dtype, device=device) for t in ts)
        sync(device)
        t0 = time.perf_counter()
        model = DBM(dof, dtype=dtype, device=device).fit(
            *on(fit_in), tau_fit.to(dtype=dtype, device=device), method="lstsq"
        )
        sync(device)
        fit_s = time.perf_counter() - t0
        err = float((model.predict(*on(held_in)).double().cpu() - tau_held).abs().max() / tau_held.abs().max())
        fits.append(dict(dtype=name, n=n_fit, fit_s=fit_s, heldout_max_rel_error=err))
        log(f"  DBM({dof}) fit {name}: {n_fit} samples, {fit_s:.3g} s, held-out max rel err {err:.2g}")
        for n in cfg["dbm_sizes"]:
            q, qd, qdd = on(draw(n))
            t, _ = timed(lambda: model.predict(q, qd, qdd), device, cfg["repeats"])
            per = t["median"] / n
            rows.append(dict(dtype=name, n=n, predict_s=t, per_s=1 / per, ratio_vs_pinocchio=per / pin_per_sample))
            log(f"  DBM({dof}) predict {name} n={n:.0e}: {t['median'] * 1e3:.3g} ms, {1 / per:.3g} /s")
            free_memory(device)
    return dict(
        dof=dof,
        n_parameters=DBM(dof).n_parameters,
        pinocchio_s_per_sample=pin_per_sample,
        pinocchio_samples=cfg["pinocchio_samples"],
        fits=fits,
        rows=rows,
    )


# ---------------------------------------------------------------------------- record
def environment(device: torch.device) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    try:
        pk_version = version("pytorch-kinematics")
    except PackageNotFoundError:
        pk_version = "unknown"
    env = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        pytorch_kinematics=pk_version,
        kbm_torch=kbm_torch.__version__,
        cpu=cpu_name(),
        cores=os.cpu_count(),
        torch_num_threads=torch.get_num_threads(),
        device=str(device),
        device_name=torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
        git_commit=git("rev-parse", "--short", "HEAD"),
        package_dirty_files=git("status", "--porcelain", "--", "kbm_torch").splitlines(),
    )
    if device.type == "cuda":
        env["cuda"] = torch.version.cuda
    return env


def checks(record: dict) -> list[dict]:
    out = []
    for r in record["predict"]:
        # speed counts only for an exact model: pk rounds its URDF origins to float32 (~2e-8 m), and a
        # float32 KBM of 2187 control points rounds to ~1e-4
        tol = 1e-6 if r["dtype"] == "float64" else 2e-3
        out.append(
            dict(
                target=f"KBM(7, 12) predict faster than pytorch-kinematics FK and equal to it within {tol:g} "
                f"({r['dtype']}, n = {r['n']:.0e})",
                measured=f"ratio {r['ratio']:.3g}, max |KBM - pk| {r['max_abs_error']:.2g}",
                ok=r["ratio"] < PREDICT_RATIO_TARGET and r["max_abs_error"] < tol,
            )
        )
    rows = {r["solver"]: r for r in record["ik"]["rows"]}
    ik, pk_ik = rows["solve_ik Robot"], rows["PseudoInverseIK"]  # the IK benchmark's target (bench_ik.py)
    out.append(
        dict(
            target="solve_ik on the Panda Robot faster per batch than PseudoInverseIK, solving at least as many targets",
            measured=f"ratio {ik['ratio']:.3g}, success {ik['success_true']:.1%} vs {pk_ik['success_true']:.1%}",
            ok=ik["ratio"] < 1.0 and ik["success_true"] >= pk_ik["success_true"],
        )
    )
    return out


def markdown(record: dict) -> str:
    env, cfg = record["environment"], record["settings"]
    cmd = f"python benchmarks/bench_gpu.py --device {env['device']}" + (" --quick" if record["quick"] else "")
    ms = lambda t: f"{t['median'] * 1e3:.3g} [{t['min'] * 1e3:.3g} - {t['max'] * 1e3:.3g}]"
    lines = [
        f"# kbm_torch on {env['device_name']} (`{env['device']}`)",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s; torch {env['torch']}, pytorch-kinematics "
        f"{env['pytorch_kinematics']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}), host CPU {env['cpu']} "
        f"({env['cores']} cores, {env['torch_num_threads']} torch threads). Times: median [min - max] of "
        f"{cfg['repeats']} synchronised calls after a warm-up. The method is in the script's docstring.",
        "",
        "## Predict: KBM(7, 12) vs pytorch-kinematics FK (Panda)",
        "",
        "| dtype | n | KBM ms | pk FK ms | KBM / s | pk / s | KBM / pk | max abs error vs pk |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in record["predict"]:
        lines.append(
            f"| {r['dtype']} | {r['n']:.0e} | {ms(r['kbm_s'])} | {ms(r['pk_s'])} | {r['kbm_per_s']:.3g} | "
            f"{r['pk_per_s']:.3g} | {r['ratio']:.3g} | {r['max_abs_error']:.2g} |"
        )
    lines += [
        "",
        "## Fit: KBM(dof, 3) on the thesis arm",
        "",
        "| dof | dtype | samples | fit s | samples / s | held-out max error m |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in record["fit"]:
        lines.append(
            f"| {r['dof']} | {r['dtype']} | {r['n']:.0e} | {r['fit_s']['median']:.3g} | {r['samples_per_s']:.3g} | "
            f"{r['heldout_max_error_m']:.2g} |"
        )
    lines += [
        "",
        "## One-sample partial_fit latency",
        "",
        "| dof | dtype | method | calls | median µs | p99 µs |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in record["incremental"]:
        lines.append(
            f"| {r['dof']} | {r['dtype']} | {r['method']} | {r['calls']} | {r['median_us']:.3g} | {r['p99_us']:.3g} |"
        )
    ik = record["ik"]
    lines += [
        "",
        f"## Batched IK on the Panda (float64, {ik['n_targets']} targets x {ik['restarts']} starts, "
        f"max {ik['max_iter']} iterations)",
        "",
        "| solver | time / batch ms | x PseudoInverseIK | success (true robot) |",
        "| --- | --- | --- | --- |",
    ]
    for r in ik["rows"]:
        lines.append(f"| {r['solver']} | {ms(r['time_s'])} | {r['ratio']:.3g} | {r['success_true']:.1%} |")
    dbm = record["dbm"]
    lines += ["", "## DBM predict (Panda's first joints, Pinocchio torques)", ""]
    if "skipped" in dbm:
        lines.append(f"Skipped: {dbm['skipped']}")
    else:
        lines += [
            f"DBM({dbm['dof']}), {dbm['n_parameters']} parameters per torque; Pinocchio RNEA "
            f"{dbm['pinocchio_s_per_sample'] * 1e6:.3g} µs per sample on the host CPU.",
            "",
        ]
        lines += [
            f"- fit {f['dtype']}: {f['n']} samples, {f['fit_s']:.3g} s, held-out max relative error "
            f"{f['heldout_max_rel_error']:.2g}"
            for f in dbm["fits"]
        ]
        lines += [
            "",
            "| dtype | n | predict ms | samples / s | time per sample / Pinocchio's |",
            "| --- | --- | --- | --- | --- |",
        ]
        for r in dbm["rows"]:
            lines.append(
                f"| {r['dtype']} | {r['n']:.0e} | {ms(r['predict_s'])} | {r['per_s']:.3g} | {r['ratio_vs_pinocchio']:.3g} |"
            )
    lines += ["", "## Targets", ""]
    lines += [f"- **{'OK' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}" for c in record["checks"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    p.add_argument("--quick", action="store_true", help="small sizes (smoke run, well under a minute on a CPU)")
    p.add_argument(
        "--out", default=None, help="output prefix: PREFIX.json and PREFIX.md (default benchmarks/results/gpu_<device>)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: CUDA is not available here; run with --device cpu")
    if device.type not in ("cuda", "cpu"):
        p.error(f"--device must be cuda or cpu, got {args.device!r}")
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = settings(args.quick, device)
    out = Path(args.out) if args.out else DEFAULT_OUT / f"gpu_{device.type}{'_quick' if args.quick else ''}"
    out.parent.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)
    env = environment(device)
    log(f"kbm_torch device benchmark ({'--quick' if args.quick else 'full'}) on {env['device_name']} ({device})")
    gen = torch.Generator().manual_seed(args.seed)
    start = time.perf_counter()
    record = dict(quick=args.quick, seed=args.seed, settings=cfg, environment=env)
    for name, fn in (
        ("predict", bench_predict),
        ("fit", bench_fit),
        ("incremental", bench_incremental),
        ("ik", bench_ik),
        ("dbm", bench_dbm),
    ):
        log(name)
        record[name] = fn(cfg, device, gen, log)
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    json_path, md_path = write_record(record, out, markdown(record))
    log_checks(record["checks"], log)
    log(f"wrote {json_path} and {md_path} ({record['total_s']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
