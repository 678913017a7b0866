"""Joint-encoder noise of thesis eq. 6.4: ``theta + e``, ``e_j ~ N(0, sigma_j^2)``."""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_finite


def joint_noise(theta, sigma, *, generator=None) -> torch.Tensor:
    """Add Gaussian joint noise (eq. 6.4).

    Args:
        theta: ``(..., dof)`` joint angles in radians.
        sigma: standard deviation in radians (>= 0): a scalar or ``(dof,)`` per joint.
        generator: optional ``torch.Generator``.

    Returns:
        ``(..., dof)`` a new tensor ``theta + N(0, sigma^2)``.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> joint_noise(torch.zeros(1000, 6), 0.01, generator=g).std().item() < 0.02
        True
    """
    theta = as_tensor(theta, name="theta")
    check_finite(theta, "theta")
    if theta.ndim == 0:
        raise ValueError(f"expected theta of shape (..., dof) (joint angles in radians), got {tuple(theta.shape)}")
    sigma = as_tensor(sigma, name="sigma", dtype=theta.dtype, device=theta.device).to(theta)
    dof = theta.shape[-1]
    if sigma.ndim > 1 or (sigma.ndim == 1 and sigma.shape[0] != dof):
        raise ValueError(
            f"expected sigma as a scalar or of shape ({dof},) (one std per joint, radians), got {tuple(sigma.shape)}"
        )
    check_finite(sigma, "sigma")
    if bool((sigma < 0).any()):
        raise ValueError(f"expected sigma >= 0 (a standard deviation in radians), got {sigma.tolist()}")
    e = torch.randn(theta.shape, generator=generator, dtype=theta.dtype, device=theta.device)  # (..., dof)
    return theta + e * sigma
