"""Subdivision IK (kbm_torch.ik.subdivision): completeness, soundness of the exclusion test, errors."""

import math

import pytest
import torch

from kbm_torch import KBM, NotFittedError
from kbm_torch.basis.subdivision import subdivide_control_points
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.ik import IncompleteSubdivisionWarning, SubdivisionResult, subdivision_ik, subdivision_ik_part
from kbm_torch.ik._refine import _merge
from kbm_torch.ik.nets import net_excludes_ball, part_position_net, position_net
from kbm_torch.robots import from_dh, thesis_arm

F64 = torch.float64


def wrap(theta):
    return torch.atan2(torch.sin(theta), torch.cos(theta))


def puma_like():
    """A 3R arm with a shoulder offset (d_2): four position-IK solutions (left/right x elbow up/down)."""
    return from_dh([0.0, 0.4, 0.35], [math.pi / 2, 0.0, 0.0], [0.3, 0.12, 0.0], dtype=F64)


def true_solutions(robot, x, gen, seeds=400, iters=40):
    """Dense multi-start damped Newton on the true robot, wrapped and merged: ``(S, dof)``."""
    theta = (torch.rand(seeds, robot.dof, generator=gen, dtype=F64) * 2 - 1) * math.pi
    eye = torch.eye(robot.dof, dtype=F64)
    for _ in range(iters):
        r = robot.position(theta) - x
        jac = robot.position_jacobian(theta)
        step = torch.linalg.solve(jac.transpose(-1, -2) @ jac + 1e-10 * eye, jac.transpose(-1, -2) @ r[..., None])
        theta = theta - step[..., 0].clamp(-0.5, 0.5)
    ok = (robot.position(theta) - x).norm(dim=-1) < 1e-11
    theta = wrap(theta[ok])
    unique = []
    for t in theta:
        if all(float(wrap(t - u).abs().max()) > 1e-6 for u in unique):
            unique.append(t)
    return torch.stack(unique)


def in_some_box(theta, boxes, slack=1e-12):
    """Whether ``theta (dof,)`` lies in one of ``boxes (K, dof, 2)`` (angles compared modulo 2 pi)."""
    lo, hi = boxes[..., 0], boxes[..., 1]
    shifted = lo + torch.remainder(theta - lo, 2 * math.pi)  # the representative at or above lo
    return bool(((shifted <= hi + slack) | ((theta - lo).abs() <= slack)).all(-1).any())


@pytest.fixture(scope="module")
def arm3():
    robot = puma_like()
    theta = (torch.rand(3**3 * 2, 3, generator=torch.Generator().manual_seed(3), dtype=F64) * 2 - 1) * math.pi
    return robot, KBM(3, 3, dtype=F64).fit(theta, robot.position(theta))


def reachable_targets(robot, n, seed):
    gen = torch.Generator().manual_seed(seed)
    return robot.position((torch.rand(n, robot.dof, generator=gen, dtype=F64) * 2 - 1) * math.pi)


# ----------------------------------------------------------------------------- completeness
@pytest.mark.parametrize("k", range(4))
def test_finds_every_solution_of_a_3r_arm(arm3, k):
    robot, model = arm3
    x = reachable_targets(robot, 4, seed=11)[k]
    truth = true_solutions(robot, x, torch.Generator().manual_seed(k))
    assert truth.shape[0] == 4  # the arm's known solution count (left/right shoulder x elbow up/down)
    res = subdivision_ik(model, x, tolerance=1e-3, resolution=0.05)
    assert isinstance(res, SubdivisionResult) and not res.truncated
    assert res.boxes.shape[1:] == (3, 2) and bool((res.boxes[..., 1] - res.boxes[..., 0] <= 0.05).all())
    for t in truth:  # completeness: every true solution lies in a surviving box
        assert in_some_box(t, res.boxes), t
    # every refined solution reproduces the target on the TRUE robot, and they are exactly the truth
    assert res.solutions.shape == truth.shape
    assert float((robot.position(res.solutions) - x).norm(dim=-1).max()) < 1e-6
    for t in truth:
        assert float(wrap(res.solutions - t).abs().amax(-1).min()) < 1e-6
    assert bool((res.solution_errors <= 1e-3).all())
    assert res.n_evaluated >= res.boxes.shape[0] and res.n_levels > 0 and res.time_s > 0


