"""Inverse kinematics on the Franka Panda: ``kbm_torch.ik.solve_ik`` on the true robot and on learned
KBM models, against pytorch-kinematics' ``PseudoInverseIK``, on the same targets, starts and budget.

Run from the repository root::

    python benchmarks/bench_ik.py                  # 1000 targets, R = 8 (and R = 1), 4-25 min on 2 busy cores
    python benchmarks/bench_ik.py --quick          # 50 targets, R = 2, small fits (smoke run, well under 60 s)
    python benchmarks/bench_ik.py --device cuda --out /tmp/ik_cuda
    python benchmarks/bench_ik.py --threads 1      # on a machine shared with other jobs (benchmarks/README.md)

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.

What is measured (one run, every solver on the SAME targets, starting configurations and budget):

- targets: ``robot.pose(q)`` of N configurations ``q`` uniform inside ``robot.joint_limits`` (seeded),
  so every target is reachable; the starts are R configurations per target, uniform inside the limits,
  drawn once and handed to every solver (``solve_ik(..., seeds=starts, restarts=0)``; the
  ``initial_config`` of ``PseudoInverseIK``), at most ``max_iter`` iterations for all;
- success: position error < 1 mm AND rotation error < 1 deg of the returned configuration on the TRUE
  robot (``kbm_torch.robots.panda()``, float64, ``kbm_torch.transforms.pose_error`` against the
  target), whatever the solver's own convergence flag says; the solvers' tolerances are tighter
  (1e-4 m, 0.1 deg);
- solvers: ``pytorch_kinematics.PseudoInverseIK`` on the robot's own pytorch-kinematics chain (float64;
  default options, and a variant that clamps to the joint limits after every step),
  ``solve_ik`` on the ``Robot``, and ``solve_ik`` on four learned models: a 12-output ``KBM(7, 12)``
  and a ``ComposedKBM(7, (4, 3))`` (``fit_independent``), each learned from noise-free samples
  (exact) and from samples with 2 deg Gaussian joint noise;
- per solver: success rate on the true robot, the solver's own converged fraction, median iterations,
  wall time per batch (median of ``repeats`` timed calls after one warm-up; the rounds are interleaved
  across solvers so that a burst of load elsewhere hits all of them alike), the ratio of wall time to
  ``PseudoInverseIK`` at the same R, and the error on the true robot of the returned configuration
  (median and 95th percentile, mm and deg); for the learned models also the fit time and the model's own
  pose error on held-out configurations.

Targets (issue): ``solve_ik`` on the Panda ``Robot`` >= 99 % success and faster per batch than
``PseudoInverseIK`` in the same run; on the exactly learned models the same success rate (on the true
robot) as on the ``Robot``.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

import kbm_torch
from kbm_torch import KBM
from kbm_torch.decomposition import ComposedKBM, ExplorationSets, exploration_sets
from kbm_torch.ik import solve_ik
from kbm_torch.robots import panda
from kbm_torch.transforms import pose_error

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import cpu_name, git, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "ik"

SUCCESS_POSITION_M = 1e-3  # success on the true robot: < 1 mm ...
SUCCESS_ROTATION_DEG = 1.0  # ... and < 1 deg
SOLVER_POSITION_TOL = 1e-4  # the solvers' own tolerances, tighter than the success criterion
SOLVER_ROTATION_TOL = math.radians(0.1)
ROBOT_SUCCESS_TARGET = 0.99
NOISE_DEG = 2.0
LIMIT_SLACK = 1e-6  # rad; pytorch-kinematics' limits are the URDF's rounded to float32 (~6e-8 off)


def settings(quick: bool) -> dict:
    if quick:
        return dict(
            n_targets=50,
            restarts=2,
            extra_restarts=[],
            max_iter=100,
            repeats=1,
            kbm_samples=3**7 + 500,
            kbm_samples_noisy=2 * 3**7,
            composed_per_part=(2 * 3**4, 2 * 3**3),
            composed_per_part_noisy=(10 * 3**4, 10 * 3**3),
            n_heldout=500,
        )
    return dict(
        n_targets=1000,
        restarts=8,
        extra_restarts=[1],
        max_iter=100,
        repeats=3,
        kbm_samples=2 * 3**7,
        kbm_samples_noisy=10 * 3**7,
        composed_per_part=(2 * 3**4, 2 * 3**3),
        composed_per_part_noisy=(10 * 3**4, 10 * 3**3),
        n_heldout=2000,
    )


# ---------------------------------------------------------------------------- helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def uniform_in_limits(lim: torch.Tensor, shape, gen: torch.Generator) -> torch.Tensor:
    """``(*shape, dof)`` uniform inside ``lim`` (drawn on the CPU in float64, then moved)."""
    lo, hi = lim[:, 0].cpu().double(), lim[:, 1].cpu().double()
    u = torch.rand(*shape, lim.shape[0], generator=gen, dtype=torch.float64)
    return (lo + u * (hi - lo)).to(dtype=lim.dtype, device=lim.device)


def quantiles(x: torch.Tensor, scale: float) -> dict:
    x = x.detach().double().cpu() * scale
    return dict(median=float(x.median()), p95=float(torch.quantile(x, 0.95)), max=float(x.max()))


def true_errors(robot, theta: torch.Tensor, targets: torch.Tensor) -> dict:
    """Errors of ``theta`` on the true robot against ``targets``, success by the benchmark's criterion."""
    pe, re = pose_error(robot.pose(theta), targets)
    ok = (pe < SUCCESS_POSITION_M) & (re < math.radians(SUCCESS_ROTATION_DEG))
    lim = robot.joint_limits
    inside = ((theta >= lim[:, 0] - LIMIT_SLACK) & (theta <= lim[:, 1] + LIMIT_SLACK)).all(-1)
    return dict(
        success_true=float(ok.double().mean()),
        n_success_true=int(ok.sum()),
        within_limits=float(inside.double().mean()),
        true_position_mm=quantiles(pe, 1e3),
        true_rotation_deg=quantiles(re, 180 / math.pi),
    )


