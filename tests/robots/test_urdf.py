"""URDF robots: float64 FK against an independent reference, pytorch-kinematics, autograd, Panda."""

import math
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from kbm_torch.robots import example_robot_data_path, from_urdf, panda

BATCHES = [(), (10,), (4, 5)]
DTYPES = [torch.float32, torch.float64]


def _origin(seed):
    g = np.random.default_rng(seed)
    xyz = " ".join(repr(float(v)) for v in g.uniform(-0.3, 0.3, 3))
    rpy = " ".join(repr(float(v)) for v in g.uniform(-math.pi, math.pi, 3))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


# Revolute, continuous (no limit), fixed, prismatic, a joint without <origin>, a non-unit axis,
# a side branch that is not on the path, an encoding declaration, and tags urdf_parser_py
# does not know (it prints "Unknown tag/attribute" for them).
TEST_URDF = f"""<?xml version="1.0" encoding="utf-8"?>
<robot name="test_arm">
  <link name="base"><foo/></link>
  <link name="l1"/><link name="l2"/><link name="l2b"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="tool"/><link name="side"/>
  <joint name="j1" type="revolute" bar="1">
    <parent link="base"/><child link="l1"/>{_origin(1)}<axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="l1"/><child link="l2"/>{_origin(2)}<axis xyz="0.3 -0.5 0.8"/>
  </joint>
  <joint name="jfix" type="fixed"><parent link="l2"/><child link="l2b"/>{_origin(3)}</joint>
  <joint name="jside" type="revolute">
    <parent link="l2"/><child link="side"/>{_origin(4)}<axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="l2b"/><child link="l3"/>{_origin(5)}<axis xyz="1 0 0"/>
    <limit lower="-1.5" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="j4" type="prismatic">
    <parent link="l3"/><child link="l4"/>{_origin(6)}<axis xyz="0 1 1"/>
    <limit lower="-0.1" upper="0.2" effort="1" velocity="1"/>
  </joint>
  <joint name="j5" type="revolute">
    <parent link="l4"/><child link="l5"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="jtool" type="fixed"><parent link="l5"/><child link="tool"/>{_origin(7)}</joint>
</robot>
"""
DOF = 5


def reference_fk(urdf_text, end, root, theta):
    """Slow float64 FK from the raw XML: stdlib parser, explicit Rz Ry Rx, matrix_exp for joints."""
    doc = ET.fromstring(urdf_text.split("?>", 1)[-1] if urdf_text.lstrip().startswith("<?") else urdf_text)
    by_child = {j.find("child").get("link"): j for j in doc.iter("joint")}
    path, link = [], end
    while link != root:
        path.append(by_child[link])
        link = path[-1].find("parent").get("link")
    t = torch.eye(4, dtype=torch.float64)
    k = 0
    for joint in reversed(path):
        o = joint.find("origin")
        xyz = [float(v) for v in (o.get("xyz") if o is not None else "0 0 0").split()]
        r, p, y = [float(v) for v in (o.get("rpy") if o is not None else "0 0 0").split()]
        rx = torch.tensor(
            [[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]], dtype=torch.float64
        )
        ry = torch.tensor(
            [[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]], dtype=torch.float64
        )
        rz = torch.tensor(
            [[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]], dtype=torch.float64
        )
        f = torch.eye(4, dtype=torch.float64)
        f[:3, :3], f[:3, 3] = rz @ ry @ rx, torch.tensor(xyz, dtype=torch.float64)
        t = t @ f
        if joint.get("type") == "fixed":
            continue
        axis = torch.tensor([float(v) for v in joint.find("axis").get("xyz").split()], dtype=torch.float64)
        axis = axis / axis.norm()
        m = torch.eye(4, dtype=torch.float64)
        if joint.get("type") == "prismatic":
            m[:3, 3] = axis * theta[k]
        else:
            w = torch.tensor(
                [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64
            )
            m[:3, :3] = torch.linalg.matrix_exp(w * theta[k])
        t = t @ m
        k += 1
    return t


def random_theta(batch, dtype, seed=0, dof=DOF):
    g = torch.Generator().manual_seed(seed)
    return ((2 * torch.rand(*batch, dof, generator=g, dtype=torch.float64) - 1) * math.pi).to(dtype)


@pytest.fixture(scope="module")
def robot64():
    return from_urdf(TEST_URDF, "tool", "base", dtype=torch.float64)


def test_structure(robot64):
    assert robot64.dof == DOF
    assert robot64.joint_names == ["j1", "j2", "j3", "j4", "j5"]
    assert robot64.joint_types == ["revolute", "revolute", "revolute", "prismatic", "revolute"]
    expected = torch.tensor([[-2.5, 2.5], [-math.pi, math.pi], [-1.5, 2.0], [-0.1, 0.2], [-3, 3]], dtype=torch.float64)
    torch.testing.assert_close(robot64.joint_limits, expected, atol=0, rtol=0)
    assert robot64.urdf == TEST_URDF
    assert (robot64.root_link, robot64.end_link) == ("base", "tool")
    assert robot64.chain.n_joints == DOF


@pytest.mark.parametrize("batch", BATCHES)
def test_fk_float64_exact_against_reference(robot64, batch):
    theta = random_theta(batch, torch.float64)
    got = robot64.pose(theta)
    assert got.shape == (*batch, 4, 4)
    flat = theta.reshape(-1, DOF)
    ref = torch.stack([reference_fk(TEST_URDF, "tool", "base", q) for q in flat]).reshape(*batch, 4, 4)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)


