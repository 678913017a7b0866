"""Position control nets of a KBM (and of one part of a ComposedKBM) and the sound test that a
net's convex hull misses a ball, for subdivision IK (:mod:`.subdivision`).

Exclusion test (sound; net points ``c_l``, target ``x``, tolerance ``eps``, rounding allowance ``r``):

1. bounding box: prune when the Euclidean distance from ``x`` to the axis-aligned box of the net
   exceeds ``eps + r``. The hull lies inside that box, so every model output of the joint box is
   farther than ``eps`` from ``x``.
2. separating direction: for a unit ``d`` prune when ``max_l <c_l - x, d> < -(eps + r)``. Then every
   point ``y`` of the hull has ``<y - x, d> < -eps`` (a convex combination keeps the bound), so
   ``|y - x| >= |<y - x, d>| > eps``. Any unit ``d`` gives a valid test; ``d`` points from the current
   Frank-Wolfe estimate ``y_k`` of the hull point nearest to ``x`` (start: the net's centroid) towards
   ``x``. The support point ``argmax_l <c_l, d>`` of each test is the next Frank-Wolfe vertex, so
   every extra step costs one pass over the net; as the steps grow the test becomes exact for the hull
   (separating hyperplane theorem: the hull misses the ball iff some ``d`` separates them).

``r`` bounds the rounding of the net (:func:`~kbm_torch.basis.subdivision.rounding_bound`, plus a few
ulp per bisection), of the test itself, and of the box bounds (floats within a few ulp of the exact
dyadic intervals the nets describe: that many radians times the model's Lipschitz bound, the sum of
the norms of its trigonometric coefficients). The guarantee is for the model: for a model fitted
exactly to a robot (any revolute chain's positions are in the KBM space) it is a guarantee for the
robot up to the fit's error.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch

from .._typing import ArrayLike
from ..models.kbm import NotFittedError
from ..transforms import POSITION_FEATURES

if TYPE_CHECKING:
    from ..models.kbm import KBM

    # a kbm_torch.decomposition.ComposedKBM: not imported for the type checker, whose files stop at
    # kbm_torch/{basis,solvers,models,robots,ik} (following the import would check the decomposition too)
    ComposedKBM = Any


def net_excludes_ball(
    nets: torch.Tensor, target: torch.Tensor, tolerance: float, *, margin: torch.Tensor | float = 0.0, steps: int = 4
) -> torch.Tensor:
    """Whether each net's convex hull provably misses the ball ``B(target, tolerance)`` (module docstring).

    Args:
        nets: ``(B, P, 3)`` control points of the boxes.
        target: ``(3,)``.
        tolerance: ball radius >= 0.
        margin: ``(B,)`` or scalar extra allowance (rounding), added to ``tolerance``.
        steps: Frank-Wolfe refinements of the separating direction after the centroid's.

    Returns:
        ``(B,)`` bool: True only where no point of the hull is within ``tolerance`` of ``target``.
    """
    return _excluded(nets, target, tolerance, margin, steps)[0]


def _excluded(nets, target, tolerance, margin, steps) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`net_excludes_ball` and each net's ``max |c|`` ``(B,)`` (for the next level's rounding allowance)."""
    x = target.to(nets)
    lower, upper = nets.amin(1), nets.amax(1)  # (B, 3)
    scale = torch.maximum(lower.abs(), upper.abs()).amax(-1)  # (B,) max |c|
    # rounding of the test itself: differences and 3-term dot products of numbers below `size`
    size = scale + x.abs().max()
    slack = torch.as_tensor(margin, dtype=nets.dtype, device=nets.device) + 8 * torch.finfo(nets.dtype).eps * size
    limit = tolerance + slack  # (B,)
    gap = torch.clamp(lower - x, min=0) + torch.clamp(x - upper, min=0)  # (B, 3) per-axis distance to the AABB
    out = gap.norm(dim=-1) > limit  # test 1
    live = (~out).nonzero().squeeze(1)
    if steps < 0 or live.numel() == 0:
        return out, scale
    # Frank-Wolfe on min |y - x| over the hull; y starts at the centroid. Rows leave the active set
    # when pruned or when y itself (a hull point) is within the limit: such a box is never pruned.
    c = nets if live.numel() == nets.shape[0] else nets[live]  # (L, P, 3)
    lim = limit.expand(nets.shape[0])[live]
    y = c.mean(1) - x  # (L, 3) relative to the target
    active = torch.ones_like(lim, dtype=torch.bool)
    tiny = torch.finfo(nets.dtype).tiny
    rows = torch.arange(c.shape[0], device=c.device)
    for _ in range(steps + 1):
        dist = y.norm(dim=-1)
        active &= dist > lim
        if 2 * int(active.sum()) < active.shape[0]:  # compact when most rows are done
            keep = active
            c, y, lim, live, dist, active = c[keep], y[keep], lim[keep], live[keep], dist[keep], active[keep]
            rows = torch.arange(c.shape[0], device=c.device)
        if live.numel() == 0:
            break
        d = -y / dist[:, None].clamp_min(tiny)  # (L, 3) unit, towards x
        proj = torch.bmm(c, d[:, :, None])[:, :, 0] - (x * d).sum(-1, keepdim=True)  # (L, P) <c_l - x, d>
        arg = proj.argmax(dim=1)  # (L,) (Tensor.max(dim) with indices is ~100x slower on some CPU builds)
        hit = active & (proj[rows, arg] < -lim)  # test 2
        out[live[hit]] = True
        active &= ~hit
        step = c[rows, arg] - x - y  # towards the Frank-Wolfe vertex, the support point
        gamma = (-(y * step).sum(-1) / (step * step).sum(-1).clamp_min(tiny)).clamp(0, 1)  # exact line search
        y = y + gamma[:, None] * step
    return out, scale