def model_error(model, robot, theta: torch.Tensor) -> dict:
    """The learned model's own pose error on held-out configurations (against the true robot)."""
    with torch.no_grad():
        pe, re = pose_error(model.pose(theta), robot.pose(theta))
    return dict(position_mm=quantiles(pe, 1e3), rotation_deg=quantiles(re, 180 / math.pi), n=int(theta.shape[0]))


# ---------------------------------------------------------------------------- solvers
class OursRun:
    """``solve_ik`` on a kinematics model (the Robot or a learned model)."""

    def __init__(self, name, model, kind, targets, starts, max_iter):
        self.name, self.model, self.kind = name, model, kind
        self.targets, self.starts, self.max_iter = targets, starts, max_iter

    def __call__(self, instrument: bool = False):
        loops = []
        sol = solve_ik(
            self.model,
            self.targets,
            seeds=self.starts,
            restarts=0,
            max_iter=self.max_iter,
            position_tolerance=SOLVER_POSITION_TOL,
            rotation_tolerance=SOLVER_ROTATION_TOL,
            callback=(lambda it, n: loops.append(it)) if instrument else None,
        )
        out = dict(theta=sol.theta, converged=sol.converged, iterations=sol.iterations)
        if instrument:
            out["loop_iterations"] = loops[-1] if loops else 0
        return out


