"""Subdivision IK: all joint configurations in a box whose KBM position reaches a target.

Thesis ch. 3 (subdivision / convex-hull property, Fig. 3.10). The model's control net is re-expressed
on boxes of joint angles (:mod:`kbm_torch.basis.subdivision`); the image of a box lies in the convex
hull of its net, so a box whose net provably misses the ball ``B(target, tolerance)`` holds no
solution and is pruned. The remaining boxes are bisected (widest joint relative to the resolution)
level by level, every level batched as tensor computations over all its boxes (in bounded chunks),
until they reach the resolution. A child's net comes from its parent's by one joint axis of the de
Casteljau split (:func:`~kbm_torch.basis.subdivision.bisect_control_points`), a convex combination.
A damped Gauss-Newton (Levenberg-Marquardt) on the net from every surviving box's centre, clamped to
the start box, refines the solutions; duplicates are merged.

The exclusion test and the nets are in :mod:`.nets`; refinement and merging in :mod:`._refine`.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from .. import basis
from .._chunks import CHUNK_ELEMENTS as _CHUNK_ELEMENTS
from .._chunks import chunk_rows
from .._typing import ArrayLike
from ..basis.subdivision import bisect_control_points_stacked, rounding_bound, subdivide_control_points
from ..exceptions import IncompleteSubdivisionWarning
from ._refine import MERGE_DISTANCE, _merge, _refine
from .nets import _excluded, _part_setup, joint_kinds, part_position_net, position_columns, position_net

if TYPE_CHECKING:
    from ..models.kbm import KBM
    from .nets import ComposedKBM

# Start boxes are cut into equal pieces no wider than this: the box basis needs width < pi, and a
# quarter circle keeps the net's middle points close (their distance grows like 1 / cos(width / 2)).
START_WIDTH = math.pi / 2
# Bound on the elements of the nets computed at once: the package's one chunk size (64 MiB of float64).
CHUNK_ELEMENTS = _CHUNK_ELEMENTS
# Nets kept from one level to the next (children then cost one joint axis, not dof): 2**24 float64 = 128 MiB.
NET_BUDGET = 2**24
# A joint whose limits coincide (locked) gets a box of this half-width around its value.
LOCKED_HALF_WIDTH = 1e-9


@dataclass
class SubdivisionResult:
    """Outcome of :func:`subdivision_ik`.

    Attributes:
        boxes: ``(K, dof, 2)`` ``[low, high]`` of the boxes that survived (at the resolution unless
            ``truncated``). Every joint configuration of the start box whose model position is within
            ``tolerance`` of the target lies in one of them.
        solutions: ``(S, dof)`` refined configurations, duplicates merged, each reproducing the target
            to ``tolerance`` (empty when ``refine=False``).
        solution_errors: ``(S,)`` their position errors on the model, metres.
        n_evaluated: control nets computed (boxes tested).
        n_levels: bisection levels after the start boxes.
        time_s: wall-clock time of the call.
        truncated: ``max_boxes`` stopped the recursion (an :class:`IncompleteSubdivisionWarning` was issued).
    """

    boxes: torch.Tensor
    solutions: torch.Tensor
    solution_errors: torch.Tensor
    n_evaluated: int
    n_levels: int
    time_s: float
    truncated: bool


def subdivision_ik(
    model: KBM,
    target: ArrayLike,
    *,
    low: ArrayLike | None = None,
    high: ArrayLike | None = None,
    tolerance: float = 1e-3,
    resolution: ArrayLike = math.radians(2),
    max_boxes: int = 200_000,
    refine: bool = True,
    columns: Sequence[int] | None = None,
    merge_distance: float | None = None,
    max_iter: int = 50,
    steps: int = 4,
) -> SubdivisionResult:
    """All joint configurations in a box whose KBM position is within ``tolerance`` of a target.

    Args:
        model: a fitted :class:`~kbm_torch.KBM` with 3 outputs (positions) or 12 (``[R | p]``; the
            position columns 3, 7, 11 are used), or another width with ``columns``. Prismatic joints
            (``joint_types``) are subdivided in their polynomial Bernstein basis; their bounds,
            resolution and merge distance are in metres.
        target: ``(3,)`` position, metres.
        low, high: start box, scalars or ``(dof,)`` radians, ``low < high``; default
            ``model.joint_limits`` when the model has them (a locked joint, lower = upper, gets a box of
            half-width 1e-9 rad), else ``[-pi, pi]`` per joint. Joints wider than pi/2 are first cut
            into equal pieces (the box basis needs width < pi).
        tolerance: radius of the target ball, metres (>= 0).
        resolution: largest box width to subdivide to, radians, scalar or ``(dof,)``.
        max_boxes: most boxes kept in one level; beyond it the recursion stops (``truncated``).
        refine: run the damped Gauss-Newton from every surviving box's centre.
        columns: position outputs of the model (see :func:`position_net`).
        merge_distance: solutions closer than this (max-norm of wrapped joint differences, radians)
            are merged; default ``MERGE_DISTANCE`` (1e-5): distinct isolated solutions stay apart. For a
            redundant arm (a solution manifold: about one solution per box) pass about the resolution
            to thin the samples.
        max_iter: Gauss-Newton iterations.
        steps: Frank-Wolfe refinements of the separating direction per box (0: centroid only;
            -1: the bounding box test only).

    Returns:
        A :class:`SubdivisionResult`; tensors in the model's dtype and device.

    Example:
        >>> import torch
        >>> from kbm_torch import KBM
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(3, dtype=torch.float64)
        >>> model = KBM(3, 3, dtype=torch.float64).init_from(arm.position)
        >>> theta = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
        >>> res = subdivision_ik(model, arm.position(theta), resolution=0.1)
        >>> bool((res.solution_errors < 1e-9).all())
        True
    """
    cp, mats = position_net(model, columns)
    kinds = joint_kinds(model)  # prismatic joints: polynomial box bases (kbm_torch.basis.joint_types)
    cols = position_columns(model.control_points.shape[1], columns)
    like = model.control_points
    dof = mats.shape[0]
    x = _target(target, cp.device)
    if low is None and high is None:
        low, high = _limits(getattr(model, "joint_limits", None), slice(0, dof))

    def error(theta):
        with torch.no_grad():
            return (model.predict(theta.to(like))[..., cols] - x.to(like)).norm(dim=-1)

    return _solve(
        cp,
        mats,
        x,
        low,
        high,
        dof,
        error,
        like,
        tolerance,
        resolution,
        max_boxes,
        refine,
        merge_distance,
        max_iter,
        steps,
        kinds,
    )


def subdivision_ik_part(
    composed: ComposedKBM,
    part_index: int,
    theta_other: ArrayLike,
    target_position: ArrayLike,
    *,
    low: ArrayLike | None = None,
    high: ArrayLike | None = None,
    tolerance: float = 1e-3,
    resolution: ArrayLike = math.radians(2),
    max_boxes: int = 200_000,
    refine: bool = True,
    merge_distance: float | None = None,
    max_iter: int = 50,
    steps: int = 4,
) -> SubdivisionResult:
    """Subdivision IK on one part of a :class:`~kbm_torch.decomposition.ComposedKBM`, the other parts fixed.

    The net is :func:`part_position_net` (thesis ch. 5.3, eq. 5.9): exact for exactly learned parts;
    otherwise the exclusion bound is on the raw (unprojected) features of part ``part_index``. Solutions
    are kept only when the composite itself (:meth:`ComposedKBM.position`, projected) reproduces the
    target to ``tolerance``.

    Args:
        composed: a fitted ``ComposedKBM`` with KBM parts.
        part_index: the part whose joints are solved for (negative counts from the end).
        theta_other: ``(dof - d_i,)`` the other parts' joints in order (or ``(dof,)``, part i's entries ignored).
        target_position: ``(3,)`` metres.
        low, high: start box of the part's joints; default the composite's ``joint_limits`` of
            those joints when it has them, else ``[-pi, pi]``.
        tolerance, resolution, max_boxes, refine, merge_distance, max_iter, steps: as in
            :func:`subdivision_ik`.

    Returns:
        A :class:`SubdivisionResult` over the part's ``d_i`` joints.
    """
    part, sl, full = _part_setup(composed, part_index, theta_other)
    x = _target(target_position, composed.reference.device)
    cp, mats = part_position_net(composed, part_index, full)
    if low is None and high is None:
        low, high = _limits(getattr(composed, "joint_limits", None), sl)

    def error(theta):
        t = full.expand(theta.shape[0], -1).clone()
        t[:, sl] = theta.to(t)
        with torch.no_grad():
            return (composed.position(t) - x.to(t)).norm(dim=-1)

    return _solve(
        cp,
        mats,
        x,
        low,
        high,
        mats.shape[0],
        error,
        composed.reference,
        tolerance,
        resolution,
        max_boxes,
        refine,
        merge_distance,
        max_iter,
        steps,
        joint_kinds(part),
    )


def _target(target, device) -> torch.Tensor:
    x = torch.as_tensor(target)
    if not x.is_floating_point():
        x = x.double()
    if x.shape != (3,):
        raise ValueError(f"expected target of shape (3,) (an end-effector position in metres), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"target must be finite, got {x.tolist()}")
    return x.detach().to(dtype=torch.float64, device=device)


def _check_options(tolerance, resolution, max_boxes, merge_distance, max_iter, steps, dof, like):
    number = isinstance(tolerance, (int, float)) and not isinstance(tolerance, bool)
    if not (number and math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"expected tolerance as a finite number >= 0 (metres), got {tolerance!r}")
    res = torch.as_tensor(resolution, dtype=torch.float64, device=like.device).flatten()
    if res.numel() == 1:
        res = res.expand(dof)
    if res.numel() != dof or not bool(torch.isfinite(res).all() & (res > 0).all()):
        raise ValueError(f"expected resolution as a number > 0 or {dof} of them (radians), got {resolution!r}")
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, int) or max_boxes < 1:
        raise ValueError(f"expected max_boxes as an int >= 1, got {max_boxes!r}")
    if merge_distance is not None and not (merge_distance >= 0):
        raise ValueError(f"expected merge_distance >= 0 (radians) or None, got {merge_distance!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
        raise ValueError(f"expected max_iter as an int >= 0, got {max_iter!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < -1:
        raise ValueError(f"expected steps as an int >= -1, got {steps!r}")
    return res


def _limits(limits, sl: slice):
    """Default start box from a model's ``joint_limits (dof, 2)`` (None: ``[-pi, pi]``); locked
    joints (lower = upper) are widened by LOCKED_HALF_WIDTH on each side."""
    if limits is None:
        return None, None
    lim = torch.as_tensor(limits).detach().to(torch.float64)[sl]
    locked = lim[:, 0] >= lim[:, 1]
    lo = torch.where(locked, lim[:, 0] - LOCKED_HALF_WIDTH, lim[:, 0])
    hi = torch.where(locked, lim[:, 0] + LOCKED_HALF_WIDTH, lim[:, 1])
    return lo, hi


def _start_box(low, high, dof: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    def bound(v, default, name):
        t = torch.as_tensor(default if v is None else v, dtype=torch.float64, device=device).flatten()
        if t.numel() == 1:
            t = t.expand(dof)
        if t.numel() != dof:
            raise ValueError(f"expected {name} as a scalar or {dof} joint angles (radians), got {t.numel()} values")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got {t.tolist()}")
        return t.clone()

    lo, hi = bound(low, -math.pi, "low"), bound(high, math.pi, "high")
    if bool((lo >= hi).any()):
        raise ValueError(f"need low < high for every joint, got low={lo.tolist()}, high={hi.tolist()}")
    return lo, hi


def _split_start(lo: torch.Tensor, hi: torch.Tensor):
    """Cut each joint into the fewest equal pieces of width <= START_WIDTH.

    Returns:
        ``low, high (B0, dof)`` and the pieces' common widths ``(dof,)``.
    """
    pieces = [max(1, math.ceil(float(b - a) / START_WIDTH - 1e-12)) for a, b in zip(lo, hi)]
    edges = [
        torch.linspace(float(a), float(b), n + 1, dtype=lo.dtype, device=lo.device) for a, b, n in zip(lo, hi, pieces)
    ]
    grids = torch.meshgrid(*[torch.arange(n, device=lo.device) for n in pieces], indexing="ij")
    idx = torch.stack([g.reshape(-1) for g in grids], dim=1)  # (B0, dof)
    low = torch.stack([edges[j][idx[:, j]] for j in range(lo.shape[0])], dim=1)
    high = torch.stack([edges[j][idx[:, j] + 1] for j in range(lo.shape[0])], dim=1)
    return low, high, (hi - lo) / torch.tensor(pieces, dtype=lo.dtype, device=lo.device)


class _Survivors:
    """Boxes kept by a level: bounds, and their nets and rounding allowances while they fit NET_BUDGET."""

    def __init__(self, points: int) -> None:
        self.points, self.size = points, 0
        self.low: list[torch.Tensor] = []
        self.high: list[torch.Tensor] = []
        self.nets: list[torch.Tensor] | None = []
        self.margin: list[torch.Tensor] = []
        self.scale: list[torch.Tensor] = []

    def add(
        self,
        low: torch.Tensor,
        high: torch.Tensor,
        nets: torch.Tensor,
        margin: torch.Tensor,
        keep: torch.Tensor,
        scale: torch.Tensor,
    ) -> None:
        self.low.append(low[keep])
        self.high.append(high[keep])
        self.margin.append(margin[keep])
        self.scale.append(scale[keep])
        self.size += int(keep.sum()) * self.points * 3
        if self.nets is not None and self.size <= NET_BUDGET:
            self.nets.append(nets[keep])
        else:
            self.nets = None  # too many to keep: the next level computes them from the root

    def result(
        self, dof: int, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor]:
        cat = lambda xs, shape: torch.cat(xs) if xs else like.new_zeros(shape)  # noqa: E731
        low, high = cat(self.low, (0, dof)), cat(self.high, (0, dof))
        nets = None if self.nets is None else cat(self.nets, (0, self.points, 3))
        return low, high, nets, cat(self.margin, (0,)), cat(self.scale, (0,))


def _chunk(points: int) -> int:
    return chunk_rows(points * 3 * 2, elements=CHUNK_ELEMENTS)


def _start_level(cp, mats, x, low, high, tolerance, steps, kinds):
    """Nets of the start boxes from the root (:func:`subdivide_control_points`), tested."""
    kept = _Survivors(cp.shape[0])
    step = _chunk(cp.shape[0])
    for s in range(0, low.shape[0], step):
        lo, hi = low[s : s + step], high[s : s + step]
        nets, margin = (
            subdivide_control_points(cp, mats, lo, hi, *kinds),
            rounding_bound(cp, mats, lo, hi, *kinds),
        )  # (b, P, 3), (b,)
        out, scale = _excluded(nets, x, tolerance, margin, steps)
        kept.add(lo, hi, nets, margin, ~out, scale)
    return kept.result(mats.shape[0], cp)


def _next_level(cp, mats, x, parents, joint: int, half: float, tolerance, steps, kinds):
    """Bisect every parent along ``joint`` (half-width ``half`` there) and test the halves."""
    low, high, nets, margin, scale = parents
    kept = _Survivors(cp.shape[0])
    step = _chunk(cp.shape[0]) // 2 or 1
    eps = torch.finfo(cp.dtype).eps
    for s in range(0, low.shape[0], step):
        lo, hi = low[s : s + step], high[s : s + step]
        mid = (lo[:, joint] + hi[:, joint]) / 2
        hi_a, lo_b = hi.clone(), lo.clone()
        hi_a[:, joint] = mid
        lo_b[:, joint] = mid  # the halves share one float mid: no gap between them
        c_lo, c_hi = torch.cat((lo, lo_b)), torch.cat((hi_a, hi))
        if nets is not None:  # the split is a convex combination: the error grows by a few ulp only
            prismatic = kinds[0] is not None and bool(kinds[0][joint])
            child = bisect_control_points_stacked(nets[s : s + step], joint, half, prismatic)  # (2b, P, 3)
            c_margin = (margin[s : s + step] + 8 * eps * scale[s : s + step]).repeat(2)
        else:
            child = subdivide_control_points(cp, mats, c_lo, c_hi, *kinds)
            c_margin = rounding_bound(cp, mats, c_lo, c_hi, *kinds)
        out, c_scale = _excluded(child, x, tolerance, c_margin, steps)
        kept.add(c_lo, c_hi, child, c_margin, ~out, c_scale)
    return kept.result(mats.shape[0], cp)


def _edge_allowance(cp, mats, lo, hi, kinds=(None, None)) -> float:
    """Position change allowed for box bounds that are off the nets' exact intervals by rounding.

    ``|d b / d theta_j| <= sum_l |w_l|`` with ``w`` the model's trigonometric coefficients
    (``b = sum_l w_l prod_j t_{l_j}(theta_j)``, every ``|d t / d theta| <= 1``); bounds are within
    64 ulp of the exact intervals (one rounding of each midpoint per level). A prismatic joint's
    features ``(1, s, s**2)`` are bounded by ``F = max(1, S**2)`` and their derivatives by
    ``max(1, 2 S) / half_width`` on the box (``S = max |s|``): the bound takes their products.
    """
    w = basis.kron_apply(mats.transpose(1, 2), cp)  # (3**dof, 3): c in the per-joint feature product basis
    lipschitz = float(w.norm(dim=-1).sum())
    prismatic, stroke = kinds
    if prismatic is not None:
        half = (stroke[:, 1] - stroke[:, 0]) / 2
        s_max = torch.maximum(
            basis.joint_types.stroke_coordinate(lo, stroke).abs(), basis.joint_types.stroke_coordinate(hi, stroke).abs()
        )  # (dof,)
        feat = torch.where(prismatic, torch.clamp(s_max**2, min=1.0), torch.ones_like(s_max))
        deriv = torch.where(prismatic, torch.clamp(2 * s_max, min=1.0) / half, torch.ones_like(s_max))
        lipschitz *= float(feat.prod()) * float(deriv.max())
    angle = 64 * torch.finfo(cp.dtype).eps * max(float(lo.abs().max()), float(hi.abs().max()), 1.0)
    return mats.shape[0] * angle * lipschitz


def _search(cp, mats, x, lo, hi, tolerance, res, max_boxes, steps, kinds=(None, None)):
    """Bisect and prune level by level; returns surviving ``low, high (K, dof)``, nets evaluated,
    levels, truncated. All boxes of a level share their widths, so one joint is bisected per level:
    the widest relative to the resolution."""
    low, high, width = _split_start(lo, hi)
    n_eval, levels, truncated = low.shape[0], 0, False
    tolerance = tolerance + _edge_allowance(cp, mats, lo, hi, kinds)
    boxes = _start_level(cp, mats, x, low, high, tolerance, steps, kinds)
    while boxes[0].shape[0] > 0:
        ratio = width / res  # (dof,)
        if not bool((ratio > 1).any()):
            break
        if 2 * boxes[0].shape[0] > max_boxes:
            truncated = True
            break
        j = int(ratio.argmax())
        n_eval += 2 * boxes[0].shape[0]
        boxes = _next_level(cp, mats, x, boxes, j, float(width[j]) / 2, tolerance, steps, kinds)
        width[j] = width[j] / 2
        levels += 1
    return boxes[0], boxes[1], n_eval, levels, truncated


def _solve(
    cp,
    mats,
    x,
    low,
    high,
    dof,
    error,
    like,
    tolerance,
    resolution,
    max_boxes,
    refine,
    merge_distance,
    max_iter,
    steps,
    kinds=(None, None),
):
    """Validate the options, search, refine, merge and package a :class:`SubdivisionResult`.

    ``cp (3**dof, 3)`` and ``mats (dof, 3, 3)`` are the float64 position net; ``error(theta (S, dof))``
    the model's own position error ``(S,)`` of the refined solutions; ``like`` sets the output dtype/device.
    """
    t0 = time.perf_counter()
    res = _check_options(tolerance, resolution, max_boxes, merge_distance, max_iter, steps, dof, cp)
    lo, hi = _start_box(low, high, dof, cp.device)
    b_lo, b_hi, n_eval, levels, truncated = _search(cp, mats, x, lo, hi, float(tolerance), res, max_boxes, steps, kinds)
    if truncated:
        warnings.warn(
            f"subdivision stopped at {b_lo.shape[0]} boxes (max_boxes={max_boxes}) before the resolution: the boxes "
            "still cover every solution but are coarser, and refinement may miss solutions; raise max_boxes, "
            "coarsen the resolution or shrink the start box",
            IncompleteSubdivisionWarning,
            stacklevel=3,
        )
    solutions = torch.zeros(0, dof, dtype=torch.float64, device=cp.device)
    errors = torch.zeros(0, dtype=torch.float64, device=cp.device)
    if refine and b_lo.shape[0] > 0:
        # Clamped to the start box, not to each small box: a box can survive next to a solution
        # without holding one (the hull is larger than the image), and clamping there would stall
        # the iteration on the box's face; from a start this close it converges to that solution.
        lower, upper = lo.expand_as(b_lo), hi.expand_as(b_hi)
        theta, err = _refine(cp, mats, x, (b_lo + b_hi) / 2, lower, upper, max_iter, kinds)
        good = err <= tolerance
        theta, err = theta[good], err[good]
        if theta.shape[0] > 0:
            dist = MERGE_DISTANCE if merge_distance is None else float(merge_distance)
            theta = theta[_merge(theta, err, dist, kinds[0])]
            check = error(theta).double()  # the model's own error (composite: projected)
            solutions, errors = theta[check <= tolerance], check[check <= tolerance]
    boxes = torch.stack((b_lo, b_hi), dim=-1)  # (K, dof, 2)
    kw = dict(dtype=like.dtype, device=like.device)
    return SubdivisionResult(
        boxes=boxes.to(**kw),
        solutions=solutions.to(**kw),
        solution_errors=errors.to(**kw),
        n_evaluated=int(n_eval),
        n_levels=int(levels),
        time_s=time.perf_counter() - t0,
        truncated=truncated,
    )
