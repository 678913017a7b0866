import itertools
import math

import pytest
import torch

from conftest import DTYPES, tol
from kbm_torch import basis


def naive_rows(phi):
    n, dof, k = phi.shape
    rows = torch.zeros(n, k**dof, dtype=phi.dtype)
    for digits in itertools.product(range(k), repeat=dof):
        iota = sum(d * k**j for j, d in enumerate(digits))  # eq. 3.17, joint 0 least significant
        val = torch.ones(n, dtype=phi.dtype)
        for j, d in enumerate(digits):
            val = val * phi[:, j, d]
        rows[:, iota] = val
    return rows


@pytest.mark.parametrize("dof", [1, 2, 4])
def test_rows_equal_naive(dof, gen):
    phi = torch.rand(6, dof, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(basis.tensor_product_rows(phi), naive_rows(phi))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dof", [1, 2, 3, 5, 6])
def test_contract_equals_materialised(dtype, dof, gen):
    phi = torch.rand(9, dof, 3, generator=gen, dtype=torch.float64).to(dtype)
    c = torch.randn(3**dof, 4, generator=gen, dtype=torch.float64).to(dtype)
    torch.testing.assert_close(
        basis.contract(c, phi), basis.tensor_product_rows(phi) @ c, atol=tol(dtype, 1e-12, 1e-4), rtol=0
    )


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 7])
def test_contract_with_jacobian(dof, gen):
    mats = basis.bezier_matrix(torch.full((dof,), math.pi / 4, dtype=torch.float64))
    c = torch.randn(3**dof, 2, generator=gen, dtype=torch.float64)
    theta = torch.randn(5, dof, generator=gen, dtype=torch.float64)
    val, jac = basis.contract_with_jacobian(
        c, basis.joint_basis(theta, mats), basis.joint_basis_derivative(theta, mats)
    )
    f = lambda t: basis.contract(c, basis.joint_basis(t[None], mats))[0]
    ref = torch.stack([torch.func.jacrev(f)(t) for t in theta])
    torch.testing.assert_close(val, basis.contract(c, basis.joint_basis(theta, mats)))
    torch.testing.assert_close(jac, ref)


def test_kron_apply_equals_kron(gen):
    mats = torch.randn(3, 3, 3, generator=gen, dtype=torch.float64)
    x = torch.randn(27, 5, generator=gen, dtype=torch.float64)
    k = torch.kron(torch.kron(mats[2], mats[1]), mats[0])
    torch.testing.assert_close(basis.kron_apply(mats, x), k @ x)
    torch.testing.assert_close(basis.kron_apply(mats, x[:, 0]), k @ x[:, 0])


def test_function_space_is_trig_tensor_product(gen):
    """KBM_NOTES §1: the normalised basis is a Kronecker change of basis of {1, cos, sin}^(x d)."""
    mats = basis.bezier_matrix(torch.tensor([0.5, 1.0, 1.4], dtype=torch.float64))
    theta = torch.randn(11, 3, generator=gen, dtype=torch.float64) * 2
    bez = basis.tensor_product_rows(basis.joint_basis(theta, mats))
    trig = basis.tensor_product_rows(basis.trig_features(theta))
    k = torch.kron(torch.kron(mats[2], mats[1]), mats[0])
    torch.testing.assert_close(bez, trig @ k.T)


def test_row_derivatives(gen):
    phi = torch.rand(4, 3, 3, generator=gen, dtype=torch.float64)
    dphi = torch.rand(4, 3, 3, generator=gen, dtype=torch.float64)
    d = basis.tensor_product_row_derivatives(phi, dphi)
    for j in range(3):
        swapped = phi.clone()
        swapped[:, j] = dphi[:, j]
        torch.testing.assert_close(d[:, j], naive_rows(swapped))
