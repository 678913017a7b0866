"""Thesis Fig. 6.10: incremental learning (NLMS, delta rule) of the inverse dynamics while the 4-dof
PUMA-560 holds a heavy tool and moves its end effector along the "figure eight" (ch. 6.2.3).

Setup:

- robots: ``puma560(dof=4)`` without the tool (the prior model's world) and
  ``puma560(dof=4, tool_mass=2.5, tool_offset=(0, 0, 0.2))``, a 2.5 kg point mass 0.2 m from the
  flange along its z axis (the thesis: "a heavy object with a length of 20 centimeters and a weight of
  25 kilograms ... The center of mass is located in the tip"; we read 25 kg as a typo for 2.5 kg,
  KBM_NOTES §6). With joints 5 and 6 fixed at 0 the flange z axis is the forearm axis, so the tool
  extends the forearm by 0.2 m, lies on joint 4's axis and loads joints 1-3 only. No noise.
- trajectory: the end effector of the 4-dof arm (the flange, i.e. the wrist centre) follows
  ``g(a) = (0.4 sin a, -0.5, 0.4 cos(a / 2) + 0.2)`` (thesis, metres), ``a`` from -2 pi to 2 pi in ten
  seconds (one period), three periods, in a frame at the shoulder (see ``SHOULDER``). The joint path
  is, on each target, the posture nearest to a rest posture (:func:`ik_path`: damped least squares
  with ``robot.jacobian`` for the first target, then Newton on the KKT system), a smooth function of
  the target and hence periodic. Joint 4 does not move the flange, so it stays at its rest value.
  ``qd`` and ``qdd`` are spectral derivatives of the periodic path (FFT over a fine grid of
  ``42 * FINE`` points per period). 42 samples per period are recorded; even samples train, odd
  samples test (21 + 21 per period, the same phases every period).
- model: ``DBM(4)`` fitted by LLMS to noise-free samples of the tool-less arm (the thesis's "perfect
  model of the dynamics prior to holding the tool"), then ``partial_fit(lr=nu)`` once per training
  sample in the order of the motion, for several learning rates ``nu``.
- errors: after every training sample, the RMS torque error (N m, pooled over the joints) over the 21
  distinct test states of a period, and the nMSE (``MSE_j / Var(tau_j)`` over those states, averaged
  over the joints whose torque varies); and online, the error on each test sample when it is recorded.

Everything is float64 on the CPU.
"""

from __future__ import annotations

import copy
import math
from functools import lru_cache

import torch

from kbm_torch import metrics
from kbm_torch.data import sample_intra

from ._common import Progress, finish_axes, generator, pyplot, row, save_figure
from ._plots import COLORS

DOF = 4
DTYPE = torch.float64
PERIOD_S = 10.0
SAMPLES_PER_PERIOD = 42
FINE = 8  # IK grid points per recorded sample (spectral derivatives)
TOOL_MASS_KG = 2.5
TOOL_LENGTH_M = 0.2

THESIS = {
    "fig6_10": {
        "figure": "Fig. 6.10",
        "caption": "Experiment for incrementally learning the inverse dynamics. (a) The 'figure eight' trajectory the "
        "robot executes during the experiment. (b) The recorded data is alternatingly divided into test (blue) and "
        "training samples (red). (c) The robot adapts to holding a heavy tool. Four KBM models were initialized with "
        "an 'ideal' of the inverse dynamics model pior to tool use. Then they were trained to absorb the tool. Four "
        "different learn rates are examined.",
        "quotes": [
            "No artificial noise is used in this experiment and a perfect model of the dynamics prior to holding the "
            "tool is created by batch learning. Then a heavy object with a length of 20 centimeters and a weight of 25 "
            "kilograms is attached to the end-effector. The center of mass is located in the tip of the simulated tool.",
            "g(.) : [-2 pi, 2 pi] -> R^3, alpha -> (0.4 sin alpha, -0.5, 0.4 cos alpha/2 + 0.2)^T, where the parameter "
            "alpha varies between (-2 pi) and (2 pi) within ten seconds.",
            "42 value pairs of generalized coordinates are recorded during a single period. The values are "
            "alternatingly divided into training and test samples ... The experiments terminates after three "
            "repetitions of the periodic movement.",
            "the prediction error reduces surprisingly quickly in this scenario- already during the first repetition. "
            "Further, it shows that lower adaptation rates initially lead to better adaptation while these decrease in "
            "the long term.",
            "The similarity of the training samples also explains why a lower adaptation rate initially leads to better "
            "results while higher rates show a mild effect of overfitting.",
        ],
        "numbers": {
            "tool_mass_kg_printed": 25.0,
            "tool_mass_kg_used": TOOL_MASS_KG,
            "tool_length_m": TOOL_LENGTH_M,
            "period_s": PERIOD_S,
            "samples_per_period": SAMPLES_PER_PERIOD,
            "periods": 3,
            "n_learn_rates": 4,
        },
    },
}
SETTINGS = {
    "full": {"periods": 3, "lrs": [0.05, 0.2, 0.5, 1.0], "prior_samples": 3 * 1831},
    "quick": {"periods": 2, "lrs": [0.2, 1.0], "prior_samples": 2 * 1831},
}


