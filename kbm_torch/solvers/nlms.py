"""Delta rule / normalised least mean squares (thesis eq. 4.9).

For one sample with basis vector ``phi`` and target ``x``: ``r = x - phi^T C`` and
``C <- C + nu * phi r^T / (phi^T phi)``. With ``nu = 1`` the model reproduces the sample exactly
after the update.
"""
from __future__ import annotations

import torch


def nlms_step(coeffs: torch.Tensor, phi: torch.Tensor, target: torch.Tensor, lr: float = 1.0) -> torch.Tensor:
    """One NLMS update; returns the new coefficients (the input is not modified).

    Args:
        coeffs: ``(P, out)``.
        phi: ``(P,)`` basis vector of the sample.
        target: ``(out,)``.
        lr: step size ``nu``, ``0 < nu <= 1`` for a stable, non-overshooting update.
    """
    residual = target - phi @ coeffs  # (out,)
    return coeffs + (lr / (phi @ phi)) * torch.outer(phi, residual)


def nlms_sequence(coeffs: torch.Tensor, phis: torch.Tensor, targets: torch.Tensor, lr: float = 1.0) -> torch.Tensor:
    """NLMS over samples in order (each update sees the previous ones); updates ``coeffs`` in place.

    Args:
        coeffs: ``(P, out)``, modified in place and returned.
        phis: ``(n, P)``.
        targets: ``(n, out)``.
    """
    gains = lr / (phis * phis).sum(1)  # (n,)
    for i in range(phis.shape[0]):
        phi = phis[i]
        residual = targets[i] - phi @ coeffs
        coeffs.add_(torch.outer(phi * gains[i], residual))
    return coeffs
