"""Product kernels of tensor-product features, and the weights a kernel solve stands for.

A tensor-product model ``f(theta) = w^T kron_j f_j(theta_j)`` (``P = prod_j k_j`` weights) has the
Gram matrix ``K[a, b] = prod_j f_j(theta_aj)^T f_j(theta_bj)``: ``dof`` small ``(n_a, n_b)`` products,
``O(n_a n_b sum_j k_j)``, with no ``P``-wide row ever built. A kernel solve gives dual coefficients
``alpha (n, out)``; the weights they stand for, ``w = sum_i alpha_i kron_j f_j(theta_ij)``, are
accumulated here in chunks of samples (memory ``O(chunk P)``), which is all the ``P``-sized work a
function-space fit does (``O(n P out)``).

Used by the KBM's kernel route (:mod:`kbm_torch.models._kbm_kernel`) and by
:class:`~kbm_torch.models.KernelKBM`.
"""

from __future__ import annotations

import torch

from .._chunks import CHUNK_ELEMENTS, row_slices
from ..basis.tensor import tensor_product_rows


def product_gram(fa: torch.Tensor, fb: torch.Tensor | None = None) -> torch.Tensor:
    """``K[a, b] = prod_j fa[a, j] . fb[b, j]`` of per-joint features ``(n_a, dof, k)``, ``(n_b, dof, k)``.

    ``fb`` None: the symmetric Gram matrix of ``fa`` (symmetrised exactly).
    """
    sym = fb is None
    fb = fa if fb is None else fb
    if fa.ndim != 3 or fb.ndim != 3 or fa.shape[1:] != fb.shape[1:]:
        raise ValueError(
            f"per-joint features must be (n, dof, k) with the same dof and k, got {tuple(fa.shape)} and {tuple(fb.shape)}"
        )
    k = fa.new_ones(fa.shape[0], fb.shape[0])
    for j in range(fa.shape[1]):
        k = k * (fa[:, j] @ fb[:, j].T)
    return (k + k.T) / 2 if sym else k


def joint_products(fa: torch.Tensor, fb: torch.Tensor | None = None) -> torch.Tensor:
    """Per-joint inner products ``(dof, n_a, n_b)`` of features ``(n, dof, k)`` (the factors of
    :func:`product_gram` before they are multiplied, for kernels with per-joint hyperparameters)."""
    fb = fa if fb is None else fb
    return torch.einsum("ajk,bjk->jab", fa, fb)


def harmonic_parts(fa: torch.Tensor, fb: torch.Tensor | None = None) -> torch.Tensor:
    """Per-joint harmonic inner products ``(dof, h, n_a, n_b)`` of features ``(n, dof, 1 + 2 h)`` laid out
    ``(1, c_1, s_1, ..., c_h, s_h)`` (:func:`~kbm_torch.basis.harmonic.harmonic_features` for ``h = 2``,
    ``(1, cos, sin)`` or ``(1, s, s**2)`` for ``h = 1``): ``[j, k] = f_j(a)[2k+1 : 2k+3] . f_j(b)[2k+1 : 2k+3]``,
    the factors of :func:`~kbm_torch.solvers.kernel_bayes.harmonic_gram`."""
    fb = fa if fb is None else fb
    h = (fa.shape[-1] - 1) // 2
    return torch.stack(
        [joint_products(fa[..., 2 * k + 1 : 2 * k + 3], fb[..., 2 * k + 1 : 2 * k + 3]) for k in range(h)], dim=1
    )


def harmonic_diagonal(f: torch.Tensor, ratio: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``k_r(theta, theta) = prod_j (1 + sum_k r_jk |f_j[2k+1 : 2k+3]|^2)`` ``(m,)`` of features ``(m, dof, 1 + 2 h)``
    (the diagonal of :func:`harmonic_parts` weighted as :func:`~kbm_torch.solvers.kernel_bayes.harmonic_gram`)."""
    h = (f.shape[-1] - 1) // 2
    sq = torch.stack([(f[..., 2 * k + 1 : 2 * k + 3] ** 2).sum(-1) for k in range(h)], dim=-1)  # (m, dof, h)
    r = torch.where(mask, ratio.to(f), torch.zeros((), dtype=f.dtype, device=f.device))
    return (1 + (sq * r).sum(-1)).prod(-1)


def weights_from_duals(features: torch.Tensor, duals: torch.Tensor, *, elements: int = CHUNK_ELEMENTS) -> torch.Tensor:
    """``w = sum_i duals_i kron_j features[i, j]`` ``(P, out)`` (the ordering of
    :func:`~kbm_torch.basis.tensor.tensor_product_rows`), accumulated over chunks of samples.

    Args:
        features: ``(n, dof, k)`` per-joint features of the samples.
        duals: ``(n, out)`` dual coefficients.
        elements: bound on the elements of one chunk of rows.
    """
    n, dof, k = features.shape
    if duals.ndim != 2 or duals.shape[0] != n:
        raise ValueError(f"duals must be (n, out) with n = {n}, got {tuple(duals.shape)}")
    p = k**dof
    w = duals.new_zeros(p, duals.shape[1])
    for part in row_slices(n, p, elements=elements):
        w.addmm_(tensor_product_rows(features[part]).T, duals[part])
    return w
