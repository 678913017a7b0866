"""Batched numerical inverse kinematics on any :class:`~kbm_torch.kinematics.KinematicsModel`.

Levenberg-Marquardt (damped least squares) with adaptive damping and step acceptance, run on
all targets x starts at once as one tensor program (no Python loop over targets):

- residual ``e = (p* - p(theta); w log(R* R(theta)^T))`` (position in the model's units, rotation by
  the SO(3) log map in the base frame, weighted by ``rotation_weight``; position targets keep the
  first part only);
- its Jacobian ``de/dtheta = -(J_v; w J_r^{-1}(log) J_w)`` from the model's geometric Jacobian
  (exact Gauss-Newton, not only near the solution);
- the step ``(A^T A + lambda I)^{-1} A^T e`` is accepted when it lowers ``|e|^2`` (then lambda
  shrinks) and rejected otherwise (lambda grows);
- joint limits through the parametrisation ``theta = mid + half sin(phi)`` of each limited joint, in
  which the step is taken (joints with a range of 2 pi or more step in theta and wrap instead);
  clamping a plain step instead left many starts stuck on a limit;
- optional null-space motion towards a rest posture, ``(I - A^+ A) k (rest - theta)``, which does
  not change the residual to first order (redundant arms).

A model learned by a KBM is solved exactly like the true robot: the solver sees only the contract.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import torch

from .._typing import ArrayLike
from .._validation import as_tensor, check_finite
from ..transforms import check_poses, so3_log, so3_right_jacobian_inverse
from .solution import IKSolution

if TYPE_CHECKING:
    from ..kinematics import KinematicsModel

_LAMBDA_MIN, _LAMBDA_MAX = 1e-12, 1e8
_LAMBDA_DOWN, _LAMBDA_UP = 0.1, 4.0


class IKState(NamedTuple):
    """What one LM iteration reads and writes; ``B`` = targets x starts, ``m`` = 3 or 6 residuals."""

    theta: torch.Tensor  # (B, dof)
    residual: torch.Tensor  # (B, m) weighted
    jacobian: torch.Tensor  # (B, m, dof), d(-residual)/dtheta
    position_error: torch.Tensor  # (B,)
    rotation_error: torch.Tensor  # (B,)
    damping: torch.Tensor  # (B,)
    null_scale: (
        torch.Tensor
    )  # (B,) step scale of the null-space motion: halves on rejection, doubles (to 1) on acceptance
    null_motion: torch.Tensor  # (B,) |(I - A^+ A) k (rest - theta)| at theta (0 without a rest posture)
    active: torch.Tensor  # (B,) bool, still iterating
    iterations: torch.Tensor  # (B,) long


class IKProblem(NamedTuple):
    """The constants of a solve (flattened over targets x starts)."""

    target_position: torch.Tensor  # (B, 3)
    target_rotation: torch.Tensor | None  # (B, 3, 3), None for position targets
    rotation_weight: float
    lower: torch.Tensor  # (dof,)
    upper: torch.Tensor  # (dof,)
    periodic: torch.Tensor  # (dof,) bool: wrap instead of clamping
    rest: torch.Tensor | None  # (B, dof)
    rest_gain: float
    rest_tolerance: float
    position_tolerance: float
    rotation_tolerance: float


def residual(
    model: KinematicsModel, theta: torch.Tensor, problem: IKProblem
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted residual ``(B, m)``, its Jacobian ``(B, m, dof)`` and the errors ``(B,)``, ``(B,)``."""
    if problem.target_rotation is None:
        p, jac = model.position_and_jacobian(theta)
        e = problem.target_position - p
        return e, jac, e.norm(dim=-1), torch.zeros_like(e[..., 0])
    pose, jac = model.pose_and_jacobian(theta)  # (B, 4, 4), (B, 6, dof)
    ep = problem.target_position - pose[..., :3, 3]
    er = so3_log(problem.target_rotation @ pose[..., :3, :3].transpose(-1, -2))  # (B, 3)
    ar = so3_right_jacobian_inverse(er) @ jac[..., 3:, :]  # (B, 3, dof)
    w = problem.rotation_weight
    e = torch.cat((ep, w * er), dim=-1)
    a = torch.cat((jac[..., :3, :], w * ar), dim=-2)
    return e, a, ep.norm(dim=-1), er.norm(dim=-1)


