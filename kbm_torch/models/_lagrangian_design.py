"""The Lagrangian DBM's design applied without forming it: the matrix-free products of its CG solve.

Each inertia entry ``M_jk`` and the potential ``V`` is a tensor-product block of per-joint features,
so ``A w``, ``A^T r`` and ``A^T A w`` of the ``(n * dof, P)`` design cost about ``4 n P`` flops per
product, computed chunk by chunk in float64 (:class:`LagrangianDesign`), with a block preconditioner
from per-joint feature moments. Used by :meth:`~kbm_torch.models.LagrangianDBM.fit` (``solver="cg"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from .._chunks import row_slices
from ..basis.harmonic import ORDER_WIDTH, harmonic_features, harmonic_features_derivative, kron_rows
from ._dynamics_base import KINDS

if TYPE_CHECKING:
    from .dbm_lagrangian import LagrangianDBM


@dataclass(frozen=True)
class _Block:
    """One tensor-product block of the weights: an inertia entry ``M_ab`` or the potential ``V``.

    Its flat weights are a tensor over the active joints (the smallest joint least significant, as
    :func:`~kbm_torch.basis.harmonic.kron_rows`), viewed as a ``(W_high, W_low)`` matrix: ``low``
    are the first active joints, ``high`` the others, split so that both sides are ~``sqrt(size)``.
    """

    lo: int  # first weight index in the model
    full: int  # tensor size (the potential's includes its constant, which has no weight)
    potential: bool
    pairs: tuple[tuple[int, int], ...]  # (torque i, acceleration k) of an inertia entry
    low: tuple[int, ...]
    high: tuple[int, ...]
    widths: tuple[int, ...]  # per joint (1 for an inactive one)

    @property
    def size(self) -> int:
        return self.full - 1 if self.potential else self.full

    @property
    def joints(self) -> tuple[int, ...]:
        """The variants' joints: ``None``-variant first (index 0), then low, then high."""
        return self.low + self.high

    @property
    def n_low(self) -> int:
        return math.prod(self.widths[l] for l in self.low)

    @property
    def n_high(self) -> int:
        return math.prod(self.widths[l] for l in self.high)


