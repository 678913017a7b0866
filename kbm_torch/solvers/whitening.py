"""Per-joint preconditioners of tensor-product fits: whitening of the joint features, circle maps.

Normal equations square the condition number, and in the plain ``(1, cos, sin)`` coordinates small
training regions are badly conditioned (|theta| <= 45 deg: the 6-joint Gram matrix has condition
~1e15). Accumulated for ``W_j (1, cos theta_j, sin theta_j)`` with ``W_j`` whitening the empirical
per-joint second moments, the same statistics are well conditioned; in exact arithmetic nothing
changes. The circle maps ``diag(1, sqrt2, sqrt2)`` make the features orthonormal for angles
uniform on the circle and bounded by ``sqrt2`` everywhere (the coordinates of exact LLMS).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from .._chunks import CHUNK_ELEMENTS, row_slices
from .._typing import ArrayLike, Device

# Relative jitter on the second moments: a joint that does not move still gets a finite map.
WHITENING_JITTER = 1e-10


def whitening_maps(
    joint_features: Callable[[torch.Tensor], torch.Tensor], theta: torch.Tensor, *, elements: int = CHUNK_ELEMENTS
) -> torch.Tensor:
    """``W_j = L_j^-1`` with ``L_j L_j^T`` the (jittered) second moments of each joint's features.

    Args:
        joint_features: ``(m, dof) -> (m, dof, k)`` per-joint feature values (e.g. ``KBM._joint_features``).
        theta: ``(n, dof)`` representative joint values, ``n >= 1``.
        elements: bound on the elements of one chunk.

    Returns:
        ``(dof, k, k)`` float64 lower-triangular maps.
    """
    n, dof = theta.shape
    if n == 0:
        raise ValueError("set_feature_map needs at least one sample")
    second = None
    for part in row_slices(n, 3 * dof, elements=elements):
        t = joint_features(theta[part].double())  # (m, dof, k)
        moments = torch.einsum("njk,njl->jkl", t, t)
        second = moments if second is None else second + moments
    assert second is not None  # n >= 1: at least one chunk
    second = second / n
    jitter = WHITENING_JITTER * second.diagonal(dim1=-2, dim2=-1).sum(-1)
    eye = torch.eye(second.shape[-1], dtype=second.dtype, device=second.device)
    chol = torch.linalg.cholesky(second + jitter[:, None, None] * eye)
    return torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False)


def circle_maps(dof: int, *, device: Device = None) -> torch.Tensor:
    """``(dof, 3, 3)`` float64 maps ``diag(1, sqrt2, sqrt2)`` (see the module docstring)."""
    d = torch.tensor([1.0, math.sqrt(2.0), math.sqrt(2.0)], dtype=torch.float64, device=device)
    return torch.diag(d).expand(dof, 3, 3)


def box_nodes(low: ArrayLike, high: ArrayLike, dof: int, points: int) -> torch.Tensor:
    """Midpoint-rule nodes ``(points, dof)`` float64 of each joint's marginal in the box ``[low, high]``.

    Args:
        low, high: scalars or ``(dof,)`` bounds, ``low < high``.
    """
    lo = torch.as_tensor(low, dtype=torch.float64).expand(dof)
    hi = torch.as_tensor(high, dtype=torch.float64).expand(dof)
    if not bool((hi > lo).all()):
        raise ValueError(f"need low < high for every joint, got low={lo.tolist()}, high={hi.tolist()}")
    u = (torch.arange(points, dtype=torch.float64) + 0.5) / points  # (points,)
    return lo + (hi - lo) * u[:, None]  # (points, dof): per-joint marginals, uniform
