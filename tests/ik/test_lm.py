"""Batched Levenberg-Marquardt IK (kbm_torch.ik.solve_ik) on the true robot and on learned models."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.ik import IKSolution, solve_ik
from kbm_torch.ik.lm import IKProblem, _initial_state, lm_step
from kbm_torch.robots import thesis_arm
from kbm_torch.transforms import pose_error

F64 = torch.float64


def _inside(robot, n, seed, shrink=1.0):
    gen = torch.Generator().manual_seed(seed)
    lim = robot.joint_limits.to(F64)
    mid, half = lim.mean(1), (lim[:, 1] - lim[:, 0]) / 2 * shrink
    return (mid + (2 * torch.rand(n, robot.dof, generator=gen, dtype=F64) - 1) * half).to(robot.joint_limits.dtype)


@pytest.fixture(scope="module")
def arm6():
    return thesis_arm(6, dtype=F64)


@pytest.fixture(scope="module")
def limited_arm():
    """The thesis 6R arm with joint limits of +-150 deg (tested against the limits)."""
    arm = thesis_arm(6, dtype=F64)
    arm.joint_limits = torch.tensor([[-2.6, 2.6]] * 6, dtype=F64)
    return arm


def test_pose_targets_on_the_true_robot(arm6):
    theta = _inside(arm6, 40, 0)
    target = arm6.pose(theta)
    sol = solve_ik(arm6, target, restarts=8, generator=torch.Generator().manual_seed(1))
    assert isinstance(sol, IKSolution) and sol.theta.shape == (40, 6)
    assert sol.success_rate >= 0.95
    dp, dr = pose_error(arm6.pose(sol.theta), target)
    ok = sol.converged
    assert float(dp[ok].max()) < 1e-4 and float(dr[ok].max()) < 1e-3
    # the reported errors are the model's
    torch.testing.assert_close(sol.position_error, dp, atol=1e-10, rtol=0)
    torch.testing.assert_close(sol.rotation_error, dr, atol=1e-9, rtol=0)


def test_position_targets_and_batch_shapes(arm6):
    theta = _inside(arm6, 12, 2).reshape(3, 4, 6)
    target = arm6.position(theta)
    sol = solve_ik(arm6, target, restarts=4, generator=torch.Generator().manual_seed(0))
    assert sol.theta.shape == (3, 4, 6) and sol.converged.shape == (3, 4)
    assert sol.all_theta.shape == (3, 4, 4, 6) and sol.position_only
    assert bool(sol.converged.all())
    assert float((arm6.position(sol.theta) - target).norm(dim=-1).max()) < 1e-4
    assert bool((sol.rotation_error == 0).all())
    single = solve_ik(arm6, target[0, 0], restarts=4, generator=torch.Generator().manual_seed(0))
    assert single.theta.shape == (6,) and single.converged.shape == ()


def test_batched_equals_one_by_one(arm6):
    theta = _inside(arm6, 5, 3)
    target = arm6.pose(theta)
    seeds = theta + 0.3
    batch = solve_ik(arm6, target, seeds=seeds[:, None], restarts=0)
    for i in range(5):
        one = solve_ik(arm6, target[i], seeds=seeds[i], restarts=0)
        torch.testing.assert_close(one.theta, batch.theta[i], atol=1e-10, rtol=0)
        assert int(one.iterations) == int(batch.iterations[i])


def test_warm_start_tracks_a_trajectory_in_few_iterations(arm6):
    t = torch.linspace(0, 1, 30, dtype=F64)[:, None]
    path = 0.3 + 0.5 * torch.sin(2 * math.pi * t + torch.arange(6, dtype=F64))  # (30, 6)
    target = arm6.pose(path)
    theta, iters, jumps = path[0], [], []
    for k in range(30):
        sol = solve_ik(arm6, target[k], seeds=theta, restarts=0, position_tolerance=1e-10, rotation_tolerance=1e-10)
        assert bool(sol.converged)
        jumps.append(float((sol.theta - theta).abs().max()))
        theta = sol.theta
        iters.append(int(sol.iterations))
    assert max(iters[1:]) <= 20 and sum(iters) / len(iters) <= 10  # each step starts next to its solution
    step = float((path[1:] - path[:-1]).abs().max())
    assert max(jumps) < 2 * step  # a continuous branch, no jump to another solution


def test_joint_limits_are_respected(limited_arm):
    theta = _inside(limited_arm, 30, 4, shrink=0.95)
    target = limited_arm.pose(theta)
    sol = solve_ik(limited_arm, target, restarts=32, generator=torch.Generator().manual_seed(2), keep_going=True)
    lim = limited_arm.joint_limits
    assert bool((sol.all_theta >= lim[:, 0] - 1e-12).all() and (sol.all_theta <= lim[:, 1] + 1e-12).all())
    assert sol.success_rate >= 0.9


def test_full_circle_joints_wrap(arm6):
    # a start outside [-pi, pi] is wrapped, not clamped, for joints with a full-circle range
    target = arm6.pose(torch.full((6,), 0.4, dtype=F64))
    sol = solve_ik(arm6, target, seeds=torch.full((6,), 0.4 + 2 * math.pi, dtype=F64), restarts=0)
    assert bool(sol.converged) and int(sol.iterations) <= 1
    torch.testing.assert_close(sol.theta, torch.full((6,), 0.4, dtype=F64), atol=1e-9, rtol=0)


def test_null_space_pulls_a_redundant_arm_to_rest():
    arm = thesis_arm(4, dtype=F64)  # 4 joints for a 3-d position target: one redundant
    rest = torch.tensor([0.2, -0.3, 0.4, 0.1], dtype=F64)
    goal_theta = torch.tensor([0.9, 0.5, -0.6, 0.7], dtype=F64)
    target = arm.position(goal_theta)
    kw = dict(seeds=goal_theta, restarts=0, max_iter=300)
    plain = solve_ik(arm, target, **kw)
    assert int(plain.iterations) == 0  # already solved: nothing to do without a rest posture
    pulled = solve_ik(arm, target, rest=rest, rest_gain=0.5, **kw)
    assert bool(pulled.converged) and float((arm.position(pulled.theta) - target).norm()) < 1e-4
    assert float((pulled.theta - rest).norm()) < float((plain.theta - rest).norm()) - 0.05
    # stationary: the remaining pull towards rest is (nearly) orthogonal to the self-motion
    jac = arm.position_jacobian(pulled.theta)
    null = torch.eye(4, dtype=F64) - torch.linalg.pinv(jac) @ jac
    assert float((null @ (rest - pulled.theta)).norm()) < 1e-3


def test_learned_models_solve_like_the_robot(arm6):
    gen = torch.Generator().manual_seed(5)
    theta = (torch.rand(2 * 3**6, 6, generator=gen, dtype=F64) - 0.5) * 2
    kbm = KBM(6, 12, dtype=F64).fit(theta, arm6.pose(theta)[..., :3, :].reshape(-1, 12))
    composed = ComposedKBM(6, (3, 3), dtype=F64)
    composed.fit_independent(arm6, 60, delta=0.785, generator=torch.Generator().manual_seed(0))
    targets = arm6.pose(_inside(arm6, 20, 6, shrink=0.6))
    for model in (kbm, composed):
        sol = solve_ik(model, targets, restarts=6, generator=torch.Generator().manual_seed(0))
        assert sol.success_rate >= 0.9
        dp, dr = pose_error(arm6.pose(sol.theta[sol.converged]), targets[sol.converged])
        assert float(dp.max()) < 1e-3 and float(dr.max()) < 1e-2  # on the TRUE robot


def test_position_only_kbm():
    arm = thesis_arm(3, dtype=F64)
    gen = torch.Generator().manual_seed(0)
    theta = (torch.rand(60, 3, generator=gen, dtype=F64) - 0.5) * 2
    kbm = KBM(3, 3, dtype=F64).fit(theta, arm.position(theta))
    target = arm.position(torch.tensor([[0.5, -0.4, 1.2]], dtype=F64))
    sol = solve_ik(kbm, target, restarts=4, generator=gen)
    assert bool(sol.converged.all())
    with pytest.raises(ValueError, match="positions only"):
        solve_ik(kbm, arm.pose(torch.zeros(3, dtype=F64)))


def test_no_targets_give_an_empty_solution(arm6):
    sol = solve_ik(arm6, torch.zeros(0, 3, dtype=F64), restarts=2, generator=torch.Generator().manual_seed(0))
    assert sol.theta.shape == (0, 6) and sol.converged.shape == (0,) and sol.all_theta.shape == (0, 2, 6)


def test_float32():
    arm = thesis_arm(4, dtype=torch.float32)
    target = arm.pose(torch.tensor([0.3, 0.2, -0.4, 0.5]))
    sol = solve_ik(
        arm,
        target,
        restarts=4,
        position_tolerance=1e-4,
        rotation_tolerance=1e-3,
        generator=torch.Generator().manual_seed(0),
    )
    assert sol.theta.dtype == torch.float32 and bool(sol.converged)


def test_compiled_step_equals_eager(arm6):
    theta = _inside(arm6, 6, 7)
    target = arm6.pose(theta)
    start = theta + 0.2
    problem = IKProblem(
        target_position=target[:, :3, 3],
        target_rotation=target[:, :3, :3],
        rotation_weight=0.2,
        lower=arm6.joint_limits[:, 0],
        upper=arm6.joint_limits[:, 1],
        periodic=torch.ones(6, dtype=torch.bool),
        rest=None,
        rest_gain=0.0,
        rest_tolerance=1e-4,
        position_tolerance=1e-4,
        rotation_tolerance=1e-3,
    )
    state = _initial_state(arm6, start, problem, 1e-3)
    eager = lm_step(arm6, state, problem)
    compiled = torch.compile(lm_step, backend="aot_eager")(arm6, state, problem)
    for a, b in zip(eager, compiled):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


def test_callback_reports_progress(arm6):
    calls = []
    target = arm6.pose(_inside(arm6, 4, 8))
    solve_ik(
        arm6, target, restarts=2, generator=torch.Generator().manual_seed(0), callback=lambda i, a: calls.append((i, a))
    )
    assert calls and calls[0][0] == 1 and all(a >= 0 for _, a in calls)


def test_bad_input(arm6):
    pose = arm6.pose(torch.zeros(6, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\) or poses \(\.\.\., 4, 4\)"):
        solve_ik(arm6, torch.zeros(5, 6, dtype=F64))
    with pytest.raises(ValueError, match="non-finite"):
        solve_ik(arm6, torch.full((3,), float("nan"), dtype=F64))
    scaled = pose.clone()
    scaled[:3, :3] *= 2
    with pytest.raises(ValueError, match="rigid transforms"):
        solve_ik(arm6, scaled)
    with pytest.raises(ValueError, match="homogeneous"):
        solve_ik(arm6, 2 * pose)
    with pytest.raises(TypeError, match="dtype"):
        solve_ik(arm6, pose.float())
    with pytest.raises(ValueError, match="seeds"):
        solve_ik(arm6, pose, seeds=torch.zeros(2, 5, dtype=F64))
    with pytest.raises(ValueError, match="no starting configurations"):
        solve_ik(arm6, pose, restarts=0)
    with pytest.raises(ValueError, match="max_iter"):
        solve_ik(arm6, pose, max_iter=0)
    with pytest.raises(ValueError, match="rest of shape"):
        solve_ik(arm6, pose, rest=torch.zeros(5, dtype=F64), rest_gain=0.1)
