"""Exploration for independent learning: vary one part, keep the others at the reference."""

import math

import pytest
import torch

from kbm_torch.decomposition import ExplorationSets, exploration_sets, part_targets
from kbm_torch.robots import thesis_arm

F64 = torch.float64


def test_each_part_varies_only_its_joints(gen):
    ref = torch.linspace(-0.3, 0.3, 8, dtype=F64)
    sets = exploration_sets(None, (3, 5), (20, 30), reference=ref, delta=0.5, generator=gen, dtype=F64)
    assert sets.counts == (20, 30) and sets.n_samples == 51 and sets.dof == 8
    a, b = sets.parts
    assert torch.equal(a[:, 3:], ref[3:].expand(20, 5))
    assert torch.equal(b[:, :3], ref[:3].expand(30, 3))
    assert bool((a[:, :3].abs() <= 0.5).all()) and bool((b[:, 3:].abs() <= 0.5).all())
    assert float(a[:, :3].std()) > 0.1  # they do vary
    assert torch.equal(sets.theta[0], ref) and torch.equal(sets.theta[1:21], a) and torch.equal(sets.theta[21:], b)
    assert torch.equal(sets.part_angles(1), b[:, 3:])


def test_default_reference_is_the_box_centre_and_robot_limits_are_the_default_box(gen):
    arm = thesis_arm(6, dtype=F64)
    sets = exploration_sets(arm, 3, 10, generator=gen)  # 3 parts of 2 joints, box = joint limits [-pi, pi]
    assert sets.splits == (2, 2, 2)
    assert torch.equal(sets.reference, torch.zeros(6, dtype=F64))
    assert sets.theta.dtype == F64
    assert float(sets.theta.abs().max()) > 2.0  # the whole circle, not a small box
    low = torch.tensor([0.0, 0.1, 0.2, 0.3], dtype=F64)
    sets = exploration_sets(None, (2, 2), 5, low=low, high=low + 0.1, generator=gen, dtype=F64)
    assert torch.allclose(sets.reference, low + 0.05)
    assert bool((sets.parts[0][:, :2] >= low[:2]).all()) and bool((sets.parts[0][:, :2] <= low[:2] + 0.1).all())


def test_seeded_draws_repeat():
    kw = dict(delta=math.radians(45), dtype=F64)
    a = exploration_sets(None, (4, 4), 9, generator=torch.Generator().manual_seed(3), **kw)
    b = exploration_sets(None, (4, 4), 9, generator=torch.Generator().manual_seed(3), **kw)
    assert torch.equal(a.theta, b.theta)


def test_targets_compose_to_the_kinematics(gen):
    # k_1(theta_1) k_2(theta_2) k_3(theta_3) = k(theta) for the unrolled Alg. 13 targets
    arm = thesis_arm(6, dtype=F64)
    ref = torch.linspace(-0.4, 0.5, 6, dtype=F64)
    sets = exploration_sets(arm, (2, 2, 2), 4, reference=ref, delta=1.0, generator=gen)
    ref_pose, targets = part_targets(sets, arm.pose(sets.theta))
    assert torch.allclose(ref_pose, arm.pose(ref))
    theta = torch.cat([sets.part_angles(i) for i in range(3)], dim=1)  # (4, 6) mixes the three parts
    composed = targets[0] @ targets[1] @ targets[2]
    assert (composed - arm.pose(theta)).abs().max() < 1e-13


def test_split_checks_the_poses(gen):
    arm = thesis_arm(4, dtype=F64)
    sets = exploration_sets(arm, (2, 2), 3, delta=0.5, generator=gen)
    poses = arm.pose(sets.theta)
    with pytest.raises(ValueError, match=r"one pose per configuration.*\(7, 4, 4\)"):
        sets.split(poses[:-1])
    bad = poses.clone()
    bad[2, :3, :3] *= 2
    with pytest.raises(ValueError, match="orthonormal"):
        sets.split(bad)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(splits=(4, 3), n_per_part=5, delta=0.5), ValueError, "sum to 7 joints, but dof = 8"),
        (dict(splits=(4, 0, 4), n_per_part=5, delta=0.5), ValueError, "empty part"),
        (dict(splits=(8,), n_per_part=5, delta=0.5), ValueError, "at least two parts"),
        (dict(splits=(4, 4), n_per_part=0, delta=0.5), ValueError, "n_per_part as an int >= 1"),
        (dict(splits=(4, 4), n_per_part=(5, 5, 5), delta=0.5), ValueError, "one int per part"),
        (dict(splits=(4, 4), n_per_part=5, delta=-1.0), ValueError, "delta > 0"),
        (dict(splits=(4, 4), n_per_part=5, delta=0.5, low=0.0, high=1.0), ValueError, "either delta or low/high"),
        (dict(splits=(4, 4), n_per_part=5, low=1.0, high=0.0), ValueError, "low <= high"),
        (
            dict(splits=(4, 4), n_per_part=5, delta=0.5, reference=torch.zeros(7)),
            ValueError,
            r"reference of shape \(8,\)",
        ),
        (
            dict(splits=(4, 4), n_per_part=5, delta=0.5, reference=torch.full((8,), float("nan"))),
            ValueError,
            "non-finite",
        ),
    ],
)
def test_bad_input(kwargs, error, match):
    robot = thesis_arm(8, dtype=F64)
    with pytest.raises(error, match=match):
        exploration_sets(robot, **kwargs)


def test_without_a_robot_the_box_must_be_given():
    with pytest.raises(ValueError, match="give delta or low/high"):
        exploration_sets(None, (2, 2), 5)
    with pytest.raises(ValueError, match="splits as a sequence"):
        exploration_sets(None, 2, 5, delta=0.5)
    assert isinstance(exploration_sets(None, (2, 2), 5, delta=0.5), ExplorationSets)


def test_grid_exploration(gen):
    ref = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=F64)
    sets = exploration_sets(None, (2, 2), grid=3, reference=ref, delta=0.5, dtype=F64)
    assert sets.counts == (9, 9)
    nodes = torch.tensor([-0.5, 0.0, 0.5], dtype=F64)
    assert torch.equal(sets.part_angles(0), torch.stack((nodes.repeat(3), nodes.repeat_interleave(3)), 1))
    assert torch.equal(sets.parts[1][:, :2], ref[:2].expand(9, 2))
    assert exploration_sets(None, (1, 3), grid=1, delta=0.5, dtype=F64).counts == (1, 1)
    with pytest.raises(ValueError, match="either n_per_part .* or grid"):
        exploration_sets(None, (2, 2), 5, grid=3, delta=0.5)
    with pytest.raises(ValueError, match="either n_per_part .* or grid"):
        exploration_sets(None, (2, 2), delta=0.5)


def test_a_3_node_lattice_per_part_determines_the_decomposition():
    # 1 + 2 * 3^4 = 163 poses, no margin: three distinct angles per joint make the KBM unisolvent
    from kbm_torch.data import sample_extra
    from kbm_torch.decomposition import ComposedKBM

    arm = thesis_arm(8, dtype=F64)
    model = ComposedKBM(8, dtype=F64).fit_independent(arm, grid=3, delta=math.radians(45))
    assert model.fit_info_.n_samples == 163
    theta = sample_extra(500, 8, math.radians(45), generator=torch.Generator().manual_seed(0), dtype=F64)
    assert (model.pose(theta) - arm.pose(theta)).abs().max() < 1e-8
