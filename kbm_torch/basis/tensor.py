"""Tensor products over joints, contracted joint by joint.

Index convention (thesis eq. 3.17, 0-based): the basis function with digit vector
``(i_0, ..., i_{d-1})`` has index ``iota = sum_j i_j 3**j``; joint 0 is the least significant digit.
Viewed as a C-ordered ``(3,) * d`` array, axis 0 is joint ``d-1`` and axis ``d-1`` is joint 0.

Prediction never materialises the ``3**d`` basis: :func:`contract` folds the control net with one
joint's 3-vector at a time (cost ~1.5 * 3**d * out per sample, memory 3**(d-1) * out per sample).
Fits may materialise rows in bounded chunks with :func:`tensor_product_rows`.
"""
from __future__ import annotations

import torch


def tensor_product_rows(phi: torch.Tensor) -> torch.Tensor:
    """Materialise the tensor-product basis rows.

    Args:
        phi: ``(n, dof, k)`` per-joint values.

    Returns:
        ``(n, k**dof)`` with column ``iota(i)`` equal to ``prod_j phi[:, j, i_j]``.
    """
    n, dof, k = phi.shape
    rows = phi[:, dof - 1]
    for j in range(dof - 2, -1, -1):
        rows = (rows[:, :, None] * phi[:, j, None, :]).reshape(n, -1)
    return rows


def contract(coeffs: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Evaluate ``sum_i coeffs[i] prod_j phi[:, j, i_j]`` without building the basis.

    Args:
        coeffs: ``(k**dof, out)`` control points / coefficients.
        phi: ``(n, dof, k)`` per-joint values.

    Returns:
        ``(n, out)``.
    """
    n, dof, k = phi.shape
    out = coeffs.shape[-1]
    t = phi[:, dof - 1] @ coeffs.reshape(k, -1)  # (n, k**(dof-1) * out)
    for j in range(dof - 2, -1, -1):
        t = torch.einsum("nk,nkr->nr", phi[:, j], t.reshape(n, k, -1))
    return t.reshape(n, out)


def contract_with_jacobian(
    coeffs: torch.Tensor, phi: torch.Tensor, dphi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Values and all partial derivatives in one sweep (shared partial contractions).

    The derivative with respect to joint ``j`` is the contraction with ``dphi`` at joint ``j`` and
    ``phi`` elsewhere. Contracting from joint ``d-1`` down, the derivatives of the joints already
    folded share every later step, so the total cost is ~2.25x one :func:`contract`, not ``d`` x.

    Args:
        coeffs: ``(k**dof, out)``.
        phi, dphi: ``(n, dof, k)`` per-joint values and derivatives.

    Returns:
        values ``(n, out)`` and Jacobian ``(n, out, dof)``.
    """
    n, dof, k = phi.shape
    out = coeffs.shape[-1]
    flat = coeffs.reshape(k, -1)
    value = phi[:, dof - 1] @ flat  # (n, R)
    deriv = (dphi[:, dof - 1] @ flat)[:, None]  # (n, 1, R): derivatives of joints d-1, d-2, ...
    for j in range(dof - 2, -1, -1):
        v = value.reshape(n, k, -1)
        d = deriv.reshape(n, deriv.shape[1], k, -1)
        new_d = torch.einsum("nk,nmkr->nmr", phi[:, j], d)
        value = torch.einsum("nk,nkr->nr", phi[:, j], v)
        deriv = torch.cat((new_d, torch.einsum("nk,nkr->nr", dphi[:, j], v)[:, None]), dim=1)
    jac = deriv.reshape(n, dof, out).flip(1).transpose(1, 2)  # joints back to 0..d-1
    return value.reshape(n, out), jac


def kron_apply(matrices: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Multiply by the Kronecker product ``M_{d-1} (x) ... (x) M_0`` without forming it.

    Args:
        matrices: ``(dof, k, k)`` one matrix per joint.
        x: ``(k**dof, ...)``.

    Returns:
        ``(k**dof, ...)``: row ``iota(i)`` is ``sum_l prod_j M_j[i_j, l_j] x[iota(l)]``.
    """
    dof, k, _ = matrices.shape
    rest = x.shape[1:]
    t = x.reshape((k,) * dof + (-1,))
    for j in range(dof):
        axis = dof - 1 - j
        t = torch.tensordot(matrices[j], t, dims=([1], [axis])).movedim(0, axis)
    return t.reshape((k**dof,) + rest)
