"""PSOM+: Lagrange lattice maths, exactness on tensor-product quadratics, the curvature penalty, lambda."""

import itertools
import math

import pytest
import torch

from conftest import DTYPES
from kbm_torch import KBM
from kbm_torch.baselines import PSOMPlusRegressor
from kbm_torch.baselines.base import validation_split
from kbm_torch.baselines.psom import curvature_penalty, lagrange_basis, lagrange_second_derivatives
from kbm_torch.data import joint_noise, sample_intra
from kbm_torch.robots import thesis_arm


def quadratic_tensor_polynomial(dof, out, gen):
    """A random polynomial of degree <= 2 in each variable: sum_e c_e prod_j theta_j^e_j."""
    exponents = list(itertools.product(range(3), repeat=dof))
    coeffs = torch.randn(len(exponents), out, generator=gen, dtype=torch.float64)

    def f(theta):
        mono = torch.stack([torch.prod(theta ** torch.tensor(e, dtype=theta.dtype), dim=-1) for e in exponents], -1)
        return mono @ coeffs

    return f


@pytest.mark.parametrize("k", [2, 3, 4, 5])
def test_lagrange_basis_is_cardinal_and_a_partition_of_unity(k):
    knots = torch.arange(k, dtype=torch.float64)[:, None].expand(k, 2)
    torch.testing.assert_close(lagrange_basis(knots, k)[:, 0], torch.eye(k, dtype=torch.float64), rtol=0, atol=1e-12)
    s = torch.linspace(-2, k + 1, 17, dtype=torch.float64)[:, None]
    torch.testing.assert_close(lagrange_basis(s, k).sum(-1), torch.ones(17, 1, dtype=torch.float64))


@pytest.mark.parametrize("k", [2, 3, 4])
def test_second_derivatives_match_autograd(k):
    d = lagrange_second_derivatives(k)
    for i in range(k):
        hess = torch.func.jacfwd(torch.func.jacfwd(lambda s: lagrange_basis(s.reshape(1, 1), k).reshape(k)))(
            torch.tensor(float(i), dtype=torch.float64)
        )
        torch.testing.assert_close(hess, d[i], rtol=0, atol=1e-10)
    if k == 3:
        torch.testing.assert_close(d, torch.tensor([[1.0, -2.0, 1.0]] * 3, dtype=torch.float64))


