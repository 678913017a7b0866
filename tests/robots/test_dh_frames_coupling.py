"""from_dh with fixed intermediate frames and coupled joints (a DH joint driven by a linear combination
of independent joints, as parallel-linkage torsos), and an explicit coupling on any Robot: FK against a
hand-composed product of elementary transforms and against pytorch-kinematics, Jacobians against
autograd and finite differences, trigonometric orders against an FFT, and DHCalibration with both."""

import math

import pytest
import torch

from kbm_torch.baselines.dh_kinematics import dh_link_transforms, dh_positions, dh_positions_and_jacobian
from kbm_torch.robots import Robot, check_kbm_representable, dh_to_urdf, from_dh
from kbm_torch.robots.coupling import trig_orders
from kbm_torch.transforms import project_to_so3

F64 = torch.float64


def rot(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    m = torch.eye(4, dtype=F64)
    i, j = {"x": (1, 2), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def trans(axis, v):
    m = torch.eye(4, dtype=F64)
    m["xyz".index(axis), 3] = v
    return m


def hand_pose(q, a, alpha, d, offset, convention, base, tool, fixed):
    """``base T_1 F_1 ... T_n F_n tool`` from elementary rotations and translations, one sample (n,)."""
    out = base.clone()
    for i in range(len(a)):
        th = float(q[i]) + float(offset[i])
        if convention == "standard":
            t = rot("z", th) @ trans("z", float(d[i])) @ trans("x", float(a[i])) @ rot("x", float(alpha[i]))
        else:
            t = rot("x", float(alpha[i])) @ trans("x", float(a[i])) @ rot("z", th) @ trans("z", float(d[i]))
        out = out @ t
        if i in fixed:
            out = out @ fixed[i]
    return out @ tool


def random_dh(dof, seed):
    g = torch.Generator().manual_seed(seed)
    a, d = (0.3 * torch.rand(2, dof, generator=g, dtype=F64) - 0.1).unbind(0)
    alpha, offset = ((2 * torch.rand(2, dof, generator=g, dtype=F64) - 1) * math.pi).unbind(0)
    return a, alpha, d, offset


def random_transform(seed, scale=0.2):
    g = torch.Generator().manual_seed(seed)
    m = torch.eye(4, dtype=F64)
    m[:3, :3] = project_to_so3(torch.randn(3, 3, generator=g, dtype=F64))
    m[:3, 3] = scale * torch.randn(3, generator=g, dtype=F64)
    return m


def angles(n, dof, seed):
    return (2 * torch.rand(n, dof, generator=torch.Generator().manual_seed(seed), dtype=F64) - 1) * math.pi


# ------------------------------------------------------------------------------------------ fixed frames


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_fixed_frames_fk_equals_the_hand_product_and_pytorch_kinematics(convention):
    a, alpha, d, offset = random_dh(5, seed=1)
    base, tool = random_transform(2), random_transform(3)
    fixed = {0: random_transform(4), 2: random_transform(5), 4: random_transform(6)}
    robot = from_dh(a, alpha, d, offset, convention=convention, base=base, tool=tool, fixed=fixed, dtype=F64)
    assert sorted(robot.dh_fixed) == [0, 2, 4]
    assert all(float((robot.dh_fixed[i] - fixed[i]).abs().max()) < 1e-15 for i in fixed)
    q = angles(20, 5, seed=7)
    want = torch.stack([hand_pose(qi, a, alpha, d, offset, convention, base, tool, fixed) for qi in q])
    got = robot.pose(q)
    assert float((got - want).abs().max()) < 1e-13
    # without the fixed frames the pose differs: the test can fail
    plain = from_dh(a, alpha, d, offset, convention=convention, base=base, tool=tool, dtype=F64)
    assert float((plain.pose(q) - want).abs().max()) > 1e-2
    # pytorch-kinematics rounds each URDF origin to float32
    pk = robot.chain.forward_kinematics(q).get_matrix()
    assert float((pk - want).abs().max()) < 1e-5


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_kinematics_with_fixed_frames(convention):
    a, alpha, d, offset = random_dh(4, seed=11)
    base = random_transform(12)
    fixed = {1: random_transform(13), 3: random_transform(14)}
    tool = torch.tensor([0.05, -0.02, 0.1], dtype=F64)
    robot = from_dh(a, alpha, d, offset, convention=convention, base=base, tool=tool, fixed=fixed, dtype=F64)
    q = angles(30, 4, seed=15)
    # dh_link_transforms multiplies F_i into T_i
    links = dh_link_transforms(q, a, alpha, d, offset, convention, fixed=fixed)
    assert (
        float((links[:, 1] - dh_link_transforms(q, a, alpha, d, offset, convention)[:, 1] @ fixed[1]).abs().max())
        < 1e-15
    )
    pos = dh_positions(q, a, alpha, d, offset, convention=convention, base=base, tool=tool, fixed=fixed)
    assert float((pos - robot.position(q)).abs().max()) < 1e-13
    # the analytic identification Jacobian (fixed frames split the frames of a row) against autograd
    p2, jac = dh_positions_and_jacobian(
        q, a, alpha, d, offset, convention=convention, base=base, tool=tool, fixed=fixed
    )
    assert float((p2 - pos).abs().max()) < 1e-14

    def f(a_, alpha_, d_, offset_, tool_):
        return dh_positions(q, a_, alpha_, d_, offset_, convention=convention, base=base, tool=tool_, fixed=fixed)

    auto = torch.func.jacrev(f, argnums=(0, 1, 2, 3, 4))(a, alpha, d, offset, tool)  # 5 x (n, 3, k)
    want = torch.cat(auto, dim=-1)
    assert float((jac - want).abs().max()) < 1e-12


def test_fixed_frame_errors():
    with pytest.raises(ValueError, match=r"0-based DH rows i, 0 <= i < 2"):
        from_dh([0.1, 0.1], [0.0, 0.0], [0.0, 0.0], fixed={2: torch.eye(4)})
    with pytest.raises(ValueError, match=r"fixed\[0\] is not a rigid transform"):
        from_dh([0.1, 0.1], [0.0, 0.0], [0.0, 0.0], fixed={0: 2 * torch.eye(4)})
    with pytest.raises(TypeError, match=r"expected fixed as a dict"):
        dh_to_urdf([0.1], [0.0], [0.0], fixed=[torch.eye(4)])
    with pytest.raises(ValueError, match=r"0-based DH rows"):
        dh_link_transforms(torch.zeros(1, 1, dtype=F64), *torch.zeros(4, 1, dtype=F64), fixed={1: torch.eye(4)})


def test_a_fixed_translation_point_and_the_urdf_structure():
    robot = from_dh([0.2, 0.3], [0.0, 0.0], [0.0, 0.0], fixed={0: [0.0, 0.0, 0.1]}, dtype=F64)
    torch.testing.assert_close(robot.position(torch.zeros(2, dtype=F64)), torch.tensor([0.5, 0.0, 0.1], dtype=F64))
    text = dh_to_urdf([0.2, 0.3], [0.0, 0.0], [0.0, 0.0], fixed={0: [0.0, 0.0, 0.1]})
    assert 'name="dh_joint_1"' in text and 'name="fixed_joint_1"' in text and 'link name="fixed_frame_1"' in text


# ---------------------------------------------------------------------------------------- coupled joints

# A parallel-linkage arm: DH joint 3 is driven by q_2 and q_3 (p_3 = q_3 - q_2 + 0.1), joint 4 by q_4.
LINKAGE = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, -1, 1, 0], [0, 0, 0, 1]], dtype=F64)
LINKAGE_OFFSET = torch.tensor([0.0, 0.0, 0.1, -0.2], dtype=F64)