def test_root_defaults_to_urdf_root(robot64):
    theta = random_theta((6,), torch.float64)
    torch.testing.assert_close(
        from_urdf(TEST_URDF, "tool", dtype=torch.float64).pose(theta), robot64.pose(theta), atol=0, rtol=0
    )


def test_sub_chain_between_inner_links():
    robot = from_urdf(TEST_URDF, "l4", "l2", dtype=torch.float64)
    assert robot.joint_names == ["j3", "j4"]
    theta = random_theta((3,), torch.float64, dof=2)
    ref = torch.stack([reference_fk(TEST_URDF, "l4", "l2", q) for q in theta])
    torch.testing.assert_close(robot.pose(theta), ref, atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCHES)
def test_fk_and_jacobian_match_pytorch_kinematics(dtype, batch):
    robot = from_urdf(TEST_URDF, "tool", "base", dtype=dtype)
    theta = random_theta(batch, dtype, seed=3)
    flat = theta.reshape(-1, DOF)
    pk_pose = robot.chain.forward_kinematics(flat).get_matrix().reshape(*batch, 4, 4)
    pk_jac = robot.chain.jacobian(flat).reshape(*batch, 6, DOF)
    pose, jac = robot.pose(theta), robot.pose_jacobian(theta)
    assert pose.dtype == dtype and jac.shape == (*batch, 6, DOF)
    # pytorch-kinematics rounds URDF origins to float32, so even in float64 it agrees only to ~1e-7.
    tol = 1e-5 if dtype == torch.float32 else 1e-6
    torch.testing.assert_close(pose, pk_pose, atol=tol, rtol=0)
    torch.testing.assert_close(jac, pk_jac, atol=tol, rtol=0)


def test_jacobian_linear_rows_match_jacrev(robot64):
    for q in random_theta((8,), torch.float64, seed=5):
        auto = torch.func.jacrev(robot64.position)(q)  # (3, dof)
        torch.testing.assert_close(robot64.pose_jacobian(q)[:3], auto, atol=1e-10, rtol=0)


def test_jacobian_matches_finite_differences(robot64):
    h = 1e-6
    for q in random_theta((4,), torch.float64, seed=6):
        jac = robot64.pose_jacobian(q)
        for j in range(DOF):
            e = torch.zeros(DOF, dtype=torch.float64)
            e[j] = h
            tp, tm = robot64.pose(q + e), robot64.pose(q - e)
            dp = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
            w_hat = (tp[:3, :3] - tm[:3, :3]) / (2 * h) @ robot64.pose(q)[:3, :3].T  # skew(w)
            w = torch.stack([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])
            torch.testing.assert_close(jac[:3, j], dp, atol=1e-8, rtol=0)
            torch.testing.assert_close(jac[3:, j], w, atol=1e-8, rtol=0)


def test_batched_equals_per_sample_loop(robot64):
    theta = random_theta((4, 5), torch.float64, seed=7)
    pose, jac = robot64.pose(theta), robot64.pose_jacobian(theta)
    for idx in np.ndindex(4, 5):
        torch.testing.assert_close(pose[idx], robot64.pose(theta[idx]), atol=1e-15, rtol=0)
        torch.testing.assert_close(jac[idx], robot64.pose_jacobian(theta[idx]), atol=1e-15, rtol=0)


