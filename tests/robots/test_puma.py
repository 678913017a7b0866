"""puma560(dof): FK and rigid-body dynamics equal roboticstoolbox's Puma560 (no friction, no motor inertia)."""

import math

import numpy as np
import pytest
import torch

from conftest import DTYPES, tol

pytest.importorskip("pinocchio")
rtb = pytest.importorskip("roboticstoolbox")

from kbm_torch.robots import dynamics, puma560, puma560_urdf  # noqa: E402
from kbm_torch.robots.puma import TOOL_GYRATION_RADIUS, _rtb_puma  # noqa: E402

DOFS = [1, 2, 3, 4, 5, 6]


def rigid_reference(tool_mass=0.0, tool_offset=(0.0, 0.0, 0.0)):
    """rtb's Puma560 reduced to rigid-body dynamics, optionally with the same tool as puma560(tool_mass=...)."""
    puma = rtb.models.DH.Puma560()
    m6 = puma.links[5].m
    if tool_mass:
        # a point mass in the flange (DH frame 6); before nofriction(), whose copy's payload() edits the
        # original's last link (its ee_links are not copied)
        puma.payload(tool_mass, np.asarray(tool_offset))
        puma.links[5].I = puma.links[5].I + tool_mass * TOOL_GYRATION_RADIUS**2 * np.eye(3)
    ref = puma.nofriction(coulomb=True, viscous=True)
    assert ref.links[5].m == pytest.approx(m6 + tool_mass)
    for link in ref.links:
        link.Jm = 0.0  # no motor (armature) inertia Jm G^2
    return ref


@pytest.fixture(scope="module")
def ref():
    return rigid_reference()


def states(n, dof, seed):
    """``(n, 6)`` q, qd, qdd with the joints past ``dof`` at 0, as numpy arrays."""
    rng = np.random.default_rng(seed)
    out = [rng.uniform(-lim, lim, (n, 6)) for lim in (math.pi, 2.0, 3.0)]
    for x in out:
        x[:, dof:] = 0.0
    return out


def t64(x, dof):
    return torch.from_numpy(np.ascontiguousarray(x[..., :dof]))