def linkage_robot(dtype=F64, coupling=LINKAGE, offset=LINKAGE_OFFSET, parallelogram=False):
    a = [0.05, 0.4, 0.35, 0.1]
    alpha = [math.pi / 2, 0.4, 0.0 if parallelogram else -math.pi / 2, 0.3]  # row 2: the twist from axis 2 to 3
    d = [0.3, 0.02, 0.0, 0.1]
    fixed = {1: [0.0, 0.01, 0.0] if parallelogram else random_transform(21, scale=0.05)}
    kw = dict(convention="modified", fixed=fixed, tool=[0.0, 0.0, 0.08], dtype=dtype)
    return from_dh(a, alpha, d, coupling=coupling, coupling_offset=offset, **kw), from_dh(a, alpha, d, **kw)


def test_coupled_fk_equals_the_robot_written_with_path_angles_and_pytorch_kinematics():
    robot, path_robot = linkage_robot()
    assert (robot.dof, robot.n_path, robot.is_coupled) == (4, 4, True)
    assert robot.joint_names == ["joint_1", "joint_2", "joint_3", "joint_4"]
    q = angles(25, 4, seed=22)
    p = q @ LINKAGE.T + LINKAGE_OFFSET
    assert float((robot.pose(q) - path_robot.pose(p)).abs().max()) == 0.0
    assert float((robot.pose(q) - path_robot.pose(q)).abs().max()) > 1e-2  # the coupling matters
    pk = robot.chain.forward_kinematics(p).get_matrix()
    assert float((pk - robot.pose(q)).abs().max()) < 1e-5