# ---------------------------------------------------------------- robots and the path
@lru_cache(maxsize=2)
def robots():
    """``(tool-less, with tool)`` 4-dof PUMA-560 models, float64."""
    from kbm_torch.robots import puma560

    return (
        puma560(dof=DOF, dtype=DTYPE),
        puma560(dof=DOF, tool_mass=TOOL_MASS_KG, tool_offset=(0.0, 0.0, TOOL_LENGTH_M), dtype=DTYPE),
    )


def figure_eight(a: torch.Tensor, origin=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """The thesis's figure eight ``g(a) = (0.4 sin a, -0.5, 0.4 cos(a / 2) + 0.2) + origin``.

    Args:
        a: ``(...)`` curve parameter in radians (one period: ``[-2 pi, 2 pi)``).
        origin: ``(3,)`` where the thesis's frame sits in the robot's base frame (metres).

    Returns:
        ``(..., 3)`` positions in metres.
    """
    o = torch.as_tensor(origin, dtype=a.dtype, device=a.device)
    return torch.stack([0.4 * torch.sin(a), torch.full_like(a, -0.5), 0.4 * torch.cos(a / 2) + 0.2], dim=-1) + o


def ik_path(
    position,
    jacobian,
    targets: torch.Tensor,
    q0: torch.Tensor,
    *,
    stride: int = 1,
    damping: float = 1e-3,
    tol: float = 1e-12,
    max_iter: int = 100,
) -> torch.Tensor:
    """Joint path through a sequence of positions: on each target the posture nearest to a rest posture.

    Per target ``x`` the path solves ``min |q - rest|^2`` subject to ``position(q) = x`` (with as many
    joints as coordinates that is plain IK). ``rest`` is the damped-least-squares solution for the
    first target from the guess ``q0``. Every ``stride``-th target is then solved by Newton's method on
    the KKT system from the previous one (continuation); the targets in between start from the linear
    interpolation of their neighbours and are solved together (batched Newton). The solution is a
    smooth function of the target, so a closed curve of targets gives a closed joint path.

    Args:
        position: ``(B, dof) -> (B, 3)`` forward kinematics of the point that follows the targets.
        jacobian: ``(B, dof) -> (B, 3, dof)`` its translational Jacobian (e.g. ``robot.position_jacobian(q)``).
        targets: ``(n, 3)`` positions in metres, ordered along the path.
        q0: ``(dof,)`` the start guess (picks the branch: elbow up or down, ...).
        stride: solve every ``stride``-th target sequentially, the rest batched.
        damping: DLS damping of the first target's solve (metres).
        tol: convergence tolerance on the position (metres) and on the step (radians).
        max_iter: iterations per solve.

    Returns:
        ``(n, dof)`` joint angles.

    Raises:
        RuntimeError: if a target is not reached to ``tol`` (out of reach, or a singularity).
    """
    if targets.ndim != 2 or targets.shape[-1] != 3 or targets.shape[0] < 1:
        raise ValueError(f"expected targets of shape (n, 3), n >= 1 (positions in metres), got {tuple(targets.shape)}")
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"expected stride as an int >= 1, got {stride!r}")
    q = q0.reshape(1, -1).clone()
    eye3 = torch.eye(3, dtype=q.dtype, device=q.device)
    for _ in range(max_iter):  # DLS to the first target
        e = targets[:1] - position(q)  # (1, 3)
        jac = jacobian(q)[0]  # (3, dof)
        step = jac.T @ torch.linalg.solve(jac @ jac.T + damping**2 * eye3, e[0])
        q = q + step
        if float(e.norm()) < tol and float(step.norm()) < tol:
            break
    else:
        _not_reached(targets[:1], position(q), max_iter)
    q = torch.remainder(q + math.pi, 2 * math.pi) - math.pi  # the same posture, angles in [-pi, pi)
    rest = q[0].clone()
    coarse_idx = list(range(0, targets.shape[0], stride))
    coarse = []
    for k in coarse_idx:
        q = _nearest_posture(position, jacobian, targets[k : k + 1], q, rest, tol, max_iter)
        coarse.append(q[0])
    coarse = torch.stack(coarse)  # (n_coarse, dof)
    if stride == 1:
        return coarse
    # linear interpolation between consecutive coarse solutions as the start of the batched solve
    n = targets.shape[0]
    pos = torch.arange(n, dtype=q.dtype, device=q.device) / stride
    lo = pos.floor().long().clamp(max=len(coarse_idx) - 1)
    hi = (lo + 1).clamp(max=len(coarse_idx) - 1)
    w = (pos - lo.to(q.dtype)).clamp(0, 1)[:, None]
    start = (1 - w) * coarse[lo] + w * coarse[hi]  # (n, dof)
    return _nearest_posture(position, jacobian, targets, start, rest, tol, max_iter)