@pytest.mark.parametrize("dof, k", [(1, 3), (2, 3), (3, 3), (2, 4)])
def test_penalty_is_psd_and_equals_the_sum_of_squared_second_derivatives(dof, k):
    s = curvature_penalty(dof, k)
    torch.testing.assert_close(s, s.T)
    assert float(torch.linalg.eigvalsh(s).min()) > -1e-10
    # naive reference: Hessian diagonal of the lattice manifold at every knot, by autograd
    g = torch.Generator().manual_seed(dof * 10 + k)
    points = torch.randn(k**dof, 2, generator=g, dtype=torch.float64)
    from kbm_torch.basis import contract

    manifold = lambda s_: contract(points, lagrange_basis(s_.reshape(1, dof), k)).reshape(2)  # noqa: E731
    total = 0.0
    for knot in itertools.product(range(k), repeat=dof):
        h = torch.func.jacfwd(torch.func.jacfwd(manifold))(torch.tensor(knot, dtype=torch.float64))  # (2, dof, dof)
        total += float((h.diagonal(dim1=1, dim2=2) ** 2).sum())
    assert math.isclose(float((points * (s @ points)).sum()), total, rel_tol=1e-10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_lambda_zero_is_exact_for_tensor_product_quadratics(dtype):
    g = torch.Generator().manual_seed(0)
    f = quadratic_tensor_polynomial(3, 2, g)
    theta = sample_intra(80, 3, 1.0, generator=g, dtype=torch.float64)
    model = PSOMPlusRegressor(lam=0.0).fit(theta.to(dtype), f(theta).to(dtype))
    test = sample_intra(200, 3, 2.0, generator=g, dtype=torch.float64)  # inside and outside the lattice
    err = (model.predict(test.to(dtype)).double() - f(test)).abs().max()
    assert float(err) < (1e-9 if dtype == torch.float64 else 0.05)


def test_reproduces_samples_on_the_lattice():
    g = torch.Generator().manual_seed(1)
    knots = torch.tensor([[-0.5, 0.1, 0.7], [0.0, 0.4, 0.8]], dtype=torch.float64)  # (dof, 3), evenly spaced
    grid = torch.cartesian_prod(knots[1], knots[0]).flip(-1)  # joint 0 fastest, as the lattice index
    x = torch.randn(9, 3, generator=g, dtype=torch.float64)
    model = PSOMPlusRegressor(lam=0.0).fit(grid, x)
    torch.testing.assert_close(model.knots_, knots)
    torch.testing.assert_close(model.points_, x, rtol=0, atol=1e-12)  # the points are the lattice's outputs
    torch.testing.assert_close(model.predict(grid), x, rtol=0, atol=1e-12)


def test_larger_lambda_reduces_curvature():
    g = torch.Generator().manual_seed(2)
    arm = thesis_arm(2, dtype=torch.float64)
    theta = sample_intra(200, 2, math.radians(60), generator=g, dtype=torch.float64)
    x = arm.position(joint_noise(theta, math.radians(2), generator=g))
    curvatures = [PSOMPlusRegressor(lam=lam).fit(theta, x).curvature() for lam in (0.0, 1e-3, 1e-2, 1e-1, 1.0)]
    assert all(a > b for a, b in zip(curvatures, curvatures[1:])), curvatures
    assert curvatures[-1] < 0.1 * curvatures[0]


def test_not_exact_for_a_revolute_arm_unlike_the_kbm():
    # the thesis's point (ch. 6.3.2): same lattice size and degree, but polynomials, not {1, cos, sin}
    g = torch.Generator().manual_seed(3)
    arm = thesis_arm(2, dtype=torch.float64)
    theta = sample_intra(200, 2, math.radians(45), generator=g, dtype=torch.float64)
    x = arm.position(theta)
    test = sample_intra(500, 2, math.radians(45), generator=g, dtype=torch.float64)
    psom_err = float((PSOMPlusRegressor(lam=0.0).fit(theta, x).predict(test) - arm.position(test)).norm(dim=-1).max())
    kbm_err = float(
        (KBM(2, 3, dtype=torch.float64).fit(theta, x).predict(test) - arm.position(test)).norm(dim=-1).max()
    )
    assert psom_err > 1e-4  # > 0.1 mm
    assert kbm_err < 1e-10


def test_validation_scores_from_statistics_match_direct_evaluation():
    g = torch.Generator().manual_seed(4)
    arm = thesis_arm(2, dtype=torch.float64)
    theta = sample_intra(150, 2, math.radians(60), generator=g, dtype=torch.float64)
    x = arm.position(joint_noise(theta, math.radians(3), generator=g))
    lams = (0.0, 1e-3, 1e-1)
    model = PSOMPlusRegressor(lambdas=lams, seed=5).fit(theta, x)
    train, val = validation_split(150, 0.2, 5)
    lo, hi = theta.min(0).values, theta.max(0).values  # the lattice spans the full training range
    for lam in lams:
        part = PSOMPlusRegressor(lam=lam, knots_low=lo, knots_high=hi).fit(theta[train], x[train])
        direct = float(((part.predict(theta[val]) - x[val]) ** 2).mean())
        assert math.isclose(model.validation_mse_[lam], direct, rel_tol=1e-6)
    assert model.params_["lam"] == min(model.validation_mse_, key=model.validation_mse_.get)


def test_noisy_data_on_a_large_lattice_chooses_smoothing():
    g = torch.Generator().manual_seed(6)
    arm = thesis_arm(4, dtype=torch.float64)
    theta = sample_intra(150, 4, math.radians(45), generator=g, dtype=torch.float64)  # 81 points
    x = arm.position(joint_noise(theta, math.radians(2), generator=g))
    model = PSOMPlusRegressor().fit(theta, x)
    assert model.params_["lam"] > 0
    assert model.validation_mse_[model.params_["lam"]] < 0.5 * model.validation_mse_[0.0]


def test_constant_joint_is_rejected():
    theta = torch.zeros(20, 2, dtype=torch.float64)
    theta[:, 0] = torch.linspace(-1, 1, 20, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"joint\(s\) \[1\].*knots_low"):
        PSOMPlusRegressor(lam=0.0).fit(theta, torch.ones(20, 1, dtype=torch.float64))