@pytest.mark.parametrize("batch", [(), (10,), (4, 5)])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_coupled_jacobian_is_the_chain_rule_and_matches_autograd(batch, dtype):
    robot, path_robot = linkage_robot(dtype)
    q = (2 * torch.rand(*batch, 4, generator=torch.Generator().manual_seed(23), dtype=F64) - 1).to(dtype)
    pose, jac = robot.pose_and_jacobian(q)
    assert pose.shape == (*batch, 4, 4) and jac.shape == (*batch, 6, 4) and jac.dtype == dtype
    p = q @ LINKAGE.T.to(dtype) + LINKAGE_OFFSET.to(dtype)
    tol = 1e-12 if dtype == F64 else 1e-5
    torch.testing.assert_close(jac, path_robot.pose_jacobian(p) @ LINKAGE.to(dtype), atol=tol, rtol=0)
    # linear rows: d position / d q by autograd
    flat = q.reshape(-1, 4)
    auto = torch.func.vmap(torch.func.jacrev(lambda x: robot.position(x)))(flat)  # (B, 3, 4)
    torch.testing.assert_close(jac.reshape(-1, 6, 4)[:, :3], auto, atol=tol, rtol=0)


def test_coupled_jacobian_against_finite_differences():
    robot, _ = linkage_robot()
    q = angles(1, 4, seed=24)[0]
    jac = robot.pose_jacobian(q)
    h = 1e-6
    for k in range(4):
        e = torch.zeros(4, dtype=F64)
        e[k] = h
        tp, tm = robot.pose(q + e), robot.pose(q - e)
        v = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
        w_hat = (tp[:3, :3] - tm[:3, :3]) / (2 * h) @ robot.pose(q)[:3, :3].T  # dR R^T = [w]_x
        w = torch.stack((w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]))
        assert float((jac[:3, k] - v).abs().max()) < 1e-8
        assert float((jac[3:, k] - w).abs().max()) < 1e-8


def _harmonics(robot, k, q0, n=16):
    """Largest Fourier coefficient magnitude of the pose per harmonic of joint k (others at q0)."""
    grid = torch.arange(n, dtype=F64) * (2 * math.pi / n)
    q = q0.expand(n, -1).clone()
    q[:, k] = grid
    spectrum = torch.fft.rfft(robot.pose(q).reshape(n, -1), dim=0).abs() / n  # (n/2 + 1, 16)
    return spectrum.max(dim=1).values


def test_trig_orders_of_a_coupled_chain_bound_the_spectrum():
    # skew axes between DH joints 2 and 3: q_2 (which drives both) has order 2, and it shows
    robot, _ = linkage_robot()
    assert robot.trig_orders == [1, 2, 1, 1]
    assert trig_orders(robot.path_joint_types, robot.coupling) == [1, 2, 1, 1]
    q0 = angles(1, 4, seed=25)[0]
    for k, order in enumerate(robot.trig_orders):
        spec = _harmonics(robot, k, q0)
        assert float(spec[order + 1 :].max()) < 1e-12  # nothing above the order
        assert float(spec[order]) > 1e-3  # and the order is reached
    # a parallelogram (parallel axes 2 and 3, a translation between): q_2's rotations cancel; the order is
    # an upper bound
    para, _ = linkage_robot(parallelogram=True)
    assert para.trig_orders[1] == 2
    assert float(_harmonics(para, 1, q0)[2:].max()) < 1e-12


