"""Exact quaternions: a standard KBM fitted to quaternions against the half-angle model (HalfAngleKBM).

Run from the repository root::

    python benchmarks/bench_quaternion.py            # 6R thesis arm and Panda, 3 * 3^dof samples (~1 min on 2 cores)
    python benchmarks/bench_quaternion.py --quick    # thesis arm 4R and 6R, fewer samples (smoke run, seconds)
    python benchmarks/bench_quaternion.py --threads 1 --out /tmp/quaternion

This is a benchmark script, not a test: a missed target is printed as ``MISS`` and never raises.

The thesis claims that a KBM represents the end-effector quaternion exactly. Its basis spans
``{1, cos theta_j, sin theta_j}^(x dof)`` (2 pi periodic in every joint), while a revolute chain's
quaternion is multilinear in ``(cos(theta_j/2), sin(theta_j/2))`` and flips sign under
``theta_j -> theta_j + 2 pi``: it is not in the KBM's span. What is measured, per robot (float64):

- training data: ``n = factor * 3^dof`` configurations uniform in ``+-train_deg`` per joint (seeded), the
  robot's rotations converted to quaternions (:func:`kbm_torch.transforms.matrix_to_quaternion`) and
  given consistent signs (:func:`kbm_torch.models.consistent_quaternion_signs`, timed);
- models: ``KBM(dof, 4)`` fitted to those consistently signed quaternions (least squares, its output
  normalised before the comparison); ``HalfAngleKBM(dof)`` fitted to the same poses (its own sign step
  included in its fit time); for reference ``KBM(dof, 9)`` fitted to the rotation-matrix entries
  (exact in the KBM basis; output projected onto SO(3));
- test sets: uniform in ``+-train_deg`` (interpolation), ``+-180 deg`` (the full circle) and, for
  the quaternion up to sign, ``+-360 deg``;
- errors: quaternion error ``min(|q - q_true|, |q + q_true|)`` (max and mean) and the rotation angle
  between the predicted and the true rotation in degrees (max and mean).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import torch

from kbm_torch import KBM, HalfAngleKBM
from kbm_torch.models import consistent_quaternion_signs
from kbm_torch.robots import panda, thesis_arm
from kbm_torch.transforms import (
    matrix_to_quaternion,
    pose_error,
    project_to_so3,
    quaternion_distance,
    quaternion_to_matrix,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import environment, log_checks, write_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "quaternion"
F64 = torch.float64
EXACT = 1e-9  # "exact": quaternion error below this
KBM_INEXACT = 1e-3  # the thesis claim fails if the KBM's quaternion error exceeds this somewhere


def settings(quick: bool) -> dict:
    if quick:
        return dict(robots=["thesis_arm_4", "thesis_arm_6"], factor=1.5, train_deg=45.0, n_test=500)
    return dict(robots=["thesis_arm_6", "panda"], factor=3.0, train_deg=45.0, n_test=5000)


def make_robot(name: str):
    if name == "panda":
        return panda(dtype=F64)
    return thesis_arm(int(name.rsplit("_", 1)[1]), dtype=F64)


def uniform(n: int, dof: int, deg: float, gen: torch.Generator) -> torch.Tensor:
    return (2 * torch.rand(n, dof, generator=gen, dtype=F64) - 1) * math.radians(deg)


def errors(q_pred: torch.Tensor, rot_pred: torch.Tensor, rot_true: torch.Tensor) -> dict:
    """Quaternion error up to sign and rotation angle error (degrees) against the true rotations."""
    qe = quaternion_distance(q_pred, matrix_to_quaternion(rot_true))
    eye = torch.eye(4, dtype=F64).expand(*rot_true.shape[:-2], 4, 4).clone()
    a, b = eye.clone(), eye
    a[..., :3, :3], b[..., :3, :3] = rot_pred, rot_true
    ang = torch.rad2deg(pose_error(a, b)[1])
    return dict(
        quaternion_max=float(qe.max()),
        quaternion_mean=float(qe.mean()),
        rotation_deg_max=float(ang.max()),
        rotation_deg_mean=float(ang.mean()),
    )


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def run_robot(name: str, cfg: dict, gen: torch.Generator, log) -> dict:
    robot = make_robot(name)
    dof = robot.dof
    n = int(round(cfg["factor"] * 3**dof))
    theta = uniform(n, dof, cfg["train_deg"], gen)
    poses = robot.pose(theta)
    q_data = matrix_to_quaternion(poses[:, :3, :3])
    q_signed, sign_s = _timed(lambda: consistent_quaternion_signs(theta, q_data))
    log(f"{name}: {n} samples, signs in {sign_s:.2f} s")
    kbm_q, kbm_q_s = _timed(lambda: KBM(dof, 4, dtype=F64).fit(theta, q_signed))
    kbm_r, kbm_r_s = _timed(lambda: KBM(dof, 9, dtype=F64).fit(theta, poses[:, :3, :3].reshape(n, 9)))
    half, half_s = _timed(lambda: HalfAngleKBM(dof, dtype=F64).fit(theta, poses=poses))
    log(f"{name}: fits KBM(4) {kbm_q_s:.2f} s, KBM(9) {kbm_r_s:.2f} s, HalfAngleKBM {half_s:.2f} s")
    with torch.no_grad():
        q_fit = kbm_q.predict(theta)
    train_rms = dict(
        kbm_quaternion=float((q_fit - q_signed).pow(2).sum(-1).mean().sqrt()),
        half_angle_quaternion=half.fit_info_.quaternion_rms * 2,
    )  # per-entry RMS x sqrt(4)
    tests = {}
    for label, deg in (("interpolation", cfg["train_deg"]), ("full_circle", 180.0), ("two_turns", 360.0)):
        t = uniform(cfg["n_test"], dof, deg, gen)
        rot_true = robot.pose(t)[..., :3, :3]
        with torch.no_grad():
            qk = kbm_q.predict(t)
            qk = qk / qk.norm(dim=-1, keepdim=True)
            rk9 = project_to_so3(kbm_r.predict(t).reshape(-1, 3, 3))
            qh = half.quaternion(t)
            ph_err = (half.position(t) - robot.position(t)).norm(dim=-1)
        tests[label] = dict(
            range_deg=deg,
            kbm_quaternion=errors(qk, quaternion_to_matrix(qk), rot_true),
            kbm_rotation_entries=errors(matrix_to_quaternion(rk9), rk9, rot_true),
            half_angle=dict(errors(qh, quaternion_to_matrix(qh), rot_true), position_m_max=float(ph_err.max())),
        )
    return dict(
        robot=name,
        dof=dof,
        n_train=n,
        train_deg=cfg["train_deg"],
        n_test=cfg["n_test"],
        fit_s=dict(signs=sign_s, kbm_quaternion=kbm_q_s, kbm_rotation_entries=kbm_r_s, half_angle=half_s),
        parameters=dict(
            kbm_quaternion=4 * 3**dof,
            kbm_rotation_entries=9 * 3**dof,
            half_angle_quaternion=4 * 2**dof,
            half_angle_position=3 * 3**dof,
        ),
        half_angle_fit_info=dataclasses.asdict(half.fit_info_),
        train_rms=train_rms,
        tests=tests,
    )


def checks(record: dict) -> list[dict]:
    out = []
    for r in record["robots"]:
        full = r["tests"]["full_circle"]
        worst_half = max(r["tests"][k]["half_angle"]["quaternion_max"] for k in r["tests"])
        out.append(
            dict(
                target=f"{r['robot']}: HalfAngleKBM quaternion exact (< {EXACT:g}) on every test set",
                measured=f"max {worst_half:.3g}",
                ok=worst_half < EXACT,
            )
        )
        kq = full["kbm_quaternion"]["quaternion_max"]
        out.append(
            dict(
                target=f"{r['robot']}: the thesis claim fails: KBM(dof, 4) quaternion error > {KBM_INEXACT:g} "
                "over the full circle",
                measured=f"max {kq:.3g}",
                ok=kq > KBM_INEXACT,
            )
        )
    return out


def markdown(record: dict) -> str:
    env, cfg = record["environment"], record["settings"]
    cmd = (
        "python benchmarks/bench_quaternion.py"
        + (" --quick" if record["quick"] else "")
        + (f" --threads {record['threads_set']}" if record.get("threads_set") is not None else "")
    )
    lines = [
        "# Exact quaternions: KBM(dof, 4) vs HalfAngleKBM",
        "",
        f"Generated by `{cmd}` in {record['total_s']:.0f} s (seed {record['seed']}), float64. Training: "
        f"{cfg['factor']:g} x 3^dof configurations uniform in +-{cfg['train_deg']:g} deg per joint; the robot's "
        "rotations as quaternions, signs made consistent by `consistent_quaternion_signs`. KBM(dof, 4): least squares "
        "on those quaternions (output normalised before comparing). KBM(dof, 9): rotation-matrix entries, projected "
        "onto SO(3) (reference: exact in the KBM basis). HalfAngleKBM(dof): the half-angle basis (2^dof functions for "
        f"the quaternion, 3^dof for the position). {cfg['n_test']} test configurations per range. Quaternion error = "
        "min(|q - q_true|, |q + q_true|); rotation error = angle of R_pred^T R_true.",
        "",
        f"Machine: {env['cpu']}, {env['cores']} cores, torch threads {env['torch_num_threads']}; python {env['python']}, "
        f"torch {env['torch']}, kbm_torch {env['kbm_torch']} (git {env['git_commit']}"
        + (f", {len(env['package_dirty_files'])} uncommitted package files" if env["package_dirty_files"] else "")
        + ").",
        "",
        "| robot | samples | test range | model | quaternion err max | mean | rotation err deg max | mean |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    names = (
        ("kbm_quaternion", "KBM(dof, 4) on quaternions"),
        ("kbm_rotation_entries", "KBM(dof, 9) on R entries"),
        ("half_angle", "HalfAngleKBM"),
    )
    for r in record["robots"]:
        for t in r["tests"].values():
            for key, title in names:
                e = t[key]
                lines.append(
                    f"| {r['robot']} | {r['n_train']} | +-{t['range_deg']:g} deg | {title} | "
                    f"{e['quaternion_max']:.3g} | {e['quaternion_mean']:.3g} | {e['rotation_deg_max']:.3g} | "
                    f"{e['rotation_deg_mean']:.3g} |"
                )
    lines += [
        "",
        "## Fit time (s) and coefficients",
        "",
        "| robot | signs | KBM(dof, 4) | KBM(dof, 9) | HalfAngleKBM (incl. signs, + position) | coefficients KBM(dof, 4) / HalfAngleKBM quaternion |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in record["robots"]:
        f, p = r["fit_s"], r["parameters"]
        lines.append(
            f"| {r['robot']} | {f['signs']:.3g} | {f['kbm_quaternion']:.3g} | {f['kbm_rotation_entries']:.3g} | "
            f"{f['half_angle']:.3g} | {p['kbm_quaternion']} / {p['half_angle_quaternion']} |"
        )
    lines += [
        "",
        "Training residual (RMS of |q_fit - q|, consistently signed training quaternions): "
        + "; ".join(
            f"{r['robot']}: KBM(dof, 4) {r['train_rms']['kbm_quaternion']:.3g}, HalfAngleKBM "
            f"{r['train_rms']['half_angle_quaternion']:.3g}"
            for r in record["robots"]
        )
        + ". The KBM's error is no failure of the solver: the quaternion is not in its function space.",
    ]
    lines += ["", "## Targets", ""]
    lines += [f"- **{'OK' if c['ok'] else 'MISS'}** {c['target']}: {c['measured']}" for c in record["checks"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="thesis arm 4R and 6R, 1.5 x 3^dof samples (smoke run)")
    p.add_argument(
        "--out",
        default=None,
        help="output prefix: PREFIX.json and PREFIX.md "
        "(default benchmarks/results/quaternion, or quaternion_quick with --quick)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = settings(args.quick)
    out = Path(args.out) if args.out else DEFAULT_OUT.with_name("quaternion_quick" if args.quick else "quaternion")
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
        thresholds=dict(exact=EXACT, kbm_inexact=KBM_INEXACT),
        robots=[run_robot(name, cfg, gen, log) for name in cfg["robots"]],
    )
    record["checks"] = checks(record)
    record["total_s"] = time.perf_counter() - start
    json_path, md_path = write_record(record, out, markdown(record))
    log_checks(record["checks"], log)
    log(f"wrote {json_path} and {md_path} ({record['total_s']:.0f} s)")
    return record


if __name__ == "__main__":
    main()