def test_gradcheck_position(robot64):
    q = random_theta((2,), torch.float64, seed=8).requires_grad_()
    assert torch.autograd.gradcheck(robot64.position, (q,))


def test_non_tensor_inputs(robot64):
    theta = random_theta((3,), torch.float64, seed=9)
    expected = robot64.pose(theta)
    torch.testing.assert_close(robot64.pose(theta.tolist()), expected, atol=0, rtol=0)
    torch.testing.assert_close(robot64.pose(theta.numpy()), expected, atol=0, rtol=0)
    assert robot64.position(torch.zeros(DOF, dtype=torch.long)).dtype == torch.float64


def test_to_float64_is_exact_and_moves_chain():
    robot = from_urdf(TEST_URDF, "tool", "base", dtype=torch.float32)
    assert robot.chain.dtype == torch.float32
    assert robot.to(dtype=torch.float64) is robot
    assert robot.dtype == torch.float64 and robot.joint_limits.dtype == torch.float64
    assert robot.chain.dtype == torch.float64
    theta = random_theta((), torch.float64, seed=10)
    torch.testing.assert_close(robot.pose(theta), reference_fk(TEST_URDF, "tool", "base", theta), atol=1e-12, rtol=0)
    robot.chain.forward_kinematics(theta[None])  # the moved chain runs in float64


def test_path_bytes_and_str_give_the_same_robot(tmp_path, robot64):
    file = tmp_path / "arm.urdf"
    file.write_text(TEST_URDF)
    theta = random_theta((7,), torch.float64, seed=11)
    expected = robot64.pose(theta)
    for source in (file, str(file), TEST_URDF.encode(), TEST_URDF):
        robot = from_urdf(source, "tool", "base", dtype=torch.float64)
        assert robot.urdf == TEST_URDF and robot.joint_names == robot64.joint_names
        torch.testing.assert_close(robot.pose(theta), expected, atol=0, rtol=0)


def test_parsing_is_silent(capfd):
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    URDF.from_xml_string(TEST_URDF.encode())
    assert "Unknown" in capfd.readouterr().err  # the noise exists ...
    robot = from_urdf(TEST_URDF, "tool", "base")
    robot.chain
    out = capfd.readouterr()
    assert out.out == "" and out.err == ""  # ... and is silenced


def test_missing_axis_defaults_to_x_as_in_the_urdf_spec():
    text = """<robot name="r"><link name="a"/><link name="b"/>
      <joint name="j" type="continuous"><parent link="a"/><child link="b"/></joint></robot>"""
    robot = from_urdf(text, "b", dtype=torch.float64)
    torch.testing.assert_close(
        robot.pose_jacobian(torch.zeros(1, dtype=torch.float64))[3:, 0],
        torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
    )
    torch.testing.assert_close(robot.joint_limits, torch.tensor([[-math.pi, math.pi]], dtype=torch.float64))