class PKRun:
    """``pytorch_kinematics.PseudoInverseIK`` on the robot's chain, with the given starts."""

    def __init__(self, name, chain, lim, targets, starts, max_iter, **options):
        import pytorch_kinematics as pk

        self.pk, self.name, self.kind = pk, name, "pytorch-kinematics"
        self.targets, self.r = targets, starts.shape[1]
        self.options = dict(
            max_iterations=max_iter,
            num_retries=self.r,
            joint_limits=lim,
            early_stopping_any_converged=True,
            pos_tolerance=SOLVER_POSITION_TOL,
            rot_tolerance=SOLVER_ROTATION_TOL,
            lr=1.0,
            **options,
        )
        self.solver = pk.PseudoInverseIK(chain, **self.options)
        # the same starts as solve_ik: (N, R, dof); solve() flattens an initial_config of N * R * dof
        # values (the constructor's own draw, (R, dof) shared by all targets, is replaced)
        self.solver.initial_config = starts

    def __call__(self, instrument: bool = False):
        pk_ik = sys.modules["pytorch_kinematics.ik"]
        original = pk_ik.IKSolution
        if instrument:
            pk_ik.IKSolution = _recording_solution(original)
        try:
            sol = self.solver.solve(self.pk.Transform3d(matrix=self.targets))
        finally:
            pk_ik.IKSolution = original
        n = self.targets.shape[0]
        # pick per target what the solver itself ranks best: a converged retry, else the smallest error
        score = (~sol.converged).to(sol.err_pos.dtype) * 1e6 + sol.err_pos + 0.2 * sol.err_rot
        best = score.argmin(dim=1)
        rows = torch.arange(n, device=best.device)
        out = dict(theta=sol.solutions[rows, best], converged=sol.converged_any.clone())
        if instrument:
            stopped = sol.stopped_at.clone()
            stopped[stopped < 0] = sol.iterations  # still active at the end of the budget
            out["iterations"] = stopped
            out["loop_iterations"] = int(sol.iterations)
        return out


def _recording_solution(base):
    """A subclass of pytorch-kinematics' IKSolution that records, per problem, the iteration at which
    it left the active set (first converged retry, or stopped for lack of improvement). Used only in
    the untimed warm-up call, to count iterations per target (the solver reports only its loop count)."""

    class Recording(base):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.stopped_at = torch.full_like(self.remaining, -1, dtype=torch.long)

        def update_remaining_with_keep_mask(self, keep):
            before = self.remaining.clone()
            out = super().update_remaining_with_keep_mask(keep)
            newly = before & ~self.remaining & (self.stopped_at < 0)
            self.stopped_at = torch.where(newly, torch.full_like(self.stopped_at, self.iterations), self.stopped_at)
            return out

    return Recording


# ---------------------------------------------------------------------------- models
def fit_models(robot, cfg, gen, log) -> list[dict]:
    """The four learned models: KBM / ComposedKBM, exact and from 2 deg joint noise."""
    lim, dtype, device = robot.joint_limits, robot.dtype, robot.device
    noise = math.radians(NOISE_DEG)
    models = []

    # -- KBM(7, 12) on kbm_samples configurations uniform in the limits
    for noisy in (False, True):
        true_theta = uniform_in_limits(lim, (cfg["kbm_samples_noisy" if noisy else "kbm_samples"],), gen)
        told = true_theta
        if noisy:  # the learner is told noisy angles; the poses are measured at the true ones
            told = true_theta + noise * torch.randn(true_theta.shape, generator=gen, dtype=torch.float64).to(true_theta)
        features = robot.pose(true_theta)[..., :3, :].reshape(-1, 12)
        _sync(device)
        t0 = time.perf_counter()
        model = KBM(7, 12, joint_limits=lim, dtype=dtype, device=device).fit(told, features)
        _sync(device)
        fit_s = time.perf_counter() - t0
        models.append(
            dict(
                name=f"KBM(7, 12) {'2 deg noise' if noisy else 'exact'}",
                model=model,
                noisy=noisy,
                n_samples=int(told.shape[0]),
                fit_s=fit_s,
                kind="KBM",
            )
        )
        log(f"  fitted {models[-1]['name']}: {models[-1]['n_samples']} samples, {fit_s:.2f} s")

    # -- ComposedKBM(7, (4, 3)), independent learning: each part's joints uniform in the limits, the other
    # joints at the centre of the limits (exploration_sets, drawn on the CPU like every other draw here)
    for noisy in (False, True):
        model = ComposedKBM(7, (4, 3), joint_limits=lim, dtype=dtype, device=device)
        per_part = cfg["composed_per_part_noisy" if noisy else "composed_per_part"]
        cpu_sets = exploration_sets(robot, (4, 3), per_part, generator=gen, device="cpu")
        sets = ExplorationSets(
            cpu_sets.splits, cpu_sets.reference.to(device), tuple(t.to(device) for t in cpu_sets.parts)
        )
        told = sets.theta  # the commanded (told) configurations of the exploration design ...
        true_theta = told
        if noisy:  # ... and, with noise, where the joints really were
            true_theta = told + noise * torch.randn(told.shape, generator=gen, dtype=torch.float64).to(told)
        poses = robot.pose(true_theta)
        _sync(device)
        t0 = time.perf_counter()
        model.fit_independent(sets, poses)
        _sync(device)
        fit_s = time.perf_counter() - t0
        models.append(
            dict(
                name=f"ComposedKBM(7, (4, 3)) {'2 deg noise' if noisy else 'exact'}",
                model=model,
                noisy=noisy,
                n_samples=int(sets.n_samples),
                fit_s=fit_s,
                kind="ComposedKBM",
            )
        )
        log(f"  fitted {models[-1]['name']}: {sets.n_samples} samples, {fit_s:.3f} s")
    return models