def _split(active: Sequence[int], widths: Sequence[int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    total, low, size = math.prod(widths[l] for l in active), [], 1
    for l in active:
        if size * size >= total:
            break
        low.append(l)
        size *= widths[l]
    return tuple(low), tuple(l for l in active if l not in low)


def _blocks(dof: int, entries: Sequence[tuple[int, int, tuple[int, ...]]], offsets: Sequence[int]) -> list[_Block]:
    out = []
    for e, (a, b, orders) in enumerate(entries):
        widths = tuple(ORDER_WIDTH[o] for o in orders)
        active = [l for l, o in enumerate(orders) if o > 0]
        pairs = ((a, b), (b, a)) if a != b else ((a, b),)
        low, high = _split(active, widths)
        out.append(_Block(offsets[e], offsets[e + 1] - offsets[e], False, pairs, low, high, widths))
    widths = (ORDER_WIDTH[1],) * dof
    low, high = _split(range(dof), widths)
    out.append(_Block(offsets[-1], 3**dof, True, (), low, high, widths))
    return out


def _variants(group: Sequence[int], widths: Sequence[int], f: torch.Tensor, df: torch.Tensor) -> torch.Tensor:
    """``(n, 1 + len(group), prod widths)``: the tensor-product features of the group's joints, then
    the same with one joint's features differentiated, for each joint of the group."""
    n = f.shape[0]
    if not group:
        return torch.ones(n, 1, 1, dtype=f.dtype, device=f.device)
    parts = [f[:, l, : widths[l]] for l in group]
    out = [kron_rows(parts)]
    for i, l in enumerate(group):
        dparts = list(parts)
        dparts[i] = df[:, l, : widths[l]]
        out.append(kron_rows(dparts))
    return torch.stack(out, 1)


class _LagrangianDesign:
    """The ``(n dof, P)`` design of :meth:`LagrangianDBM.fit`, applied without being formed.

    Row ``(s, i)`` is ``_rows(...)[s, i] / scale[i]``. For every block (an inertia entry or the
    potential) a row is ``sum_v C[s, i, v] kron_v(s)``: ``v = 0`` the block's tensor-product
    features, ``v = l`` their derivative in joint ``l``, with coefficients ``C`` from ``qd, qdd``
    (the Euler-Lagrange terms of :meth:`LagrangianDBM._rows`). With the block's weights as a
    ``(W_high, W_low)`` matrix ``W`` and ``kron_v = high_v (x) low_v``, ``kron_v . w =
    high_v^T W low_v``: two matrix products per chunk and block, each way, whose cost is ``n`` times
    the block's size (not ``n dof`` times all parameters, as the dense rows). Chunks of samples
    bound the work space; float64 throughout.
    """

    def __init__(
        self,
        model: LagrangianDBM,
        q: torch.Tensor,
        qd: torch.Tensor,
        qdd: torch.Tensor,
        scale: torch.Tensor,
        *,
        elements: int = 2**24,
        kinds: Collection[str] = KINDS,
        cache_bytes: float = 0,
    ) -> None:
        self.dof, self.p, self.friction, self.width = model.dof, model.n_parameters, model.friction, model.coulomb_width
        self.kinds = frozenset(kinds)
        self.q, self.qd, self.qdd = q, qd, qdd
        self.inv_s2 = scale.pow(-2)
        self.blocks = _blocks(model.dof, model._entries, model._offsets)
        per_row = sum(
            (1 + len(b.low)) * b.n_low + (1 + len(b.high)) * b.n_high + 2 * (b.n_low + b.n_high) for b in self.blocks
        )
        self.slices = list(row_slices(q.shape[0], per_row + 4 * self.dof**2, elements=elements))
        self.work_elements = per_row * (self.slices[0].stop - self.slices[0].start) if self.slices else 0
        # the chunks' features and coefficients, kept between products when they fit cache_bytes
        kept = sum(
            (1 + len(b.low)) * b.n_low + (1 + len(b.high)) * b.n_high + self.dof * (1 + len(b.joints))
            for b in self.blocks
        )
        self.cache_elements = kept * q.shape[0]
        self._cache: dict[int, list] | None = {} if 8 * self.cache_elements <= cache_bytes else None

    def chunks(self):
        """``(slice, chunk)`` over the samples (from the cache after the first pass, when it is on)."""
        for i, s in enumerate(self.slices):
            if self._cache is None:
                yield s, self._chunk(s)
            else:
                if i not in self._cache:
                    self._cache[i] = self._chunk(s)
                yield s, self._cache[i]

    # ---- per chunk
    def _coefficients(self, b: _Block, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        n, d = qd.shape
        c = qd.new_zeros(n, d, 1 + len(b.joints))
        if b.potential:
            for v, l in enumerate(b.joints, 1):
                c[:, l, v] = 1.0 if "gravity" in self.kinds else 0.0
            return c
        for i, k in b.pairs if "inertia" in self.kinds else ():  # M qdd ...
            c[:, i, 0] += qdd[:, k]
        if "coriolis" not in self.kinds:
            return c
        a, bb = b.pairs[0]
        quad = qd[:, a] * qd[:, bb] * (1.0 if a == bb else 2.0)
        for v, l in enumerate(b.joints, 1):  # ... + (dM/dt) qd - 1/2 d(qd^T M qd)/dq
            for i, k in b.pairs:
                c[:, i, v] += qd[:, l] * qd[:, k]
            c[:, l, v] -= 0.5 * quad
        return c

    def _chunk(self, s: slice) -> list[tuple[_Block, torch.Tensor, torch.Tensor, torch.Tensor]]:
        q, qd, qdd = self.q[s], self.qd[s], self.qdd[s]
        f, df = harmonic_features(q), harmonic_features_derivative(q)
        return [
            (
                b,
                self._coefficients(b, qd, qdd),
                _variants(b.low, b.widths, f, df),
                _variants(b.high, b.widths, f, df),
            )
            for b in self.blocks
        ]

    def _block_weights(self, b: _Block, w: torch.Tensor) -> torch.Tensor:
        wb = w[b.lo : b.lo + b.size]
        if b.potential:
            wb = torch.cat([wb.new_zeros(1), wb])
        return wb.view(b.n_high, b.n_low)

    def _forward(self, chunk, s: slice, w: torch.Tensor) -> torch.Tensor:
        """Raw (unscaled) torques of the chunk, ``(n, dof)``."""
        qd = self.qd[s]
        tau = qd.new_zeros(qd.shape)
        for b, c, low, high in chunk:
            wm = self._block_weights(b, w)
            hw = high[:, 0] @ wm  # (n, W_low)
            vals = [(hw[:, None, :] * low).sum(-1)]  # variants 0 and low
            if b.high:
                lw = low[:, 0] @ wm.T  # (n, W_high)
                vals.append((lw[:, None, :] * high[:, 1:]).sum(-1))
            tau += torch.einsum("niv,nv->ni", c, torch.cat(vals, 1))
        if self.friction:
            lo = self.p - 2 * self.dof
            if "viscous" in self.kinds:
                tau += qd * w[lo : lo + self.dof]
            if "coulomb" in self.kinds:
                tau += torch.tanh(qd / self.width) * w[lo + self.dof :]
        return tau

    def _transpose(self, chunk, s: slice, r: torch.Tensor, out: torch.Tensor) -> None:
        """``out += rows_raw^T r`` for the chunk's raw rows, ``r`` of shape ``(n, dof)``."""
        for b, c, low, high in chunk:
            dv = torch.einsum("niv,ni->nv", c, r)
            nl = 1 + len(b.low)
            g = high[:, 0].T @ torch.einsum("nv,nvw->nw", dv[:, :nl], low)
            if b.high:
                g += torch.einsum("nv,nvw->nw", dv[:, nl:], high[:, 1:]).T @ low[:, 0]
            g = g.reshape(-1)
            out[b.lo : b.lo + b.size] += g[1:] if b.potential else g
        if self.friction:
            qd, lo = self.qd[s], self.p - 2 * self.dof
            out[lo : lo + self.dof] += (qd * r).sum(0)
            out[lo + self.dof :] += (torch.tanh(qd / self.width) * r).sum(0)

    # ---- the products
    def matvec(self, w: torch.Tensor) -> torch.Tensor:
        """Scaled torques ``A w``, ``(n, dof)``."""
        return torch.cat([self._forward(chunk, s, w) for s, chunk in self.chunks()]) * self.inv_s2.sqrt()

    def rmatvec(self, y: torch.Tensor) -> torch.Tensor:
        """``A^T y`` for scaled targets ``y`` of shape ``(n, dof)``."""
        out = y.new_zeros(self.p)
        for s, chunk in self.chunks():
            self._transpose(chunk, s, y[s] * self.inv_s2.sqrt(), out)
        return out

    def normal(self, w: torch.Tensor) -> torch.Tensor:
        """``A^T A w`` in one pass over the chunks."""
        out = w.new_zeros(self.p)
        for s, chunk in self.chunks():
            self._transpose(chunk, s, self._forward(chunk, s, w) * self.inv_s2, out)
        return out

    # ---- the preconditioner
    def preconditioner(self, ridge: float) -> Callable[[torch.Tensor], torch.Tensor]:
        """``r -> M^{-1} r``: per block a Kronecker-factored ``M_b = c_b (x)_j S_j + ridge I``.

        ``S_j`` is the block's second moment of joint ``j``'s features (weighted by the block's
        coefficients, with the derivative where the row has it); ``c_b`` matches ``M_b``'s trace to
        the block's exact ``trace(S^{-1} G_b)``. For independent joints (and ``qd, qdd``
        independent of ``q``) ``M_b`` is the exact diagonal block ``G_b`` of the normal matrix; for
        others a good approximation. Friction: its exact ``2 x 2`` block per joint. Two passes.
        """
        d = self.dof
        moments: list[dict[int, torch.Tensor]] = [{} for _ in self.blocks]
        fric = self.q.new_zeros(d, 2, 2)

        def weights(c: torch.Tensor) -> torch.Tensor:  # (n, V, V): sum_i C_iv C_iu / s_i^2
            return torch.einsum("niv,niu,i->nvu", c, c, self.inv_s2)

        for s in self.slices:
            q, qd, qdd = self.q[s], self.qd[s], self.qdd[s]
            f, df = harmonic_features(q), harmonic_features_derivative(q)
            for bi, b in enumerate(self.blocks):
                qs = weights(self._coefficients(b, qd, qdd))
                total = qs.sum((1, 2))
                for v, j in enumerate(b.joints, 1):
                    row = qs[:, v].sum(-1)
                    gamma = qs[:, v, v]
                    beta = row - gamma
                    alpha = total - 2 * row + gamma
                    fj, dj = f[:, j, : b.widths[j]], df[:, j, : b.widths[j]]
                    m = fj.T @ (alpha[:, None] * fj) + dj.T @ (gamma[:, None] * dj)
                    cross = fj.T @ (beta[:, None] * dj)
                    m += cross + cross.T
                    moments[bi][j] = moments[bi].get(j, 0) + m
            t = torch.stack([qd, torch.tanh(qd / self.width)], -1)  # (n, d, 2)
            fric += torch.einsum("nja,njb->jab", t, t) * self.inv_s2[:, None, None]
        eig: list[dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = []
        for mom in moments:
            e = {}
            for j, m in mom.items():
                lam, u = torch.linalg.eigh(m)
                lam = lam.clamp_min(float(lam.max()) * 1e-12 + 1e-300)
                e[j] = (lam, u, (u / lam) @ u.T)  # the pseudo-inverse
            eig.append(e)
        traces = [0.0] * len(self.blocks)
        for s in self.slices:
            q, qd, qdd = self.q[s], self.qd[s], self.qdd[s]
            f, df = harmonic_features(q), harmonic_features_derivative(q)
            for bi, b in enumerate(self.blocks):
                qs = weights(self._coefficients(b, qd, qdd))
                n, nv = qs.shape[0], qs.shape[1]
                prod = qs.new_ones(n)
                ratio_b, ratio_c = [], []
                for j in b.joints:
                    inv = eig[bi][j][2]
                    fj, dj = f[:, j, : b.widths[j]], df[:, j, : b.widths[j]]
                    a_ = ((fj @ inv) * fj).sum(-1)
                    prod = prod * a_
                    ratio_b.append(((fj @ inv) * dj).sum(-1) / a_)
                    ratio_c.append(((dj @ inv) * dj).sum(-1) / a_)
                pm = qs.new_ones(n, nv, nv)
                if b.joints:
                    rb, rc = torch.stack(ratio_b, 1), torch.stack(ratio_c, 1)
                    pm[:, 0, 1:] = rb
                    pm[:, 1:, 0] = rb
                    pm[:, 1:, 1:] = rb[:, :, None] * rb[:, None, :]
                    idx = torch.arange(1, nv, device=pm.device)
                    pm[:, idx, idx] = rc
                traces[bi] += float((qs * pm * prod[:, None, None]).sum())
        scales = [max(t / b.full, 0.0) for t, b in zip(traces, self.blocks)]
        fric_inv = torch.linalg.inv(fric + (ridge + 1e-300) * torch.eye(2, dtype=fric.dtype, device=fric.device))

        def apply(r: torch.Tensor) -> torch.Tensor:
            z = torch.empty_like(r)
            for b, e, c in zip(self.blocks, eig, scales):
                rb = r[b.lo : b.lo + b.size]
                if b.potential:
                    rb = torch.cat([rb.new_zeros(1), rb])
                joints = [l for l in range(d) if b.widths[l] > 1]  # tensor dims: the last joint first
                x = rb.view(*(b.widths[l] for l in reversed(joints))) if joints else rb
                lam = x.new_ones(())
                for k, l in enumerate(reversed(joints)):  # into the eigenbases
                    x = torch.movedim(torch.movedim(x, k, -1) @ e[l][1], -1, k)
                    lam = lam[..., None] * e[l][0] if k else e[l][0]
                x = x / (c * lam + ridge) if (c > 0 or ridge > 0) else x
                for k, l in enumerate(reversed(joints)):  # back
                    x = torch.movedim(torch.movedim(x, k, -1) @ e[l][1].T, -1, k)
                x = x.reshape(-1)
                z[b.lo : b.lo + b.size] = x[1:] if b.potential else x
            if self.friction:
                lo = self.p - 2 * d
                pair = torch.stack([r[lo : lo + d], r[lo + d :]], -1)
                zz = torch.einsum("jab,jb->ja", fric_inv, pair)
                z[lo : lo + d], z[lo + d :] = zz[:, 0], zz[:, 1]
            return z

        return apply