def test_kbm_representability_of_coupled_chains():
    robot, _ = linkage_robot()
    with pytest.raises(ValueError, match=r"joint 'joint_2' drives the path joints 'joint_2' x 1, 'joint_3' x -1"):
        check_kbm_representable(robot)
    # each independent joint drives one DH joint with +-1 (a permutation with signs): representable
    perm = torch.tensor([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], dtype=F64)
    ok, _ = linkage_robot(coupling=perm)
    check_kbm_representable(ok)
    assert ok.trig_orders == [1, 1, 1, 1] and ok.joint_names == ["joint_2", "joint_1", "joint_3", "joint_4"]
    # two DH joints on one independent joint (a 2:1 gear would be order 2 as well)
    gear, _ = linkage_robot(coupling=torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 0, 1]], dtype=F64))
    assert gear.dof == 3 and gear.trig_orders == [1, 3, 1]
    assert gear.joint_limits.shape == (3, 2)


def test_explicit_coupling_on_a_urdf_robot_overrides_its_mimic_joints():
    urdf = dh_to_urdf([0.1, 0.2, 0.3], [0.3, -0.5, 0.2], [0.1, 0.0, 0.05])
    mimic = urdf.replace(
        '<joint name="joint_3" type="revolute">',
        '<joint name="joint_3" type="revolute"><mimic joint="joint_2" multiplier="-1" offset="0.2"/>',
    )
    from_mimic = Robot(mimic, "ee_link", dtype=F64)
    assert from_mimic.dof == 2
    explicit = Robot(urdf, "ee_link", dtype=F64, coupling=[[1.0, 0], [0, 1], [0, -1]], coupling_offset=[0.0, 0.0, 0.2])
    q = angles(10, 2, seed=26)
    assert float((explicit.pose(q) - from_mimic.pose(q)).abs().max()) < 1e-15
    torch.testing.assert_close(explicit.coupling, from_mimic.coupling)
    # the explicit identity on the mimic URDF undoes the mimic: three independent joints
    free = Robot(mimic, "ee_link", dtype=F64, coupling=torch.eye(3), joint_limits=[[-1, 1]] * 3)
    assert (free.dof, free.is_coupled) == (3, False)
    assert free.joint_limits.tolist() == [[-1.0, 1.0]] * 3
    named = Robot(urdf, "ee_link", coupling=[[1.0], [1.0], [1.0]], joint_names=["spin"])
    assert named.joint_names == ["spin"] and named.trig_orders == [3]


