"""Least squares by a streamed QR factorisation (no squared condition number).

The normal equations square the condition number of the design matrix. A Dynamic Bézier Map on the
thesis's ranges (|q| <= 45 deg, products of velocities) has design condition numbers near 1e7, so
``F^T F`` loses every digit in float64 while a QR factorisation keeps about nine; a KBM solved in
coordinates that stay bounded on the whole circle (exact extrapolation, see ``KBM.fit``) has
condition numbers ~1e7 too.

This accumulator keeps only the triangular factor ``[R, Q^T X; 0, S]`` of the augmented matrix
``[F, X]`` (``(P + out)`` square at most): ``torch.linalg.qr(..., mode="r")`` never forms ``Q``.
Rows are buffered into blocks of at least ``block_rows`` and each block is stacked under the
factor and refactorised (TSQR), so memory is O((P + out)^2). Factors of disjoint parts merge by
stacking them and refactorising (:meth:`merge`; across processes: all-gather :meth:`tensors`).
"""

from __future__ import annotations

import torch

from .._typing import Device, DType
from .normal_equations import SolveInfo, default_rtol, warn_rank_deficient_design, warn_underdetermined


class StreamingQR:
    """Accumulate the QR factor of the augmented design ``[F, X]`` chunk by chunk.

    Args:
        n_features: P, number of columns of F.
        n_outputs: number of columns of X.
        dtype, device: of the factor (float64 advised).
        block_rows: rows buffered before a refactorisation (default ``2 (P + out)``, at least 256):
            each refactorisation costs about that of a block of ``P + out`` fresh rows, so small
            updates (e.g. mini-batches) are collected first.

    Attributes:
        count: number of accumulated rows.

    Example:
        >>> qr = StreamingQR(3, 1, dtype=torch.float64)
        >>> f = torch.randn(10, 3, dtype=torch.float64)
        >>> _ = qr.update(f[:4], f[:4].sum(1, keepdim=True)).update(f[4:], f[4:].sum(1, keepdim=True))
        >>> w, info = qr.solve()
        >>> bool(torch.allclose(w, torch.ones(3, 1, dtype=torch.float64)))
        True
    """

    def __init__(
        self,
        n_features: int,
        n_outputs: int,
        *,
        dtype: DType = torch.float64,
        device: Device = None,
        block_rows: int | None = None,
    ) -> None:
        self._p = int(n_features)
        self._out = int(n_outputs)
        width = self._p + self._out
        self._factor = torch.zeros(0, width, dtype=dtype, device=device)
        self._pending: list[torch.Tensor] = []
        self._pending_rows = 0
        self.block_rows = max(2 * width, 256) if block_rows is None else max(1, int(block_rows))
        self.count = 0

    # ------------------------------------------------------------------ shape and factor
    @property
    def n_features(self) -> int:
        return self._p

    @property
    def n_outputs(self) -> int:
        return self._out

    @property
    def dtype(self) -> torch.dtype:
        return self._factor.dtype

    @property
    def device(self) -> torch.device:
        return self._factor.device

    @property
    def factor(self) -> torch.Tensor:
        """Upper-trapezoidal factor of ``[F, X]``, ``(k, P + out)`` with ``k <= P + out`` rows."""
        self._flush()
        return self._factor

    @property
    def r(self) -> torch.Tensor:
        """``R`` of ``F``, ``(k, P)`` (``k = min(count, P + out)``; rows beyond P are zero)."""
        return self.factor[: self._p, : self._p]

    @property
    def qty(self) -> torch.Tensor:
        """``Q^T X``, ``(k, out)``, matching :attr:`r`."""
        return self.factor[: self._p, self._p :]

    # ------------------------------------------------------------------ accumulation
    def update(self, features: torch.Tensor, targets: torch.Tensor) -> StreamingQR:
        """Add a chunk of rows; returns ``self``.

        Args:
            features: ``(n, P)``.
            targets: ``(n, out)``.
        """
        if features.shape[-1] != self._p or targets.shape[-1] != self._out or features.shape[0] != targets.shape[0]:
            raise ValueError(
                f"expected features (n, {self._p}) and targets (n, {self._out}), "
                f"got {tuple(features.shape)} and {tuple(targets.shape)}"
            )
        rows = torch.cat([features.to(self._factor), targets.to(self._factor)], dim=1)
        self._pending.append(rows)
        self._pending_rows += rows.shape[0]
        self.count += rows.shape[0]
        if self._pending_rows >= self.block_rows:
            self._flush()
        return self

    def _flush(self) -> None:
        if not self._pending:
            return
        self._factor = _triangularise(torch.cat([self._factor, *self._pending]))
        self._pending, self._pending_rows = [], 0

    def merge(self, other: StreamingQR) -> StreamingQR:
        """Factor of the union of both accumulators' rows (stacked factors, refactorised), a new object."""
        if (other.n_features, other.n_outputs) != (self.n_features, self.n_outputs):
            raise ValueError(
                f"cannot merge a QR factor of shape ({other.n_features}, {other.n_outputs}) "
                f"into ({self.n_features}, {self.n_outputs})"
            )
        out = StreamingQR(self._p, self._out, dtype=self.dtype, device=self.device, block_rows=self.block_rows)
        out._factor = _triangularise(torch.cat([self.factor, other.factor.to(self._factor)]))
        out.count = self.count + other.count
        return out

    def tensors(self) -> list[torch.Tensor]:
        """The state as same-shaped tensors on every process, for ``torch.distributed.all_gather``:
        the factor zero-padded to ``(P + out, P + out)`` and the count. Factors do NOT sum: gather
        them and :meth:`merge` (or :func:`merge_gathered`)."""
        f = self.factor
        padded = f.new_zeros(self._p + self._out, self._p + self._out)
        padded[: f.shape[0]] = f
        return [padded, torch.tensor([float(self.count)], dtype=f.dtype, device=f.device)]

    def load_tensors(self, tensors: list[torch.Tensor]) -> StreamingQR:
        """Inverse of :meth:`tensors` (of one process); returns ``self``."""
        factor, count = tensors
        self._factor = _triangularise(factor.to(self._factor))
        self._pending, self._pending_rows = [], 0
        self.count = int(round(float(count.item())))
        return self

    # ------------------------------------------------------------------ solve
    def solve(
        self, penalty: torch.Tensor | float | None = None, *, rtol: float | None = None, warn: bool = True
    ) -> tuple[torch.Tensor, SolveInfo]:
        """Minimise ``||F W - X||^2 + ||L W||^2``.

        Back substitution when ``R`` is well conditioned; otherwise (fewer samples than unknowns
        without a penalty, or a numerically singular ``R``) the minimum-norm solution by an SVD of
        ``R``, with an :class:`UnderdeterminedWarning` / :class:`RankDeficientWarning`.

        Args:
            penalty: None; a scalar ``lambda`` (``L = sqrt(lambda) I``); a ``(P,)`` vector ``d`` of
                nonnegative weights (``L = diag(sqrt(d))``); or the rows ``L`` themselves, ``(k, P)``
                (penalty ``L^T L``). Added as extra rows of the factor, not squared.
            rtol: ``|diag R|`` (and singular values) below ``rtol * max`` count as zero
                (default ``10 P eps``, on singular values: QR does not square them).
            warn: emit warnings for underdetermined / rank-deficient systems.

        Returns:
            ``W (P, out)`` and a :class:`SolveInfo` (``rms_residual`` of the data term, from the
            factor without cancellation).
        """
        if self.count == 0:
            raise ValueError("no samples accumulated: call update() before solve()")
        p = self._p
        factor = self.factor
        rows = penalty_rows(penalty, p, factor)
        if rows is not None:
            factor = _triangularise(torch.cat([factor, torch.cat([rows, rows.new_zeros(rows.shape[0], self._out)], 1)]))
        r, qty = factor[:p, :p], factor[:p, p:]
        rtol = default_rtol(p, r.dtype) if rtol is None else rtol
        if r.shape[0] == p:
            diag = r.diagonal().abs()
            if float(diag.min()) > rtol * float(diag.max()):
                w = torch.linalg.solve_triangular(r, qty, upper=True)
                return w, self._info("qr", p, w)
        if warn:
            if self.count < p and rows is None:
                warn_underdetermined(self.count, p, stacklevel=3)
            else:
                warn_rank_deficient_design(self.count, p, stacklevel=3)
        w, rank = pinv_svd_apply(r, qty, rtol)
        return w, self._info("svd", rank, w)

    def residual_sq(self, solution: torch.Tensor) -> torch.Tensor:
        """Sum of squared training residuals ``||X - F W||^2`` per output, from the factor."""
        f = self.factor
        w = solution.to(f)
        return (f[:, : self._p] @ w - f[:, self._p :]).pow(2).sum(0)

    def _info(self, method: str, rank: int, w: torch.Tensor) -> SolveInfo:
        rms = (self.residual_sq(w) / max(self.count, 1)).sqrt()
        return SolveInfo(method, rank, self.count, self._p, rms)


