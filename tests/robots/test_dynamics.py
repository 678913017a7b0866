"""Pinocchio dynamics of a Robot: analytic 2-link arm, M qdd + C qd + g == RNEA, regressor, shapes, errors."""

import math

import pytest
import torch

from conftest import BATCH_SHAPES, DTYPES, tol, uniform

pin = pytest.importorskip("pinocchio")

from kbm_torch.robots import (  # noqa: E402
    dynamics,  # noqa: E402
    from_urdf,
    panda,
    thesis_arm,
)

M1, M2, L1, L2, C1, C2, I1, I2 = 2.0, 1.5, 0.5, 0.4, 0.2, 0.15, 0.03, 0.02
G0 = 9.81


def _link(name, mass, com, izz):
    return (
        f'<link name="{name}"><inertial><origin xyz="{com} 0 0" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="{izz}"/></inertial></link>'
    )


PLANAR_URDF = f"""<robot name="planar2">
  <link name="base"/>
  {_link("link1", M1, C1, I1)}
  {_link("link2", M2, C2, I2)}
  <link name="tip"/>
  <joint name="j1" type="continuous"><parent link="base"/><child link="link1"/><axis xyz="0 0 1"/></joint>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/>
    <origin xyz="{L1} 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="link2"/><child link="tip"/><origin xyz="{L2} 0 0"/></joint>
</robot>
"""
PLANAR_G = (0.0, -G0, 0.0)  # gravity in the arm's plane


def planar_truth(q, qd, qdd):
    """Textbook 2-link planar arm (joints about z, gravity along -y): M, C qd, g."""
    q1, q2 = q[..., 0], q[..., 1]
    c2, s2 = torch.cos(q2), torch.sin(q2)
    m11 = I1 + I2 + M1 * C1**2 + M2 * (L1**2 + C2**2 + 2 * L1 * C2 * c2)
    m12 = I2 + M2 * (C2**2 + L1 * C2 * c2)
    m22 = I2 + M2 * C2**2 + 0 * c2
    mass = torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)
    h = M2 * L1 * C2 * s2
    cor = torch.stack([-h * (2 * qd[..., 0] * qd[..., 1] + qd[..., 1] ** 2), h * qd[..., 0] ** 2], -1)
    g2 = M2 * C2 * G0 * torch.cos(q1 + q2)
    grav = torch.stack([(M1 * C1 + M2 * L1) * G0 * torch.cos(q1) + g2, g2], -1)
    tau = (mass @ qdd[..., None])[..., 0] + cor + grav
    return mass, cor, grav, tau


def _states(dof, batch, gen, dtype=torch.float64):
    return [uniform((*batch, dof), -lim, lim, gen, dtype) for lim in (math.pi, 2.0, 3.0)]


@pytest.fixture(scope="module")
def planar():
    return from_urdf(PLANAR_URDF, "tip", dtype=torch.float64)


@pytest.fixture(scope="module")
def arm7():
    return panda(dtype=torch.float64)


