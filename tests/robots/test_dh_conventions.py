"""from_dh with the modified (Craig) convention and base / tool transforms, against outside truth: the
Franka Panda's modified-DH table against example-robot-data's URDF (through Pinocchio-free FK of both),
an independent DH matrix product, and pytorch-kinematics on the generated URDF."""

import math

import pytest
import torch

from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH, dh_link_transforms
from kbm_torch.robots import dh_to_urdf, from_dh
from kbm_torch.transforms import project_to_so3

F64 = torch.float64


def random_dh(dof, seed):
    g = torch.Generator().manual_seed(seed)
    a, d = (0.3 * torch.rand(2, dof, generator=g, dtype=F64) - 0.1).unbind(0)
    alpha, offset = ((2 * torch.rand(2, dof, generator=g, dtype=F64) - 1) * math.pi).unbind(0)
    return a, alpha, d, offset


def random_transform(seed):
    g = torch.Generator().manual_seed(seed)
    m = torch.eye(4, dtype=F64)
    m[:3, :3] = project_to_so3(torch.randn(3, 3, generator=g, dtype=F64))
    m[:3, 3] = torch.randn(3, generator=g, dtype=F64)
    return m


def dh_pose(theta, a, alpha, d, offset, convention, base=None, tool=None):
    """``base @ T_1 ... T_n @ tool`` by the DH formulas of dh_kinematics (a second implementation)."""
    t = dh_link_transforms(theta, a, alpha, d, offset, convention)  # (n, dof, 4, 4)
    out = torch.eye(4, dtype=F64).expand(theta.shape[0], 4, 4) if base is None else base.expand(theta.shape[0], 4, 4)
    for j in range(theta.shape[1]):
        out = out @ t[:, j]
    return out if tool is None else out @ tool


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_pose_equals_the_dh_product_with_base_and_tool(convention):
    a, alpha, d, offset = random_dh(6, seed=1)
    base, tool = random_transform(2), random_transform(3)
    robot = from_dh(a, alpha, d, offset, convention=convention, base=base, tool=tool, dtype=F64)
    theta = (2 * torch.rand(50, 6, generator=torch.Generator().manual_seed(4), dtype=F64) - 1) * math.pi
    want = dh_pose(theta, a, alpha, d, offset, convention, base, tool)
    assert float((robot.pose(theta) - want).abs().max()) < 1e-13
    # pytorch-kinematics on the same URDF rounds each origin's 6 numbers to float32: each of the
    # chain's origins moves the end by up to ~eps32 * (1 + its lever arm), summed over the origins
    pk = robot.chain.forward_kinematics(theta).get_matrix()
    origins = robot.chain.n_joints + 4  # joints, plus the fixed base / twist / ee / tool origins (at most)
    origins += 6 if convention == "modified" else 0
    reach = float(want[:, :3, 3].norm(dim=-1).max())
    assert float((pk - want).abs().max()) < origins * 2.0**-24 * (1 + reach) * 2
    assert robot.dh_convention == convention
    assert float((robot.dh_base - base).abs().max()) < 1e-15 and float((robot.dh_tool - tool).abs().max()) < 1e-15


def test_modified_table_of_the_panda_equals_its_urdf():
    from kbm_torch.robots import panda

    try:
        urdf = panda(dtype=F64)  # example-robot-data, to panda_link8 (the flange)
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    p = PANDA_MODIFIED_DH
    craig = from_dh(p["a"], p["alpha"], p["d"], p["offset"], convention="modified", tool=p["tool"], dtype=F64)
    theta = urdf.joint_limits[:, 0] + torch.rand(200, 7, dtype=F64) * (
        urdf.joint_limits[:, 1] - urdf.joint_limits[:, 0]
    )
    assert float((craig.position(theta) - urdf.position(theta)).abs().max()) < 1e-12


def test_a_tool_point_is_a_translation():
    a, alpha, d, offset = random_dh(3, seed=5)
    point = torch.tensor([0.01, -0.02, 0.15], dtype=F64)
    with_point = from_dh(a, alpha, d, offset, convention="modified", tool=point, dtype=F64)
    flange = from_dh(a, alpha, d, offset, convention="modified", dtype=F64)
    theta = torch.rand(20, 3, dtype=F64)
    moved = flange.pose(theta)[:, :3, :3] @ point + flange.position(theta)
    assert float((with_point.position(theta) - moved).abs().max()) < 1e-14


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-5])
@pytest.mark.parametrize("noise", [0.0, 3e-10])
def test_gimbal_lock_rotations_are_written_exactly(pitch, noise):
    """rpy at and near cos(pitch) = 0 (only yaw -/+ roll defined) still gives the same rotation, also for a
    rotation that is orthonormal only to the accepted 1e-9 (the robot holds its projection)."""
    cy, sy, cp, sp = math.cos(0.7), math.sin(0.7), math.cos(pitch), math.sin(pitch)
    rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=F64)
    ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=F64)
    rx = torch.tensor([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)], [0, math.sin(0.3), math.cos(0.3)]], dtype=F64)
    base = torch.eye(4, dtype=F64)
    base[:3, :3] = rz @ ry @ rx
    noisy = base.clone()
    noisy[:3, :3] += noise * torch.randn(3, 3, generator=torch.Generator().manual_seed(9), dtype=F64)
    robot = from_dh([0.2], [0.0], [0.0], base=noisy, dtype=F64)
    zero = torch.zeros(1, 1, dtype=F64)
    want = base @ dh_pose(zero, *(torch.tensor([v], dtype=F64) for v in (0.2, 0.0, 0.0, 0.0)), "standard")[0]
    assert float((robot.pose(zero)[0] - want).abs().max()) < 1e-15 + 10 * noise
    held = robot.dh_base[:3, :3]
    assert float((held.T @ held - torch.eye(3, dtype=F64)).abs().max()) < 10 * torch.finfo(F64).eps  # projected


def test_the_calibration_starts_from_a_modified_robot_with_base_and_tool():
    pytest.importorskip("scipy")
    from kbm_torch.baselines.calibration import DHCalibration

    a, alpha, d, offset = random_dh(4, seed=6)
    base, tool = random_transform(7), random_transform(8)
    robot = from_dh(a, alpha, d, offset, convention="modified", base=base, tool=tool, dtype=F64)
    cal = DHCalibration(robot)
    assert cal.convention == "modified"
    assert float((cal.nominal_["base"] - base).abs().max()) < 1e-15
    assert float((cal.nominal_["tool"] - tool[:3, 3]).abs().max()) < 1e-15
    theta = torch.rand(30, 4, dtype=F64)
    p0 = cal._initial_vector()
    assert float((cal._positions(theta, p0) - robot.position(theta)).abs().max()) < 1e-13


def test_clear_errors():
    with pytest.raises(ValueError, match="convention"):
        dh_to_urdf([0.1], [0.0], [0.0], convention="craig")
    with pytest.raises(ValueError, match="rigid transform"):
        from_dh([0.1], [0.0], [0.0], base=2 * torch.eye(4))
    with pytest.raises(ValueError, match=r"\(4, 4\) homogeneous transform or a \(3,\) point"):
        from_dh([0.1], [0.0], [0.0], tool=[0.0, 0.1])
    bad = torch.eye(4)
    bad[0, 3] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        from_dh([0.1], [0.0], [0.0], tool=bad)
