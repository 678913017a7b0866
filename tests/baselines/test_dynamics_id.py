"""Rigid-body parameter identification (Pinocchio regressor) and the GPyTorch GP baseline."""

import math

import pytest
import torch

pytest.importorskip("pinocchio")

from kbm_torch.baselines.dynamics_id import RigidBodyIdentification, friction_columns  # noqa: E402
from kbm_torch.robots import example_robot_data_path, from_urdf  # noqa: E402


@pytest.fixture(scope="module")
def ur10():
    return from_urdf(
        example_robot_data_path("ur_description/urdf/ur10_robot.urdf"), "wrist_3_link", "base_link", dtype=torch.float64
    )


def _samples(n, dof, seed):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, dof, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    return (
        q,
        torch.randn(n, dof, generator=g, dtype=torch.float64),
        torch.randn(n, dof, generator=g, dtype=torch.float64),
    )


def test_nominal_parameters_reproduce_rnea(ur10):
    q, qd, qdd = _samples(50, 6, 0)
    m = RigidBodyIdentification(ur10, friction=())
    tau = ur10.inverse_dynamics(q, qd, qdd)
    assert torch.allclose(m.regressor(q, qd, qdd) @ m.nominal_parameters(), tau, atol=1e-10)


@pytest.mark.parametrize("prior", ["zero", "nominal"])
def test_identification_is_exact_on_noiseless_torques(ur10, prior):
    """Other inertias + friction, noiseless torques: the identifiable part is recovered to machine precision."""
    g = torch.Generator().manual_seed(1)
    q, qd, qdd = _samples(400, 6, 2)
    m = RigidBodyIdentification(ur10, friction=("viscous", "coulomb", "offset"), prior=prior)
    theta = m.nominal_parameters() * (1 + 0.5 * torch.rand(60, generator=g, dtype=torch.float64))
    phi = torch.randn(18, generator=g, dtype=torch.float64)
    truth = torch.cat([theta, phi])
    tau = m.regressor(q, qd, qdd) @ truth
    m.fit(q, qd, qdd, tau)
    # predictions on fresh samples equal the true model's (the regressor is RNEA for the true parameters)
    q2, qd2, qdd2 = _samples(300, 6, 3)
    tau2 = m.regressor(q2, qd2, qdd2) @ truth
    assert float((m.predict(q2, qd2, qdd2) - tau2).abs().max()) < 1e-8 * float(tau2.abs().max())
    # friction is fully identifiable, so it comes back exactly
    assert torch.allclose(m.phi_, phi, atol=1e-8)
    # the error of the inertial parameters lies in the regressor's null space (unidentifiable only)
    a = m.regressor(q, qd, qdd).reshape(-1, m.n_parameters)
    err = torch.cat([m.theta_, m.phi_]) - truth
    assert float((a @ err).abs().max()) < 1e-8 * float(tau.abs().max())
    assert 0 < m.rank_ < m.n_parameters  # a serial chain has fewer base parameters than 10 per body
    if prior == "nominal":  # minimum change from the prior: the unidentifiable part stays at the URDF's values
        _, s, vh = torch.linalg.svd(a, full_matrices=False)
        null = vh[s < 1e-8 * s.max()]
        prior_vec = torch.cat([m.nominal_parameters(), torch.zeros(18, dtype=torch.float64)])
        assert torch.allclose(null @ torch.cat([m.theta_, m.phi_]), null @ prior_vec, atol=1e-6)


def test_identification_with_noise_beats_nominal(ur10):
    g = torch.Generator().manual_seed(4)
    q, qd, qdd = _samples(600, 6, 5)
    m = RigidBodyIdentification(ur10, friction=("viscous",))
    truth = torch.cat([m.nominal_parameters() * 1.3, torch.full((6,), 2.0, dtype=torch.float64)])
    clean = m.regressor(q, qd, qdd) @ truth
    noisy = clean + 0.05 * clean.std(0) * torch.randn(clean.shape, generator=g, dtype=torch.float64)
    m.fit(q, qd, qdd, noisy)
    nominal = ur10.inverse_dynamics(q, qd, qdd)
    assert float(((m.predict(q, qd, qdd) - clean) ** 2).mean()) < 0.01 * float(((nominal - clean) ** 2).mean())


def test_friction_columns_layout():
    qd = torch.tensor([[0.5, -2.0]], dtype=torch.float64)
    f = friction_columns(qd, ("viscous", "coulomb", "offset"))
    expected = torch.tensor([[[0.5, 1.0, 1.0, 0, 0, 0], [0, 0, 0, -2.0, -1.0, 1.0]]], dtype=torch.float64)
    assert torch.equal(f, expected)


def test_errors(ur10):
    with pytest.raises(ValueError, match="friction"):
        RigidBodyIdentification(ur10, friction=("stiction",))
    with pytest.raises(ValueError, match="prior"):
        RigidBodyIdentification(ur10, prior="urdf")
    m = RigidBodyIdentification(ur10)
    q, qd, qdd = _samples(5, 6, 0)
    with pytest.raises(Exception, match="not fitted"):
        m.predict(q, qd, qdd)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        m.fit(q[:, :5], qd[:, :5], qdd[:, :5], qd[:, :5])
    bad = q.clone()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        m.fit(bad, qd, qdd, qd)


# ---------------------------------------------------------------- GPyTorch GP
def test_torch_gp_learns_a_smooth_map_and_subsets():
    pytest.importorskip("gpytorch")
    from kbm_torch.baselines.gp_torch import TorchGPRegressor

    g = torch.Generator().manual_seed(0)
    x = torch.rand(500, 3, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.stack([torch.sin(3 * x[:, 0]) + x[:, 1] ** 2, torch.cos(2 * x[:, 2])], 1)
    y = y + 0.01 * torch.randn(500, 2, generator=g, dtype=torch.float64)
    gp = TorchGPRegressor(max_train=300, n_hyper=150, n_iter=60).fit(x[:400], y[:400])
    assert gp.n_train_ == 300 and gp.params_["n_hyper"] == 150
    pred = gp.predict(x[400:])
    assert pred.shape == (100, 2) and pred.dtype == torch.float64
    nmse = ((pred - y[400:]) ** 2).mean(0) / y[400:].var(0)
    assert float(nmse.max()) < 0.02
    assert gp.predict(x[400:].float()).dtype == torch.float32
    with pytest.raises(ValueError, match="max_train"):
        TorchGPRegressor(max_train=1)


def test_float32_inputs(ur10):
    q, qd, qdd = _samples(200, 6, 7)
    tau = ur10.inverse_dynamics(q, qd, qdd)
    m = RigidBodyIdentification(ur10, friction=("viscous",)).fit(q.float(), qd.float(), qdd.float(), tau.float())
    pred = m.predict(q.float(), qd.float(), qdd.float())
    assert pred.dtype == torch.float32 and m.theta_.dtype == torch.float64
    assert float((pred.double() - tau).abs().max()) < 1e-3 * float(tau.abs().max())