def test_planar_arm_matches_textbook_formulas(planar, gen):
    q, qd, qdd = _states(2, (20,), gen)
    mass, cor, grav, tau = planar_truth(q, qd, qdd)
    torch.testing.assert_close(planar.mass_matrix(q), mass, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(planar.coriolis(q, qd), cor, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(planar.gravity(q, gravity=PLANAR_G), grav, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(planar.inverse_dynamics(q, qd, qdd, gravity=PLANAR_G), tau, rtol=1e-12, atol=1e-12)


def test_gravity_vector_attribute_and_default(planar, gen):
    q, qd, qdd = _states(2, (6,), gen)
    # default (0, 0, -9.81) is along the joint axes of this planar arm: no gravity torque
    torch.testing.assert_close(planar.gravity(q), torch.zeros_like(q), rtol=0, atol=1e-12)
    robot = from_urdf(PLANAR_URDF, "tip", dtype=torch.float64)
    robot.gravity_vector = PLANAR_G
    torch.testing.assert_close(robot.gravity(q), planar_truth(q, qd, qdd)[2], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(robot.gravity(q, gravity=(0, 0, 0)), torch.zeros_like(q))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_panda_decomposition_equals_rnea(arm7, gen, dtype, batch):
    q, qd, qdd = _states(7, batch, gen, dtype)
    tau = arm7.inverse_dynamics(q, qd, qdd)
    mass, cor, grav = arm7.mass_matrix(q), arm7.coriolis(q, qd), arm7.gravity(q)
    assert tau.shape == cor.shape == grav.shape == (*batch, 7) and mass.shape == (*batch, 7, 7)
    assert {t.dtype for t in (tau, mass, cor, grav)} == {dtype}
    rebuilt = (mass @ qdd[..., None])[..., 0] + cor + grav
    torch.testing.assert_close(rebuilt, tau, rtol=tol(dtype, 1e-10, 1e-5), atol=tol(dtype, 1e-10, 1e-4))


def test_batched_equals_per_sample_pinocchio(arm7, gen):
    q, qd, qdd = _states(7, (4, 3), gen)
    tau = arm7.inverse_dynamics(q, qd, qdd)
    model = dynamics.pinocchio_model(arm7)
    data = model.createData()
    for idx in [(0, 0), (2, 1), (3, 2)]:
        ref = pin.rnea(model, data, q[idx].numpy(), qd[idx].numpy(), qdd[idx].numpy())
        torch.testing.assert_close(tau[idx], torch.from_numpy(ref), rtol=0, atol=0)


def test_mass_matrix_symmetric_positive_definite(arm7, gen):
    q = _states(7, (50,), gen)[0]
    mass = arm7.mass_matrix(q)
    torch.testing.assert_close(mass, mass.transpose(-1, -2), rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(mass).min()) > 0


def test_mass_matrix_is_independent_of_the_first_joint(arm7, gen):
    q = _states(7, (30,), gen)[0]
    shifted = q.clone()
    shifted[:, 0] = uniform((30,), -math.pi, math.pi, gen)
    torch.testing.assert_close(arm7.mass_matrix(shifted), arm7.mass_matrix(q), rtol=1e-12, atol=1e-12)
    # ... but not of the second (the check can fail)
    shifted[:, 1] += 0.5
    assert not torch.allclose(arm7.mass_matrix(shifted), arm7.mass_matrix(q), atol=1e-6)


@pytest.mark.parametrize("robot_name", ["planar", "arm7"])
def test_regressor_times_parameters_equals_rnea(robot_name, request, gen):
    robot = request.getfixturevalue(robot_name)
    q, qd, qdd = _states(robot.dof, (3, 4), gen)
    g = PLANAR_G if robot_name == "planar" else None
    reg = robot.torque_regressor(q, qd, qdd, gravity=g)
    params = dynamics.inertial_parameters(robot)
    assert reg.shape == (3, 4, robot.dof, 10 * robot.dof) and params.shape == (10 * robot.dof,)
    torch.testing.assert_close(reg @ params, robot.inverse_dynamics(q, qd, qdd, gravity=g), rtol=1e-10, atol=1e-10)
    # the masses are the URDF's
    if robot_name == "planar":
        torch.testing.assert_close(params[[0, 10]], torch.tensor([M1, M2], dtype=torch.float64))


def test_other_joints_are_locked_at_zero():
    # panda.urdf also has two finger joints; a shorter path locks panda_joint5..7 and the fingers at 0
    full = panda(dtype=torch.float64)
    short = panda(end_link="panda_link4", dtype=torch.float64)
    assert short.dof == 4 and dynamics.pinocchio_model(short).nv == 4
    gen = torch.Generator().manual_seed(3)
    q4, qd4, qdd4 = _states(4, (5,), gen)
    pad = torch.zeros(5, 3, dtype=torch.float64)
    ref = full.inverse_dynamics(torch.cat([q4, pad], -1), torch.cat([qd4, pad], -1), torch.cat([qdd4, pad], -1))
    torch.testing.assert_close(short.inverse_dynamics(q4, qd4, qdd4), ref[:, :4], rtol=1e-12, atol=1e-12)


def test_non_tensor_and_integer_inputs(arm7):
    tau = arm7.inverse_dynamics([0.0] * 7, [0] * 7, torch.zeros(7, dtype=torch.int64))
    assert tau.dtype == torch.float64 and tau.shape == (7,)
    torch.testing.assert_close(tau, arm7.gravity(torch.zeros(7, dtype=torch.float64)))


def test_the_model_is_cached_on_the_robot(arm7):
    assert dynamics.pinocchio_model(arm7) is dynamics.pinocchio_model(arm7)


def test_errors(arm7):
    z = torch.zeros(7, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"expected qd of shape \(\.\.\., 7\)"):
        arm7.inverse_dynamics(z, torch.zeros(6, dtype=torch.float64), z)
    with pytest.raises(ValueError, match="same leading"):
        arm7.inverse_dynamics(z, z.expand(2, 7), z)
    with pytest.raises(ValueError, match="non-finite"):
        arm7.coriolis(z, torch.full((7,), math.nan, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        arm7.mass_matrix(torch.full((7,), math.inf, dtype=torch.float64))
    with pytest.raises(TypeError, match="dtype torch.float32"):
        arm7.inverse_dynamics(z, z.float(), z)
    with pytest.raises(ValueError, match="expected gravity as 3 finite numbers"):
        arm7.gravity(z, gravity=(0.0, -9.81))
    with pytest.raises(TypeError, match="expected a kbm_torch.robots.Robot"):
        dynamics.mass_matrix("panda", z)


def test_urdf_without_inertias_is_refused():
    arm = thesis_arm(3, dtype=torch.float64)  # DH arms carry no <inertial>
    with pytest.raises(ValueError, match="moves no mass.*URDF with masses and inertias"):
        arm.inverse_dynamics(torch.zeros(3), torch.zeros(3), torch.zeros(3))


def test_missing_pinocchio_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pinocchio", None)
    with pytest.raises(ImportError, match=r'pip install "kbm_torch\[dynamics\]"'):
        from_urdf(PLANAR_URDF, "tip").gravity(torch.zeros(2))


def test_device_mix_is_refused(arm7):
    z = torch.zeros(7, dtype=torch.float64)
    with pytest.raises(ValueError, match="qd is on device meta but q is on cpu"):
        arm7.inverse_dynamics(z, z.to("meta"), z)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", DTYPES)
def test_results_follow_the_input_device(arm7, gen, dtype):
    q, qd, qdd = _states(7, (3,), gen)
    cuda = [x.to("cuda", dtype) for x in (q, qd, qdd)]
    tau = arm7.inverse_dynamics(*cuda)
    assert tau.device.type == "cuda" and tau.dtype == dtype
    torch.testing.assert_close(
        tau.cpu().double(),
        arm7.inverse_dynamics(q, qd, qdd),
        rtol=tol(dtype, 1e-12, 1e-5),
        atol=tol(dtype, 1e-12, 1e-4),
    )
    assert arm7.mass_matrix(cuda[0]).device.type == "cuda"
    assert arm7.torque_regressor(*cuda).device.type == "cuda"