def test_pose_model_uses_position_columns(arm3):
    robot, model3 = arm3
    model12 = KBM(3, 12, dtype=F64).init_from(lambda t: robot.pose(t)[..., :3, :].reshape(-1, 12))
    cp, _ = position_net(model12)
    torch.testing.assert_close(cp, model12.control_points[:, [3, 7, 11]])
    x = reachable_targets(robot, 1, seed=5)[0]
    a = subdivision_ik(model3, x, resolution=0.1)
    b = subdivision_ik(model12, x, resolution=0.1)
    assert a.solutions.shape == b.solutions.shape == (4, 3)
    for t in a.solutions:
        assert float(wrap(b.solutions - t).abs().amax(-1).min()) < 1e-8


def test_start_box_restricts_solutions(arm3):
    robot, model = arm3
    x = reachable_targets(robot, 1, seed=7)[0]
    every = subdivision_ik(model, x, resolution=0.1).solutions
    centre = every[0]
    res = subdivision_ik(model, x, low=centre - 0.3, high=centre + 0.3, resolution=0.02)
    assert res.solutions.shape[0] == 1
    torch.testing.assert_close(res.solutions[0], centre, atol=1e-8, rtol=0)
    assert bool((res.boxes[..., 0] >= centre - 0.3 - 1e-12).all() & (res.boxes[..., 1] <= centre + 0.3 + 1e-12).all())


def test_joint_limits_are_the_default_box(arm3):
    robot, base = arm3
    model = KBM(3, 3, dtype=F64)
    model.load_state_dict(base.state_dict())
    limits = torch.tensor([[0.0, math.pi], [-math.pi, math.pi], [-math.pi, math.pi]], dtype=F64)
    model.joint_limits = limits
    x = reachable_targets(robot, 1, seed=7)[0]
    every = subdivision_ik(base, x, resolution=0.1).solutions
    res = subdivision_ik(model, x, resolution=0.1)
    expected = int(((every[:, 0] >= 0) & (every[:, 0] <= math.pi)).sum())
    assert res.solutions.shape[0] == expected
    assert bool((res.solutions[:, 0] >= 0).all())


def test_unreachable_target_has_no_box(arm3):
    _, model = arm3
    res = subdivision_ik(model, torch.tensor([3.0, 0.0, 0.0], dtype=F64))
    assert res.boxes.shape == (0, 3, 2) and res.solutions.shape == (0, 3) and res.solution_errors.shape == (0,)
    assert res.n_levels == 0


def test_truncation_warns_and_still_covers(arm3):
    robot, model = arm3
    x = reachable_targets(robot, 1, seed=2)[0]
    truth = true_solutions(robot, x, torch.Generator().manual_seed(0))
    with pytest.warns(IncompleteSubdivisionWarning, match="max_boxes"):
        res = subdivision_ik(model, x, resolution=0.01, max_boxes=40)
    assert res.truncated
    assert bool((res.boxes[..., 1] - res.boxes[..., 0] > 0.01).any())  # coarser than asked
    for t in truth:
        assert in_some_box(t, res.boxes)


def test_float32_model(arm3):
    robot, base = arm3
    model = KBM(3, 3, dtype=torch.float32).init_from(lambda t: robot.position(t.double()).float())
    x = reachable_targets(robot, 1, seed=1)[0]
    res = subdivision_ik(model, x.float(), resolution=0.1)
    assert res.solutions.dtype == torch.float32 and res.boxes.dtype == torch.float32
    assert res.solutions.shape[0] == 4
    assert float((robot.position(res.solutions.double()) - x).norm(dim=-1).max()) < 1e-4