# ----------------------------------------------------------------------------- bad inputs
def test_wrong_dof_message(robot64):
    with pytest.raises(
        ValueError, match=r"^expected theta of shape \(\.\.\., 5\) \(joint angles in radians\), got \(128, 7\)$"
    ):
        robot64.pose(torch.zeros(128, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"expected theta of shape \(\.\.\., 5\).*got \(\)"):
        robot64.pose_jacobian(torch.tensor(0.0, dtype=torch.float64))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_theta(robot64, bad):
    theta = torch.zeros(3, DOF, dtype=torch.float64)
    theta[1, 2] = bad
    with pytest.raises(ValueError, match=r"theta contains 1 non-finite value"):
        robot64.position(theta)


def test_dtype_mix(robot64):
    with pytest.raises(TypeError, match=r"theta has dtype torch.float32 but the robot has dtype torch.float64"):
        robot64.pose(torch.zeros(DOF, dtype=torch.float32))


@pytest.mark.parametrize(
    "text, message",
    [
        ("<robot><link name='a'>", r"not well-formed XML"),
        ("<foo><link name='a'/></foo>", r"root element is <robot>, got <foo>"),
        ("<robot name='r'/>", r"no <link> elements"),
        (
            "<robot name='r'><link name='a'/><joint name='j' type='weird'><parent link='a'/><child link='b'/></joint></robot>",
            r"could not parse the URDF.*weird",
        ),
        ("not a urdf", r"neither XML text .* nor an existing file"),
        (b"\x00\x01", r"not well-formed XML"),
    ],
)
def test_malformed_urdf(text, message):
    with pytest.raises(ValueError, match=message):
        from_urdf(text, "a")


def test_missing_file():
    with pytest.raises(FileNotFoundError, match=r"URDF file not found"):
        from_urdf(pathlib.Path("/nonexistent/robot.urdf"), "a")
    with pytest.raises(TypeError, match=r"expected urdf as a path"):
        from_urdf(42, "a")


def test_unknown_links_list_available_names():
    with pytest.raises(
        ValueError, match=r"end_link 'hand' is not a link of this URDF; available links: \['base', 'l1',"
    ):
        from_urdf(TEST_URDF, "hand")
    with pytest.raises(ValueError, match=r"root_link 'world' is not a link"):
        from_urdf(TEST_URDF, "tool", "world")
    with pytest.raises(ValueError, match=r"root_link 'side' is not an ancestor of end_link 'tool'"):
        from_urdf(TEST_URDF, "tool", "side")
    with pytest.raises(ValueError, match=r"no movable joint between 'l2' and 'l2b'"):
        from_urdf(TEST_URDF, "l2b", "l2")


def test_unsupported_joint_type_on_path():
    text = """<robot name="r"><link name="a"/><link name="b"/>
      <joint name="free" type="floating"><parent link="a"/><child link="b"/></joint></robot>"""
    with pytest.raises(ValueError, match=r"joint 'free' on the path 'a' -> 'b' has type 'floating'"):
        from_urdf(text, "b")


# ---------------------------------------------------------------------------------- Panda
PANDA_LIMITS = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
]


def panda_urdf() -> pathlib.Path:
    try:
        return example_robot_data_path("panda_description/urdf/panda.urdf")
    except FileNotFoundError:
        pytest.skip("example-robot-data's panda.urdf not found")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("end", ["panda_link8", "panda_hand"])
def test_panda_against_pytorch_kinematics(dtype, end):
    robot = from_urdf(panda_urdf(), end, "panda_link0", dtype=dtype)
    assert robot.dof == 7
    assert robot.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    torch.testing.assert_close(robot.joint_limits, torch.tensor(PANDA_LIMITS, dtype=dtype), atol=0, rtol=0)
    low, high = robot.joint_limits.unbind(-1)
    theta = low + (high - low) * torch.rand(64, 7, generator=torch.Generator().manual_seed(0), dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-6
    torch.testing.assert_close(robot.pose(theta), robot.chain.forward_kinematics(theta).get_matrix(), atol=tol, rtol=0)
    torch.testing.assert_close(robot.pose_jacobian(theta), robot.chain.jacobian(theta), atol=tol, rtol=0)


def test_panda_float64_reference_and_rest_pose():
    path = panda_urdf()
    robot = from_urdf(path, "panda_link8", dtype=torch.float64)
    assert robot.root_link == "panda_link0"
    text = path.read_text()
    theta = random_theta((3,), torch.float64, seed=12, dof=7)
    for q in theta:
        torch.testing.assert_close(
            robot.pose(q), reference_fk(text, "panda_link8", "panda_link0", q), atol=1e-12, rtol=0
        )
    # Rest pose from the file: z = 0.333 + 0.316 + 0.384 - 0.107, x = 0.088.
    torch.testing.assert_close(
        robot.position(torch.zeros(7, dtype=torch.float64)),
        torch.tensor([0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], dtype=torch.float64),
        atol=1e-12,
        rtol=0,
    )


def test_panda_helper_matches_from_urdf():
    path = panda_urdf()
    a = panda(dtype=torch.float64)
    b = from_urdf(path, "panda_link8", "panda_link0", dtype=torch.float64)
    q = torch.linspace(-1, 1, 7, dtype=torch.float64)
    assert a.dof == 7
    torch.testing.assert_close(a.pose(q), b.pose(q), rtol=0, atol=0)


def test_example_robot_data_missing_file_message():
    with pytest.raises(FileNotFoundError, match="pip install example-robot-data"):
        example_robot_data_path("no_such_robot/urdf/none.urdf")