# ---------------------------------------------------------------------------- environment
def environment(device: torch.device) -> dict:
    try:
        from importlib.metadata import version

        pk_version = version("pytorch-kinematics")
    except Exception:  # noqa: BLE001
        pk_version = "unknown"
    lm_path = Path(kbm_torch.__file__).parent / "ik" / "lm.py"
    env = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        pytorch_kinematics=pk_version,
        kbm_torch=kbm_torch.__version__,
        cpu=cpu_name(),
        cores=os.cpu_count(),
        torch_num_threads=torch.get_num_threads(),
        device=str(device),
        git_commit=git("rev-parse", "--short", "HEAD"),
        package_dirty_files=git("status", "--porcelain", "--", "kbm_torch").splitlines(),
        lm_py_sha256=hashlib.sha256(lm_path.read_bytes()).hexdigest()[:16] if lm_path.is_file() else None,
    )
    if device.type == "cuda":
        env["gpu"] = torch.cuda.get_device_name(device)
    return env


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# ---------------------------------------------------------------------------- run
def run(cfg: dict, device: torch.device, seed: int, log) -> dict:
    dtype = torch.float64
    robot = panda(dtype=dtype, device=device)
    lim = robot.joint_limits
    gen = torch.Generator().manual_seed(seed)
    n, r_main = cfg["n_targets"], cfg["restarts"]
    q_targets = uniform_in_limits(lim, (n,), gen)
    targets = robot.pose(q_targets)
    r_all = max([r_main, *cfg["extra_restarts"]])
    starts_all = uniform_in_limits(lim, (n, r_all), gen)  # starts[:, :R] for every R
    heldout = uniform_in_limits(lim, (cfg["n_heldout"],), gen)

    log("fitting the learned models")
    models = fit_models(robot, cfg, gen, log)
    for m in models:
        m["heldout_error"] = model_error(m["model"], robot, heldout)
        e = m["heldout_error"]
        log(
            f"  {m['name']}: held-out error median {e['position_mm']['median']:.3g} mm / "
            f"{e['rotation_deg']['median']:.3g} deg, max {e['position_mm']['max']:.3g} mm / {e['rotation_deg']['max']:.3g} deg"
        )

    chain = robot.chain  # float64, same device as the robot
    configs = []
    for r in [r_main, *[x for x in cfg["extra_restarts"] if x != r_main]]:
        starts = starts_all[:, :r].contiguous()
        configs.append((r, PKRun("PseudoInverseIK", chain, lim, targets, starts, cfg["max_iter"])))
        if r == r_main:
            configs.append(
                (
                    r,
                    PKRun(
                        "PseudoInverseIK clamp_to_limits",
                        chain,
                        lim,
                        targets,
                        starts,
                        cfg["max_iter"],
                        clamp_to_limits=True,
                    ),
                )
            )
        configs.append((r, OursRun("solve_ik Robot", robot, "Robot", targets, starts, cfg["max_iter"])))
        for m in models:
            if r == r_main or not m["noisy"]:
                configs.append(
                    (r, OursRun(f"solve_ik {m['name']}", m["model"], m["kind"], targets, starts, cfg["max_iter"]))
                )

    results = {}
    log(f"warm-up (also counts iterations per target): {len(configs)} solver configurations")
    for r, solver in configs:
        t0 = time.perf_counter()
        out = solver(instrument=True)
        _sync(device)
        dt = time.perf_counter() - t0
        rec = dict(solver=solver.name, kind=solver.kind, restarts=r, warmup_s=dt)
        rec.update(true_errors(robot, out["theta"], targets))
        rec["converged_own"] = float(out["converged"].double().mean())
        rec["median_iterations"] = float(out["iterations"].double().median())
        rec["mean_iterations"] = float(out["iterations"].double().mean())
        rec["loop_iterations"] = int(out["loop_iterations"])
        rec["_theta"] = out["theta"]
        results[(r, solver.name)] = rec
        log(f"  R={r} {solver.name}: {dt:.2f} s, success {rec['success_true']:.3f}, own {rec['converged_own']:.3f}")
    times = {key: [] for key in results}
    for rep in range(cfg["repeats"]):
        log(f"timed round {rep + 1}/{cfg['repeats']}")
        for r, solver in configs:
            _sync(device)
            t0 = time.perf_counter()
            out = solver()
            _sync(device)
            times[(r, solver.name)].append(time.perf_counter() - t0)
            # deterministic: same starts, same answer (checked, so the warm-up's numbers are the timed runs')
            rec = results[(r, solver.name)]
            rec["deterministic"] = rec.get("deterministic", True) and bool(
                torch.allclose(out["theta"], rec["_theta"], atol=1e-9, rtol=0)
            )
    rows = []
    for key, rec in results.items():
        t = times[key]
        rec.pop("_theta")
        rec["time_s"] = dict(
            median=statistics.median(t) if t else rec["warmup_s"],
            min=min(t) if t else None,
            max=max(t) if t else None,
            all=t,
        )
        rows.append(rec)
    for rec in rows:
        base = results[(rec["restarts"], "PseudoInverseIK")]
        rec["time_ratio_vs_pk"] = rec["time_s"]["median"] / base["time_s"]["median"]
    model_rows = [
        dict(
            name=m["name"],
            kind=m["kind"],
            noisy=m["noisy"],
            n_samples=m["n_samples"],
            fit_s=m["fit_s"],
            heldout_error=m["heldout_error"],
        )
        for m in models
    ]
    return dict(rows=rows, models=model_rows)


