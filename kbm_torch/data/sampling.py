"""Joint-space samplers of thesis ch. 6.1: the training box (eq. 6.2), the extrapolation shell
(eq. 6.5) and plain boxes such as a robot's joint limits."""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_finite
from ._checks import check_count, check_positive


def _dtype(dtype):
    return dtype or torch.get_default_dtype()


def sample_intra(n: int, dof: int, delta: float, *, generator=None, dtype=None, device=None) -> torch.Tensor:
    """Uniform samples of ``Theta_intra(delta) = {theta : |theta_j| <= delta for all j}`` (eq. 6.2).

    Args:
        n: number of samples (>= 0).
        dof: number of joints (>= 1).
        delta: half-width of the box in radians (> 0).
        generator: optional ``torch.Generator`` for reproducible draws.
        dtype, device: of the result; default ``torch.get_default_dtype()``, CPU.

    Returns:
        ``(n, dof)`` joint angles in radians.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> sample_intra(4, 6, 0.5, generator=g).shape
        torch.Size([4, 6])
    """
    check_count(n)
    check_count(dof, "dof", 1)
    delta = check_positive(delta, "delta")
    u = torch.rand(n, dof, generator=generator, dtype=_dtype(dtype), device=device)  # (n, dof) in [0, 1)
    return (2.0 * u - 1.0) * delta


def sample_extra(n: int, dof: int, delta: float, *, generator=None, dtype=None, device=None) -> torch.Tensor:
    """Uniform samples of the extrapolation region ``Theta_extra(delta)`` (eq. 6.5).

    The region is the union over joints i of the boxes ``|theta_j| <= delta (j != i)`` and
    ``delta < |theta_i| <= 3 delta``. The boxes are disjoint and of equal volume, so a uniform
    sample picks i uniformly, ``theta_i`` uniformly on ``[-3 delta, -delta) U (delta, 3 delta]``
    and the other joints uniformly on ``[-delta, delta]``.

    Args:
        n: number of samples (>= 0).
        dof: number of joints (>= 1).
        delta: half-width of the training box in radians (> 0).
        generator: optional ``torch.Generator``.
        dtype, device: of the result.

    Returns:
        ``(n, dof)``: each row has exactly one joint with ``delta < |theta| <= 3 delta``.
    """
    check_count(n)
    check_count(dof, "dof", 1)
    delta = check_positive(delta, "delta")
    kw = dict(generator=generator, dtype=_dtype(dtype), device=device)
    theta = (2.0 * torch.rand(n, dof, **kw) - 1.0) * delta  # (n, dof)
    joint = torch.randint(0, dof, (n,), generator=generator, device=device)  # (n,)
    magnitude = delta * (1.0 + 2.0 * (1.0 - torch.rand(n, **kw)))  # (n,) in (delta, 3 delta]
    outer_value = torch.where(torch.rand(n, **kw) < 0.5, -magnitude, magnitude)  # (n,)
    outer = torch.nn.functional.one_hot(joint, dof).bool()  # (n, dof)
    return torch.where(outer, outer_value[:, None], theta)


def sample_uniform(n: int, low, high, *, generator=None, dtype=None, device=None) -> torch.Tensor:
    """Uniform samples in the box ``low <= theta <= high``, e.g. a robot's joint limits.

    Args:
        n: number of samples (>= 0).
        low: ``(dof,)`` lower bounds (e.g. ``robot.joint_limits[:, 0]``).
        high: ``(dof,)`` upper bounds, ``>= low``.
        generator: optional ``torch.Generator``.
        dtype, device: of the result; default: those of ``low`` if it is a floating tensor,
            else ``torch.get_default_dtype()``, CPU.

    Returns:
        ``(n, dof)``.
    """
    check_count(n)
    if isinstance(low, torch.Tensor) and low.is_floating_point():
        dtype = dtype or low.dtype
        device = device or low.device
    dtype = _dtype(dtype)
    low = as_tensor(low, name="low", dtype=dtype, device=device).to(dtype=dtype, device=device)
    high = as_tensor(high, name="high", dtype=dtype, device=device).to(dtype=dtype, device=device)
    if low.ndim != 1 or high.shape != low.shape or low.numel() == 0:
        raise ValueError(
            f"expected low and high of one shape (dof,) with dof >= 1, got {tuple(low.shape)} and {tuple(high.shape)}"
        )
    check_finite(low, "low")
    check_finite(high, "high")
    if bool((high < low).any()):
        bad = torch.nonzero(high < low).flatten().tolist()
        raise ValueError(f"expected low <= high for every joint, but high < low at joint index(es) {bad}")
    u = torch.rand(n, low.numel(), generator=generator, dtype=dtype, device=device)  # (n, dof)
    return low + u * (high - low)
