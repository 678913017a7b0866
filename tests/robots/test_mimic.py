"""Mimic joints: coupled chains q_path = C q + c, FK/Jacobian/limits vs Pinocchio, KBM representability."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.robots import example_robot_data_path, from_urdf
from kbm_torch.robots.coupling import check_kbm_representable, trig_orders

pin = pytest.importorskip("pinocchio")


def _j(name, parent, child, axis, xyz, kind="revolute", lim=(-2.0, 2.0), mimic=""):
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="0.3 -0.2 0.5"/><axis xyz="{axis}"/>'
        f'<limit lower="{lim[0]}" upper="{lim[1]}" effort="1" velocity="1"/>{mimic}</joint>'
    )


def _urdf(joints, links):
    return '<robot name="m">' + "".join(f'<link name="{n}"/>' for n in links) + "".join(joints) + "</robot>"


# The source "finger_joint" sits on a side branch; "jm" on the path mimics it (-1, +0.3) and "jm2" mimics jm.
# (Its name sorts before "j1": Pinocchio's mimic=True parser needs the source visited first.)
OFF_PATH = _urdf(
    [
        _j("finger_joint", "base", "finger", "0 0 1", "0.1 0.2 0", lim=(-1.0, 0.5)),
        _j("j1", "base", "l1", "0 0 1", "0 0 0.3"),
        _j("j2", "l1", "l2", "0 1 0", "0.25 0 0.1"),
        _j("jm", "l2", "l3", "1 0 0", "0.2 0.05 0", mimic='<mimic joint="finger_joint" multiplier="-1" offset="0.3"/>'),
        '<joint name="jtool" type="fixed"><parent link="l3"/><child link="tool"/><origin xyz="0.1 0.02 0.03"/></joint>',
        _j("jm2", "l3", "tip", "0 1 1", "0.05 0 0", mimic='<mimic joint="jm" multiplier="2" offset="-0.1"/>'),
    ],
    ["base", "finger", "l1", "l2", "l3", "tool", "tip"],
)

# "jm" mimics "j1", which is on the same path: order 2 in j1.
ON_PATH = _urdf(
    [
        _j("j1", "base", "l1", "0 0 1", "0 0 0.3"),
        _j("j2", "l1", "l2", "0 1 0", "0.25 0 0.1"),
        _j("jm", "l2", "l3", "0 1 0", "0.2 0 0", mimic='<mimic joint="j1" multiplier="1"/>'),
    ],
    ["base", "l1", "l2", "l3"],
)


def pin_frame(model, names, values, frame):
    """Pinocchio's placement of body ``frame`` with the named joints at ``values``, the others neutral
    (continuous joints have nq = 2: (cos q, sin q))."""
    data = model.createData()
    qp = pin.neutral(model)
    for name, v in zip(names, values.tolist()):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 1:
            qp[jm.idx_q] = v
        else:
            qp[jm.idx_q], qp[jm.idx_q + 1] = math.cos(v), math.sin(v)
    pin.framesForwardKinematics(model, data, qp)
    return torch.from_numpy(data.oMf[model.getFrameId(frame, pin.BODY)].homogeneous.copy())


def pin_pose(model, robot, q, frame):
    """Pinocchio with mimic joints as ordinary joints, the path set by the coupling."""
    return pin_frame(model, robot.path_joint_names, robot.coupling @ q + robot.coupling_offset, frame)


def pin_mimic_pose(model, names, q, frame):
    """Pinocchio with ``mimic=True``: only the independent joints are in q."""
    return pin_frame(model, names, q, frame)


def sample(robot, n, seed=0):
    lo, hi = robot.joint_limits.unbind(-1)
    return lo + (hi - lo) * torch.rand(n, robot.dof, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_mimic_structure_off_path_source():
    robot = from_urdf(OFF_PATH, "tool", dtype=torch.float64)
    assert robot.path_joint_names == ["j1", "j2", "jm"] and robot.n_path == 3
    assert robot.joint_names == ["j1", "j2", "finger_joint"] and robot.dof == 3 and robot.is_coupled
    torch.testing.assert_close(robot.coupling, torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, -1]], dtype=torch.float64))
    torch.testing.assert_close(robot.coupling_offset, torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64))
    # the source's own limits, not those of its mimic
    torch.testing.assert_close(robot.joint_limits[2], torch.tensor([-1.0, 0.5], dtype=torch.float64))
    assert robot.trig_orders == [1, 1, 1]
    check_kbm_representable(robot)
    # a mimic of a mimic resolves to the root source: jm2 = 2 (-finger_joint + 0.3) - 0.1
    tip = from_urdf(OFF_PATH, "tip", dtype=torch.float64)
    assert tip.joint_names == ["j1", "j2", "finger_joint"] and tip.path_joint_names == ["j1", "j2", "jm", "jm2"]
    torch.testing.assert_close(tip.coupling[3], torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64))
    assert float(tip.coupling_offset[3]) == pytest.approx(0.5)
    assert tip.trig_orders == [1, 1, 3]
    with pytest.raises(
        ValueError, match=r"joint 'finger_joint' drives the path joints 'jm' x -1, 'jm2' x -2: the pose is order 3"
    ):
        check_kbm_representable(tip)


@pytest.mark.parametrize("end", ["tool", "tip"])
def test_mimic_fk_and_jacobian_match_pinocchio(end, tmp_path):
    robot = from_urdf(OFF_PATH, end, dtype=torch.float64)
    file, resolved = tmp_path / "m.urdf", tmp_path / "resolved.urdf"
    file.write_text(OFF_PATH)
    # Pinocchio 4.1 refuses a mimic of a mimic: give it jm2 = 2 (-q + 0.3) - 0.1 = -2 q + 0.5 directly
    resolved.write_text(
        OFF_PATH.replace(
            '<mimic joint="jm" multiplier="2" offset="-0.1"/>',
            '<mimic joint="finger_joint" multiplier="-2" offset="0.5"/>',
        )
    )
    plain, mimic = pin.buildModelFromUrdf(str(file)), pin.buildModelFromUrdf(str(resolved), mimic=True)
    theta = sample(robot, 6)
    pose, jac = robot.pose_and_jacobian(theta)
    for k, q in enumerate(theta):
        torch.testing.assert_close(pose[k], pin_pose(plain, robot, q, end), atol=1e-12, rtol=0)
        torch.testing.assert_close(pose[k], pin_mimic_pose(mimic, robot.joint_names, q, end), atol=1e-12, rtol=0)
        torch.testing.assert_close(jac[k, :3], torch.func.jacrev(robot.position)(q), atol=1e-12, rtol=0)
    assert jac.shape == (6, 6, 3)


def test_mimic_jacobian_matches_finite_differences():
    robot = from_urdf(OFF_PATH, "tip", dtype=torch.float64)
    q, h = sample(robot, 1, seed=3)[0], 1e-6
    jac = robot.pose_jacobian(q)
    for j in range(robot.dof):
        e = torch.zeros(robot.dof, dtype=torch.float64)
        e[j] = h
        tp, tm = robot.pose(q + e), robot.pose(q - e)
        w_hat = (tp[:3, :3] - tm[:3, :3]) / (2 * h) @ robot.pose(q)[:3, :3].T
        torch.testing.assert_close(jac[:3, j], (tp[:3, 3] - tm[:3, 3]) / (2 * h), atol=1e-8, rtol=0)
        torch.testing.assert_close(jac[3:, j], torch.stack([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]]), atol=1e-8, rtol=0)


def test_kbm_learns_an_off_path_mimic_exactly():
    robot = from_urdf(OFF_PATH, "tool", dtype=torch.float64)
    check_kbm_representable(robot)
    gen = torch.Generator().manual_seed(1)
    theta = (2 * torch.rand(4 * 3**robot.dof, robot.dof, generator=gen, dtype=torch.float64) - 1) * 0.75
    model = KBM(robot.dof, 3, dtype=torch.float64).fit(theta, robot.position(theta))
    test = (2 * torch.rand(500, robot.dof, generator=gen, dtype=torch.float64) - 1) * math.pi
    err = (model.predict(test) - robot.position(test)).norm(dim=-1).max()
    assert float(err) < 1e-9


def test_mimic_source_on_path_is_not_kbm_representable():
    robot = from_urdf(ON_PATH, "l3", dtype=torch.float64)
    assert robot.joint_names == ["j1", "j2"] and robot.path_joint_names == ["j1", "j2", "jm"]
    assert robot.trig_orders == [2, 1]
    with pytest.raises(ValueError, match=r"joint 'j1' drives the path joints 'j1' x 1, 'jm' x 1: the pose is order 2"):
        check_kbm_representable(robot)


def test_trig_orders_non_integer_and_prismatic():
    c = torch.tensor([[1.5, 0.0], [0.0, 1.0]], dtype=torch.float64)
    assert trig_orders(["revolute", "prismatic"], c) == [None, 0]
    robot = from_urdf(ON_PATH.replace('multiplier="1"', 'multiplier="1.05"'), "l3", dtype=torch.float64)
    with pytest.raises(ValueError, match=r"not a trigonometric polynomial \(non-integer multiplier\)"):
        check_kbm_representable(robot)
    check_kbm_representable(object())  # other kinematics models are not checked


def test_mimic_errors():
    missing = ON_PATH.replace('mimic joint="j1"', 'mimic joint="nope"')
    with pytest.raises(ValueError, match=r"joint 'jm' mimics 'nope', which is not a joint of this URDF"):
        from_urdf(missing, "l3")
    from_urdf(missing, "l2")  # off the path: not looked at
    cyc = OFF_PATH.replace('<mimic joint="jm" multiplier="2"', '<mimic joint="jm2" multiplier="2"').replace(
        '<limit lower="-2.0" upper="2.0" effort="1" velocity="1"/></joint><joint name="jtool"',
        '<limit lower="-2.0" upper="2.0" effort="1" velocity="1"/></joint><joint name="jtool"',
    )
    cyc = cyc.replace('<mimic joint="finger_joint" multiplier="-1" offset="0.3"/>', '<mimic joint="jm2"/>')
    with pytest.raises(ValueError, match=r"the mimic joints .* form a cycle"):
        from_urdf(cyc, "tool")


def test_dynamics_refuse_coupled_chains():
    robot = from_urdf(OFF_PATH, "tool", dtype=torch.float64)
    z = torch.zeros(robot.dof, dtype=torch.float64)
    with pytest.raises(NotImplementedError, match=r"mimic joints on its path are not implemented"):
        robot.inverse_dynamics(z, z, z)


# ------------------------------------------------------------- real grippers of example-robot-data
REAL = [
    ("panda_description/urdf/panda.urdf", "panda_rightfinger", ["panda_finger_joint1"]),
    ("tiago_pro_description/robots/tiago_pro.urdf", "gripper_left_fingertip_left_link", None),
    ("baxter_description/urdf/baxter.urdf", "l_gripper_r_finger_tip", None),
    ("pr2_description/urdf/pr2.urdf", "r_gripper_r_finger_tip_link", None),
]


@pytest.mark.parametrize("rel, leaf, sources", REAL)
def test_real_gripper_chain_through_mimic_matches_pinocchio(rel, leaf, sources):
    try:
        path = example_robot_data_path(rel)
    except FileNotFoundError:
        pytest.skip(f"{rel} of example-robot-data not installed")
    robot = from_urdf(path, leaf, dtype=torch.float64)
    assert robot.is_coupled
    if sources is not None:
        assert robot.joint_names[-len(sources) :] == sources
    plain, mimic = pin.buildModelFromUrdf(str(path)), pin.buildModelFromUrdf(str(path), mimic=True)
    for q in sample(robot, 3, seed=7):
        pose = robot.pose(q)
        torch.testing.assert_close(pose, pin_pose(plain, robot, q, leaf), atol=1e-12, rtol=0)
        torch.testing.assert_close(pose, pin_mimic_pose(mimic, robot.joint_names, q, leaf), atol=1e-12, rtol=0)