def pinv_svd_apply(r: torch.Tensor, b: torch.Tensor, rtol: float) -> tuple[torch.Tensor, int]:
    """``r^+ b`` by an SVD (singular values at or below ``rtol * max`` count as zero) and the rank."""
    u, s, vh = torch.linalg.svd(r, full_matrices=False)
    keep = s > rtol * s.max().clamp_min(torch.finfo(r.dtype).tiny)
    inv = torch.where(keep, 1.0 / torch.where(keep, s, torch.ones_like(s)), torch.zeros_like(s))
    return vh.T @ (inv[:, None] * (u.T @ b)), int(keep.sum())


def penalty_rows(penalty: torch.Tensor | float | None, p: int, like: torch.Tensor) -> torch.Tensor | None:
    """Rows ``L`` with ``L^T L`` = the penalty of :meth:`StreamingQR.solve` (None for no penalty)."""
    if penalty is None:
        return None
    if not isinstance(penalty, torch.Tensor):
        if float(penalty) == 0:
            return None
        return torch.eye(p, dtype=like.dtype, device=like.device) * float(penalty) ** 0.5
    pen = penalty.to(like)
    if pen.ndim == 0:
        return None if float(pen) == 0 else torch.eye(p, dtype=like.dtype, device=like.device) * pen.sqrt()
    if pen.ndim == 1 and pen.shape[0] == p:
        return torch.diag(pen.clamp_min(0).sqrt())
    if pen.ndim == 2 and pen.shape[1] == p:
        return pen
    raise ValueError(f"penalty must be a scalar, a ({p},) vector or (k, {p}) rows, got shape {tuple(pen.shape)}")


def merge_gathered(factors: torch.Tensor, counts: torch.Tensor, n_features: int) -> StreamingQR:
    """One :class:`StreamingQR` from all-gathered :meth:`StreamingQR.tensors` of several processes.

    Args:
        factors: ``(world, P + out, P + out)`` stacked padded factors.
        counts: ``(world, 1)`` stacked counts.
        n_features: P.
    """
    width = factors.shape[-1]
    out = StreamingQR(n_features, width - n_features, dtype=factors.dtype, device=factors.device)
    out._factor = _triangularise(factors.reshape(-1, width))
    out.count = int(round(float(counts.sum().item())))
    return out


def _triangularise(rows: torch.Tensor) -> torch.Tensor:
    """Upper-trapezoidal ``R`` of ``rows`` (``min(n, width)`` rows), without forming Q."""
    if rows.shape[0] == 0:
        return rows
    return torch.linalg.qr(rows, mode="r")[1]