def test_redundant_arm_solutions_reach_target():
    arm = thesis_arm(4, dtype=F64)
    model = KBM(4, 3, dtype=F64).init_from(arm.position)
    theta = torch.tensor([0.3, -0.4, 0.5, 0.2], dtype=F64)
    x = arm.position(theta)
    res = subdivision_ik(model, x, low=theta - 0.4, high=theta + 0.4, resolution=0.2, merge_distance=0.1)
    assert in_some_box(theta, res.boxes)
    assert res.solutions.shape[0] > 1  # a curve of solutions, sampled
    assert float((arm.position(res.solutions) - x).norm(dim=-1).max()) < 1e-6
    d = wrap(res.solutions[:, None] - res.solutions[None]).abs().amax(-1) + 10 * torch.eye(res.solutions.shape[0])
    assert float(d.min()) > 0.1  # merged down to the merge distance


def test_thesis_6r_arm_on_a_small_box():
    arm = thesis_arm(6, dtype=F64)
    model = KBM(6, 3, dtype=F64).init_from(arm.position)
    theta = torch.tensor([0.4, -0.3, 0.6, 0.2, -0.5, 0.3], dtype=F64)
    x = arm.position(theta)
    res = subdivision_ik(model, x, low=theta - 0.3, high=theta + 0.3, resolution=0.3, merge_distance=0.3)
    assert in_some_box(theta, res.boxes) and not res.truncated
    assert res.solutions.shape[0] >= 1
    assert float((arm.position(res.solutions) - x).norm(dim=-1).max()) < 1e-6
    assert bool((res.solutions >= theta - 0.3 - 1e-12).all() & (res.solutions <= theta + 0.3 + 1e-12).all())


# ----------------------------------------------------------------------------- exclusion test
@pytest.mark.parametrize("steps", [-1, 0, 4])
def test_pruned_boxes_hold_no_close_point(arm3, steps):
    """Soundness: every pruned box, sampled densely, has no point within the tolerance."""
    robot, model = arm3
    gen = torch.Generator().manual_seed(100 + steps)
    tol = 0.02
    centre = (torch.rand(300, 3, generator=gen, dtype=F64) * 2 - 1) * math.pi
    width = 0.05 + 0.6 * torch.rand(300, 3, generator=gen, dtype=F64)
    low, high = centre - width / 2, centre + width / 2
    # targets near the image of each box: at the prediction of a nearby angle, pushed off by ~tol
    near = centre + width * (torch.rand(300, 3, generator=gen, dtype=F64) - 0.5) * 1.5
    push = torch.randn(300, 3, generator=gen, dtype=F64)
    targets = model.predict(near) + 2 * tol * push / push.norm(dim=-1, keepdim=True)
    nets = subdivide_control_points(model.control_points, model.matrices, low, high)
    pruned = torch.stack([net_excludes_ball(nets[b : b + 1], targets[b], tol, steps=steps)[0] for b in range(300)])
    assert 20 < int(pruned.sum()) < 280  # the test decides both ways on these near misses
    idx = pruned.nonzero()[:, 0]
    u = torch.rand(1, 3000, 3, generator=gen, dtype=F64)
    theta = low[idx, None] + (high - low)[idx, None] * u  # (n_pruned, 3000, 3) dense samples of each box
    closest = (model.predict(theta) - targets[idx, None]).norm(dim=-1).amin(-1)  # (n_pruned,)
    assert float(closest.min()) > tol
    assert float(closest.min()) < 2 * tol  # some pruned boxes were near misses, not trivial


def test_exclusion_batched_equals_per_box(gen):
    nets = torch.randn(64, 27, 3, generator=gen, dtype=F64) * 0.2 + torch.randn(64, 1, 3, generator=gen, dtype=F64)
    x = torch.zeros(3, dtype=F64)
    batched = net_excludes_ball(nets, x, 0.3)
    single = torch.stack([net_excludes_ball(nets[b : b + 1], x, 0.3)[0] for b in range(64)])
    assert torch.equal(batched, single) and 0 < int(batched.sum()) < 64