def project_to_limits(theta: torch.Tensor, problem: IKProblem) -> torch.Tensor:
    """Clamp into ``[lower, upper]``; joints with a range of at least 2 pi wrap into it."""
    lo, hi = problem.lower, problem.upper
    wrapped = lo + torch.remainder(theta - lo, 2 * math.pi)
    return torch.where(problem.periodic, wrapped, torch.minimum(torch.maximum(theta, lo), hi))


def lm_step(model: KinematicsModel, state: IKState, problem: IKProblem) -> IKState:
    """One Levenberg-Marquardt iteration on every (target, start) pair; pure (no host syncs of its
    own), so it can be wrapped in ``torch.compile``."""
    a, e = state.jacobian, state.residual
    dof = a.shape[-1]
    eye = torch.eye(dof, dtype=a.dtype, device=a.device)
    # limited joints step in phi with theta = mid + half sin(phi): the limits hold by construction and
    # a joint near its limit slows down smoothly instead of sticking to it (clamped steps get stuck)
    mid, half = (problem.upper + problem.lower) / 2, (problem.upper - problem.lower) / 2
    limited = ~problem.periodic
    ratio = ((state.theta - mid) / torch.where(half > 0, half, torch.ones_like(half))).clamp(-1 + 1e-9, 1 - 1e-9)
    phi = torch.asin(ratio)
    scale = torch.where(limited, half * torch.cos(phi), torch.ones_like(phi))  # d theta / d u, (B, dof)
    b = a * scale[:, None, :]
    hess = b.transpose(-1, -2) @ b  # (B, dof, dof)
    grad = (b.transpose(-1, -2) @ e[..., None])[..., 0]  # (B, dof)
    du = torch.linalg.solve(hess + state.damping[:, None, None] * eye, grad)
    candidate = torch.where(limited, mid + half * torch.sin(phi + du), state.theta + du)
    use_rest = problem.rest is not None and problem.rest_gain > 0
    if use_rest:
        candidate = candidate + state.null_scale[:, None] * _null_motion(a, state.theta, problem)
    candidate = project_to_limits(candidate, problem)
    e2, a2, pe2, re2 = residual(model, candidate, problem)
    task_ok2 = (pe2 < problem.position_tolerance) & (re2 < problem.rotation_tolerance)
    # a step is taken when it lowers the residual, or (null-space motion) keeps the task solved
    better = ((e2.pow(2).sum(-1) < e.pow(2).sum(-1)) | task_ok2) & state.active
    b1, b2 = better[:, None], better[:, None, None]
    damping = torch.where(better, state.damping * _LAMBDA_DOWN, state.damping * _LAMBDA_UP)
    damping = torch.where(state.active, damping.clamp(_LAMBDA_MIN, _LAMBDA_MAX), state.damping)
    null_scale = torch.where(better, (state.null_scale * 2).clamp(max=1.0), state.null_scale / 2)
    null_scale = torch.where(state.active, null_scale, state.null_scale)
    null_motion = state.null_motion
    if use_rest:
        null_motion = torch.where(better, _null_motion(a2, candidate, problem).norm(dim=-1), null_motion)
    new = IKState(
        theta=torch.where(b1, candidate, state.theta),
        residual=torch.where(b1, e2, e),
        jacobian=torch.where(b2, a2, a),
        position_error=torch.where(better, pe2, state.position_error),
        rotation_error=torch.where(better, re2, state.rotation_error),
        damping=damping,
        null_scale=null_scale,
        null_motion=null_motion,
        active=state.active,
        iterations=state.iterations + state.active.long(),
    )
    stalled = damping >= _LAMBDA_MAX
    return new._replace(active=state.active & ~_converged(new, problem) & ~stalled)


