"""Consistent signs for measured quaternions of a revolute chain (``q`` and ``-q`` are one rotation).

A half-angle model (:class:`kbm_torch.models.half_angle.HalfAngleKBM`) learns the chain's quaternion
*function* ``q(theta) = C_0 r_1(theta_1) C_1 ... r_d(theta_d) C_d``, ``r_j(t) = (cos(t/2), sin(t/2) u_j)``,
which is smooth in ``theta`` and changes sign under ``theta_j -> theta_j + 2 pi``. Measured quaternions
(or quaternions converted from rotation matrices) come with arbitrary signs; before a least-squares fit
each must be turned into ``+q(theta)`` or all into ``-q(theta)``. Two exact rules relate samples ``a, b``:

1. **One joint apart.** If ``theta_a`` and ``theta_b`` differ in exactly one joint j, by ``Delta``, then
   ``q_a^* q_b = C^* r_j(Delta) C`` (C: the fixed product after joint j, up to the other joints), whose
   scalar part is the dot product: ``q_a . q_b = cos(Delta / 2)``. The sign of the measured dot, against
   ``sign(cos(Delta / 2))``, fixes the relative sign (usable while ``|cos(Delta / 2)| >= min_dot``).
2. **Close.** Changing joint j by ``Delta_j`` moves ``q`` by the angle ``|Delta_j| / 2`` on the unit
   sphere S^3, so the geodesic distance of ``q_a, q_b`` is at most ``sum_j |Delta_j| / 2``: for
   ``sum_j |Delta_j| < pi`` the true dot is positive. Used with a margin, ``sum_j |Delta_j| < max_path``
   (default ``0.9 pi``: true dot ``>= cos(0.45 pi) = 0.156``).

The samples and these edges (only those with a measured ``|dot| >= min_dot``, so noise cannot flip
them) form a graph; the signs are propagated breadth first from sample 0, taking for every new sample
its strongest edge (largest ``|dot|``) to the samples signed in the previous round. The global sign is
fixed by making sample 0's ``w >= 0``. Angles are used as given (not wrapped): ``theta`` and
``theta + 2 pi e_j`` are different samples whose quaternions have opposite signs, as the function's do.
Cost: ``O(n^2 dof)`` time, ``O(chunk n)`` memory.
"""

from __future__ import annotations

import math

import torch

from .._chunks import chunk_rows

__all__ = ["consistent_quaternion_signs"]


def consistent_quaternion_signs(
    theta: torch.Tensor, quaternions: torch.Tensor, *, max_path: float = 0.9 * math.pi, min_dot: float = 0.1
) -> torch.Tensor:
    """Flip the signs of ``quaternions`` so that they are samples of one smooth ``q(theta)`` (module docstring).

    Args:
        theta: ``(n, dof)`` joint angles (radians, not wrapped).
        quaternions: ``(n, 4)`` unit quaternions (w, x, y, z) of those configurations, any signs.
        max_path: the "close" rule's bound on ``sum_j |Delta_j|`` in radians, at most ``pi``.
        min_dot: edges need ``|measured dot| >= min_dot`` (and one-joint edges ``|cos(Delta/2)| >= min_dot``).

    Returns:
        ``(n, 4)``: each row ``+-`` the input row, consistently signed, row 0 with ``w >= 0``.

    Raises:
        ValueError: wrong shapes, ``max_path`` outside ``(0, pi]``, or a graph that does not connect every
            sample to sample 0 (then the signs are undetermined: add samples in between, e.g. a grid
            as :func:`kbm_torch.basis.half_angle_grid`, or pass consistently signed quaternions with
            ``signs="given"``).
    """
    if theta.ndim != 2 or quaternions.shape != (theta.shape[0], 4):
        raise ValueError(
            f"expected theta (n, dof) and quaternions (n, 4), got {tuple(theta.shape)} and {tuple(quaternions.shape)}"
        )
    if not 0 < max_path <= math.pi:
        raise ValueError(f"max_path must lie in (0, pi] (sum |Delta| < pi implies a positive dot), got {max_path!r}")
    n, dof = theta.shape
    if n == 0:
        return quaternions.clone()
    scale = max(1.0, float(theta.abs().max()))
    same_tol = 64 * torch.finfo(theta.dtype).eps * scale  # "equal" joint values
    sign = torch.zeros(n, dtype=quaternions.dtype, device=quaternions.device)
    sign[0] = -1.0 if float(quaternions[0, 0]) < 0 else 1.0
    frontier = torch.zeros(1, dtype=torch.long, device=theta.device)
    while frontier.numel():
        unknown = (sign == 0).nonzero().flatten()
        if unknown.numel() == 0:
            break
        best = torch.zeros(unknown.numel(), dtype=quaternions.dtype, device=quaternions.device)
        best_sign = torch.zeros_like(best)
        step = chunk_rows(unknown.numel() * dof)
        tu, qu = theta[unknown], quaternions[unknown]
        for i in range(0, frontier.numel(), step):
            f = frontier[i : i + step]
            d = tu[None] - theta[f][:, None]  # (f, u, dof)
            moved = d.abs() > same_tol
            one = moved.sum(-1) == 1
            cos_half = torch.cos((d * moved).sum(-1) / 2)  # the moved joint's cos(Delta / 2) where `one`
            close = d.abs().sum(-1) < max_path
            dot = (quaternions[f] * sign[f, None]) @ qu.T  # (f, u)
            valid = ((one & (cos_half.abs() >= min_dot)) | close) & (dot.abs() >= min_dot)
            expected = torch.where(one & ~close, torch.sign(cos_half), torch.ones_like(cos_half))
            score = torch.where(valid, dot.abs(), torch.zeros_like(dot))
            top, arg = score.max(0)
            pick = torch.gather(expected * torch.sign(dot), 0, arg[None])[0]
            better = top > best
            best = torch.where(better, top, best)
            best_sign = torch.where(better, pick, best_sign)
        found = best > 0
        sign[unknown[found]] = best_sign[found]
        frontier = unknown[found]
    missing = int((sign == 0).sum())
    if missing:
        raise ValueError(
            f"cannot give the quaternions consistent signs: {missing} of {n} samples are not linked to sample 0 by a "
            f"chain of samples that differ in one joint (by Delta with |cos(Delta/2)| >= {min_dot:g}) or lie close "
            f"(sum_j |Delta_j| < {max_path:.3g} rad) with |q_a . q_b| >= {min_dot:g}; add samples in between "
            "(e.g. kbm_torch.basis.half_angle_grid, or denser samples), or give consistently signed quaternions "
            "with signs='given'"
        )
    return quaternions * sign[:, None]