def test_explicit_coupling_errors():
    urdf = dh_to_urdf([0.1, 0.2], [0.3, -0.5], [0.1, 0.0])
    with pytest.raises(ValueError, match=r"expected coupling of shape \(n_path, dof\) = \(2, dof\)"):
        Robot(urdf, "ee_link", coupling=torch.eye(3))
    with pytest.raises(ValueError, match=r"column\(s\) \[1\] are zero"):
        Robot(urdf, "ee_link", coupling=[[1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match=r"rank 1 < dof 2"):
        Robot(urdf, "ee_link", coupling=[[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match=r"coupling_offset as a finite \(2,\) vector"):
        Robot(urdf, "ee_link", coupling=torch.eye(2), coupling_offset=[0.0])
    with pytest.raises(ValueError, match=r"pass coupling= \(n_path, dof\) too"):
        Robot(urdf, "ee_link", joint_names=["a", "b"])
    with pytest.raises(ValueError, match=r"2 unique joint_names"):
        Robot(urdf, "ee_link", coupling=torch.eye(2), joint_names=["a", "a"])
    with pytest.raises(ValueError, match=r"joint_limits as finite \(2, 2\)"):
        Robot(urdf, "ee_link", coupling=torch.eye(2), joint_limits=[[1.0, -1.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"coupling contains NaN"):
        from_dh([0.1, 0.2], [0.3, -0.5], [0.1, 0.0], coupling=[[float("nan")], [1.0]])


# ---------------------------------------------------------------------------------------- calibration


def test_dh_calibration_with_fixed_frames_and_coupling_recovers_the_true_chain():
    pytest.importorskip("scipy")
    from kbm_torch.baselines.calibration import DHCalibration, perturbed

    true, _ = linkage_robot()
    g = torch.Generator().manual_seed(27)
    rough = perturbed(true.dh, 2e-3, 2e-3, generator=g)
    nominal = from_dh(
        rough["a"],
        rough["alpha"],
        rough["d"],
        rough["offset"],
        convention="modified",
        fixed=true.dh_fixed,
        tool=true.dh_tool[:3, 3],
        coupling=true.coupling,
        coupling_offset=true.coupling_offset,
        dtype=F64,
    )
    cal = DHCalibration(nominal)
    assert cal.input_dof == 4 and sorted(cal.fixed_) == [1]
    q = angles(200, 4, seed=28)
    x = true.position(q)
    assert float((cal.fit(q, x).predict(q) - x).abs().max()) < 1e-9
    assert cal.params_["nominal_rms_position_error_m"] > 1e-4  # it had something to correct
    # rows 0 and 1 (up to the fixed frame) come out true; rows 2, 3 with the tool point have null directions
    keys = ("a", "alpha", "d", "offset")

    def row_error(fit):
        return max(float((fit.parameters_[k][:2] - true.dh[k][:2]).abs().max()) for k in keys)

    assert row_error(cal) < 1e-9
    # a DH chain can absorb the fixed frame into other parameters (any serial chain has a DH form), but
    # then they are not the true ones: the fixed frame was used as a constant
    without = {**rough, "convention": "modified", "tool": true.dh_tool[:3, 3], "coupling": true.coupling}
    bare = DHCalibration({**without, "coupling_offset": true.coupling_offset}).fit(q, x)
    assert bare.params_["rms_position_error_m"] < 1e-6 and row_error(bare) > 1e-3
    with pytest.raises(ValueError, match=r"theta of shape \(n, 4\)"):
        cal.fit(torch.zeros(10, 5, dtype=F64), torch.zeros(10, 3, dtype=F64))


def test_dh_calibration_refuses_prismatic_joints():
    pytest.importorskip("scipy")
    from kbm_torch.baselines.calibration import DHCalibration

    robot = from_dh([0.1, 0.2], [0.3, 0.0], [0.1, 0.0], joint_types=["revolute", "prismatic"])
    with pytest.raises(ValueError, match=r"revolute joints only"):
        DHCalibration(robot)


def test_default_limits_of_independent_joints_map_every_driven_path_joint():
    # p_1 = -2 q + 0.5 in [-1, 2] gives q in [-0.75, 0.75]; p_2 = q in [-0.5, 0.5] narrows it to [-0.5, 0.5]
    def limits(coupling, offset, path_limits):
        r = from_dh(
            [0.2] * len(path_limits),
            [0.0] * len(path_limits),
            [0.0] * len(path_limits),
            dtype=F64,
            coupling=coupling,
            coupling_offset=offset,
            joint_limits=path_limits,
        )
        lo, hi = r.joint_limits.unbind(-1)
        q = torch.stack((lo, hi))  # the ends keep every path joint within its limits
        p = q @ torch.as_tensor(coupling, dtype=F64).T + torch.as_tensor(offset, dtype=F64)
        path = torch.as_tensor(path_limits, dtype=F64)
        assert bool(((p >= path[:, 0] - 1e-12) & (p <= path[:, 1] + 1e-12)).all())
        return r.joint_limits.tolist()

    assert limits([[-2.0], [1.0]], [0.5, 0.0], [[-1.0, 2.0], [-0.5, 0.5]]) == [[-0.5, 0.5]]
    assert limits([[-2.0], [1.0]], [0.5, 0.0], [[-1.0, 2.0], [-3.0, 3.0]]) == [[-0.75, 0.75]]
    assert limits([[1.0], [-1.0]], [0.0, 0.0], [[-1.0, 2.0], [-0.5, 0.5]]) == [[-0.5, 0.5]]
    # p_3 = q_1 + q_2: the limits come from the path joints each drives alone
    assert limits([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], [0.0] * 3, [[-1.0, 1.0], [-2.0, 2.0], [-3.0, 3.0]]) == [
        [-1.0, 1.0],
        [-2.0, 2.0],
    ]
    with pytest.raises(ValueError, match="admit no common value"):
        from_dh(
            [0.2, 0.2],
            [0.0, 0.0],
            [0.0, 0.0],
            coupling=[[1.0], [1.0]],
            coupling_offset=[0.0, 5.0],
            joint_limits=[[-1.0, 1.0], [-1.0, 1.0]],
        )
