"""The calibration's batched DH forward kinematics against the robots package (outside truth)."""

import math

import pytest
import torch

from kbm_torch.baselines import PANDA_MODIFIED_DH, DHCalibration, dh_positions
from kbm_torch.baselines.dh_kinematics import dh_positions_and_jacobian, rotvec_to_rotmat
from kbm_torch.data import sample_uniform
from kbm_torch.robots import from_dh

KEYS = ("a", "alpha", "d", "offset")


def random_dh(dof, gen):
    return {
        "a": 0.1 + 0.2 * torch.rand(dof, generator=gen, dtype=torch.float64),
        "alpha": math.pi * (2 * torch.rand(dof, generator=gen, dtype=torch.float64) - 1),
        "d": 0.2 * torch.randn(dof, generator=gen, dtype=torch.float64),
        "offset": torch.randn(dof, generator=gen, dtype=torch.float64),
    }


@pytest.mark.parametrize("dof", [1, 4, 7])
def test_standard_dh_matches_from_dh(dof):
    g = torch.Generator().manual_seed(dof)
    p = random_dh(dof, g)
    robot = from_dh(*(p[k] for k in KEYS), dtype=torch.float64)
    theta = math.pi * (2 * torch.rand(50, dof, generator=g, dtype=torch.float64) - 1)
    torch.testing.assert_close(dh_positions(theta, *(p[k] for k in KEYS)), robot.position(theta), rtol=0, atol=1e-13)


def test_base_and_tool():
    g = torch.Generator().manual_seed(8)
    p = random_dh(3, g)
    robot = from_dh(*(p[k] for k in KEYS), dtype=torch.float64)
    theta = torch.randn(20, 3, generator=g, dtype=torch.float64)
    base = torch.eye(4, dtype=torch.float64)
    base[:3, :3] = rotvec_to_rotmat(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))
    base[:3, 3] = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    tool = torch.tensor([0.01, -0.02, 0.05], dtype=torch.float64)
    ref = (base @ robot.pose(theta) @ torch.cat((tool, torch.ones(1, dtype=torch.float64))))[:, :3]
    got = dh_positions(theta, *(p[k] for k in KEYS), base=base, tool=tool)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-13)


def test_panda_modified_dh_matches_the_urdf():
    from kbm_torch.robots import panda

    try:
        robot = panda(dtype=torch.float64)  # flange panda_link8
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    g = torch.Generator().manual_seed(0)
    theta = sample_uniform(200, robot.joint_limits[:, 0], robot.joint_limits[:, 1], generator=g)
    t = {k: torch.tensor(PANDA_MODIFIED_DH[k], dtype=torch.float64) for k in KEYS}
    got = dh_positions(
        theta,
        *(t[k] for k in KEYS),
        convention="modified",
        tool=torch.tensor(PANDA_MODIFIED_DH["tool"], dtype=torch.float64),
    )
    assert float((got - robot.position(theta)).abs().max()) < 1e-9


def test_rotvec_to_rotmat():
    g = torch.Generator().manual_seed(2)
    for r in [
        torch.zeros(3, dtype=torch.float64),
        1e-6 * torch.randn(3, generator=g, dtype=torch.float64),
        torch.randn(3, generator=g, dtype=torch.float64),
    ]:
        k = torch.tensor([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]], dtype=torch.float64)
        torch.testing.assert_close(rotvec_to_rotmat(r), torch.linalg.matrix_exp(k), rtol=0, atol=1e-14)
    # differentiable at zero (the nominal base correction)
    jac = torch.func.jacfwd(rotvec_to_rotmat)(torch.zeros(3, dtype=torch.float64))
    assert bool(torch.isfinite(jac).all())
    torch.testing.assert_close(jac[:, :, 2], torch.tensor([[0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.float64))


def test_bad_convention():
    with pytest.raises(ValueError, match="convention"):
        dh_positions(torch.zeros(1, 1), *(torch.zeros(1) for _ in KEYS), convention="craig")


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_analytic_jacobian_matches_autograd(convention):
    g = torch.Generator().manual_seed(11)
    p = random_dh(4, g)
    theta = torch.randn(15, 4, generator=g, dtype=torch.float64)
    base = torch.eye(4, dtype=torch.float64)
    base[:3, :3] = rotvec_to_rotmat(torch.tensor([0.2, 0.4, -0.1], dtype=torch.float64))
    base[:3, 3] = torch.tensor([0.1, 0.0, 0.3], dtype=torch.float64)
    tool = torch.tensor([0.05, -0.03, 0.1], dtype=torch.float64)
    vec = torch.cat([p[k] for k in KEYS] + [tool])

    def f(v):
        return dh_positions(
            theta, *(v[i * 4 : (i + 1) * 4] for i in range(4)), convention=convention, base=base, tool=v[16:]
        )

    pos, jac = dh_positions_and_jacobian(theta, *(p[k] for k in KEYS), convention=convention, base=base, tool=tool)
    torch.testing.assert_close(pos, f(vec), rtol=0, atol=1e-14)
    torch.testing.assert_close(jac, torch.func.jacfwd(f)(vec), rtol=0, atol=1e-12)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_calibration_jacobian_with_base_and_tool_matches_autograd(convention):
    g = torch.Generator().manual_seed(12)
    p = random_dh(3, g)
    model = DHCalibration(p, convention=convention, fit_base=True, fit_tool=True)
    theta = torch.randn(10, 3, generator=g, dtype=torch.float64)
    vec = model._initial_vector() + 0.1 * torch.randn(12 + 6 + 3, generator=g, dtype=torch.float64)  # r != 0
    pos, jac = model.positions_and_jacobian(theta, vec)
    torch.testing.assert_close(pos, model._positions(theta, vec), rtol=0, atol=1e-14)
    torch.testing.assert_close(jac, torch.func.jacfwd(lambda v: model._positions(theta, v))(vec), rtol=0, atol=1e-12)
    assert len(model.parameter_names()) == jac.shape[-1]
