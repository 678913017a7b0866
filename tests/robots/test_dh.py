"""Standard-DH robots: FK against a DH matrix product written out here, thesis arm (eq. 6.1, 6.6)."""

import math

import pytest
import torch
from lxml import etree

from kbm_torch.robots import Robot, dh_to_urdf, from_dh, thesis_arm

BATCHES = [(), (10,), (4, 5)]


def dh_matrix(a, alpha, d, theta):
    """Rz(theta) Tz(d) Tx(a) Rx(alpha), float64, theta (...,)."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    z, o = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [z, sa * o, ca * o, d * o],
        [z, z, z, o],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def dh_product(a, alpha, d, offset, theta):
    """T_1 ... T_n with T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i); theta (..., n)."""
    t = torch.eye(4, dtype=torch.float64).expand(*theta.shape[:-1], 4, 4)
    for i in range(theta.shape[-1]):
        t = t @ dh_matrix(a[i], alpha[i], d[i], theta[..., i] + offset[i])
    return t


def random_dh(n, seed):
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: (lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)).tolist()  # noqa: E731
    return u(-0.5, 0.5), u(-math.pi, math.pi), u(-0.3, 0.3), u(-math.pi, math.pi)


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("n", [1, 3, 7])
def test_from_dh_fk_matches_dh_product_float64(batch, n):
    a, alpha, d, offset = random_dh(n, seed=n)
    robot = from_dh(a, alpha, d, offset, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    theta = (2 * torch.rand(*batch, n, generator=g, dtype=torch.float64) - 1) * math.pi
    expected = dh_product(a, alpha, d, offset, theta)
    got = robot.pose(theta)
    assert got.shape == (*batch, 4, 4)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(robot.position(theta), expected[..., :3, 3], atol=1e-12, rtol=0)


def test_from_dh_float32_close_to_float64_product():
    a, alpha, d, offset = random_dh(6, seed=3)
    robot = from_dh(a, alpha, d, offset, dtype=torch.float32)
    theta = (2 * torch.rand(50, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64) - 1) * math.pi
    got = robot.pose(theta.float())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), dh_product(a, alpha, d, offset, theta), atol=1e-5, rtol=0)


def test_from_dh_offset_defaults_to_zero():
    a, alpha, d, _ = random_dh(4, seed=5)
    theta = torch.rand(8, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = from_dh(a, alpha, d, dtype=torch.float64).pose(theta)
    torch.testing.assert_close(got, dh_product(a, alpha, d, [0.0] * 4, theta), atol=1e-12, rtol=0)


def test_from_dh_keeps_parameters_and_limits():
    a, alpha, d, offset = random_dh(3, seed=7)
    robot = from_dh(a, alpha, d, offset, dtype=torch.float64)
    assert robot.dof == 3
    assert robot.joint_names == ["joint_1", "joint_2", "joint_3"]
    assert (robot.root_link, robot.end_link) == ("base_link", "ee_link")
    for key, value in zip(("a", "alpha", "d", "offset"), (a, alpha, d, offset)):
        assert robot.dh[key].dtype == torch.float64
        assert robot.dh[key].tolist() == value  # exact
    torch.testing.assert_close(robot.joint_limits, torch.tensor([[-math.pi, math.pi]] * 3, dtype=torch.float64))
    robot.to(torch.float32)
    assert robot.dh["a"].dtype == torch.float32 and robot.joint_limits.dtype == torch.float32


def test_thesis_arm_rest_pose_is_1_2_m_along_x():
    robot = thesis_arm(6, dtype=torch.float64)
    zero = torch.zeros(6, dtype=torch.float64)
    expected = dh_product([0.2] * 6, [math.pi / 2] * 6, [0.0] * 6, [0.0] * 6, zero)
    torch.testing.assert_close(expected[:3, 3], torch.tensor([1.2, 0.0, 0.0], dtype=torch.float64), atol=1e-15, rtol=0)
    torch.testing.assert_close(robot.position(zero), expected[:3, 3], atol=1e-12, rtol=0)
    torch.testing.assert_close(robot.pose(zero), expected, atol=1e-12, rtol=0)
    assert robot.dh["alpha"].tolist() == [math.pi / 2] * 6


def test_thesis_arm_tool_lengthens_last_link_by_0_2_m():
    plain = thesis_arm(6, dtype=torch.float64)
    tool = thesis_arm(6, tool=0.2, dtype=torch.float64)
    assert tool.dh["a"].tolist() == [0.2] * 5 + [0.4]  # eq. 6.6
    zero = torch.zeros(6, dtype=torch.float64)
    torch.testing.assert_close(
        tool.position(zero), torch.tensor([1.4, 0.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0
    )
    theta = (2 * torch.rand(20, 6, generator=torch.Generator().manual_seed(4), dtype=torch.float64) - 1) * math.pi
    pose = plain.pose(theta)
    shift = tool.position(theta) - pose[..., :3, 3]
    # a_6 is along the last frame's x axis, so the tip moves 0.2 m along it.
    torch.testing.assert_close(shift, 0.2 * pose[..., :3, 0], atol=1e-12, rtol=0)


@pytest.mark.parametrize("dof", [2, 8, 12])
def test_thesis_arm_other_dof(dof):
    robot = thesis_arm(dof, dtype=torch.float64)
    assert robot.dof == dof
    torch.testing.assert_close(
        robot.position(torch.zeros(dof, dtype=torch.float64)),
        torch.tensor([0.2 * dof, 0.0, 0.0], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )


def test_default_dtype_follows_torch_default():
    assert thesis_arm().dtype == torch.get_default_dtype()
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        assert thesis_arm().dtype == torch.float64
    finally:
        torch.set_default_dtype(old)


def test_dh_to_urdf_structure_and_exact_numbers():
    a, alpha, d, offset = random_dh(3, seed=11)
    text = dh_to_urdf(a, alpha, d, offset, name="my_arm")
    root = etree.fromstring(text.encode())
    assert root.get("name") == "my_arm"
    assert [l.get("name") for l in root.iter("link")] == ["base_link", "link_1", "link_2", "link_3", "ee_link"]
    joints = list(root.iter("joint"))
    assert [(j.get("name"), j.get("type")) for j in joints] == [
        ("joint_1", "revolute"),
        ("joint_2", "revolute"),
        ("joint_3", "revolute"),
        ("ee_joint", "fixed"),
    ]
    # joint_2 sits at F_1: rpy = (alpha_1, 0, offset_1), xyz = (a_1 cos offset_1, a_1 sin offset_1, d_1), exact.
    origin = joints[1].find("origin")
    assert [float(v) for v in origin.get("rpy").split()] == [alpha[0], 0.0, offset[0]]
    assert [float(v) for v in origin.get("xyz").split()] == [
        a[0] * math.cos(offset[0]),
        a[0] * math.sin(offset[0]),
        d[0],
    ]
    assert joints[0].find("origin").get("xyz") == "0.0 0.0 0.0"
    assert [float(v) for v in joints[3].find("origin").get("rpy").split()] == [alpha[2], 0.0, offset[2]]


def test_dh_urdf_loads_like_from_dh():
    a, alpha, d, offset = random_dh(4, seed=13)
    theta = torch.rand(5, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    via_urdf = Robot(dh_to_urdf(a, alpha, d, offset), "ee_link", dtype=torch.float64)
    torch.testing.assert_close(
        via_urdf.pose(theta), from_dh(a, alpha, d, offset, dtype=torch.float64).pose(theta), atol=0, rtol=0
    )


def test_from_dh_rejects_bad_parameters():
    with pytest.raises(ValueError, match=r"one common non-zero length dof, got lengths"):
        from_dh([0.1, 0.2], [0.0], [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"DH parameter d contains NaN"):
        from_dh([0.1], [0.0], [float("nan")], [0.0])
    with pytest.raises(ValueError, match=r"1-D list"):
        from_dh([[0.1]], [[0.0]], [[0.0]], [[0.0]])
    with pytest.raises(ValueError, match=r"expected dof as an int >= 1, got 0"):
        thesis_arm(0)