def _null_motion(a: torch.Tensor, theta: torch.Tensor, problem: IKProblem) -> torch.Tensor:
    """``(I - A^+ A) k (rest - theta)``, ``(B, dof)``: motion towards the rest posture that leaves the
    task unchanged to first order."""
    assert problem.rest is not None  # called only with a rest posture
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    null = eye - torch.linalg.pinv(a) @ a  # (B, dof, dof) projector onto the task's null space
    return (null @ (problem.rest_gain * (problem.rest - theta))[..., None])[..., 0]


def _prismatic(model, like: torch.Tensor) -> torch.Tensor:
    """``(dof,)`` bool: the model's prismatic joints (a Robot's or a KBM's joint types); they never wrap."""
    kinds = getattr(model, "joint_types", None)
    if kinds is None or len(kinds) != like.shape[0]:
        return torch.zeros(like.shape[0], dtype=torch.bool, device=like.device)
    return torch.tensor([k == "prismatic" for k in kinds], dtype=torch.bool, device=like.device)


def _targets(model, target):
    like = model.joint_limits
    target = as_tensor(target, name="target", like=like, owner="the model")
    check_finite(target, "target")
    if target.ndim >= 2 and target.shape[-2:] == (4, 4):
        if not model.has_orientation:
            raise ValueError(
                f"pose targets (..., 4, 4) need a model with orientation, but this {type(model).__name__} "
                "predicts positions only: pass target[..., :3, 3] (position targets) or learn a 12-output model"
            )
        poses = check_poses(target, "target")
        batch = target.shape[:-2]
        flat = poses.reshape(-1, 4, 4)
        return batch, flat[:, :3, 3], flat[:, :3, :3]
    if target.ndim >= 1 and target.shape[-1] == 3:
        return target.shape[:-1], target.reshape(-1, 3), None
    raise ValueError(f"expected target positions (..., 3) or poses (..., 4, 4), got {tuple(target.shape)}")


def _starts(model, n: int, seeds, restarts: int, generator) -> torch.Tensor:
    """``(n, R, dof)``: the given seeds, then ``restarts`` uniform draws inside the joint limits."""
    lim, dof = model.joint_limits, model.dof
    parts = []
    if seeds is not None:
        s = as_tensor(seeds, name="seeds", like=lim, owner="the model")
        check_finite(s, "seeds")
        if s.shape[-1:] != (dof,) or s.ndim > 3:
            raise ValueError(
                f"expected seeds of shape (dof,), (S, dof) or (N, S, dof) with dof = {dof}, got {tuple(s.shape)}"
            )
        if s.ndim == 1:
            s = s.expand(n, 1, dof)
        elif s.ndim == 2:
            s = s[:, None] if (s.shape[0] == n and n > 1) else s.expand(n, *s.shape)
        elif s.shape[0] != n:
            raise ValueError(f"seeds (N, S, dof) need N = {n} (one row per target), got {tuple(s.shape)}")
        parts.append(s)
    if restarts < 0:
        raise ValueError(f"restarts must be >= 0, got {restarts}")
    if restarts:
        u = torch.rand(n, restarts, dof, generator=generator, dtype=torch.float64).to(lim)
        parts.append(lim[:, 0] + u * (lim[:, 1] - lim[:, 0]))
    if not parts:
        raise ValueError("no starting configurations: give seeds or restarts >= 1")
    return torch.cat(parts, dim=1)