# ----------------------------------------------------------------------------- position nets
def position_net(model: KBM, columns: Sequence[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The 3-output net of a KBM's positions: ``(3**dof, 3)`` control points and ``(dof, 3, 3)`` maps, float64.

    Args:
        model: a fitted :class:`~kbm_torch.KBM` with 3 outputs (positions) or 12 (rows of ``[R | p]``:
            columns 3, 7, 11), or any width with ``columns``.
        columns: three output indices holding x, y, z; None picks them from ``out_features``.
    """
    cp, mats = _kbm_buffers(model)
    return cp[:, position_columns(cp.shape[1], columns)], mats


def _kbm_buffers(model) -> tuple[torch.Tensor, torch.Tensor]:
    """A fitted KBM's ``control_points (3**dof, out)`` and ``matrices (dof, 3, 3)``, float64, detached."""
    cp = getattr(model, "control_points", None)
    mats = getattr(model, "matrices", None)
    if not isinstance(cp, torch.Tensor) or not isinstance(mats, torch.Tensor):
        raise TypeError(
            f"expected a KBM (control_points and matrices), got {type(model).__name__}; for a ComposedKBM use "
            "subdivision_ik_part"
        )
    if not bool(getattr(model, "fitted", True)):
        raise NotFittedError("KBM is not fitted yet: call fit(), partial_fit(), init_linear() or init_from() first")
    return cp.detach().double(), mats.detach().double()


def joint_kinds(model: KBM) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """A KBM's ``prismatic (dof,)`` mask and ``stroke (dof, 2)`` (float64), or ``(None, None)`` when all
    its joints are revolute (:mod:`kbm_torch.basis.joint_types`)."""
    if not getattr(model, "has_prismatic", False):
        return None, None
    return model.prismatic.detach(), model.stroke.detach().double()


def position_columns(out: int, columns: Sequence[int] | None = None) -> list[int]:
    """The three output indices holding x, y, z: ``columns``, or from ``out`` (3: 0, 1, 2; 12: 3, 7, 11)."""
    if columns is None:
        if out == 3:
            return [0, 1, 2]
        if out == 12:
            return list(POSITION_FEATURES)
        raise ValueError(
            f"cannot tell the position outputs of a KBM with {out} outputs: expected 3 (positions) or 12 "
            "(rows of [R | p]); pass columns=(ix, iy, iz)"
        )
    columns = list(columns)
    if len(columns) != 3 or any(isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < out for c in columns):
        raise ValueError(f"expected columns as three output indices in [0, {out}), got {columns!r}")
    return columns


def part_position_net(
    composed: ComposedKBM, part_index: int, theta_other: ArrayLike
) -> tuple[torch.Tensor, torch.Tensor]:
    """End position of a :class:`~kbm_torch.decomposition.ComposedKBM` as a 3-output net of one part.

    With the other parts fixed (thesis eq. 5.9) the end position is
    ``P L_i F_i(theta_i) R_i S e_4``: prefix ``P`` (parts before i), gauges ``L_i, R_i``, suffix ``S``
    (parts after i) and ``F_i`` the part's raw ``[R | p]`` (unprojected). With ``v = R_i S e_4`` and
    ``Q = P L_i`` that is ``Q[:3, :3] F_i v + Q[:3, 3]``, linear in the part's 12 features, so its
    control points are ``Q[:3, :3] (C_l v) + Q[:3, 3]`` (``C_l`` the part's control point as 3x4).

    The composite itself projects ``F_i``'s rotation onto SO(3); for a part learned exactly (a rotation
    already) the projection is the identity and the net is the composite's. Otherwise the net bounds
    the positions of the raw features, not of the projected composite.

    Args:
        composed: a fitted ``ComposedKBM`` whose part ``part_index`` is a 12-output KBM.
        part_index: which part's joints are free (negative counts from the end).
        theta_other: ``(dof - d_i,)`` the other parts' joints in order, or ``(dof,)`` (part i's entries ignored).

    Returns:
        ``(3**d_i, 3)`` control points and ``(d_i, 3, 3)`` per-joint maps, float64.
    """
    part, sl, full = _part_setup(composed, part_index, theta_other)
    i = _part_number(composed, part_index)
    cp12, mats = _kbm_buffers(part)
    with torch.no_grad():
        poses = [p.double() for p in composed.part_poses(full)]  # list of (4, 4)
    eye = torch.eye(4, dtype=torch.float64, device=cp12.device)
    prefix, suffix = eye, eye
    for p in poses[:i]:
        prefix = prefix @ p
    for p in poses[i + 1 :]:
        suffix = suffix @ p
    q = prefix @ composed.gauge_left[i].double()  # (4, 4)
    v = (composed.gauge_right[i].double() @ suffix)[:, 3]  # (4,) homogeneous, last entry 1
    local = cp12.reshape(-1, 3, 4) @ v  # (P, 3) = C_l v
    return local @ q[:3, :3].T + q[:3, 3], mats


def _part_number(composed, part_index) -> int:
    m = getattr(composed, "n_parts", None)
    if m is None or not hasattr(composed, "parts"):
        raise TypeError(f"expected a ComposedKBM, got {type(composed).__name__}")
    if isinstance(part_index, bool) or not isinstance(part_index, int) or not -m <= part_index < m:
        raise ValueError(f"expected part_index as an int in [{-m}, {m}) for {m} parts, got {part_index!r}")
    return part_index % m


def _part_setup(composed, part_index, theta_other):
    i = _part_number(composed, part_index)
    sl = composed.slices[i]
    part = composed.parts[i]
    if not isinstance(getattr(part, "control_points", None), torch.Tensor) or part.control_points.shape[1] != 12:
        raise TypeError(
            f"part {i} must be a 12-output KBM (the default part) for subdivision, got {type(part).__name__}"
        )
    ref = composed.reference
    t = torch.as_tensor(theta_other, dtype=ref.dtype, device=ref.device)
    d_i = sl.stop - sl.start
    if t.shape == (composed.dof,):
        full = t.clone()
    elif t.shape == (composed.dof - d_i,):
        full = torch.cat((t[: sl.start], torch.zeros(d_i, dtype=t.dtype, device=t.device), t[sl.start :]))
    else:
        raise ValueError(
            f"expected theta_other of shape ({composed.dof - d_i},) (the other parts' joints) or ({composed.dof},), "
            f"got {tuple(t.shape)}"
        )
    if not bool(torch.isfinite(t).all()):
        raise ValueError("theta_other contains NaN or inf")
    full[sl] = 0
    return part, sl, full


# ----------------------------------------------------------------------------- public solvers