def test_exclusion_on_simple_hulls():
    x = torch.zeros(3, dtype=F64)
    point = torch.tensor([[[0.0, 0.0, 0.5]] * 5], dtype=F64)  # a hull that is one point at distance 0.5
    assert bool(net_excludes_ball(point, x, 0.49)[0]) and not bool(net_excludes_ball(point, x, 0.51)[0])
    # a triangle whose nearest point is an interior point of an edge at distance 0.3, not a vertex
    tri = torch.tensor([[[-1.0, 0.3, 0.0], [1.0, 0.3, 0.0], [0.0, 2.0, 0.0]]], dtype=F64)
    assert bool(net_excludes_ball(tri, x, 0.29, steps=8)[0]) and not bool(net_excludes_ball(tri, x, 0.31, steps=8)[0])
    # a hull that surrounds the target is never pruned, whatever the tolerance
    octa = torch.cat((torch.eye(3, dtype=F64), -torch.eye(3, dtype=F64)))[None]
    assert not bool(net_excludes_ball(octa, x, 0.0, steps=16)[0])


def test_more_steps_prune_more(arm3):
    robot, model = arm3
    x = reachable_targets(robot, 1, seed=4)[0]
    counts = [subdivision_ik(model, x, resolution=0.05, steps=s, refine=False).n_evaluated for s in (-1, 0, 4)]
    assert counts[0] >= counts[1] >= counts[2] and counts[0] > counts[2]


def test_merge_equals_greedy_reference(gen):
    base = (torch.rand(40, 4, generator=gen, dtype=F64) * 2 - 1) * math.pi
    base[0, 0] = math.pi - 1e-8
    copies = [base + 1e-9 * torch.randn(40, 4, generator=gen, dtype=F64) for _ in range(3)]
    copies[1][0, 0] = -math.pi + 1e-8  # the same angle across the wrap
    theta = torch.cat(copies)
    err = torch.rand(120, generator=gen, dtype=F64)
    keep = _merge(theta, err, 1e-5)
    order, chosen = torch.argsort(err).tolist(), []  # greedy: most accurate first
    for i in order:
        if all(float(wrap(theta[i] - theta[j]).abs().max()) > 1e-5 for j in chosen):
            chosen.append(i)
    assert sorted(keep.tolist()) == sorted(chosen) and len(chosen) == 40


# ----------------------------------------------------------------------------- decomposed models
@pytest.fixture(scope="module")
def composed6():
    arm = thesis_arm(6, dtype=F64)
    model = ComposedKBM(6, (3, 3), dtype=F64)
    model.fit_independent(arm, 40, delta=0.785, generator=torch.Generator().manual_seed(0))
    model.normalise(torch.tensor([0.3, -0.2, 0.5, 0.1, -0.4, 0.2], dtype=F64))  # a non-trivial gauge
    return arm, model


@pytest.mark.parametrize("part", [0, 1])
def test_part_net_is_the_composite(composed6, part, gen):
    arm, model = composed6
    other = torch.randn(3, generator=gen, dtype=F64)
    cp, mats = part_position_net(model, part, other)
    free = (torch.rand(50, 3, generator=gen, dtype=F64) * 2 - 1) * math.pi
    full = torch.cat((free, other.expand(50, 3)), 1) if part == 0 else torch.cat((other.expand(50, 3), free), 1)
    net = KBM(3, 3, dtype=F64)
    net.control_points.copy_(cp)
    net.fitted.fill_(True)
    torch.testing.assert_close(net.predict(free), model.position(full), atol=1e-9, rtol=0)


@pytest.mark.parametrize("part", [0, 1])
def test_subdivision_on_a_part(composed6, part, gen):
    arm, model = composed6
    theta = (torch.rand(6, generator=gen, dtype=F64) * 2 - 1) * 1.5
    x = arm.position(theta)
    sl = slice(0, 3) if part == 0 else slice(3, 6)
    other = torch.cat((theta[:0], theta[3:])) if part == 0 else theta[:3]
    res = subdivision_ik_part(model, part, other, x, resolution=0.05)
    assert in_some_box(theta[sl], res.boxes)
    assert res.solutions.shape[0] >= 1
    full = theta.expand(res.solutions.shape[0], 6).clone()
    full[:, sl] = res.solutions
    assert float((arm.position(full) - x).norm(dim=-1).max()) < 1e-6
    assert float(wrap(res.solutions - theta[sl]).abs().amax(-1).min()) < 1e-6
    # theta_other may also be the full configuration (the part's own entries are ignored)
    again = subdivision_ik_part(model, part, theta + 0.0, x, resolution=0.05)
    torch.testing.assert_close(again.solutions, res.solutions)