def rel_err(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


@pytest.mark.parametrize("dof", DOFS)
def test_fk_equals_rtb_fkine(ref, dof):
    robot = puma560(dof, dtype=torch.float64)
    q, _, _ = states(20, dof, seed=dof)
    assert robot.dof == dof and robot.joint_names == [f"joint_{i}" for i in range(1, dof + 1)]
    expected = np.stack([ref.fkine(qi).A for qi in q])
    np.testing.assert_allclose(robot.pose(t64(q, dof)).numpy(), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dof", DOFS)
def test_inverse_dynamics_equals_rtb_rne(ref, dof):
    robot = puma560(dof, dtype=torch.float64)
    q, qd, qdd = states(20, dof, seed=10 + dof)
    tau = robot.inverse_dynamics(t64(q, dof), t64(qd, dof), t64(qdd, dof)).numpy()
    expected = np.stack([ref.rne(q[i], qd[i], qdd[i]) for i in range(len(q))])[:, :dof]
    assert rel_err(tau, expected) < 1e-10


@pytest.mark.parametrize("dof", [2, 4, 6])
def test_components_equal_rtb(ref, dof):
    robot = puma560(dof, dtype=torch.float64)
    q, qd, _ = states(10, dof, seed=20 + dof)
    qt, qdt = t64(q, dof), t64(qd, dof)
    mass = np.stack([ref.inertia(qi) for qi in q])[:, :dof, :dof]
    assert rel_err(robot.mass_matrix(qt).numpy(), mass) < 1e-10
    grav = np.stack([ref.gravload(qi) for qi in q])[:, :dof]
    assert rel_err(robot.gravity(qt).numpy(), grav) < 1e-10
    cor = np.stack([ref.coriolis(q[i], qd[i]) @ qd[i] for i in range(len(q))])[:, :dof]
    assert rel_err(robot.coriolis(qt, qdt).numpy(), cor) < 1e-10


def test_rigid_body_only_differs_from_rtb_with_motor_inertia():
    # the motor inertia Jm G^2 is left out on purpose: rtb's full model gives other torques
    robot = puma560(4, dtype=torch.float64)
    full = rtb.models.DH.Puma560().nofriction(coulomb=True, viscous=True)
    q, qd, qdd = states(5, 4, seed=3)
    tau = robot.inverse_dynamics(t64(q, 4), t64(qd, 4), t64(qdd, 4)).numpy()
    assert rel_err(tau, np.stack([full.rne(q[i], qd[i], qdd[i]) for i in range(5)])[:, :4]) > 1e-3


def test_gravity_is_rtbs(ref):
    robot = puma560(4)
    assert robot.gravity_vector == tuple(float(v) for v in ref.gravity) == (0.0, 0.0, -9.81)


@pytest.mark.parametrize("dof", [4, 6])
def test_decomposition_and_regressor_equal_rnea(dof):
    robot = puma560(dof, dtype=torch.float64)
    q, qd, qdd = (t64(x, dof) for x in states(30, dof, seed=40 + dof))
    tau = robot.inverse_dynamics(q, qd, qdd)
    mass = robot.mass_matrix(q)
    rebuilt = (mass @ qdd[..., None])[..., 0] + robot.coriolis(q, qd) + robot.gravity(q)
    torch.testing.assert_close(rebuilt, tau, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(mass, mass.transpose(-1, -2), rtol=0, atol=0)
    assert float(torch.linalg.eigvalsh(mass).min()) > 0
    reg = robot.torque_regressor(q, qd, qdd)
    torch.testing.assert_close(reg @ dynamics.inertial_parameters(robot), tau, rtol=1e-10, atol=1e-10)


def test_mass_matrix_does_not_depend_on_q1():
    robot = puma560(4, dtype=torch.float64)
    q = t64(states(30, 4, seed=5)[0], 4)
    shifted = q.clone()
    shifted[:, 0] = torch.linspace(-math.pi, math.pi, 30, dtype=torch.float64)
    torch.testing.assert_close(robot.mass_matrix(shifted), robot.mass_matrix(q), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_dtypes_and_batch_shapes(dtype):
    robot = puma560(4, dtype=dtype)
    q = torch.zeros(2, 3, 4, dtype=dtype)
    tau = robot.inverse_dynamics(q, q, q)
    assert tau.shape == (2, 3, 4) and tau.dtype == dtype
    ref64 = puma560(4, dtype=torch.float64).gravity(torch.zeros(4, dtype=torch.float64))
    torch.testing.assert_close(tau[1, 2].double(), ref64, rtol=tol(dtype, 1e-12, 1e-6), atol=tol(dtype, 1e-12, 1e-5))


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.02, -0.03, 0.1)])
def test_tool_mass_equals_rtb_payload(offset):
    robot = puma560(6, tool_mass=2.5, tool_offset=offset, dtype=torch.float64)
    tooled = rigid_reference(2.5, offset)
    q, qd, qdd = states(15, 6, seed=7)
    tau = robot.inverse_dynamics(t64(q, 6), t64(qd, 6), t64(qdd, 6)).numpy()
    assert rel_err(tau, np.stack([tooled.rne(q[i], qd[i], qdd[i]) for i in range(15)])) < 1e-10
    # the tool matters and FK is still the flange's
    plain = puma560(6, dtype=torch.float64)
    assert rel_err(tau, plain.inverse_dynamics(t64(q, 6), t64(qd, 6), t64(qdd, 6)).numpy()) > 1e-2
    torch.testing.assert_close(robot.pose(t64(q, 6)), plain.pose(t64(q, 6)))


def test_tool_on_a_4_dof_arm_stays_attached():
    # joints 5, 6 fixed at 0: the 2.5 kg tool rides on link 4, so the 4-dof torques equal the 6-dof ones at q5 = q6 = 0
    four = puma560(4, tool_mass=2.5, tool_offset=(0.0, 0.0, 0.05), dtype=torch.float64)
    six = puma560(6, tool_mass=2.5, tool_offset=(0.0, 0.0, 0.05), dtype=torch.float64)
    q, qd, qdd = states(10, 4, seed=8)
    tau6 = six.inverse_dynamics(*(t64(x, 6) for x in (q, qd, qdd)))
    torch.testing.assert_close(
        four.inverse_dynamics(*(t64(x, 4) for x in (q, qd, qdd))), tau6[:, :4], rtol=1e-12, atol=1e-12
    )


def test_urdf_text_is_cached_and_has_inertias():
    assert puma560_urdf(4) is puma560_urdf(4, 0.0, [0, 0, 0])
    text = puma560_urdf(4)
    assert text.count("<inertial>") == 6 and text.count('type="revolute"') == 4 and text.count('type="fixed"') == 3
    assert '<link name="tool">' not in text and '<link name="tool">' in puma560_urdf(4, 2.5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dof=0), "dof as an int in 1..6"),
        (dict(dof=7), "dof as an int in 1..6"),
        (dict(dof=True), "dof as an int in 1..6"),
        (dict(tool_mass=-1.0), "tool_mass as a finite number >= 0"),
        (dict(tool_mass=math.nan), "tool_mass as a finite number >= 0"),
        (dict(tool_offset=(0.0, 0.1)), "tool_offset as 3 finite numbers"),
        (dict(tool_offset=(0.0, math.inf, 0.0)), "tool_offset as 3 finite numbers"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        puma560(**kwargs)


def test_missing_rtb_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "roboticstoolbox", None)
    with pytest.raises(ImportError, match=r'pip install "kbm_torch\[puma\]"'):
        _rtb_puma.__wrapped__()
