"""LagrangianDBM: M and V learned once for all torques; exact on the PUMA-560 from few samples."""

import math

import pytest
import torch

from kbm_torch import LagrangianDBM, NotFittedError
from kbm_torch.exceptions import FitStatus
from kbm_torch.models.dbm_lagrangian import lagrangian_n_parameters

TRAIN = (math.pi / 4, 0.25, 1.0)


def draw(n, ranges, seed, dof):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(n, dof, generator=g, dtype=torch.float64) * 2 - 1) * r for r in ranges]


@pytest.fixture(scope="module")
def puma():
    pytest.importorskip("pinocchio")
    pytest.importorskip("roboticstoolbox")
    from kbm_torch.robots import puma560

    return puma560(4, dtype=torch.float64)


@pytest.fixture(scope="module")
def fitted(puma):
    model = LagrangianDBM(4, dtype=torch.float64)
    n = math.ceil(1.5 * model.n_parameters / 4)  # each sample gives 4 equations: 154 samples
    q, qd, qdd = draw(n, TRAIN, 0, 4)
    return model.fit(q, qd, qdd, puma.inverse_dynamics(q, qd, qdd))


def test_parameter_counts():
    assert [lagrangian_n_parameters(d) for d in range(1, 8)] == [3, 17, 84, 410, 2013, 9947, 49374]
    assert LagrangianDBM(3, friction=True).n_parameters == 84 + 6


@pytest.mark.parametrize("scale, tol", [(1, 1e-11), (2, 1e-7)])
def test_exact_from_few_samples(fitted, puma, scale, tol):
    q, qd, qdd = draw(500, [r * scale for r in TRAIN], 1, 4)
    tau = puma.inverse_dynamics(q, qd, qdd)
    assert float((fitted.predict(q, qd, qdd) - tau).abs().max()) < tol * float(tau.abs().max())


def test_components_and_symmetry(fitted, puma):
    q, qd, _ = draw(200, TRAIN, 2, 4)
    assert fitted.fit_info_.status is FitStatus.SOLVED and fitted.fit_info_.method == "lstsq"
    assert fitted.fit_info_.n_samples == 154 and fitted.fit_info_.parts[0].outputs == (0, 1, 2, 3)
    m = fitted.mass_matrix(q)
    assert torch.equal(m, m.transpose(-1, -2))
    assert torch.allclose(m, puma.mass_matrix(q), atol=1e-8)
    assert torch.allclose(fitted.gravity(q), puma.gravity(q), atol=1e-9)
    assert torch.allclose(fitted.coriolis(q, qd), puma.coriolis(q, qd), atol=1e-9)


def test_friction_columns_learn_viscous_and_coulomb_friction(puma):
    q, qd, qdd = draw(300, [math.pi / 4, 1.0, 1.0], 3, 4)
    fv = torch.tensor([0.5, 1.0, 0.2, 0.1], dtype=torch.float64)
    fc = torch.tensor([0.3, 0.2, 0.1, 0.05], dtype=torch.float64)
    tau = puma.inverse_dynamics(q, qd, qdd) + fv * qd + fc * torch.tanh(qd / 1e-2)
    model = LagrangianDBM(4, friction=True, dtype=torch.float64).fit(q, qd, qdd, tau)
    lo = model.n_parameters - 8
    assert torch.allclose(model.weights[lo : lo + 4], fv, atol=1e-8)
    assert torch.allclose(model.weights[lo + 4 :], fc, atol=1e-8)
    assert torch.allclose(model.friction_torque(qd), fv * qd + fc * torch.tanh(qd / 1e-2), atol=1e-8)
    assert torch.equal(
        LagrangianDBM(4, dtype=torch.float64).fit(q, qd, qdd, tau).friction_torque(qd), torch.zeros_like(qd)
    )
    plain = LagrangianDBM(4, dtype=torch.float64).fit(q, qd, qdd, tau)
    assert float((plain.predict(q, qd, qdd) - tau).abs().max()) > 1e-3  # negative control


def test_block_nlms_reproduces_the_sample_and_learns(puma):
    q, qd, qdd = draw(400, TRAIN, 4, 4)
    tau = puma.inverse_dynamics(q, qd, qdd)
    model = LagrangianDBM(4, dtype=torch.float64)
    model.partial_fit(q[:1], qd[:1], qdd[:1], tau[:1], lr=1.0)
    assert torch.allclose(model.predict(q[:1], qd[:1], qdd[:1]), tau[:1], atol=1e-9)
    before = float((model.predict(q, qd, qdd) - tau).abs().mean())
    model.partial_fit(q, qd, qdd, tau, lr=0.5)
    after = float((model.predict(q, qd, qdd) - tau).abs().mean())
    assert after < 0.5 * before


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_and_batches(puma, dtype):
    q, qd, qdd = draw(200, TRAIN, 5, 4)
    tau = puma.inverse_dynamics(q, qd, qdd)
    model = LagrangianDBM(4, dtype=dtype).fit(q.to(dtype), qd.to(dtype), qdd.to(dtype), tau.to(dtype))
    x = torch.zeros(2, 3, 4, dtype=dtype)
    assert model.predict(x, x, x).shape == (2, 3, 4)
    assert model.mass_matrix(x).shape == (2, 3, 4, 4)
    err = (model.predict(q.to(dtype), qd.to(dtype), qdd.to(dtype)) - tau.to(dtype)).abs().max()
    assert float(err) < (1e-8 if dtype == torch.float64 else 1e-2)


def test_forward_is_differentiable():
    model = LagrangianDBM(2, dtype=torch.float64).trainable()
    q = torch.randn(5, 2, dtype=torch.float64)
    model(q, q, q).sum().backward()
    assert model.weights.grad is not None


def test_errors():
    model = LagrangianDBM(2, dtype=torch.float64)
    q = torch.zeros(3, 2, dtype=torch.float64)
    for call in (lambda: model.predict(q, q, q), lambda: model(q, q, q), lambda: model.friction_torque(q)):
        with pytest.raises(NotFittedError, match="LagrangianDBM is not fitted yet"):
            call()
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        model.fit(torch.zeros(3, 3, dtype=torch.float64), q, q, q)
    with pytest.raises(MemoryError, match="partial_fit"):
        model.fit(q, q, q, q, max_memory=10)
    with pytest.raises(ValueError, match="torque_scale"):
        model.fit(q, q, q, q, torque_scale=[1.0, -1.0])
    with pytest.raises(ValueError, match="lr"):
        model.partial_fit(q, q, q, q, lr=0)
    with pytest.raises(ValueError, match="dof"):
        LagrangianDBM(0)