# ----------------------------------------------------------------------------- errors
def test_errors(arm3):
    _, model = arm3
    x = torch.tensor([0.3, 0.2, 0.4], dtype=F64)
    with pytest.raises(ValueError, match=r"target of shape \(3,\)"):
        subdivision_ik(model, torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"target of shape \(3,\)"):
        subdivision_ik(model, torch.zeros(12, dtype=F64))
    with pytest.raises(ValueError, match="finite"):
        subdivision_ik(model, torch.tensor([0.1, float("nan"), 0.0], dtype=F64))
    with pytest.raises(NotFittedError, match="not fitted"):
        subdivision_ik(KBM(3, 3, dtype=F64), x)
    with pytest.raises(ValueError, match="low < high"):
        subdivision_ik(model, x, low=[0.5, 0.0, 0.0], high=[0.4, 1.0, 1.0])
    with pytest.raises(ValueError, match="3 joint angles"):
        subdivision_ik(model, x, low=[0.0, 0.0], high=[1.0, 1.0])
    with pytest.raises(ValueError, match="tolerance"):
        subdivision_ik(model, x, tolerance=-1e-3)
    with pytest.raises(ValueError, match="resolution"):
        subdivision_ik(model, x, resolution=0.0)
    with pytest.raises(ValueError, match="max_boxes"):
        subdivision_ik(model, x, max_boxes=0)
    with pytest.raises(ValueError, match="columns"):
        subdivision_ik(KBM(2, 7, dtype=F64).init_from(lambda t: t.new_zeros(t.shape[0], 7)), x)
    with pytest.raises(TypeError, match="subdivision_ik_part"):
        subdivision_ik(ComposedKBM(4, (2, 2), dtype=F64), x)
    with pytest.raises(ValueError, match="part_index"):
        subdivision_ik_part(ComposedKBM(4, (2, 2), dtype=F64), 2, torch.zeros(2, dtype=F64), x)
    with pytest.raises(ValueError, match="theta_other"):
        subdivision_ik_part(ComposedKBM(4, (2, 2), dtype=F64), 0, torch.zeros(3, dtype=F64), x)
    with pytest.raises(TypeError, match="unexpected keyword"):
        subdivision_ik_part(ComposedKBM(4, (2, 2), dtype=F64), 0, torch.zeros(2, dtype=F64), x, columns=[0, 1, 2])


def test_box_too_wide_for_the_basis():
    """The ik layer splits wide start boxes itself; the basis layer refuses them with a hint."""
    model = KBM(1, 3, dtype=F64).init_from(lambda t: torch.cat((t.cos(), t.sin(), 0 * t), -1))
    res = subdivision_ik(model, torch.tensor([-1.0, 0.0, 0.0], dtype=F64), resolution=0.01)  # at theta = pi
    assert res.solutions.shape[0] == 1 and abs(abs(float(res.solutions[0, 0])) - math.pi) < 1e-8
    with pytest.raises(ValueError, match="split the box first"):
        low, high = torch.tensor([-2.0], dtype=F64), torch.tensor([2.0], dtype=F64)
        subdivide_control_points(model.control_points, model.matrices, low, high)


def test_merge_thinning_is_greedy_not_chained(gen):
    """Points along a line 0.04 apart, merge distance 0.1: every third kept, not one chain."""
    t = torch.arange(30, dtype=F64) * 0.04
    theta = torch.stack((t, 0 * t, 0 * t), 1)
    keep = _merge(theta, t.clone(), 0.1)  # most accurate: the first
    assert keep.tolist() == list(range(0, 30, 3))