def solve_ik(
    model: KinematicsModel,
    target: ArrayLike,
    *,
    seeds: ArrayLike | None = None,
    restarts: int = 8,
    max_iter: int = 100,
    position_tolerance: float = 1e-4,
    rotation_tolerance: float = 1e-3,
    rotation_weight: float = 0.2,
    rest: ArrayLike | None = None,
    rest_gain: float = 0.0,
    rest_tolerance: float = 1e-4,
    damping: float = 1e-3,
    generator: torch.Generator | None = None,
    compile: bool = False,
    callback: Callable[[int, int], None] | None = None,
    keep_going: bool = False,
) -> IKSolution:
    """Solve ``model(theta) = target`` for every target, from several starts at once.

    Args:
        model: any :class:`~kbm_torch.kinematics.KinematicsModel` (``Robot``, ``KBM``, ``ComposedKBM``).
        target: ``(..., 3)`` positions or ``(..., 4, 4)`` poses (rigid transforms) in the model's
            base frame, in the model's dtype and device.
        seeds: starting configurations tried first: ``(dof,)`` or ``(S, dof)`` for every target,
            ``(N, dof)`` one per target (warm start along a trajectory, N = number of targets), or
            ``(N, S, dof)``.
        restarts: uniform random starts inside ``model.joint_limits`` per target, after the seeds.
        max_iter: LM iterations at most.
        position_tolerance: converged when the position error is below this (model units, e.g. m)...
        rotation_tolerance: ...and the rotation error below this (radians; pose targets).
        rotation_weight: weight of the rotation residual (length units per radian).
        rest: ``(dof,)`` or ``(N, dof)`` rest posture for the null-space objective (redundant arms);
            with ``rest_gain > 0`` each step adds ``(I - A^+ A) rest_gain (rest - theta)``.
        rest_gain: gain of the null-space objective (0: off).
        rest_tolerance: with a rest posture, a start has converged when also its null-space motion
            is below this (radians): it is as close to ``rest`` as the task allows (locally).
        damping: initial LM damping ``lambda`` (adapted per start).
        generator: for the random restarts.
        compile: run the iteration through ``torch.compile`` (worth it for long runs on a GPU).
        callback: ``callback(iteration, n_active)`` after each iteration (progress reporting).
        keep_going: iterate every start to convergence (``all_theta`` then holds every solution
            found); by default a target's other starts stop once one of them converged.

    Returns:
        :class:`IKSolution`; ``theta (..., dof)`` with ``...`` the targets' batch shape.

    Example:
        >>> import torch
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(3, dtype=torch.float64)
        >>> goal = arm.position(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64))
        >>> sol = solve_ik(arm, goal, generator=torch.Generator().manual_seed(0))
        >>> bool(sol.converged), bool((arm.position(sol.theta) - goal).norm() < 1e-4)
        (True, True)
    """
    for name, value in (
        ("max_iter", max_iter),
        ("position_tolerance", position_tolerance),
        ("rotation_tolerance", rotation_tolerance),
        ("rotation_weight", rotation_weight),
        ("damping", damping),
        ("rest_tolerance", rest_tolerance),
    ):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    if not (isinstance(rest_gain, (int, float)) and math.isfinite(rest_gain) and rest_gain >= 0):
        raise ValueError(f"rest_gain must be >= 0, got {rest_gain!r}")
    batch, target_position, target_rotation = _targets(model, target)
    n = target_position.shape[0]
    starts = _starts(model, n, seeds, restarts, generator)  # (n, R, dof)
    r, dof = starts.shape[1], model.dof
    lim = model.joint_limits
    rest_flat = None
    if rest is not None:
        rest_t = as_tensor(rest, name="rest", like=lim, owner="the model")
        check_finite(rest_t, "rest")
        if rest_t.shape not in ((dof,), (n, dof)):
            raise ValueError(f"expected rest of shape ({dof},) or ({n}, {dof}), got {tuple(rest_t.shape)}")
        rest_flat = rest_t.expand(n, dof).repeat_interleave(r, dim=0)
    problem = IKProblem(
        target_position=target_position.repeat_interleave(r, dim=0),
        target_rotation=None if target_rotation is None else target_rotation.repeat_interleave(r, dim=0),
        rotation_weight=float(rotation_weight),
        lower=lim[:, 0],
        upper=lim[:, 1],
        periodic=((lim[:, 1] - lim[:, 0]) >= 2 * math.pi - 1e-9) & ~_prismatic(model, lim),
        rest=rest_flat,
        rest_gain=float(rest_gain),
        rest_tolerance=float(rest_tolerance),
        position_tolerance=float(position_tolerance),
        rotation_tolerance=float(rotation_tolerance),
    )
    theta = project_to_limits(starts.reshape(n * r, dof), problem)
    state = _initial_state(model, theta, problem, damping)
    step = torch.compile(lm_step, dynamic=True) if compile else lm_step
    for it in range(max_iter):
        idx = state.active.nonzero()[:, 0]
        if idx.numel() == 0:
            break
        # iterate on the active (target, start) pairs only: most converge in a few iterations
        sub = step(model, _take(state, idx), _take_problem(problem, idx))
        state = IKState(*(full.index_copy(0, idx, part) for full, part in zip(state, sub)))
        if not keep_going:  # a target is done once one of its starts converged
            solved = _converged(state, problem)
            solved = solved.reshape(n, r).any(dim=1).repeat_interleave(r)
            state = state._replace(active=state.active & ~solved)
        if callback is not None:
            callback(it + 1, int(state.active.sum()))
    return _collect(state, problem, batch, n, r, target_rotation is None)