def _nearest_posture(position, jacobian, targets, q, rest, tol, max_iter, fd_step: float = 1e-6):
    """Batched Newton on ``(q - rest) + J^T lam = 0``, ``position(q) = target`` for ``(B, 3)`` targets.

    The Hessian of the Lagrangian, ``I + sum_i lam_i d^2 p_i / dq^2``, takes the second derivatives from
    central differences of ``jacobian``: they set the convergence rate only, not the solution.
    """
    b, dof = q.shape
    eye = torch.eye(dof, dtype=q.dtype, device=q.device)
    zeros = torch.zeros(b, 3, 3, dtype=q.dtype, device=q.device)
    for _ in range(max_iter):
        e = position(q) - targets  # (B, 3)
        jac = jacobian(q)  # (B, 3, dof)
        # least-squares multipliers for the current point (keeps Newton local and warm-start free)
        lam = -torch.linalg.solve(jac @ jac.mT, (jac @ (q - rest)[..., None]))[..., 0]  # (B, 3)
        d2 = torch.stack(
            [(jacobian(q + fd_step * eye[j]) - jacobian(q - fd_step * eye[j])) / (2 * fd_step) for j in range(dof)],
            dim=-1,
        )  # (B, 3, dof, dof): d J[:, i, k] / d q_j
        hess = eye + torch.einsum("bi,bikj->bkj", lam, d2)
        kkt = torch.cat([torch.cat([hess, jac.mT], dim=2), torch.cat([jac, zeros], dim=2)], dim=1)  # (B, dof+3, dof+3)
        rhs = -torch.cat([(q - rest) + (jac.mT @ lam[..., None])[..., 0], e], dim=1)
        step = torch.linalg.solve(kkt, rhs)[:, :dof]  # (B, dof)
        q = q + step
        if float(e.norm(dim=1).max()) < tol and float(step.norm(dim=1).max()) < tol:
            return q
    _not_reached(targets, position(q), max_iter)


def _not_reached(targets: torch.Tensor, reached: torch.Tensor, iters: int):
    err = (targets - reached).norm(dim=-1)
    k = int(err.argmax())
    raise RuntimeError(
        f"IK did not converge: position error {float(err[k]):.3g} m at target {targets[k].tolist()} after "
        f"{iters} iterations; the target may be out of reach or near a singularity (move the trajectory "
        "or pick another start posture q0)"
    )


