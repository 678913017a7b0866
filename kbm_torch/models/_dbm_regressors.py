"""The DBM's regressors as functions of a group's blocks: rows, their product with weights, kernels,
NLMS rows, and the two batch solves over them (streamed QR / PLS-1, kernel ridge).

A :class:`Group` is the torques sharing one block layout (:mod:`~kbm_torch.models.dbm_structure`);
every function here takes it with flat ``(n, dof)`` joint states and returns tensors, touching no
model state (the estimator :class:`~kbm_torch.DBM` holds the weights and calls these).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence
from typing import TypeAlias

import torch

from .._chunks import chunk_rows, row_slices
from .._typing import Device
from ..basis.harmonic import ORDER_WIDTH, harmonic_features, kron_rows, order_matrices
from ..solvers import NormalEquations, PLSInfo, SolveInfo, StreamingQR, pls1
from ..solvers.kernel import solve_kernel
from ..solvers.normal_equations import default_rtol
from .dbm_structure import Block

# Tensor products per order tuple within one call (None: the constant).
BasisCache: TypeAlias = dict[tuple[int, ...], torch.Tensor | None]


class Group:
    """Torques that share one block layout (all of them for ``"full"``), and their columns."""

    def __init__(self, blocks: tuple[Block, ...], outputs: list[int]) -> None:
        self.blocks = blocks
        self.outputs = outputs
        self.offsets = [0]
        for b in blocks:
            self.offsets.append(self.offsets[-1] + b.size)
        self.size = self.offsets[-1]

    def select(self, kinds: Collection[str]) -> list[int]:
        """Indices of the blocks of the given kinds."""
        return [i for i, b in enumerate(self.blocks) if b.kind in kinds]

    def columns(self, blocks: Iterable[int], device: Device) -> torch.Tensor:
        """Weight rows of ``blocks``, a long tensor."""
        idx = [torch.arange(self.offsets[i], self.offsets[i + 1]) for i in blocks]
        return torch.cat(idx).to(device) if idx else torch.zeros(0, dtype=torch.long, device=device)


def joint_factors(q: torch.Tensor) -> list[torch.Tensor]:
    """Per-joint trigonometric features by order 0, 1, 2 (the weights' coordinates), each ``(n, dof, width)``."""
    f = harmonic_features(q)  # (n, dof, 5)
    return [f[..., : ORDER_WIDTH[o]] for o in range(3)]


def bezier_factors(q: torch.Tensor, alpha: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per order, the Bézier values ``b = A f`` and ``A^T b`` (the delta rule's metric), ``(n, dof, width)`` each."""
    mats = [m.to(q) for m in order_matrices(alpha.to(torch.float64))]
    bez = [torch.einsum("jkl,njl->njk", m, t) for m, t in zip(mats, joint_factors(q))]
    back = [torch.einsum("jlk,njl->njk", m, b) for m, b in zip(mats, bez)]
    return list(zip(bez, back))


def block_scalars(block: Block, qd: torch.Tensor, qdd: torch.Tensor, coulomb_width: float) -> torch.Tensor:
    """The block's scalar factor per sample, ``(n,)``: 1, ``qdd_j``, ``qd_j qd_k``, ``qd_j`` or ``tanh(qd_j / width)``."""
    if block.kind == "gravity":
        return torch.ones_like(qd[:, 0])
    if block.kind == "inertia":
        return qdd[:, block.joints[0]]
    if block.kind == "viscous":
        return qd[:, block.joints[0]]
    if block.kind == "coulomb":
        return torch.tanh(qd[:, block.joints[0]] / coulomb_width)
    j, k = block.joints
    return qd[:, j] * qd[:, k]


def tensor_basis(orders: tuple[int, ...], factors: Sequence[torch.Tensor], cache: BasisCache) -> torch.Tensor | None:
    """Per-joint tensor product of one order tuple, ``(n, size)`` (None: the constant), cached per call."""
    if orders not in cache:
        parts = [factors[o][:, l] for l, o in enumerate(orders) if o > 0]
        cache[orders] = kron_rows(parts) if parts else None
    return cache[orders]


def regressor_rows(
    group: Group, blocks: Iterable[int], q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, coulomb_width: float
) -> torch.Tensor:
    """Regressor rows of ``group`` restricted to ``blocks``: ``(n, sum of block sizes)``."""
    factors = joint_factors(q)
    cache: BasisCache = {}
    rows: list[torch.Tensor] = []
    for b in blocks:
        block = group.blocks[b]
        basis = tensor_basis(block.orders, factors, cache)
        s = block_scalars(block, qd, qdd, coulomb_width)[:, None]
        rows.append(s if basis is None else basis * s)
    return torch.cat(rows, dim=1)


def apply_weights(
    group: Group,
    blocks: Iterable[int],
    weights: torch.Tensor,
    q: torch.Tensor,
    qd: torch.Tensor,
    qdd: torch.Tensor,
    coulomb_width: float,
) -> torch.Tensor:
    """``rows @ weights`` without materialising the rows: blocks that share a basis share one product
    with their stacked weights, ``(n, outputs of the group)``."""
    factors = joint_factors(q)
    cache: BasisCache = {}
    by_orders: dict[tuple[int, ...], list[int]] = {}
    for b in blocks:
        by_orders.setdefault(group.blocks[b].orders, []).append(b)
    n = q.shape[0]
    out = q.new_zeros(n, len(group.outputs))
    for orders, members in by_orders.items():
        basis = tensor_basis(orders, factors, cache)
        w = torch.stack([weights[group.offsets[b] : group.offsets[b + 1]] for b in members], dim=1)  # (size, k, out)
        values = (
            w.sum(0, keepdim=True).expand(n, -1, -1)
            if basis is None
            else (basis @ w.reshape(w.shape[0], -1)).reshape(n, len(members), w.shape[-1])
        )
        scalars = torch.stack([block_scalars(group.blocks[b], qd, qdd, coulomb_width) for b in members], dim=1)
        out = out + (values * scalars[..., None]).sum(1)
    return out


def gram(
    group: Group, blocks: Iterable[int], xa: Sequence[torch.Tensor], xb: Sequence[torch.Tensor], coulomb_width: float
) -> torch.Tensor:
    """Gram matrix of the group's regressors between two sample sets ``(q, qd, qdd)``, ``(na, nb)``.

    The entries are products over the joints of ``1 + cos(q_l - q'_l) [+ cos 2(q_l - q'_l)]`` (the
    inner products of the trigonometric features of order 1 [2]) times the blocks' scalars: no
    features are materialised.
    """
    qa, qda, qdda = xa
    qb, qdb, qddb = xb
    by_orders: dict[tuple[int, ...], list[Block]] = {}
    for b in blocks:
        by_orders.setdefault(group.blocks[b].orders, []).append(group.blocks[b])
    c1 = torch.cos(qa.T[:, :, None] - qb.T[:, None, :])  # (dof, na, nb), contiguous per joint
    per_order = {1: 1 + c1, 2: 1 + c1 + (2 * c1 * c1 - 1)}
    k = qa.new_zeros(qa.shape[0], qb.shape[0])
    for orders, members in by_orders.items():
        sa = torch.stack([block_scalars(b, qda, qdda, coulomb_width) for b in members], dim=1)
        sb = torch.stack([block_scalars(b, qdb, qddb, coulomb_width) for b in members], dim=1)
        part = sa @ sb.T
        for l, o in enumerate(orders):
            if o > 0:
                part.mul_(per_order[o][l])
        k += part
    return k


def nlms_rows(
    group: Group, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, alpha: torch.Tensor, coulomb_width: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trig rows ``(n, P)``, NLMS directions ``K^T phi`` ``(n, P)`` and ``phi^T phi`` ``(n,)`` (``phi`` Bézier)."""
    trig = joint_factors(q)
    metric = bezier_factors(q, alpha)
    back = [m[1] for m in metric]
    caches: tuple[BasisCache, BasisCache] = ({}, {})
    rows: list[torch.Tensor] = []
    dirs: list[torch.Tensor] = []
    norm = q.new_zeros(q.shape[0])
    for block in group.blocks:
        s = block_scalars(block, qd, qdd, coulomb_width)[:, None]
        for out, factors, cache in ((rows, trig, caches[0]), (dirs, back, caches[1])):
            basis = tensor_basis(block.orders, factors, cache)
            out.append(s if basis is None else basis * s)
        sq = s[:, 0] * s[:, 0]
        for l, o in enumerate(block.orders):
            if o > 0:
                sq = sq * metric[o][0][:, l].pow(2).sum(-1)
        norm += sq
    return torch.cat(rows, 1), torch.cat(dirs, 1), norm


def trig_to_bezier(group: Group, w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """The group's weights ``(P, out)`` in the Bézier coordinates: per block ``c = kron_l A_l^{-T} w``."""
    mats = [m.to(torch.float64) for m in order_matrices(alpha.to(torch.float64))]
    parts = []
    for b, block in enumerate(group.blocks):
        c = w[group.offsets[b] : group.offsets[b + 1]]
        active = [l for l, o in enumerate(block.orders) if o > 0]
        if active:
            widths = [ORDER_WIDTH[block.orders[l]] for l in active]
            t = c.reshape(*reversed(widths), -1)  # most significant joint first
            for axis, l in enumerate(reversed(active)):
                inv_t = torch.linalg.inv(mats[block.orders[l]][l]).T
                t = torch.movedim(torch.tensordot(inv_t, t, dims=([1], [axis])), 0, axis)
            c = t.reshape(block.size, -1)
        parts.append(c)
    return torch.cat(parts)


def fit_dense(
    group: Group,
    blocks: Sequence[int],
    x: Sequence[torch.Tensor],
    y: torch.Tensor,
    ridge: float,
    method: str,
    e_max: float | None,
    coulomb_width: float,
) -> tuple[torch.Tensor, SolveInfo | PLSInfo]:
    """Weights of ``blocks`` from float64 samples ``x = (q, qd, qdd)`` and targets ``y (n, out)``.

    ``method="lstsq"``: a streamed QR factor (the DBM's designs are too ill-conditioned to square,
    :mod:`kbm_torch.solvers.streaming_qr`), ridge ``ridge * n``; ``"pls"``: PLS-1 on the normal
    equations, stopping at RMS residual ``e_max``. Chunks of at least ``P`` rows keep the QR cheap.

    Returns:
        ``w (P, out)`` and the solver's :class:`~kbm_torch.solvers.SolveInfo` / ``PLSInfo``.
    """
    p = sum(group.blocks[b].size for b in blocks)
    stats: NormalEquations | StreamingQR = (NormalEquations if method == "pls" else StreamingQR)(
        p, y.shape[1], dtype=torch.float64, device=y.device
    )
    for s in row_slices(y.shape[0], 1, elements=max(chunk_rows(p), p)):
        q, qd, qdd = (t[s] for t in x)
        stats.update(regressor_rows(group, blocks, q, qd, qdd, coulomb_width), y[s])
    if method == "pls":
        assert isinstance(stats, NormalEquations) and e_max is not None  # DBM's fit_options: e_max 0.0 by default
        return pls1(stats, e_max=e_max)
    return stats.solve(ridge * y.shape[0] if ridge else None)


def fit_kernel(
    group: Group, blocks: Sequence[int], x: Sequence[torch.Tensor], y: torch.Tensor, ridge: float, coulomb_width: float
) -> tuple[torch.Tensor, SolveInfo]:
    """Dual coefficients of ``blocks``: ``(K + ridge n I) a = y`` with the samples' Gram matrix ``K``.

    The same ridge solution as :func:`fit_dense`, through the ``n x n`` kernel (for large dof).

    Returns:
        ``a (n, out)`` and a :class:`~kbm_torch.solvers.SolveInfo` (``method="kernel"``, the RMS
        training residual, the kernel solve's ``status``).
    """
    n, p = y.shape[0], sum(group.blocks[b].size for b in blocks)
    k = y.new_zeros(n, n)
    for s in row_slices(n, n * (x[0].shape[1] + 2)):
        k[s] = gram(group, blocks, tuple(t[s] for t in x), x, coulomb_width)
    coef, info = solve_kernel(k, y, ridge=ridge * n, n_parameters=p, rtol=default_rtol(n, torch.float64), stacklevel=6)
    rms = (y - (k + k.T) / 2 @ coef).pow(2).mean(0).sqrt()  # K a, without the ridge
    solve = SolveInfo("kernel", info.rank, n, p, rms)
    solve.status = info.status  # SOLVED, or RANK_DEFICIENT after the minimum-norm fallback
    return coef, solve
