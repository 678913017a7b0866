"""Per-joint functions of trigonometric order 0, 1 and 2 (the Dynamic Bézier Map's building blocks).

Order 2 is ``(1, cos q, sin q, cos 2q, sin 2q)``: the span of the products of two order-1 functions,
and of the five normalised rational Bézier functions of degree 4 with weights
``(1, g, (1 + 2 g^2) / 3, g, 1)``, ``g = cos(alpha)`` (thesis ch. 3.2.2, KBM_NOTES §3). Those are
the pairwise products of the degree-2 functions: ``beta4_k = sum_{a + b = k} beta_a beta_b`` (the
weighted degree-2 Bernstein polynomials multiply into the weighted degree-4 ones), so they too are
a fixed linear map of the trigonometric features, :func:`bezier4_matrix`.
"""

from __future__ import annotations

from typing import cast

import torch

from .joint import bezier_matrix

# Functions per joint for order 0, 1, 2.
ORDER_WIDTH = (1, 3, 5)


def harmonic_features(theta: torch.Tensor) -> torch.Tensor:
    """``(1, cos q, sin q, cos 2q, sin 2q)`` per joint; the order-1 features are the first three.

    Args:
        theta: ``(..., dof)`` radians.

    Returns:
        ``(..., dof, 5)``.
    """
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.ones_like(theta), c, s, c * c - s * s, 2 * s * c), dim=-1)


def harmonic_features_derivative(theta: torch.Tensor) -> torch.Tensor:
    """``d/dq`` of :func:`harmonic_features`, ``(..., dof, 5)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.zeros_like(theta), -s, c, -4 * s * c, 2 * (c * c - s * s)), dim=-1)


def _product_table(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``T[m, n]``: the order-2 coordinates of ``f_m f_n`` for ``f = (1, cos, sin)``, ``(3, 3, 5)``."""
    t = torch.zeros(3, 3, 5, dtype=dtype, device=device)
    t[0, 0, 0] = 1
    for m in (1, 2):
        t[0, m, m] = t[m, 0, m] = 1
    t[1, 1, 0], t[1, 1, 3] = 0.5, 0.5  # cos^2 = (1 + cos 2q) / 2
    t[2, 2, 0], t[2, 2, 3] = 0.5, -0.5  # sin^2 = (1 - cos 2q) / 2
    t[1, 2, 4] = t[2, 1, 4] = 0.5  # cos sin = sin 2q / 2
    return t


def bezier4_matrix(alpha: torch.Tensor) -> torch.Tensor:
    """Matrix ``A4`` with ``beta4_hat = A4 @ (1, cos, sin, cos 2q, sin 2q)`` (normalised, degree 4).

    Args:
        alpha: ``(...)`` opening angle(s) in radians (valid as for the degree-2 basis).

    Returns:
        ``(..., 5, 5)``; row k is the k-th degree-4 function; the rows sum to ``e_0`` (partition of unity).
    """
    a2 = bezier_matrix(alpha)  # (..., 3, 3)
    t = _product_table(a2.dtype, a2.device)
    pair = torch.einsum("...am,...bn,mnk->...abk", a2, a2, t)  # (..., 3, 3, 5): beta_a beta_b
    # sum() of at least one tensor is a tensor (mypy sees the int start 0 too)
    rows = [cast(torch.Tensor, sum(pair[..., a, k - a, :] for a in range(3) if 0 <= k - a <= 2)) for k in range(5)]
    return torch.stack(rows, dim=-2)


def order_matrices(alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-joint Bézier maps for orders 0, 1, 2: ``(dof, 1, 1)``, ``(dof, 3, 3)``, ``(dof, 5, 5)``.

    Args:
        alpha: ``(dof,)`` opening angles.
    """
    ones = torch.ones(alpha.shape[0], 1, 1, dtype=alpha.dtype, device=alpha.device)
    return ones, bezier_matrix(alpha), bezier4_matrix(alpha)


def kron_rows(factors: list[torch.Tensor]) -> torch.Tensor:
    """Row-wise Kronecker product, the first factor the least significant index.

    Args:
        factors: ``[(n, w_0), (n, w_1), ...]``.

    Returns:
        ``(n, w_0 * w_1 * ...)`` with column ``i_0 + w_0 (i_1 + w_1 (i_2 + ...))``.
    """
    out = factors[0]
    for f in factors[1:]:
        out = (f[:, :, None] * out[:, None, :]).flatten(1)  # not reshape(n, -1): n may be 0
    return out
