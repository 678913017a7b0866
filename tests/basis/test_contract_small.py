"""The few-row contraction and the dense Kronecker route equal the general ones (values and gradients)."""

import pytest
import torch

from kbm_torch import KBM, basis
from kbm_torch.basis import tensor as tensor_module
from kbm_torch.models import kbm as kbm_module
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 7])
def test_contract_small_equals_contract(dof):
    gen = torch.Generator().manual_seed(dof)
    phi = torch.randn(9, dof, 3, generator=gen, dtype=F64)
    coeffs = torch.randn(3**dof, 5, generator=gen, dtype=F64)
    index = basis.half_index(dof)
    torch.testing.assert_close(
        basis.contract_small(coeffs, phi, index), basis.contract(coeffs, phi), atol=1e-12, rtol=0
    )
    rows = basis.tensor_product_rows(phi)
    torch.testing.assert_close(basis.contract_small(coeffs, phi, index), rows @ coeffs, atol=1e-12, rtol=0)


def test_small_batches_predict_and_differentiate_like_large_ones(monkeypatch):
    arm = thesis_arm(5, dtype=F64)
    model = KBM(5, 3, dtype=F64).init_from(arm.position)
    theta = (torch.rand(6, 5, dtype=F64, generator=torch.Generator().manual_seed(0)) - 0.5) * 4
    t1 = theta.clone().requires_grad_(True)
    small = model(t1)  # 6 rows: basis.contract_small
    (g_small,) = torch.autograd.grad(small.sum(), t1)
    monkeypatch.setattr(kbm_module, "SMALL_BATCH_ROWS", 0)
    t2 = theta.clone().requires_grad_(True)
    large = model(t2)
    (g_large,) = torch.autograd.grad(large.sum(), t2)
    torch.testing.assert_close(small, large, atol=1e-13, rtol=0)
    torch.testing.assert_close(g_small, g_large, atol=1e-12, rtol=0)
    torch.testing.assert_close(small, arm.position(theta), atol=1e-12, rtol=0)
    assert model.predict(theta[0]).shape == (3,) and model.predict(theta[:0]).shape == (0, 3)


@pytest.mark.parametrize("dof", [1, 3, 5, 6])
def test_dense_kron_route_equals_the_axis_sweep(dof, monkeypatch):
    gen = torch.Generator().manual_seed(10 + dof)
    mats = torch.randn(dof, 3, 3, generator=gen, dtype=F64)
    x = torch.randn(3**dof, 2, generator=gen, dtype=F64)
    dense = basis.kron_apply(mats, x)
    monkeypatch.setattr(tensor_module, "DENSE_KRON_MAX", 0)
    sweep = basis.kron_apply(mats, x)
    torch.testing.assert_close(dense, sweep, atol=1e-12, rtol=1e-12)
    full = mats[dof - 1]
    for j in range(dof - 2, -1, -1):
        full = torch.kron(full, mats[j])
    torch.testing.assert_close(sweep, full @ x, atol=1e-12, rtol=1e-12)
