"""Streaming, mergeable normal equations for linear least squares (LLMS, thesis ch. 4.1).

``gram = F^T F``, ``moment = F^T X`` and ``sq = diag(X^T X)`` are sufficient statistics: accumulate
them chunk by chunk (bounded memory), sum them across processes (:meth:`merge`, or an
``all_reduce`` of :meth:`tensors`), then :meth:`solve` once.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from .._typing import Device, DType
from ..basis.tensor import kron_apply
from ..exceptions import FitStatus, RankDeficientWarning, UnderdeterminedWarning

# Routes of a direct solve that return the minimum-norm solution of a singular / underdetermined system.
MIN_NORM_METHODS = ("eigh", "svd")


@dataclass
class SolveInfo:
    """What :meth:`NormalEquations.solve` did.

    Attributes:
        method: ``"cholesky"`` or ``"eigh"`` (minimum-norm pseudo-inverse; ``KBM.fit`` with fewer
            samples than parameters takes it through the ``(n, n)`` kernel ``F F^T``).
        rank: numerical rank of the (penalised) Gram matrix.
        n_samples: number of accumulated samples.
        n_parameters: number of unknowns per output.
        rms_residual: ``(out,)`` root mean squared training residual per output, computed from the
            statistics: it cancels below about ``sqrt(eps) * |x|``, so it cannot resolve residuals
            of near-exact fits (evaluate the data for that).
        status: :attr:`FitStatus.SOLVED`, or :attr:`FitStatus.RANK_DEFICIENT` for a minimum-norm
            solution (``"eigh"`` / ``"svd"``; the default follows from ``method``).
    """

    method: str
    rank: int
    n_samples: int
    n_parameters: int
    rms_residual: torch.Tensor
    status: FitStatus | None = None

    def __post_init__(self) -> None:
        if self.status is None:
            self.status = FitStatus.RANK_DEFICIENT if self.method in MIN_NORM_METHODS else FitStatus.SOLVED


class NormalEquations:
    """Accumulator of ``F^T F``, ``F^T X`` and ``sum X**2``.

    Args:
        n_features: P, number of columns of F.
        n_outputs: number of columns of X.
        dtype, device: of the statistics (float64 is advised: normal equations square the
            condition number).

    Example:
        >>> ne = NormalEquations(3, 1, dtype=torch.float64)
        >>> f = torch.randn(10, 3, dtype=torch.float64)
        >>> _ = ne.update(f, f @ torch.ones(3, 1, dtype=torch.float64))
        >>> w, info = ne.solve()
    """

    def __init__(self, n_features: int, n_outputs: int, *, dtype: DType = torch.float64, device: Device = None) -> None:
        self.gram = torch.zeros(n_features, n_features, dtype=dtype, device=device)
        self.moment = torch.zeros(n_features, n_outputs, dtype=dtype, device=device)
        self.sq = torch.zeros(n_outputs, dtype=dtype, device=device)
        self.count = 0
        self._symmetric = True  # update() fills only the upper block triangle of gram

    @property
    def gram(self) -> torch.Tensor:
        """``F^T F``, ``(P, P)`` (symmetrised on access)."""
        if not self._symmetric:
            _mirror_upper(self._gram)
            self._symmetric = True
        return self._gram

    @gram.setter
    def gram(self, value: torch.Tensor) -> None:
        self._gram = value
        self._symmetric = True

    @property
    def n_features(self) -> int:
        return self._gram.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.moment.shape[1]

    def update(self, features: torch.Tensor, targets: torch.Tensor) -> NormalEquations:
        """Add a chunk of rows in place; returns ``self``.

        Args:
            features: ``(n, P)``.
            targets: ``(n, out)``.
        """
        f = features.to(self._gram.dtype)
        x = targets.to(self._gram.dtype)
        _add_upper_gram(self._gram, f)
        self.moment.addmm_(f.T, x)
        self.sq += (x * x).sum(0)
        self.count += f.shape[0]
        self._symmetric = False
        return self

    def merge(self, other: NormalEquations) -> NormalEquations:
        """Sum of two accumulators (statistics of the union of their samples), a new object."""
        if (other.n_features, other.n_outputs) != (self.n_features, self.n_outputs):
            raise ValueError(
                f"cannot merge normal equations of shape ({other.n_features}, {other.n_outputs}) "
                f"into ({self.n_features}, {self.n_outputs})"
            )
        out = NormalEquations(self.n_features, self.n_outputs, dtype=self.gram.dtype, device=self.gram.device)
        out.gram = self.gram + other.gram.to(self.gram)
        out.moment = self.moment + other.moment.to(self.moment)
        out.sq = self.sq + other.sq.to(self.sq)
        out.count = self.count + other.count
        return out

    def tensors(self) -> list[torch.Tensor]:
        """The statistics as tensors, e.g. for ``torch.distributed.all_reduce`` (count included)."""
        count = torch.tensor([float(self.count)], dtype=self.gram.dtype, device=self.gram.device)
        return [self.gram, self.moment, self.sq, count]

    def load_tensors(self, tensors: list[torch.Tensor]) -> NormalEquations:
        """Inverse of :meth:`tensors` (after a reduction); returns ``self``."""
        self.gram, self.moment, self.sq, count = tensors
        self.count = int(round(float(count.item())))
        return self

    def residual_sq(self, solution: torch.Tensor) -> torch.Tensor:
        """Sum of squared training residuals ``||X - F W||^2`` per output, from the statistics."""
        w = solution.to(self.gram.dtype)
        return (self.sq - 2 * (w * self.moment).sum(0) + (w * (self.gram @ w)).sum(0)).clamp_min(0)

    def solve(
        self,
        penalty: torch.Tensor | float | None = None,
        *,
        rtol: float | None = None,
        warn: bool = True,
        stacklevel: int = 2,
    ) -> tuple[torch.Tensor, SolveInfo]:
        """Solve ``(F^T F + penalty) W = F^T X``.

        Cholesky when the system is well posed; otherwise (fewer samples than unknowns without a
        penalty, or a numerically singular matrix) the minimum-norm solution via an
        eigendecomposition, with an :class:`UnderdeterminedWarning` / :class:`RankDeficientWarning`.

        Args:
            penalty: None, a scalar ``lambda`` (adds ``lambda I``), or a ``(P, P)`` PSD matrix.
            rtol: eigenvalues below ``rtol * max`` count as zero (default ``P * eps``... see code).
            warn: emit warnings for underdetermined / rank-deficient systems.
            stacklevel: of the warnings, counted from the caller of this method (default: its caller's caller).

        Returns:
            ``W (P, out)`` and a :class:`SolveInfo`.
        """
        p = self.n_features
        if self.count == 0:
            raise ValueError("no samples accumulated: call update() before solve()")
        has_penalty = penalty is not None and not (isinstance(penalty, (int, float)) and penalty == 0)
        a = self.gram
        if has_penalty:  # copy only when the matrix changes (P x P temporaries dominate the memory)
            assert penalty is not None  # has_penalty
            if isinstance(penalty, torch.Tensor) and penalty.ndim == 2:
                a = a + penalty.to(a)
            else:
                a = a.clone()
                a.diagonal().add_(float(penalty))
        rtol = default_rtol(p, a.dtype) if rtol is None else rtol
        underdetermined = self.count < p and not has_penalty
        if not underdetermined:
            chol, info = torch.linalg.cholesky_ex(a)
            if int(info) == 0:
                # Pivots of the factor estimate how close to singular the system is.
                pivots = chol.diagonal() ** 2
                if float(pivots.min()) > rtol * float(a.diagonal().max()):
                    y = torch.linalg.solve_triangular(chol, self.moment, upper=False)
                    w = torch.linalg.solve_triangular(chol.T, y, upper=True)
                    return w, self._info("cholesky", p, w)
        if warn:
            if underdetermined:
                warn_underdetermined(self.count, p, stacklevel=stacklevel + 1)
            else:
                warnings.warn(
                    f"rank-deficient fit: the {p}x{p} normal equations are numerically singular "
                    f"({self.count} samples); returning the minimum-norm solution "
                    "(spread the samples over more configurations or set ridge > 0)",
                    RankDeficientWarning,
                    stacklevel=stacklevel + 1,
                )
        w, rank = pinv_eigh_apply(a, self.moment, rtol)
        return w, self._info("eigh", rank, w)

    def _info(self, method: str, rank: int, w: torch.Tensor) -> SolveInfo:
        # From the statistics: cancels below ~sqrt(eps) * |x| (an exact fit reports ~1e-8, not 1e-15).
        rms = (self.residual_sq(w) / max(self.count, 1)).sqrt()
        return SolveInfo(method, rank, self.count, self.n_features, rms)


def default_rtol(n_parameters: int, dtype: torch.dtype) -> float:
    """Relative eigenvalue cut-off of the minimum-norm solves: ``10 * P * eps``."""
    return n_parameters * torch.finfo(dtype).eps * 10


def pinv_eigh_apply(a: torch.Tensor, b: torch.Tensor, rtol: float) -> tuple[torch.Tensor, int]:
    """``a^+ b`` for a symmetric PSD ``a`` by an eigendecomposition, and the numerical rank.

    Eigenvalues at or below ``rtol * max`` count as zero (minimum-norm solution).
    """
    evals, evecs = torch.linalg.eigh(a)
    keep = evals > rtol * evals.max().clamp_min(torch.finfo(a.dtype).tiny)
    inv = torch.where(keep, 1.0 / torch.where(keep, evals, torch.ones_like(evals)), torch.zeros_like(evals))
    return evecs @ (inv[:, None] * (evecs.T @ b)), int(keep.sum())


def warn_underdetermined(count: int, n_parameters: int, *, stacklevel: int = 2) -> None:
    """Emit the :class:`UnderdeterminedWarning` of a fit with fewer samples than parameters."""
    warnings.warn(
        f"underdetermined fit: {count} samples for {n_parameters} parameters per output; "
        "returning the minimum-norm solution (add samples, set ridge > 0, or fit method='bayes' with "
        "prior_mean= a nominal model: fewer samples than parameters take the n x n kernel route)",
        UnderdeterminedWarning,
        stacklevel=stacklevel + 1,
    )


def warn_rank_deficient_design(count: int, n_parameters: int, *, stacklevel: int = 2) -> None:
    """Emit the :class:`RankDeficientWarning` of a least-squares design that is numerically singular."""
    warnings.warn(
        f"rank-deficient fit: the {n_parameters}-column design is numerically singular ({count} samples); "
        "returning the minimum-norm solution (spread the samples over more configurations or set ridge > 0)",
        RankDeficientWarning,
        stacklevel=stacklevel + 1,
    )


def kron_transformed(stats: NormalEquations, mats: torch.Tensor) -> NormalEquations:
    """Statistics of the features ``g = kron_j(M_j) f`` from those of ``f`` (a new object).

    Args:
        stats: statistics of tensor-product features ``f`` (``P = k**dof``).
        mats: ``(dof, k, k)`` per-joint maps.
    """
    out = NormalEquations(stats.n_features, stats.n_outputs, dtype=stats.gram.dtype, device=stats.gram.device)
    out.gram = kron_apply(mats, kron_apply(mats, stats.gram).T)
    out.moment = kron_apply(mats, stats.moment)
    out.sq = stats.sq.clone()
    out.count = stats.count
    return out


# Column blocks of the Gram update: only blocks on or above the diagonal are computed (~0.6x the
# flops of F^T F); the lower triangle is mirrored once, when gram is read.
_GRAM_BLOCKS = 4


def _add_upper_gram(gram: torch.Tensor, f: torch.Tensor) -> None:
    p = gram.shape[0]
    if p < 128:
        gram.addmm_(f.T, f)
        return
    edges = [round(i * p / _GRAM_BLOCKS) for i in range(_GRAM_BLOCKS + 1)]
    for a, b in zip(edges[:-1], edges[1:]):
        gram[a:b, a:].addmm_(f[:, a:b].T, f[:, a:])


def _mirror_upper(gram: torch.Tensor) -> None:
    p = gram.shape[0]
    if p < 128:
        return
    edges = [round(i * p / _GRAM_BLOCKS) for i in range(_GRAM_BLOCKS + 1)]
    for a, b in zip(edges[:-1], edges[1:]):
        gram[b:, a:b] = gram[a:b, b:].T
