"""Prismatic joints and mimic coupling: which kinds a KBM needs, and what it can represent exactly."""

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.robots import check_kbm_representable, from_urdf, kbm_joint_types
from kbm_torch.transforms import pose_to_features

F64 = torch.float64


def _urdf(joints):
    links = sorted({l for j in joints for l in (j[2], j[3])})
    body = "".join(f'<link name="{l}"/>' for l in links)
    for name, kind, parent, child, xyz, axis, extra in joints:
        body += (
            f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="0.1 0.2 0.3"/><axis xyz="{axis}"/>'
            f'<limit lower="-0.4" upper="0.6" effort="1" velocity="1"/>{extra}</joint>'
        )
    return f'<?xml version="1.0"?><robot name="t">{body}</robot>'


# s1 drives two prismatic path joints (s2 mimics it at 0.5 x + 0.1): still affine in s1.
PRISMATIC_MIMIC = _urdf(
    [
        ("s1", "prismatic", "base", "a", "0 0 0.3", "1 0 0", ""),
        ("r", "revolute", "a", "b", "0.2 0 0", "0 0 1", ""),
        ("s2", "prismatic", "b", "c", "0.1 0 0", "0 1 0", '<mimic joint="s1" multiplier="0.5" offset="0.1"/>'),
        ("tool", "fixed", "c", "t", "0 0.05 0.02", "1 0 0", ""),
    ]
)

# r drives itself and a prismatic mimic: the pose has terms q cos q, no KBM basis holds them.
MIXED_MIMIC = _urdf(
    [
        ("r", "revolute", "base", "a", "0 0 0.3", "0 0 1", ""),
        ("s", "prismatic", "a", "b", "0.2 0 0", "1 0 0", '<mimic joint="r" multiplier="0.3" offset="0"/>'),
    ]
)


def test_a_prismatic_source_of_prismatic_mimics_is_learned_exactly():
    robot = from_urdf(PRISMATIC_MIMIC, "t", dtype=F64)
    assert robot.dof == 2 and robot.is_coupled and kbm_joint_types(robot) == ["prismatic", "revolute"]
    model = KBM.for_robot(robot, 12)
    assert model.joint_types == ("prismatic", "revolute")
    g = torch.Generator().manual_seed(0)
    lim = robot.joint_limits
    theta = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(9, 2, generator=g, dtype=F64)  # 3**2 samples
    model.fit(theta, pose_to_features(robot.pose(theta)))
    test = torch.stack((3 * torch.randn(200, generator=g, dtype=F64), 3 * torch.randn(200, generator=g, dtype=F64)), 1)
    assert float((model.predict(test) - pose_to_features(robot.pose(test))).abs().max()) < 1e-9


def test_revolute_only_models_and_mixed_coupling_are_refused():
    robot = from_urdf(PRISMATIC_MIMIC, "t", dtype=F64)
    with pytest.raises(ValueError, match=r"joint 's1' drives the prismatic path joint\(s\) 's1', 's2'.*revolute"):
        check_kbm_representable(robot)  # None: an all-revolute model
    with pytest.raises(ValueError, match="joint 'r' is revolute for the robot but the model's joint 1 is prismatic"):
        check_kbm_representable(robot, joint_types=["prismatic", "prismatic"])
    with pytest.raises(ValueError, match="model has 3 joints"):
        check_kbm_representable(robot, joint_types=["prismatic", "revolute", "revolute"])
    mixed = from_urdf(MIXED_MIMIC, "b", dtype=F64)
    with pytest.raises(ValueError, match=r"joint 'r' drives the prismatic path joint\(s\) 's' and the revolute"):
        KBM.for_robot(mixed, 3)