def _take(state: IKState, idx: torch.Tensor) -> IKState:
    return IKState(*(t.index_select(0, idx) for t in state))


def _take_problem(problem: IKProblem, idx: torch.Tensor) -> IKProblem:
    def sel(t):
        return None if t is None else t.index_select(0, idx)

    return problem._replace(
        target_position=sel(problem.target_position),
        target_rotation=sel(problem.target_rotation),
        rest=sel(problem.rest),
    )


def _converged(state: IKState, problem: IKProblem) -> torch.Tensor:
    """Task solved and (with a rest posture) no null-space motion left, ``(B,)``."""
    task = (state.position_error < problem.position_tolerance) & (state.rotation_error < problem.rotation_tolerance)
    return task & (state.null_motion < problem.rest_tolerance)


def _initial_state(model, theta: torch.Tensor, problem: IKProblem, damping: float) -> IKState:
    e, a, pe, re = residual(model, theta, problem)
    b = theta.shape[0]
    null_motion = torch.zeros_like(pe)
    if problem.rest is not None and problem.rest_gain > 0:
        null_motion = _null_motion(a, theta, problem).norm(dim=-1)
    state = IKState(
        theta=theta,
        residual=e,
        jacobian=a,
        position_error=pe,
        rotation_error=re,
        damping=torch.full((b,), float(damping), dtype=theta.dtype, device=theta.device),
        null_scale=torch.ones(b, dtype=theta.dtype, device=theta.device),
        null_motion=null_motion,
        active=torch.ones(b, dtype=torch.bool, device=theta.device),
        iterations=torch.zeros(b, dtype=torch.long, device=theta.device),
    )
    return state._replace(active=~_converged(state, problem))


def _collect(state: IKState, problem: IKProblem, batch, n: int, r: int, position_only: bool) -> IKSolution:
    dof = state.theta.shape[-1]
    pe, re = state.position_error.reshape(n, r), state.rotation_error.reshape(n, r)
    conv = (pe < problem.position_tolerance) & (re < problem.rotation_tolerance)
    cost = state.residual.pow(2).sum(-1).reshape(n, r)
    worst = cost.amax() if cost.numel() else cost.new_zeros(())
    score = torch.where(conv, cost, cost + worst.clamp_min(1.0) + 1.0)  # converged first
    best = score.argmin(dim=1)  # (n,)
    rows = torch.arange(n, device=best.device)
    thetas = state.theta.reshape(n, r, dof)
    return IKSolution(
        theta=thetas[rows, best].reshape(*batch, dof),
        converged=conv[rows, best].reshape(batch),
        position_error=pe[rows, best].reshape(batch),
        rotation_error=re[rows, best].reshape(batch),
        iterations=state.iterations.reshape(n, r)[rows, best].reshape(batch),
        restart=best.reshape(batch),
        all_theta=thetas.reshape(*batch, r, dof),
        all_converged=conv.reshape(*batch, r),
        all_position_error=pe.reshape(*batch, r),
        all_rotation_error=re.reshape(*batch, r),
        position_only=position_only,
    )
