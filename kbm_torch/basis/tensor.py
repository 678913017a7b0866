"""Tensor products over joints, contracted joint by joint.

Index convention (thesis eq. 3.17, 0-based): the basis function with digit vector
``(i_0, ..., i_{d-1})`` has index ``iota = sum_j i_j 3**j``; joint 0 is the least significant digit.
Viewed as a C-ordered ``(3,) * d`` array, axis 0 is joint ``d-1`` and axis ``d-1`` is joint 0.

Prediction never materialises the ``3**d`` basis: :func:`contract` builds the small tensor products
of the two halves of the joints (``3**(d//2)`` and ``3**(d - d//2)`` columns) and meets in the middle
with one GEMM (cost ~2 * 3**d * out flops, memory 3**(d//2) * out per sample). Fits may materialise
rows in bounded chunks with :func:`tensor_product_rows`.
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
    rows = phi[:, 0]
    for j in range(1, dof):
        # joint j is the more significant digit: put it on the slow axis, so the long axis of the
        # broadcast product stays contiguous
        rows = (phi[:, j, :, None] * rows[:, None, :]).flatten(1)  # flatten, not reshape(n, -1): n may be 0
    return rows


def tensor_product_row_derivatives(phi: torch.Tensor, dphi: torch.Tensor) -> torch.Tensor:
    """Partial derivatives of :func:`tensor_product_rows`, ``(n, dof, k) x2 -> (n, dof, k**dof)``.

    Entry ``[:, j]`` is the product with ``dphi`` at joint ``j`` and ``phi`` elsewhere.
    """
    rows = []
    for j in range(phi.shape[1]):
        swapped = torch.cat((phi[:, :j], dphi[:, j : j + 1], phi[:, j + 1 :]), dim=1)
        rows.append(tensor_product_rows(swapped))
    return torch.stack(rows, dim=1)


def split_point(dof: int) -> int:
    """Joints ``0..h-1`` form the low half, ``h..dof-1`` the high half of a contraction."""
    return dof // 2


def contract(coeffs: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Evaluate ``sum_i coeffs[i] prod_j phi[:, j, i_j]`` without building the ``k**dof`` basis.

    Meet in the middle: the index splits as ``iota = iota_high * k**h + iota_low``, so with the
    small tensor products of each half (``k**h`` and ``k**(dof-h)`` columns) the sum is one GEMM
    ``high @ coeffs.view(k**(dof-h), k**h * out)`` followed by a contraction with ``low``. Memory
    per sample is ``k**h * out``; the GEMM has a long inner dimension, unlike a joint-by-joint sweep.

    Args:
        coeffs: ``(k**dof, out)`` control points / coefficients.
        phi: ``(n, dof, k)`` per-joint values.

    Returns:
        ``(n, out)``.
    """
    n, dof, k = phi.shape
    out = coeffs.shape[-1]
    h = split_point(dof)
    high = tensor_product_rows(phi[:, h:])  # (n, k**(dof-h))
    t = high @ coeffs.reshape(k ** (dof - h), -1)  # (n, k**h * out)
    if h == 0:
        return t
    low = tensor_product_rows(phi[:, :h])  # (n, k**h)
    return torch.bmm(low.unsqueeze(1), t.reshape(n, k**h, out)).squeeze(1)


def half_index(dof: int) -> torch.Tensor:
    """Gather indices of both halves' tensor-product rows, for :func:`contract_small`.

    Returns ``(max(h, dof - h), 3**h + 3**(dof - h))`` indices into ``phi.reshape(n, 3 * dof)``
    extended by a trailing 1 (index ``3 * dof``, padding the shorter half): the product over the
    first axis of the gathered values is the low half's row (first ``3**h`` columns) and the high
    half's (the rest), joint 0 the least significant digit.
    """
    h = split_point(dof)
    factors = max(h, dof - h, 1)
    cols = []
    for joints in (list(range(h)), list(range(h, dof))):
        n = 3 ** len(joints)
        iota = torch.arange(n)
        rows = [3 * j + (iota // 3**k) % 3 for k, j in enumerate(joints)]
        rows += [torch.full((n,), 3 * dof)] * (factors - len(rows))
        cols.append(torch.stack(rows))
    return torch.cat(cols, dim=1)


def contract_small(coeffs: torch.Tensor, phi: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """:func:`contract` for a few rows: both halves from one gather and one product (fewer operations
    than the joint-by-joint products, which pays for batches of ~1-64 rows, the IK loop's regime).

    Args:
        coeffs: ``(3**dof, out)``; phi: ``(n, dof, 3)``; index: :func:`half_index` ``(dof)`` on phi's device.
    """
    n, dof, k = phi.shape
    out = coeffs.shape[-1]
    h = split_point(dof)
    n_low = k**h
    ext = torch.cat((phi.reshape(n, dof * k), phi.new_ones(n, 1)), dim=1)
    # index_select on the flat index: cheaper per call than torch's advanced indexing at these sizes
    both = ext.index_select(1, index.reshape(-1)).reshape(n, *index.shape).prod(1)  # (n, n_low + n_high)
    t = both[:, n_low:] @ coeffs.reshape(k ** (dof - h), n_low * out)
    return (t.reshape(n, n_low, out) * both[:, :n_low, None]).sum(1)


def contract_with_jacobian(
    coeffs: torch.Tensor, phi: torch.Tensor, dphi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Values and all partial derivatives, sharing the GEMM of :func:`contract`.

    Args:
        coeffs: ``(k**dof, out)``.
        phi, dphi: ``(n, dof, k)`` per-joint values and derivatives.

    Returns:
        values ``(n, out)`` and Jacobian ``(n, out, dof)``.
    """
    n, dof, k = phi.shape
    out = coeffs.shape[-1]
    h = split_point(dof)
    high = tensor_product_rows(phi[:, h:])[:, None]  # (n, 1, K)
    high_d = tensor_product_row_derivatives(phi[:, h:], dphi[:, h:])  # (n, dof-h, K)
    stack = torch.cat((high, high_d), dim=1)
    t = (stack.reshape(-1, stack.shape[-1]) @ coeffs.reshape(k ** (dof - h), -1)).reshape(n, dof - h + 1, k**h, out)
    if h == 0:
        return t[:, 0, 0], t[:, 1:, 0].transpose(1, 2)
    low = tensor_product_rows(phi[:, :h])  # (n, k**h)
    low_d = tensor_product_row_derivatives(phi[:, :h], dphi[:, :h])  # (n, h, k**h)
    value = torch.einsum("nl,nlo->no", low, t[:, 0])
    jac_low = torch.einsum("nml,nlo->nom", low_d, t[:, 0])
    jac_high = torch.einsum("nl,nmlo->nom", low, t[:, 1:])
    return value, torch.cat((jac_low, jac_high), dim=2)


DENSE_KRON_MAX = 243  # kron_apply forms the Kronecker matrix up to this size (3**5)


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
    if k**dof <= DENSE_KRON_MAX:  # small: form the Kronecker product (fewer, larger operations)
        dense = matrices[dof - 1]
        for j in range(dof - 2, -1, -1):
            dense = torch.kron(dense, matrices[j])
        return (dense @ x.reshape(k**dof, -1)).reshape((k**dof,) + rest)
    t = x.reshape((k,) * dof + (-1,))
    for j in range(dof):
        axis = dof - 1 - j
        t = torch.tensordot(matrices[j], t, dims=([1], [axis])).movedim(0, axis)
    return t.reshape((k**dof,) + rest)