def checks(record: dict) -> list[dict]:
    r = record["settings"]["restarts"]
    by = {(x["restarts"], x["solver"]): x for x in record["rows"]}
    robot, pk_row = by[(r, "solve_ik Robot")], by[(r, "PseudoInverseIK")]
    out = [
        dict(
            target=f"solve_ik on the Panda Robot: success on the true robot >= {ROBOT_SUCCESS_TARGET:.0%} (R = {r})",
            measured=f"{robot['success_true']:.1%} ({robot['n_success_true']}/{record['settings']['n_targets']})",
            ok=robot["success_true"] >= ROBOT_SUCCESS_TARGET,
        ),
        dict(
            target=f"solve_ik on the Panda Robot faster per batch than PseudoInverseIK (R = {r}, same run)",
            measured=f"{robot['time_s']['median']:.3g} s vs {pk_row['time_s']['median']:.3g} s, ratio {robot['time_ratio_vs_pk']:.2f}",
            ok=robot["time_ratio_vs_pk"] < 1.0,
        ),
    ]
    for m in record["models"]:
        if m["noisy"]:
            continue
        row = by[(r, f"solve_ik {m['name']}")]
        n = record["settings"]["n_targets"]
        out.append(
            dict(
                target=f"solve_ik on {m['name']}: success on the true robot >= {ROBOT_SUCCESS_TARGET:.0%} (R = {r})",
                measured=f"{row['success_true']:.1%} ({row['n_success_true']}/{n})",
                ok=row["success_true"] >= ROBOT_SUCCESS_TARGET,
            )
        )
        out.append(
            dict(
                target=f"solve_ik on {m['name']}: the same success on the true robot as solve_ik on the Robot (R = {r})",
                measured=f"{row['n_success_true']}/{n} vs Robot {robot['n_success_true']}/{n}",
                ok=row["n_success_true"] == robot["n_success_true"],
            )
        )
    return out


