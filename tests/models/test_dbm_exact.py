"""A DBM learns rigid-body inverse dynamics exactly (issue 4, deliverable 3): PUMA-560, 4 dof."""

import math

import pytest
import torch

from kbm_torch import DBM

pytest.importorskip("pinocchio")
pytest.importorskip("roboticstoolbox")

# thesis ch. 6.2 ranges: |q| <= 45 deg, |qd| <= 0.25 rad/s, |qdd| <= 1 rad/s^2
TRAIN = (math.pi / 4, 0.25, 1.0)


@pytest.fixture(scope="module")
def puma():
    from kbm_torch.robots import puma560

    return puma560(4, dtype=torch.float64)


def draw(n, ranges, seed, dof=4):
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(n, dof, generator=g, dtype=torch.float64) * 2 - 1) * r for r in ranges]


@pytest.fixture(scope="module", params=["full", "serial"])
def fitted(request, puma):
    model = DBM(4, structure=request.param, dtype=torch.float64)
    q, qd, qdd = draw(3 * model.n_parameters, TRAIN, 0)
    model.fit(q, qd, qdd, puma.inverse_dynamics(q, qd, qdd), method="lstsq")
    return model


@pytest.mark.parametrize("scale, tol", [(1, 1e-10), (2, 1e-6)])
def test_predicts_torques_inside_and_outside_the_training_ranges(fitted, puma, scale, tol):
    ranges = [r * scale for r in TRAIN]
    q, qd, qdd = draw(500, ranges, 1)
    tau = puma.inverse_dynamics(q, qd, qdd)
    err = (fitted.predict(q, qd, qdd) - tau).abs().max()
    assert float(err) < tol * float(tau.abs().max())


def test_learned_components_equal_the_rigid_body_terms(fitted, puma):
    q, qd, _ = draw(200, [math.pi / 2, 0.5, 1.0], 2)
    assert torch.allclose(fitted.gravity(q), puma.gravity(q), atol=1e-8)
    assert torch.allclose(fitted.mass_matrix(q), puma.mass_matrix(q), atol=1e-7)
    assert torch.allclose(fitted.coriolis(q, qd), puma.coriolis(q, qd), atol=1e-7)


def test_kernel_route_gives_the_same_model(puma):
    q, qd, qdd = draw(600, TRAIN, 3)
    tau = puma.inverse_dynamics(q, qd, qdd)
    dense = DBM(4, structure="serial", dtype=torch.float64).fit(q, qd, qdd, tau, method="lstsq", ridge=1e-6)
    kernel = DBM(4, structure="serial", dtype=torch.float64).fit(q, qd, qdd, tau, method="kernel", ridge=1e-6)
    qt, qdt, qddt = draw(300, [2 * r for r in TRAIN], 4)
    a, b = dense.predict(qt, qdt, qddt), kernel.predict(qt, qdt, qddt)
    assert float((a - b).abs().max()) < 1e-6 * float(a.abs().max())


def test_staged_fit_recovers_each_term(puma):
    model = DBM(4, structure="serial", dtype=torch.float64)
    n = 3 * model.n_parameters
    q, qd, qdd = draw(n, TRAIN, 5)
    zero = torch.zeros_like(q)
    model.fit_staged(
        static=(q, puma.inverse_dynamics(q, zero, zero)),
        no_acceleration=(q, qd, puma.inverse_dynamics(q, qd, zero)),
        dynamic=(q, qd, qdd, puma.inverse_dynamics(q, qd, qdd)),
    )
    qt, qdt, qddt = draw(200, TRAIN, 6)
    tau = puma.inverse_dynamics(qt, qdt, qddt)
    assert float((model.predict(qt, qdt, qddt) - tau).abs().max()) < 1e-8
    assert torch.allclose(model.gravity(qt), puma.gravity(qt), atol=1e-9)


def test_full_fit_without_velocities_cannot_separate_coriolis(puma):
    # Negative control: static data alone leaves the inertia and Coriolis terms undetermined.
    model = DBM(4, dtype=torch.float64)
    q, _, _ = draw(400, TRAIN, 7)
    zero = torch.zeros_like(q)
    model.fit_staged(static=(q, puma.inverse_dynamics(q, zero, zero)))
    qt, qdt, qddt = draw(100, TRAIN, 8)
    err = (model.predict(qt, qdt, qddt) - puma.inverse_dynamics(qt, qdt, qddt)).abs().max()
    assert float(err) > 1e-3
