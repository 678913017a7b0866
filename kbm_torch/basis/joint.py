"""Per-joint basis functions: the three normalised rational quadratic Bernstein functions.

For every opening angle alpha, the normalised Bézier functions (thesis eq. 3.16 ff.) span exactly
``{1, cos theta, sin theta}`` (KBM_NOTES §1): ``beta_hat(theta) = A(alpha) @ (1, cos theta, sin theta)``.
With ``tau = tan(alpha/2)``, ``c = cos(alpha)`` and ``u = tan(theta/2)`` the thesis parameter is
``t = u / (2 tau) + 1/2``; multiplying the three weighted Bernstein polynomials by
``(2 tau cos(theta/2))^2`` turns them into

    beta_0 ~ (tau^2 + 1)/2 + (tau^2 - 1)/2 cos theta - tau sin theta
    beta_1 ~ c (tau^2 - 1) + c (tau^2 + 1) cos theta
    beta_2 ~ (tau^2 + 1)/2 + (tau^2 - 1)/2 cos theta + tau sin theta

whose sum is the constant ``2 (1 - c)``. Evaluating in this trigonometric form is exact over the
whole circle: no ``tan`` blow-up at theta = +-pi.

The hyperparameter-free spline variant (three segments of opening angle pi/3 centred at
-2pi/3, 0, 2pi/3 whose end control points are midpoints of three shared control points) is the
barycentric map of the triangle's incircle: ``N_k(theta) = (1 + cos(theta - phi_k)) / 3``.

All functions here are pure tensor maths: no state, no nn.Module.
"""
from __future__ import annotations

import math

import torch

SPLINE_CENTRES = (-2.0 * math.pi / 3.0, 0.0, 2.0 * math.pi / 3.0)

# |cos(alpha)| below this makes the middle function vanish: the basis loses rank.
_MIN_ABS_COS_ALPHA = 1e-3


def check_alpha(alpha: torch.Tensor) -> None:
    """Raise ValueError unless every opening angle gives an invertible per-joint basis.

    Valid: ``0 < alpha < pi`` and ``alpha`` away from ``pi/2`` (where the middle weight
    ``cos(alpha)`` vanishes and the three functions span only ``{1, sin}``).
    """
    a = alpha.detach().double()
    if not bool(torch.isfinite(a).all()):
        raise ValueError(f"alpha must be finite, got {alpha.tolist()}")
    if bool(((a <= 0) | (a >= math.pi)).any()):
        raise ValueError(f"alpha (opening angle, radians) must lie in (0, pi), got {alpha.tolist()}")
    if bool((torch.cos(a).abs() < _MIN_ABS_COS_ALPHA).any()):
        raise ValueError(
            f"alpha = pi/2 makes the Bézier basis degenerate (cos(alpha) = 0), got {alpha.tolist()}; "
            "use an opening angle such as pi/4 or the 'spline' variant"
        )


def trig_features(theta: torch.Tensor) -> torch.Tensor:
    """``(1, cos theta, sin theta)`` per joint.

    Args:
        theta: ``(..., dof)`` joint angles in radians.

    Returns:
        ``(..., dof, 3)``.
    """
    return torch.stack((torch.ones_like(theta), torch.cos(theta), torch.sin(theta)), dim=-1)


def trig_features_derivative(theta: torch.Tensor) -> torch.Tensor:
    """``d/dtheta (1, cos theta, sin theta) = (0, -sin theta, cos theta)``; ``(..., dof) -> (..., dof, 3)``."""
    return torch.stack((torch.zeros_like(theta), -torch.sin(theta), torch.cos(theta)), dim=-1)


def bezier_matrix(alpha: torch.Tensor) -> torch.Tensor:
    """Matrix ``A`` with ``beta_hat = A @ (1, cos, sin)`` for the Bézier variant.

    Args:
        alpha: ``(...)`` opening angle(s) in radians.

    Returns:
        ``(..., 3, 3)``; rows are beta_hat_0, beta_hat_1, beta_hat_2.
    """
    tau = torch.tan(alpha / 2)
    c = torch.cos(alpha)
    t2 = tau * tau
    zero = torch.zeros_like(alpha)
    denom = 2 * (1 - c)
    row0 = torch.stack(((t2 + 1) / 2, (t2 - 1) / 2, -tau), dim=-1)
    row1 = torch.stack((c * (t2 - 1), c * (t2 + 1), zero), dim=-1)
    row2 = torch.stack(((t2 + 1) / 2, (t2 - 1) / 2, tau), dim=-1)
    return torch.stack((row0, row1, row2), dim=-2) / denom[..., None, None]


def spline_matrix(*, dtype=None, device=None) -> torch.Tensor:
    """Matrix ``S`` with ``N = S @ (1, cos, sin)`` for the spline variant, ``(3, 3)``."""
    phi = torch.tensor(SPLINE_CENTRES, dtype=torch.float64)
    s = torch.stack((torch.ones(3, dtype=torch.float64), torch.cos(phi), torch.sin(phi)), dim=-1) / 3
    return s.to(dtype=dtype or torch.get_default_dtype(), device=device)


def joint_basis(theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """Normalised per-joint basis values.

    Args:
        theta: ``(..., dof)`` radians.
        matrices: ``(dof, 3, 3)`` per-joint maps from ``(1, cos, sin)`` (see :func:`bezier_matrix`).

    Returns:
        ``(..., dof, 3)``; each row sums to one.
    """
    return torch.einsum("jkl,...jl->...jk", matrices, trig_features(theta))


def joint_basis_derivative(theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """``d/dtheta_j`` of :func:`joint_basis`, ``(..., dof, 3)``."""
    return torch.einsum("jkl,...jl->...jk", matrices, trig_features_derivative(theta))


def linear_init_points(matrices: torch.Tensor) -> torch.Tensor:
    """Per-joint control coordinates ``rho`` with ``sum_k beta_hat_k(theta) rho_k = sin(theta)``.

    For the Bézier variant this is ``(-sin alpha, 0, sin alpha)`` (the thesis's Alg. 8 uses
    ``+-alpha``, which gives a slope of ``alpha / sin(alpha)`` instead of 1, KBM_NOTES §2).

    Args:
        matrices: ``(dof, 3, 3)``.

    Returns:
        ``(dof, 3)``.
    """
    e_sin = torch.zeros(matrices.shape[0], 3, 1, dtype=matrices.dtype, device=matrices.device)
    e_sin[:, 2] = 1
    return torch.linalg.solve(matrices.transpose(-1, -2), e_sin)[..., 0]
