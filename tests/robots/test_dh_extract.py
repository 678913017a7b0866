"""dh_from_robot: DH parameters read off a robot's joint axes reproduce its end-effector pose, on the
Franka Panda (against its published modified-DH table), the iCub torso + arm, the PUMA-560 (against
roboticstoolbox's standard-DH table), random DH chains (round trip), parallel, intersecting and
coincident axes, prismatic and coupled joints."""

import math

import pytest
import torch

from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
from kbm_torch.robots import Robot, dh_from_robot, dh_to_urdf, from_dh
from kbm_torch.transforms import project_to_so3

F64 = torch.float64
KEYS = ("a", "alpha", "d", "offset")


def angles(n, dof, seed, scale=math.pi):
    return (2 * torch.rand(n, dof, generator=torch.Generator().manual_seed(seed), dtype=F64) - 1) * scale


def assert_same_chain(robot, params, seed=0, tol=1e-9):
    """``from_dh(**params)`` has ``robot``'s end-effector pose at random configurations; returns it."""
    copy = from_dh(**params, dtype=F64)
    assert copy.dof == robot.dof
    lo, hi = robot.joint_limits.to(F64).unbind(-1)
    q = lo + (hi - lo) * torch.rand(200, robot.dof, generator=torch.Generator().manual_seed(seed), dtype=F64)
    err = float((copy.pose(q) - robot.to(F64).pose(q)).abs().max())
    assert err < tol, err
    return copy


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_panda(convention):
    from kbm_torch.robots import panda

    try:
        robot = panda(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    params = dh_from_robot(robot, convention)
    copy = assert_same_chain(robot, params, tol=1e-12)
    torch.testing.assert_close(copy.joint_limits, robot.joint_limits, atol=0, rtol=0)
    if convention == "modified":  # the published table, with the flange as tool point
        for k in KEYS:
            torch.testing.assert_close(params[k], torch.tensor(PANDA_MODIFIED_DH[k], dtype=F64), atol=1e-12, rtol=0)
        torch.testing.assert_close(params["base"], torch.eye(4, dtype=F64), atol=1e-12, rtol=0)
        tool = torch.eye(4, dtype=F64)
        tool[:3, 3] = torch.tensor(PANDA_MODIFIED_DH["tool"], dtype=F64)
        torch.testing.assert_close(params["tool"], tool, atol=1e-12, rtol=0)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_icub_torso_and_arm(convention):
    from kbm_torch.robots import icub_arm

    try:
        robot = icub_arm(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    assert robot.dof == 10
    params = dh_from_robot(robot, convention)
    assert_same_chain(robot, params, seed=1)
    # the table is sane: lengths of a humanoid arm, no far-away common normals
    assert float(torch.cat((params["a"], params["d"])).abs().max()) < 0.5


def test_icub_dh_calibration_starts_from_the_urdf():
    pytest.importorskip("scipy")
    from kbm_torch.baselines.calibration import DHCalibration
    from kbm_torch.robots import icub_arm

    try:
        robot = icub_arm(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    cal = DHCalibration(from_dh(**dh_from_robot(robot), dtype=F64))
    lo, hi = robot.joint_limits.unbind(-1)
    q = lo + (hi - lo) * torch.rand(50, 10, generator=torch.Generator().manual_seed(2), dtype=F64)
    assert float((cal.nominal_positions(q) - robot.position(q)).abs().max()) < 1e-12


def test_puma560_against_roboticstoolbox_table():
    rtb = pytest.importorskip("roboticstoolbox")
    from kbm_torch.robots import puma560

    robot = puma560(6, dtype=F64)
    params = dh_from_robot(robot, "standard")
    assert_same_chain(robot, params, seed=3, tol=1e-12)
    links = rtb.models.DH.Puma560().links
    for k in ("a", "alpha", "d"):
        want = torch.tensor([float(getattr(link, k)) for link in links], dtype=F64)
        torch.testing.assert_close(params[k], want, atol=1e-12, rtol=0)
    torch.testing.assert_close(params["offset"], torch.tensor([float(lk.offset) for lk in links], dtype=F64))
    assert_same_chain(robot, dh_from_robot(robot, "modified"), seed=4, tol=1e-12)


def random_table(dof, seed, convention):
    """A generic DH table whose x axes turn by less than 80 deg (so the sign rule picks them back)."""
    g = torch.Generator().manual_seed(seed)
    a = 0.05 + 0.3 * torch.rand(dof, generator=g, dtype=F64)
    a = a * torch.where(torch.rand(dof, generator=g) < 0.5, -1.0, 1.0).to(F64)
    d = 0.3 * torch.rand(dof, generator=g, dtype=F64) - 0.15
    alpha = (0.1 + 0.8 * torch.rand(dof, generator=g, dtype=F64)) * math.pi
    alpha = alpha * torch.where(torch.rand(dof, generator=g) < 0.5, -1.0, 1.0).to(F64)
    offset = (2 * torch.rand(dof, generator=g, dtype=F64) - 1) * math.radians(80)
    if convention == "modified":  # the last frame's d and offset go to the tool
        d[-1], offset[-1] = 0.0, 0.0
    return dict(a=a, alpha=alpha, d=d, offset=offset)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_random_chains_round_trip(convention, seed):
    table = random_table(6, seed, convention)
    robot = from_dh(**table, convention=convention, dtype=F64)
    params = dh_from_robot(robot, convention)
    for k in KEYS:
        torch.testing.assert_close(params[k], table[k], atol=1e-12, rtol=0)
    for k in ("base", "tool"):
        torch.testing.assert_close(params[k], torch.eye(4, dtype=F64), atol=1e-12, rtol=0)
    assert_same_chain(robot, params, seed=seed)
    # the other convention describes the same chain
    other = "standard" if convention == "modified" else "modified"
    assert_same_chain(robot, dh_from_robot(robot, other), seed=seed)


def random_transform(seed):
    g = torch.Generator().manual_seed(seed)
    m = torch.eye(4, dtype=F64)
    m[:3, :3] = project_to_so3(torch.randn(3, 3, generator=g, dtype=F64))
    m[:3, 3] = 0.2 * torch.randn(3, generator=g, dtype=F64)
    return m


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_random_chains_with_base_tool_and_fixed_frames(convention):
    table = random_table(5, 7, convention)
    fixed = {1: random_transform(8), 2: random_transform(9)}
    robot = from_dh(**table, convention=convention, base=random_transform(10), tool=random_transform(11), fixed=fixed)
    assert_same_chain(robot, dh_from_robot(robot, convention), seed=9)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_parallel_intersecting_and_coincident_axes(convention):
    # rows 1-2 parallel (alpha = 0), row 3 intersecting (a = 0), rows 4-5 coincident (a = alpha = 0)
    table = dict(
        a=[0.1, 0.4, 0.35, 0.0, 0.0, 0.08],
        alpha=[math.pi / 2, 0.0, 0.0, -math.pi / 2, 0.0, math.pi / 2],
        d=[0.3, 0.0, 0.0, 0.2, 0.0, 0.0],
        offset=[0.0, 0.3, -0.4, 0.0, 0.0, 0.0],
    )
    robot = from_dh(**table, convention=convention, dtype=F64)
    params = dh_from_robot(robot, convention)
    assert_same_chain(robot, params, seed=10, tol=1e-12)
    assert float(params["a"].abs().max()) < 0.5 and float(params["d"].abs().max()) < 0.5  # no far-away normals
    torch.testing.assert_close(params["a"][:4].abs(), torch.tensor(table["a"][:4], dtype=F64).abs(), atol=1e-12, rtol=0)
    # a planar 3R arm: all axes parallel; the normals go through the previous feet, so d = 0
    planar = from_dh([0.3, 0.25, 0.1], [0.0] * 3, [0.0] * 3, [0.2, -0.5, 0.1], convention=convention, dtype=F64)
    pp = dh_from_robot(planar, convention)
    assert_same_chain(planar, pp, seed=11, tol=1e-12)
    assert float(pp["d"].abs().max()) < 1e-12 and float(pp["alpha"].abs().max()) < 1e-12


def test_nearly_parallel_axes_are_snapped_or_warned():
    # axis 1 tilts by 1e-7 rad towards axis 0 in their common plane: the lines meet ~3e6 m away
    tilt = torch.eye(4, dtype=F64)
    tilt[0, 0], tilt[0, 2], tilt[2, 0], tilt[2, 2] = math.cos(1e-7), math.sin(1e-7), -math.sin(1e-7), math.cos(1e-7)
    robot = from_dh([0.3, 0.25, 0.1], [0.0, 0.5, 0.0], [0.0, 0.05, 0.0], fixed={0: tilt}, dtype=F64)
    with pytest.warns(RuntimeWarning, match="almost parallel"):
        far = dh_from_robot(robot, "standard")
    assert float(far["d"].abs().max()) > 1e5
    assert_same_chain(robot, far, tol=1e-6)  # exact in theory; the distant normal costs digits
    with pytest.warns(RuntimeWarning, match="differs from its DH form by 1e-07"):
        near = dh_from_robot(robot, "standard", parallel_tol=1e-6)  # snapped to parallel: ~1e-7 rad off
    assert float(near["d"].abs().max()) < 1.0
    assert_same_chain(robot, near, tol=1e-6)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_prismatic_joints(convention):
    kinds = ["revolute", "prismatic", "revolute", "prismatic"]
    limits = [[-2.0, 2.0], [0.0, 0.4], [-1.0, 1.5], [-0.1, 0.1]]
    table = dict(a=[0.1, 0.0, 0.2, 0.05], alpha=[math.pi / 2, -math.pi / 2, 0.4, 0.0], d=[0.2, 0.1, 0.0, 0.03])
    robot = from_dh(**table, convention=convention, joint_types=kinds, joint_limits=limits, dtype=F64)
    assert robot.joint_types == kinds and robot.joint_limits.tolist() == limits
    # a prismatic joint adds its value to d
    q = angles(5, 4, seed=12, scale=0.3)
    d_moved = torch.tensor(table["d"], dtype=F64) + q * torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=F64)
    revolute_q = q * torch.tensor([1.0, 0.0, 1.0, 0.0], dtype=F64)
    for i in range(5):
        same = from_dh(table["a"], table["alpha"], d_moved[i], convention=convention, dtype=F64)
        torch.testing.assert_close(robot.pose(q[i]), same.pose(revolute_q[i]), atol=1e-14, rtol=0)
    params = dh_from_robot(robot, convention)
    assert params["joint_types"] == kinds
    assert_same_chain(robot, params, seed=13)


def test_urdf_robot_with_mimic_joints_keeps_its_coupling():
    urdf = dh_to_urdf([0.1, 0.2, 0.3], [0.3, -0.5, 0.2], [0.1, 0.0, 0.05], [0.1, 0.2, 0.3])
    mimic = urdf.replace(
        '<joint name="joint_3" type="revolute">',
        '<joint name="joint_3" type="revolute"><mimic joint="joint_2" multiplier="-1" offset="0.2"/>',
    )
    robot = Robot(mimic, "ee_link", dtype=F64)
    params = dh_from_robot(robot)
    torch.testing.assert_close(params["coupling"], robot.coupling)
    copy = assert_same_chain(robot, params, seed=14)
    assert copy.is_coupled and copy.dof == 2


def test_a_generic_urdf_and_float32_robot():
    # URDF joints with arbitrary origins and tilted axes, one continuous
    joints = [
        ("0.1 0.2 0.3", "0.3 -0.2 0.5", "0 0 1"),
        ("0.25 0 0.1", "1.2 0.1 -0.4", "0 1 0"),
        ("0.2 0.05 0", "0 0 0", "1 1 0"),
        ("0.0 0.1 0.2", "-0.7 0.3 0.2", "0.2 0.3 0.9"),
    ]
    body = "".join(f'<link name="l{i}"/>' for i in range(5))
    for i, (xyz, rpy, axis) in enumerate(joints):
        kind = "continuous" if i == 2 else "revolute"
        body += (
            f'<joint name="j{i}" type="{kind}"><parent link="l{i}"/><child link="l{i + 1}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>'
        )
    robot = Robot(f'<robot name="g">{body}</robot>', "l4", dtype=torch.float32)
    for convention in ("standard", "modified"):
        params = dh_from_robot(robot, convention)
        assert params["a"].dtype == F64  # read from the float64 masters
        assert_same_chain(robot, params, seed=15)


def test_errors():
    robot = from_dh([0.1], [0.0], [0.0])
    with pytest.raises(ValueError, match="convention"):
        dh_from_robot(robot, "craig")
    with pytest.raises(ValueError, match="parallel_tol as a finite number > 0"):
        dh_from_robot(robot, parallel_tol=0.0)


@pytest.mark.parametrize("tilt_rad", [1.5e-10, 3e-10, 9e-10])
def test_axes_tilted_below_the_default_tolerance_are_parallel(tilt_rad):
    # a tolerance of 1e-10 gave the exact but distant normal: DH lengths ~1e9 m and a 1.4e-8 pose error
    tilt = torch.eye(4, dtype=F64)
    tilt[0, 0], tilt[0, 2], tilt[2, 0], tilt[2, 2] = (
        math.cos(tilt_rad),
        math.sin(tilt_rad),
        -math.sin(tilt_rad),
        math.cos(tilt_rad),
    )
    robot = from_dh([0.3, 0.25, 0.1], [0.0, 0.5, 0.0], [0.0, 0.05, 0.0], fixed={0: tilt}, dtype=F64)
    for convention in ("standard", "modified"):
        params = dh_from_robot(robot, convention)
        assert float(torch.cat((params["a"], params["d"])).abs().max()) < 1.0
        assert_same_chain(robot, params, tol=2 * tilt_rad)  # snapped: off by about the tilt
