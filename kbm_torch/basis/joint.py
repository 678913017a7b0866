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

import functools
import math
from collections.abc import Sequence

import torch

from .._typing import Device, DType

SPLINE_CENTRES = (-2.0 * math.pi / 3.0, 0.0, 2.0 * math.pi / 3.0)

# Largest accepted condition number of the per-joint map ``bezier_matrix(alpha)``. It grows like
# ~4.2 / alpha^2 at both ends (tan(alpha/2), 1/(1 - cos alpha)) and like ~0.7 / |alpha - pi/2| in the
# middle (the middle function's weight cos(alpha) vanishes). The error of predictions made through the
# control points grows with it (to the power dof), and so does the ill-conditioning of the NLMS metric:
# alpha = 1e-4 (condition 4e8) fits a 3R arm to 7e5 m, and NLMS at alpha = 0.01 (4e4) does not converge.
# 200 admits alpha in about [0.145, 2.996] less a band of +-0.0035 around pi/2 (condition 2.9 to 5.8
# across the common range 0.7 .. 2.0; the property tests' extremes 0.15 and pi - 0.15 have 188); there a
# 6R fit is exact to 1e-10 m and NLMS converges.
MAX_ALPHA_CONDITION = 200.0


def alpha_condition(alpha: torch.Tensor) -> torch.Tensor:
    """2-norm condition number of the per-joint Bézier map :func:`bezier_matrix` (``inf`` where singular
    or not finite, e.g. ``alpha = 1e-8``, where ``1 - cos(alpha)`` rounds to 0)."""
    a = torch.as_tensor(alpha, dtype=torch.float64)
    mats = bezier_matrix(a)
    finite = torch.isfinite(mats).all(-1).all(-1)
    s = torch.linalg.svdvals(torch.where(finite[..., None, None], mats, torch.eye(3, dtype=mats.dtype)))
    ok = finite & (s[..., -1] > 0)
    return torch.where(ok, s[..., 0] / torch.where(ok, s[..., -1], 1.0), torch.full_like(s[..., 0], math.inf))


def _boundary(lo: float, hi: float) -> float:
    """The alpha in ``[lo, hi]`` where the condition number crosses the bound (it is monotone there)."""
    f = lambda a: float(alpha_condition(torch.tensor(a, dtype=torch.float64))) - MAX_ALPHA_CONDITION  # noqa: E731
    below_at_lo = f(lo) < 0
    for _ in range(80):
        mid = (lo + hi) / 2
        if (f(mid) < 0) == below_at_lo:
            lo = mid
        else:
            hi = mid
    return lo if below_at_lo else hi  # the accepted side


@functools.cache
def accepted_alpha_range() -> tuple[tuple[float, float], tuple[float, float]]:
    """The two intervals of opening angles (radians) that :func:`check_alpha` accepts, either side of pi/2."""
    half = math.pi / 2
    return (
        (_boundary(1e-6, math.pi / 4), _boundary(1.2, half)),
        (_boundary(half, 2.0), _boundary(2.0, math.pi - 1e-6)),
    )


def check_alpha(alpha: torch.Tensor) -> None:
    """Raise ValueError unless every opening angle gives a well-conditioned per-joint basis.

    Valid: ``0 < alpha < pi`` with the condition number of :func:`bezier_matrix` at most
    :data:`MAX_ALPHA_CONDITION`, i.e. inside :func:`accepted_alpha_range` (which excludes the ends,
    where the basis functions become huge and cancel, and a band around ``pi/2``, where the middle
    weight ``cos(alpha)`` vanishes and the three functions span only ``{1, sin}``).
    """
    a = torch.as_tensor(alpha).detach().double().flatten()
    if not bool(torch.isfinite(a).all()):
        raise ValueError(f"alpha must be finite, got {a.tolist()}")
    if bool(((a <= 0) | (a >= math.pi)).any()):
        raise ValueError(f"alpha (opening angle, radians) must lie in (0, pi), got {a.tolist()}")
    cond = alpha_condition(a)
    bad = cond > MAX_ALPHA_CONDITION
    if bool(bad.any()):
        (a0, a1), (a2, a3) = accepted_alpha_range()
        up, down = (lambda v: math.ceil(v * 1e4) / 1e4), (lambda v: math.floor(v * 1e4) / 1e4)  # round inwards
        a0, a1, a2, a3 = up(a0), down(a1), up(a2), down(a3)
        got = ", ".join(f"{float(x):.6g} (condition {float(c):.3g})" for x, c in zip(a[bad], cond[bad]))
        raise ValueError(
            f"alpha must give a per-joint Bézier basis map with condition number <= {MAX_ALPHA_CONDITION:g}, "
            f"got alpha = {got}: accepted range [{a0:.4f}, {a1:.4f}] or [{a2:.4f}, {a3:.4f}] radians "
            "(near 0 and pi the basis functions blow up and cancel; pi/2 is degenerate, cos(alpha) = 0). "
            "Use e.g. the default pi/4, or the 'spline' variant"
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


def spline_matrix(*, dtype: DType = None, device: Device = None) -> torch.Tensor:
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


def linear_init_points(
    matrices: torch.Tensor, joint_types: Sequence[str] | None = None, stroke: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-joint control coordinates ``rho`` with ``sum_k beta_hat_k(theta) rho_k = sin(theta)``
    (revolute) or ``= d`` (prismatic: the Bernstein control values ``(low, centre, high)`` of the line).

    For the Bézier variant this is ``(-sin alpha, 0, sin alpha)`` (the thesis's Alg. 8 uses
    ``+-alpha``, which gives a slope of ``alpha / sin(alpha)`` instead of 1, KBM_NOTES §2).

    Args:
        matrices: ``(dof, 3, 3)``.
        joint_types: per-joint kinds (None: all revolute); stroke: ``(dof, 2)`` with them.

    Returns:
        ``(dof, 3)``.
    """
    if joint_types is None or "prismatic" not in joint_types:
        e = torch.zeros(matrices.shape[0], 3, 1, dtype=matrices.dtype, device=matrices.device)
        e[:, 2] = 1
    else:
        from .joint_types import linear_coordinate_coefficients

        if stroke is None:
            raise ValueError("linear_init_points needs the strokes of the prismatic joints (stroke=)")
        e = linear_coordinate_coefficients(joint_types, stroke, dtype=matrices.dtype, device=matrices.device)[..., None]
    return torch.linalg.solve(matrices.transpose(-1, -2), e)[..., 0]
