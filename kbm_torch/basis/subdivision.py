"""Subdivision of a KBM control net onto boxes of joint angles (thesis ch. 3, Fig. 3.10).

On a joint interval ``[lo, hi]`` with centre ``m`` and half-width ``h < pi/2`` the rational quadratic
Bernstein functions of opening angle ``h``, shifted to ``m``,

    beta'(theta) = A(h) @ (1, cos(theta - m), sin(theta - m)) = G @ (1, cos theta, sin theta),
    G = A(h) R(m),   R(m) = [[1, 0, 0], [0, cos m, sin m], [0, -sin m, cos m]],

(``A = bezier_matrix``) are non-negative on the interval and sum to one (their weight ``cos h > 0``),
and they span ``{1, cos, sin}`` like the model's own per-joint basis ``beta_hat = A_j @ (1, cos, sin)``.
So ``beta_hat = M_j beta'`` with ``M_j = A_j G^-1``, and the model
``b(theta) = sum_i c_i prod_j beta_hat_{i_j}(theta_j)`` equals ``sum_l c'_l prod_j beta'_{l_j}(theta_j)``
with the box's control net

    c'_l = sum_i prod_j M_j[i_j, l_j] c_i      (a Kronecker change of basis, one joint axis at a time).

Inside the box every ``prod_j beta'_{l_j}`` is >= 0 and they sum to one: ``b(box)`` lies in the convex
hull of the ``c'_l`` (the subdivision / convex-hull property). The net equals the de Casteljau split of
the rational quadratic segments.

Conditioning: ``G^-1 = R(m)^T A(h)^-1`` is written in closed form, ``A(h)^-1 = [[1, 1, 1],
[cos h, 1/cos h, cos h], [-sin h, 0, sin h]]`` (columns: the arc's control points ``(1, cos, sin)`` in
homogeneous form), so no factor grows as a box shrinks: a net is computed directly from the model's
control points at any depth, with rounding error a few ulp of the net's size.

Prismatic joints (``prismatic`` mask and ``stroke``, :mod:`.joint_types`): their box basis is the
polynomial quadratic Bernstein basis of the sub-interval (weight 1, no width limit), ``G = P T`` with the
closed-form inverse ``T^-1 P^-1`` (:func:`~.joint_types.polynomial_interval_inverse`, blossoming), so the
same Kronecker change of basis gives the net of a box of a mixed model.

Index convention as in :mod:`.tensor`: joint 0 is the fastest (least significant) digit.
All functions are pure tensor maths: no state, no nn.Module.
"""

from __future__ import annotations

import math

import torch

from .joint import bezier_matrix
from .joint_types import (
    bernstein_inverse,
    polynomial_bisection_matrices,
    polynomial_box_to_stroke,
    polynomial_interval_inverse,
    polynomial_interval_matrices,
)

# Widths at or beyond pi make the middle weight cos(h) <= 0: the box basis is no longer non-negative.
MAX_WIDTH = math.pi