def spectral_derivatives(q: torch.Tensor, period: float) -> tuple[torch.Tensor, torch.Tensor]:
    """First and second time derivatives of a periodic path sampled uniformly over one period.

    Args:
        q: ``(n, dof)`` values at ``t_k = k period / n``, ``k = 0..n-1`` (smooth and periodic).
        period: seconds.

    Returns:
        ``qd (n, dof)``, ``qdd (n, dof)`` (per second, per second squared).
    """
    n = q.shape[0]
    omega = 2 * math.pi * torch.fft.fftfreq(n, d=period / n, dtype=q.dtype, device=q.device)  # (n,) rad/s
    spec = torch.fft.fft(q, dim=0)  # (n, dof)
    first = 1j * omega
    if n % 2 == 0:
        first[n // 2] = 0  # the Nyquist mode has no odd derivative
    qd = torch.fft.ifft(first[:, None] * spec, dim=0).real
    qdd = torch.fft.ifft(-(omega**2)[:, None] * spec, dim=0).real
    return qd, qdd


# ---------------------------------------------------------------- the recorded motion
SHOULDER = (0.0, 0.0, 0.6718)  # rtb's d_1: the thesis's frame at the shoulder (see path_setup())
Q_START = (-math.pi / 2, -0.5, 0.5, 0.0)  # IK start guess: arm towards -y, elbow up


def recorded_motion(periods: int) -> dict:
    """The figure-eight motion recorded at 42 samples per period over ``periods`` periods.

    Returns:
        ``{"t": (n,), "x": (n, 3), "q", "qd", "qdd": (n, 4), "train": (n,) bool, "closing_gap": float,
        "fine_points": int}`` with ``n = 42 * periods``; ``closing_gap`` is ``max |q(T) - q(0)|`` of the IK
        path (rad), which shows the path is periodic.
    """
    robot = robots()[0]
    n_fine = SAMPLES_PER_PERIOD * FINE
    t_fine = torch.arange(n_fine + 1, dtype=DTYPE) * (PERIOD_S / n_fine)  # one period, both ends
    targets = figure_eight(-2 * math.pi + 4 * math.pi * t_fine / PERIOD_S, SHOULDER)  # (n_fine + 1, 3)
    q_fine = ik_path(
        robot.position, lambda q: robot.position_jacobian(q), targets, torch.tensor(Q_START, dtype=DTYPE), stride=FINE
    )
    gap = float((q_fine[-1] - q_fine[0]).abs().max())
    q_fine = q_fine[:-1]
    qd_fine, qdd_fine = spectral_derivatives(q_fine, PERIOD_S)
    pick = torch.arange(0, n_fine, FINE)  # the 42 recorded phases
    k = torch.arange(SAMPLES_PER_PERIOD * periods)
    phase = pick[k % SAMPLES_PER_PERIOD]
    return {
        "t": k.to(DTYPE) * (PERIOD_S / SAMPLES_PER_PERIOD),
        "x": targets[phase],
        "q": q_fine[phase],
        "qd": qd_fine[phase],
        "qdd": qdd_fine[phase],
        "train": k % 2 == 0,
        "closing_gap": gap,
        "fine_points": n_fine,
    }


def prior_model(n: int, seed: int, motion: dict):
    """``DBM(4)`` fitted by LLMS to ``n`` noise-free samples of the tool-less arm (the 'ideal' model).

    Angles uniform on the whole circle, velocities and accelerations uniform in boxes 1.5 times the
    motion's largest magnitudes, so the fit covers the motion (it is exact everywhere anyway).
    """
    from kbm_torch.models import DBM

    gen = generator(seed, "dbm-prior")
    qd_max = 1.5 * float(motion["qd"].abs().max())
    qdd_max = 1.5 * float(motion["qdd"].abs().max())
    q = sample_intra(n, DOF, math.pi, generator=gen, dtype=DTYPE)
    qd = sample_intra(n, DOF, qd_max, generator=gen, dtype=DTYPE)
    qdd = sample_intra(n, DOF, qdd_max, generator=gen, dtype=DTYPE)
    model = DBM(DOF, dtype=DTYPE).fit(q, qd, qdd, robots()[0].inverse_dynamics(q, qd, qdd), method="lstsq")
    return model, {"n_samples": n, "q_box_rad": math.pi, "qd_box": qd_max, "qdd_box": qdd_max}


def _errors(model, q, qd, qdd, tau) -> tuple[float, float, list[float]]:
    """RMSE (N m, pooled), nMSE (mean over joints; joints with zero variance left out) and per-joint RMSE."""
    pred = model.predict(q, qd, qdd)
    mse = (pred - tau).pow(2).mean(dim=0)  # (4,)
    moving = tau.var(dim=0) > 0  # (4,)
    return (
        float(mse.mean().sqrt()),
        float(metrics.nmse(pred[:, moving], tau[:, moving], correction=1).mean()),
        [float(v) for v in mse.sqrt()],
    )


def learning_curve(prior, motion: dict, tau: torch.Tensor, lr: float) -> dict:
    """NLMS from a copy of ``prior``, one update per training sample in the order of the motion.

    Returns:
        ``{"rmse", "nmse": [after 0, 1, ... training samples], "rmse_per_joint_final", "online": [per test sample]}``:
        errors over the distinct test states of one period, and the error on each test sample when it is
        recorded (before the next training sample; pooled RMS over the joints, N m).
    """
    model = copy.deepcopy(prior)
    q, qd, qdd, train = motion["q"], motion["qd"], motion["qdd"], motion["train"]
    test = [k for k in range(SAMPLES_PER_PERIOD) if not bool(train[k])]  # one period's test states
    tq, tqd, tqdd, ttau = q[test], qd[test], qdd[test], tau[test]
    rmse, nmse, online = [], [], []
    first = _errors(model, tq, tqd, tqdd, ttau)
    rmse.append(first[0])
    nmse.append(first[1])
    for k in range(q.shape[0]):
        if bool(train[k]):
            model.partial_fit(q[k : k + 1], qd[k : k + 1], qdd[k : k + 1], tau[k : k + 1], lr=lr)
            r, n, per_joint = _errors(model, tq, tqd, tqdd, ttau)
            rmse.append(r)
            nmse.append(n)
        else:
            err = model.predict(q[k : k + 1], qd[k : k + 1], qdd[k : k + 1]) - tau[k : k + 1]
            online.append(float(err.pow(2).mean().sqrt()))
    return {"rmse": rmse, "nmse": nmse, "rmse_per_joint_final": per_joint, "online": online}


def run(name: str, *, quick: bool, seed: int) -> dict:
    """Run ``fig6_10``; returns ``{"setup": ..., "results": ...}``."""
    cfg = SETTINGS["quick" if quick else "full"]
    progress = Progress(name, 2 + len(cfg["lrs"]))
    motion = recorded_motion(cfg["periods"])
    plain, tool = robots()
    tau_plain = plain.inverse_dynamics(motion["q"], motion["qd"], motion["qdd"])  # (n, 4)
    tau_tool = tool.inverse_dynamics(motion["q"], motion["qd"], motion["qdd"])
    progress.step(f"figure eight: {motion['q'].shape[0]} samples, IK path closes to {motion['closing_gap']:.1e} rad")
    prior, prior_info = prior_model(cfg["prior_samples"], seed, motion)
    prior_err = _errors(prior, motion["q"], motion["qd"], motion["qdd"], tau_plain)
    progress.step(f"prior DBM (tool-less arm): RMSE {prior_err[0]:.2e} N m on the motion")
    curves = {}
    for lr in cfg["lrs"]:
        curves[str(lr)] = learning_curve(prior, motion, tau_tool, lr)
        c = curves[str(lr)]["rmse"]
        progress.step(f"lr={lr:g}: RMSE {c[0]:.3g} -> {c[SAMPLES_PER_PERIOD // 2]:.3g} (1 period) -> {c[-1]:.3g} N m")
    test = ~motion["train"][:SAMPLES_PER_PERIOD]
    setup = {
        "robots": "puma560(dof=4) and puma560(dof=4, tool_mass=2.5, tool_offset=(0, 0, 0.2)): a 2.5 kg point mass 0.2 m "
        "along the flange z axis (the thesis prints 25 kg, read as 2.5 kg: KBM_NOTES §6); with q5 = q6 = 0 that axis is the "
        "forearm axis, so the tool loads joints 1-3 only; rigid-body dynamics only",
        "trajectory": "the flange (end effector of the 4-dof arm, the wrist centre) follows g(a) = (0.4 sin a, -0.5, "
        f"0.4 cos(a/2) + 0.2) m + {SHOULDER} (the thesis's frame at the shoulder: rtb-python's PUMA has its base "
        f"d_1 = 0.6718 m below the shoulder, MATLAB RTB 9's had none), a from -2 pi to 2 pi in {PERIOD_S:g} s",
        "ik": f"nearest posture to the rest posture on each target (Newton on the KKT system, tolerance 1e-12 m), rest = "
        f"the DLS solution from q0 = {tuple(round(v, 4) for v in Q_START)} (elbow up); joint 4 does not move the flange "
        "position, so it stays at its rest value 0",
        "derivatives": f"qd, qdd spectrally (FFT) from {motion['fine_points']} IK points per period",
        "recording": f"{SAMPLES_PER_PERIOD} samples per period, {cfg['periods']} periods; even samples train, odd test "
        "(the same 21 phases each period)",
        "prior_model": f"DBM(4).fit(method='lstsq') on {prior_info['n_samples']} noise-free samples of the tool-less "
        f"arm: q uniform in [-pi, pi]^4, |qd| <= {prior_info['qd_box']:.3g} rad/s, |qdd| <= {prior_info['qdd_box']:.3g} "
        "rad/s^2",
        "learner": "DBM.partial_fit(q, qd, qdd, tau, lr) on each training sample in the order of the motion (NLMS in the "
        "Bezier metric, eq. 4.9)",
        "learn_rates": cfg["lrs"],
        "errors": "RMSE in N m pooled over the 4 joints and nMSE (MSE_j / Var(tau_j) over the test states, mean over "
        "the joints), on the 21 distinct test states of a period after each training sample; online: the RMSE of "
        "each test sample when it is recorded",
        "noise": "none (thesis)",
    }
    results = {
        "t": [float(v) for v in motion["t"]],
        "x": motion["x"].tolist(),
        "q": motion["q"].tolist(),
        "qd_max": [float(v) for v in motion["qd"].abs().max(dim=0).values],
        "qdd_max": [float(v) for v in motion["qdd"].abs().max(dim=0).values],
        "train": [bool(v) for v in motion["train"]],
        "closing_gap_rad": motion["closing_gap"],
        "tau_rms_tool": float(tau_tool[:SAMPLES_PER_PERIOD][test].pow(2).mean().sqrt()),
        "tool_effect_rms": float((tau_tool - tau_plain).pow(2).mean().sqrt()),
        "tool_effect_per_joint_rms": [float(v) for v in (tau_tool - tau_plain).pow(2).mean(dim=0).sqrt()],
        "prior": {
            **prior_info,
            "rmse_on_motion": prior_err[0],
            "max_abs_on_motion": float(
                (prior.predict(motion["q"], motion["qd"], motion["qdd"]) - tau_plain).abs().max()
            ),
        },
        "learn_rates": cfg["lrs"],
        "train_per_period": SAMPLES_PER_PERIOD // 2,
        "curves": curves,
    }
    return {"setup": setup, "results": results}


# ---------------------------------------------------------------- plot
def plot(record: dict, path: str) -> bool:
    """Write the figure: (a) the path with train/test samples, (b) error after each training sample,
    (c) online error of each test sample; returns False when matplotlib is missing."""
    plt = pyplot()
    if plt is None:
        return False
    res = record["results"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), gridspec_kw={"width_ratios": [1, 1.4, 1.4]})
    x = torch.tensor(res["x"])
    train = torch.tensor(res["train"])
    n_period = 2 * res["train_per_period"]
    ax = axes[0]
    ax.plot(x[:n_period, 0], x[:n_period, 2], color="0.6", lw=0.8)
    ax.scatter(
        x[:n_period][train[:n_period], 0], x[:n_period][train[:n_period], 2], s=14, color="tab:red", label="train"
    )
    ax.scatter(
        x[:n_period][~train[:n_period], 0], x[:n_period][~train[:n_period], 2], s=14, color="tab:blue", label="test"
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m] (base frame)")
    ax.set_title("(a, b) flange path, y = -0.5 m, one period", fontsize=10)
    ax.legend(fontsize=7)
    per = res["train_per_period"]
    for j, lr in enumerate(res["learn_rates"]):
        c = res["curves"][str(lr)]
        color = COLORS[j % len(COLORS)]
        axes[1].plot(range(len(c["rmse"])), c["rmse"], color=color, lw=1.5, label=f"nu = {lr:g}")
        t_test = [t for t, tr in zip(res["t"], res["train"]) if not tr]
        axes[2].plot(t_test, c["online"], color=color, lw=1.2, marker=".", ms=3, label=f"nu = {lr:g}")
    for k in range(1, len(res["curves"][str(res["learn_rates"][0])]["rmse"]) // per + 1):
        axes[1].axvline(k * per, color="0.7", lw=0.8)
        axes[2].axvline(k * 10.0, color="0.7", lw=0.8)
    finish_axes(
        axes[1],
        xlabel="training samples seen (grey: period ends)",
        ylabel="RMS torque error [N m]",
        title="(c) error on the 21 test states after each update",
    )
    finish_axes(
        axes[2],
        xlabel="time [s]",
        ylabel="RMS torque error [N m]",
        title="online: error of each test sample when recorded",
    )
    fig.suptitle("Fig. 6.10 (ours): NLMS adapting the tool-less DBM(4) to a 2.5 kg tool on the PUMA-560", fontsize=11)
    save_figure(fig, path)
    return True


# ---------------------------------------------------------------- comparison with the thesis
def compare(record: dict, others: dict | None = None) -> list[dict]:
    """Rows for RESULTS.md (``others`` unused)."""
    res = record["results"]
    lrs, per = res["learn_rates"], res["train_per_period"]
    c = {lr: res["curves"][str(lr)]["rmse"] for lr in lrs}
    start = c[lrs[0]][0]
    after1 = {lr: c[lr][per] for lr in lrs}
    early = {lr: sum(c[lr][1 : per + 1]) / per for lr in lrs}
    end = {lr: c[lr][-1] for lr in lrs}
    lo, hi = min(lrs), max(lrs)
    prior = res["prior"]
    rows = [
        row(
            "a perfect model of the tool-less dynamics by batch learning",
            "perfect",
            f"max |error| {prior['max_abs_on_motion']:.1e} N m on the motion",
            prior["max_abs_on_motion"] < 1e-6,
            f"LLMS on {prior['n_samples']} noise-free samples; decided as: below 1e-6 N m",
        ),
        row(
            "the tool influences the dynamics greatly",
            "greatly",
            f"tool-less model on the tool arm: RMSE {start:.3g} N m (torque RMS {res['tau_rms_tool']:.3g} N m; per joint "
            + ", ".join(f"{v:.3g}" for v in res["tool_effect_per_joint_rms"])
            + ")",
            start > 0.1 * res["tau_rms_tool"],
            "decided as: start error above 10 % of the torque RMS",
        ),
        row(
            "the error reduces quickly, already during the first repetition",
            "within period 1",
            ", ".join(f"nu = {lr:g}: {100 * after1[lr] / start:.0f} %" for lr in lrs) + " of the start after 1 period",
            all(after1[lr] < 0.5 * start for lr in lrs),
            f"after the first {per} training samples; decided as: below half the start error for every rate",
        ),
        row(
            "lower adaptation rates initially lead to better adaptation",
            "lower nu better early",
            ", ".join(f"nu = {lr:g}: {early[lr]:.3g}" for lr in lrs) + " N m mean over period 1",
            all(early[a] <= early[b] for a, b in zip(lrs, lrs[1:])),
            "mean test RMSE over the first period's updates; decided as: non-decreasing in nu",
        ),
        row(
            "... this advantage decreases in the long term (higher rates: mild overfitting)",
            "advantage shrinks",
            f"error(nu = {lo:g}) / error(nu = {hi:g}): {early[lo] / early[hi]:.2f} in period 1, {end[lo] / end[hi]:.2f} "
            f"at the end; final: " + ", ".join(f"{end[lr]:.3g}" for lr in lrs) + " N m",
            end[lo] / end[hi] > early[lo] / early[hi] if early[lo] < early[hi] else None,
            "decided as: the ratio of the lowest to the highest rate's error is below 1 in period 1 and grows towards the "
            "end; n/a when the lowest rate has no advantage in period 1",
        ),
    ]
    return rows