# ---------------------------------------------------------------------------- output
def _fmt_q(q: dict, digits=3) -> str:
    return f"{q['median']:.{digits}g} / {q['p95']:.{digits}g}"


def markdown(record: dict) -> str:
    cfg, env = record["settings"], record["environment"]
    cmd = (
        "python benchmarks/bench_ik.py"
        + (" --quick" if record["quick"] else "")
        + (f" --device {env['device']}" if env["device"] != "cpu" else "")
        + (f" --threads {env['threads_set']}" if env.get("threads_set") is not None else "")
    )
    lines = [
        "# Inverse kinematics on the Franka Panda: solve_ik vs pytorch-kinematics PseudoInverseIK",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s. {cfg['n_targets']} reachable full-pose targets (FK of "
        f"configurations uniform inside the joint limits, seed {record['seed']}); every solver gets the same targets, the "
        f"same R starting configurations per target (uniform inside the limits) and at most {cfg['max_iter']} iterations. "
        f"Solver tolerances {SOLVER_POSITION_TOL:g} m and {math.degrees(SOLVER_ROTATION_TOL):g} deg. **Success** = the "
        f"returned configuration is within {SUCCESS_POSITION_M * 1e3:g} mm and {SUCCESS_ROTATION_DEG:g} deg of the target "
        "on the TRUE robot (`kbm_torch.robots.panda()`, float64), whatever the solver reports. Everything in float64.",
        "",
        f"Machine: {env['cpu']}, {env['cores']} cores, torch threads {env['torch_num_threads']} "
        + (
            "(torch's default)"
            if env.get("threads_set") is None
            else f"(set by --threads; default {env['threads_default']})"
        )
        + f", device `{env['device']}`"
        + (f" ({env['gpu']})" if env.get("gpu") else "")
        + f"; python {env['python']}, torch {env['torch']}, "
        f"pytorch-kinematics {env['pytorch_kinematics']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}"
        + (
            f", {len(env['package_dirty_files'])} uncommitted package files, lm.py sha256 {env['lm_py_sha256']}"
            if env["package_dirty_files"]
            else ""
        )
        + f"). Load average at start / end: {record['loadavg_start']} / {record['loadavg_end']}. "
        "The machine is shared with other jobs: absolute times vary from run to run (by 2x or more); compare only the "
        "ratios, which come from the same run with the timed rounds interleaved across solvers.",
        "",
        f"Time = wall time of one call on the whole batch ({cfg['n_targets']} targets x R starts), median of "
        f"{cfg['repeats']} timed calls after one warm-up [min - max]; x PK = that time / PseudoInverseIK's at the same R. "
        "Iterations: median over targets of the iterations until the target was done (solve_ik: of the winning start; "
        "PseudoInverseIK: until its first retry converged or it stopped for lack of improvement, counted in the untimed "
        "warm-up; its 10 joint-limit refinement iterations after the loop are not counted). Own = the solver's own "
        "converged flag (on the model it solved). True-robot errors: median / 95th percentile over all targets.",
        "",
        "| solver | R | success (true robot) | own converged | median iters | time / batch s | x PK | pos err mm (med / p95) | rot err deg (med / p95) | within limits |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for x in record["rows"]:
        t = x["time_s"]
        spread = f" [{t['min']:.3g} - {t['max']:.3g}]" if t["min"] is not None else ""
        lines.append(
            f"| {x['solver']} | {x['restarts']} | {x['success_true']:.1%} | {x['converged_own']:.1%} | "
            f"{x['median_iterations']:.0f} | {t['median']:.3g}{spread} | {x['time_ratio_vs_pk']:.2f} | "
            f"{_fmt_q(x['true_position_mm'])} | {_fmt_q(x['true_rotation_deg'])} | {x['within_limits']:.1%} |"
        )
    lines += [
        "",
        "## Learned models",
        "",
        f"Exact: noise-free samples. Noisy: the learner is told joint angles with {NOISE_DEG:g} deg Gaussian noise per "
        "joint, the poses are measured at the true angles (KBM: true angles uniform in the limits, told = true + noise; "
        "ComposedKBM: the exploration design's configurations are commanded, the joints really are at commanded + noise). "
        f"KBM (3^7 = 2187 control points per output): {cfg['kbm_samples']} configurations uniform inside the joint limits "
        f"(noisy: {cfg['kbm_samples_noisy']}). ComposedKBM: `fit_independent(sets, poses)` on `exploration_sets`, {cfg['composed_per_part'][0]} + "
        f"{cfg['composed_per_part'][1]} configurations (noisy: {cfg['composed_per_part_noisy'][0]} + "
        f"{cfg['composed_per_part_noisy'][1]}; parts of 4 and 3 joints, the other joints at the centre of the limits) plus "
        "the reference. The noisy models get more samples, as a user with noisy data would collect; plain least squares "
        "(no ridge). Fit s: the `fit` / `fit_independent` call alone (the samples are drawn and measured before). "
        "Held-out error: the model's pose against the true robot on "
        f"{cfg['n_heldout']} configurations uniform inside the limits.",
        "",
        "| model | samples | fit s | held-out pos err mm (med / p95 / max) | held-out rot err deg (med / p95 / max) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for m in record["models"]:
        e = m["heldout_error"]
        lines.append(
            f"| {m['name']} | {m['n_samples']} | {m['fit_s']:.3g} | {_fmt_q(e['position_mm'])} / {e['position_mm']['max']:.3g} | "
            f"{_fmt_q(e['rotation_deg'])} / {e['rotation_deg']['max']:.3g} |"
        )
    lines += ["", "## Targets", ""]
    for c in record["checks"]:
        lines.append(f"- **{'OK' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}")
    lines += [
        "",
        "## Notes",
        "",
        "- PseudoInverseIK (pytorch-kinematics "
        f"{env['pytorch_kinematics']}) runs on `robot.chain` (float64; its URDF origins are rounded to float32, about "
        "2e-8 m, far below the 1 mm criterion) with `early_stopping_any_converged=True`, `lr=1.0` and its other defaults "
        '(`lm_damping=0.1`, `early_stopping_no_improvement="any"` with patience 2, `enforce_joint_limits=True`: after the '
        "loop the retries are wrapped by 2 pi, clamped into the limits and refined for 10 clamped iterations, then judged "
        "again). It iterates without limits, so its own convergence before the clamping does not count. The "
        "`clamp_to_limits` row clamps after every step instead (projected steps, like solve_ik); it is information, the "
        "target compares against the default. Its starts are set through `initial_config` (N, R, dof), the same tensor "
        "solve_ik gets as `seeds`. The configuration returned per target is its converged retry with the smallest "
        "error, else the retry with the smallest position + 0.2 x rotation error (what the solver itself reports).",
        "- solve_ik: `solve_ik(model, targets, seeds=starts, restarts=0, max_iter, position_tolerance=1e-4, "
        "rotation_tolerance=0.1 deg)`, other options default; it iterates only on the (target, start) pairs still "
        "active, and stops a target's other starts once one converged.",
        "- Timed calls: the solver object (PseudoInverseIK) and the models are built beforehand; the call includes the "
        "conversion of the targets (`Transform3d` / solve_ik's checks). Every timed call returned the same configurations "
        "as the warm-up (`deterministic` in the JSON).",
        f"- Threads: {env['torch_num_threads']}. With more than one torch thread on a machine that other jobs keep busy, "
        "torch's batched small linear-algebra calls (`torch.linalg.solve` on (B, 7, 7) in solve_ik, (B, 6, 6) in "
        "PseudoInverseIK) and copies of large tensors run in OpenMP parallel regions that wait for a busy core: on the "
        "2-core development machine one `linalg.solve` call then cost ~9 ms whatever the batch size (0.2-0.5 ms with one "
        "thread), and the same call varied up to 10x between rounds. `--threads 1` avoids that (benchmarks/README.md).",
    ]
    return "\n".join(lines) + "\n"


def print_table(record: dict) -> None:
    header = ["solver", "R", "success", "own", "iters", "time s", "x PK", "pos mm med/p95", "rot deg med/p95"]
    rows = [
        [
            x["solver"],
            x["restarts"],
            f"{x['success_true']:.1%}",
            f"{x['converged_own']:.1%}",
            f"{x['median_iterations']:.0f}",
            f"{x['time_s']['median']:.3g}",
            f"{x['time_ratio_vs_pk']:.2f}",
            _fmt_q(x["true_position_mm"]),
            _fmt_q(x["true_rotation_deg"]),
        ]
        for x in record["rows"]
    ]
    widths = [max(len(h), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(h.rjust(w) for h, w in zip(header, widths)))
    print("-" * (sum(widths) + 2 * len(widths)))
    for r in rows:
        print("  ".join(str(c).rjust(w) for c, w in zip(r, widths)))
    for c in record["checks"]:
        print(f"{'OK  ' if c['ok'] else 'MISS'} {c['target']}: {c['measured']}")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="50 targets, R = 2, small fits, one timed call (smoke run)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument(
        "--out",
        default=None,
        help="output prefix: writes PREFIX.json and PREFIX.md "
        "(default benchmarks/results/ik, or ik_quick with --quick)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=None, help="timed calls per solver after the warm-up")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch.set_num_threads (default: leave torch's default; on a machine shared with other jobs "
        "1 thread avoids OpenMP waits in the batched small solves, see benchmarks/README.md)",
    )
    args = p.parse_args(argv)
    threads_default = torch.get_num_threads()
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: CUDA is not available here")
    cfg = settings(args.quick)
    if args.repeats is not None:
        cfg["repeats"] = max(0, args.repeats)
    out = Path(args.out) if args.out else DEFAULT_OUT.with_name("ik_quick" if args.quick else "ik")
    out.parent.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    env = environment(device)
    env["threads_set"] = args.threads
    env["threads_default"] = threads_default
    log(
        f"kbm_torch IK benchmark ({'--quick' if args.quick else 'full'}): {cfg['n_targets']} targets, R = {cfg['restarts']} "
        f"(+ {cfg['extra_restarts']}), max_iter {cfg['max_iter']}, device {device}; {env['cpu']}, "
        f"{env['torch_num_threads']} threads, load {_loadavg()}"
    )
    load_start = _loadavg()
    start = time.perf_counter()
    res = run(cfg, device, args.seed, log)
    record = dict(
        quick=args.quick,
        seed=args.seed,
        settings=cfg,
        environment=env,
        loadavg_start=load_start,
        success_criterion=dict(position_m=SUCCESS_POSITION_M, rotation_deg=SUCCESS_ROTATION_DEG),
        solver_tolerances=dict(position_m=SOLVER_POSITION_TOL, rotation_rad=SOLVER_ROTATION_TOL),
        **res,
    )
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    record["loadavg_end"] = _loadavg()
    json_path, md_path = write_record(record, out, markdown(record))
    print()
    print_table(record)
    log(f"wrote {json_path} and {md_path} ({record['total_s']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