def _boxes(low, high, prismatic=None) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Validate ``low, high`` (``(B, dof)`` or ``(dof,)``): returns ``(B, dof)`` tensors and whether
    the input was unbatched. The width limit applies to revolute joints only (``prismatic`` mask)."""
    low = torch.as_tensor(low)
    high = torch.as_tensor(high)
    if not (low.is_floating_point() and high.is_floating_point()):
        raise TypeError(f"expected floating low and high, got {low.dtype} and {high.dtype}")
    if low.shape != high.shape or low.ndim not in (1, 2) or low.shape[-1] == 0:
        raise ValueError(
            f"expected low and high of one shape (B, dof) or (dof,), got {tuple(low.shape)} and {tuple(high.shape)}"
        )
    if not bool(torch.isfinite(low).all() & torch.isfinite(high).all()):
        raise ValueError("low and high must be finite joint angles (radians), got NaN or inf")
    width = high - low
    if bool((width <= 0).any()):
        bad = int((width <= 0).sum())
        raise ValueError(f"need low < high for every joint of every box, got {bad} joint interval(s) with low >= high")
    if prismatic is not None:
        width = torch.where(prismatic.to(width.device), torch.zeros_like(width), width)
    if bool((width >= MAX_WIDTH).any()):
        raise ValueError(
            f"box widths must be < pi (the box basis has weight cos(width / 2), which must be > 0), got a width "
            f"of {float(width.max()):.6g} rad; split the box first (e.g. bisect every joint wider than pi/2)"
        )
    unbatched = low.ndim == 1
    if unbatched:
        low, high = low[None], high[None]
    return low, high, unbatched


def _rotation(m: torch.Tensor) -> torch.Tensor:
    """``R(m)`` with ``(1, cos(theta - m), sin(theta - m)) = R(m) (1, cos theta, sin theta)``.

    ``(...) -> (..., 3, 3)``.
    """
    c, s = torch.cos(m), torch.sin(m)
    one, zero = torch.ones_like(m), torch.zeros_like(m)
    rows = (
        torch.stack((one, zero, zero), dim=-1),
        torch.stack((zero, c, s), dim=-1),
        torch.stack((zero, -s, c), dim=-1),
    )
    return torch.stack(rows, dim=-2)


def _bezier_inverse(h: torch.Tensor) -> torch.Tensor:
    """Closed-form ``A(h)^-1`` (module docstring); ``(...) -> (..., 3, 3)``."""
    c, s = torch.cos(h), torch.sin(h)
    one, zero = torch.ones_like(h), torch.zeros_like(h)
    rows = (
        torch.stack((one, one, one), dim=-1),
        torch.stack((c, 1 / c, c), dim=-1),
        torch.stack((-s, zero, s), dim=-1),
    )
    return torch.stack(rows, dim=-2)


def interval_matrices(
    low: torch.Tensor, high: torch.Tensor, prismatic: torch.Tensor | None = None, stroke: torch.Tensor | None = None
) -> torch.Tensor:
    """Maps ``G`` from ``(1, cos theta, sin theta)`` to each box's Bernstein basis.

    ``beta'_j(theta_j) = G[b, j] @ (1, cos theta_j, sin theta_j)`` is non-negative on
    ``[low[b, j], high[b, j]]`` and sums to one; use it like ``KBM.matrices`` (e.g. in
    :func:`~kbm_torch.basis.joint_basis`).

    Args:
        low, high: ``(B, dof)`` (or ``(dof,)``) box bounds in radians, ``0 < high - low < pi``.
        prismatic, stroke: ``(dof,)`` mask and ``(dof, 2)`` strokes of a mixed model (None: all
            revolute); prismatic rows map ``(1, s, s**2)`` (bounds in metres, any width).

    Returns:
        ``(B, dof, 3, 3)`` (or ``(dof, 3, 3)``).

    Raises:
        ValueError: shapes differ, non-finite bounds, ``low >= high`` or a (revolute) width ``>= pi``.
    """
    lo, hi, unbatched = _boxes(low, high, prismatic)
    g = bezier_matrix((hi - lo) / 2) @ _rotation((hi + lo) / 2)  # (B, dof, 3, 3)
    if prismatic is not None:
        if stroke is None:
            raise ValueError("interval_matrices needs the strokes of the prismatic joints (stroke=)")
        g = torch.where(prismatic.to(g.device)[:, None, None], polynomial_interval_matrices(lo, hi, stroke.to(lo)), g)
    return g[0] if unbatched else g


def interval_inverse(
    low: torch.Tensor, high: torch.Tensor, prismatic: torch.Tensor | None = None, stroke: torch.Tensor | None = None
) -> torch.Tensor:
    """``G^-1 = R(m)^T A(h)^-1`` in closed form: box Bernstein basis -> ``(1, cos, sin)``.

    Args:
        low, high, prismatic, stroke: box bounds and joint kinds, as in :func:`interval_matrices`.

    Returns:
        ``(B, dof, 3, 3)`` (or ``(dof, 3, 3)``).
    """
    lo, hi, unbatched = _boxes(low, high, prismatic)
    g_inv = _inverse(lo, hi, prismatic, stroke)
    return g_inv[0] if unbatched else g_inv


def _inverse(lo, hi, prismatic, stroke) -> torch.Tensor:
    """``G^-1`` of validated ``(B, dof)`` boxes, by joint kind."""
    g_inv = _rotation((hi + lo) / 2).transpose(-1, -2) @ _bezier_inverse((hi - lo) / 2)  # (B, dof, 3, 3)
    if prismatic is not None:
        poly = polynomial_interval_inverse(lo, hi, stroke.to(lo))
        g_inv = torch.where(prismatic.to(g_inv.device)[:, None, None], poly, g_inv)
    return g_inv


def subdivision_matrices(
    matrices: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    prismatic: torch.Tensor | None = None,
    stroke: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-joint changes of basis ``M_j = A_j G_j^-1`` with ``beta_hat = M_j beta'``.

    Args:
        matrices: ``(dof, 3, 3)`` the model's per-joint maps ``A_j`` (``KBM.matrices``).
        low, high: ``(B, dof)`` (or ``(dof,)``) box bounds.
        prismatic, stroke: joint kinds of a mixed model (see :func:`interval_matrices`).

    Returns:
        ``(B, dof, 3, 3)`` (or ``(dof, 3, 3)``).
    """
    lo, hi, unbatched = _boxes(low, high, prismatic)
    _check_matrices(matrices, lo.shape[-1])
    g_inv = _inverse(lo, hi, prismatic, stroke)
    m = matrices.to(g_inv) @ g_inv  # (B, dof, 3, 3)
    return m[0] if unbatched else m


def _check_matrices(matrices: torch.Tensor, dof: int) -> None:
    if not isinstance(matrices, torch.Tensor) or matrices.shape != (dof, 3, 3):
        got = tuple(matrices.shape) if isinstance(matrices, torch.Tensor) else type(matrices).__name__
        raise ValueError(f"expected matrices of shape ({dof}, 3, 3) (one per joint, like KBM.matrices), got {got}")


def batched_kron_apply(mats: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``y[b, l] = sum_i prod_j mats[b, j, i_j, l_j] x[i]`` without forming the Kronecker product.

    The transposed counterpart of :func:`~kbm_torch.basis.kron_apply`, batched over boxes: one
    joint axis at a time, ``O(B * dof * k**(dof+1) * out)`` flops.

    Args:
        mats: ``(B, dof, k, k)``.
        x: ``(k**dof, out)`` (shared by all boxes) or ``(B, k**dof, out)``.

    Returns:
        ``(B, k**dof, out)``.
    """
    b, dof, k, _ = mats.shape
    t = x if x.ndim == 3 else x.expand(b, *x.shape)
    out = t.shape[-1]
    for j in range(dof):
        # digit i_j has stride k**j * out in the flattened (k**dof * out) layout: joint 0 is fastest
        view = t.reshape(b, k ** (dof - 1 - j), k, k**j * out)
        t = torch.einsum("bpiq,bil->bplq", view, mats[:, j])
    return t.reshape(b, k**dof, out)


def subdivide_control_points(
    control_points: torch.Tensor,
    matrices: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    prismatic: torch.Tensor | None = None,
    stroke: torch.Tensor | None = None,
) -> torch.Tensor:
    """Control nets of boxes: ``b(theta) = sum_l c'[b, l] prod_j beta'_{l_j}(theta_j)`` on box ``b``.

    Every prediction of the model inside box ``b`` is a convex combination of the ``c'[b]``.

    Args:
        control_points: ``(3**dof, out)`` the model's control points (joint 0 fastest).
        matrices: ``(dof, 3, 3)`` the model's per-joint maps (``KBM.matrices``).
        low, high: ``(B, dof)`` (or ``(dof,)``) box bounds in radians, ``0 < high - low < pi``.
        prismatic, stroke: ``KBM.prismatic`` and ``KBM.stroke`` of a mixed model (None: all revolute).

    Returns:
        ``(B, 3**dof, out)`` (or ``(3**dof, out)``), dtype of ``control_points``.

    Example:
        >>> import torch, math
        >>> from kbm_torch.basis import bezier_matrix
        >>> a = bezier_matrix(torch.full((2,), math.pi / 4, dtype=torch.float64))
        >>> c = torch.randn(9, 3, dtype=torch.float64)
        >>> low, high = torch.zeros(4, 2, dtype=torch.float64), torch.ones(4, 2, dtype=torch.float64)
        >>> subdivide_control_points(c, a, low, high).shape
        torch.Size([4, 9, 3])
    """
    lo, hi, unbatched = _boxes(low, high, prismatic)
    dof = lo.shape[-1]
    if control_points.ndim != 2 or control_points.shape[0] != 3**dof:
        raise ValueError(
            f"expected control_points of shape (3**{dof} = {3**dof}, out) for boxes of {dof} joints, "
            f"got {tuple(control_points.shape)}"
        )
    m = subdivision_matrices(matrices, lo, hi, prismatic, stroke).to(control_points)  # (B, dof, 3, 3)
    nets = batched_kron_apply(m, control_points)  # (B, 3**dof, out)
    return nets[0] if unbatched else nets


def bisection_matrices(half_width: torch.Tensor | float) -> torch.Tensor:
    """Change of basis from a box's Bernstein basis to those of its two halves along one joint.

    For an interval of half-width ``h`` (centre m), the left half ``[m - h, m]`` and the right half
    ``[m, m + h]`` have ``beta'_parent = S_k beta'_half``, ``S_k = A(h) R(+-h/2) A(h/2)^-1``
    (k = 0 left, 1 right). It depends on ``h`` only, not on ``m``. In closed form, with ``c = cos h``,

        S_left = [[1, 1/(1+c), 1/(2+2c)], [0, c/(1+c), c/(1+c)], [0, 0, 1/(2+2c)]],

    and ``S_right`` is ``S_left`` with both indices reversed: the de Casteljau split of the rational
    quadratic (weights 1, c, 1) at its parameter midpoint, whose halves have weight ``cos(h/2)``.
    Entries are non-negative and every column sums to one: each point of a half's net is a convex
    combination of the parent's.

    Args:
        half_width: scalar tensor ``h`` in (0, pi/2), radians.

    Returns:
        ``(2, 3, 3)``: ``[S_left, S_right]``.
    """
    h = torch.as_tensor(half_width)
    if h.ndim != 0 or not h.is_floating_point() or not (0 < float(h) < MAX_WIDTH / 2):
        raise ValueError(f"expected half_width as a floating scalar in (0, pi/2) radians, got {half_width!r}")
    c = torch.cos(h)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    left = torch.stack(
        (
            torch.stack((one, 1 / (1 + c), 1 / (2 + 2 * c))),
            torch.stack((zero, c / (1 + c), c / (1 + c))),
            torch.stack((zero, zero, 1 / (2 + 2 * c))),
        )
    )
    return torch.stack((left, left.flip(0, 1)))


def bisect_control_points(
    nets: torch.Tensor, joint: int, half_width: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Control nets of the two halves of boxes bisected along ``joint`` (all of half-width ``half_width`` there).

    Equal to :func:`subdivide_control_points` on the halves (in exact arithmetic), at the cost of one
    joint axis instead of all; the split is a convex combination, so it does not amplify rounding.

    Args:
        nets: ``(B, 3**dof, out)`` nets of the parent boxes.
        joint: the joint that is bisected.
        half_width: the parents' half-width ``h`` along ``joint`` (shared), radians.

    Returns:
        ``(B, 3**dof, out)`` nets of the lower halves and of the upper halves.
    """
    halves = bisect_control_points_stacked(nets, joint, half_width)
    return halves[: nets.shape[0]], halves[nets.shape[0] :]


def bisect_control_points_stacked(
    nets: torch.Tensor, joint: int, half_width: torch.Tensor | float, prismatic: bool = False
) -> torch.Tensor:
    """:func:`bisect_control_points` as one ``(2B, 3**dof, out)`` tensor: all lower halves, then all upper.

    ``prismatic``: the joint is prismatic, its split the polynomial de Casteljau one
    (:func:`~.joint_types.polynomial_bisection_matrices`, independent of ``half_width``)."""
    if nets.ndim != 3:
        raise ValueError(f"expected nets of shape (B, 3**dof, out), got {tuple(nets.shape)}")
    b, p, out = nets.shape
    dof = round(math.log(p, 3)) if p > 0 else 0
    if p == 0 or 3**dof != p or isinstance(joint, bool) or not isinstance(joint, int) or not 0 <= joint < dof:
        raise ValueError(
            f"expected nets of shape (B, 3**dof, out) and an int 0 <= joint < dof, got {tuple(nets.shape)}, joint={joint!r}"
        )
    if prismatic:
        s = polynomial_bisection_matrices(dtype=nets.dtype, device=nets.device)
    else:
        s = bisection_matrices(torch.as_tensor(half_width, dtype=torch.float64)).to(nets)  # (2, 3, 3)
    view = nets.reshape(b, 3 ** (dof - 1 - joint), 3, 3**joint * out)  # digit of `joint` on axis 2
    return torch.einsum("bpiq,kil->kbplq", view, s).reshape(2 * b, p, out)  # c'_l = sum_i S[i, l] c_i


def subdivide_control_points_naive(
    control_points: torch.Tensor, matrices: torch.Tensor, low: torch.Tensor, high: torch.Tensor
) -> torch.Tensor:
    """Slow, obvious reference of :func:`subdivide_control_points` (tiny dof only).

    Per box: ``G_j`` from its definition, ``M_j = A_j inv(G_j)`` by ``torch.linalg.inv``, the full
    ``3**dof x 3**dof`` Kronecker product ``K = M_{d-1} (x) ... (x) M_0`` (joint 0 fastest) and
    ``c' = K^T c``.
    """
    lo, hi, unbatched = _boxes(low, high)
    out = []
    for b in range(lo.shape[0]):
        kron = torch.ones(1, 1, dtype=control_points.dtype, device=control_points.device)
        for j in reversed(range(lo.shape[1])):  # slowest digit first
            m, h = float(hi[b, j] + lo[b, j]) / 2, float(hi[b, j] - lo[b, j]) / 2
            c, s = math.cos(m), math.sin(m)
            rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]], dtype=torch.float64)
            g = bezier_matrix(torch.tensor(h, dtype=torch.float64)) @ rot  # beta' = A(h) (1, cos(t - m), sin(t - m))
            kron = torch.kron(kron, (matrices[j].double() @ torch.linalg.inv(g)).to(control_points))
        out.append(kron.T @ control_points)
    nets = torch.stack(out)
    return nets[0] if unbatched else nets


def rounding_bound(
    control_points: torch.Tensor,
    matrices: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    prismatic: torch.Tensor | None = None,
    stroke: torch.Tensor | None = None,
) -> torch.Tensor:
    """Upper bound on the floating-point error of :func:`subdivide_control_points`, per box.

    First-order forward error of ``dof`` stages of 3-term sums with matrix entries that are products
    of three 3x3 factors: ``|c'_computed - c'| <= (12 dof + 12) eps (prod_j ||N_j^T||_inf) max|c|`` with
    ``N_j = |A_j| |R(m)^T| |A(h)^-1|`` elementwise (taken with a factor 2 for the second-order terms);
    ``N_j = |P| |T^-1| |P^-1|`` for a prismatic joint (``prismatic``, ``stroke`` as in :func:`interval_matrices`).

    Args:
        control_points: ``(3**dof, out)``.
        matrices: ``(dof, 3, 3)``.
        low, high: ``(B, dof)`` box bounds.

    Returns:
        ``(B,)`` a bound valid for every coordinate of every control point of the box.
    """
    lo, hi, _ = _boxes(low, high, prismatic)
    dof = lo.shape[-1]
    n = matrices.abs().to(lo) @ _rotation((hi + lo) / 2).abs().transpose(-1, -2) @ _bezier_inverse((hi - lo) / 2).abs()
    if prismatic is not None:
        if stroke is None:
            raise ValueError("rounding_bound needs the strokes of the prismatic joints (stroke=)")
        t_inv = polynomial_box_to_stroke(lo, hi, stroke.to(lo)).abs()
        n_p = matrices.abs().to(lo) @ t_inv @ bernstein_inverse(dtype=lo.dtype, device=lo.device).abs()
        n = torch.where(prismatic.to(lo.device)[:, None, None], n_p, n)
    norms = n.sum(-2).amax(-1).prod(-1)  # (B,) prod_j ||N_j^T||_inf: c'_l = sum_i M[i, l] c_i sums a column
    eps = torch.finfo(control_points.dtype).eps
    return 2 * (12 * dof + 12) * eps * norms * control_points.abs().max().to(lo)
