"""Kernel (function-space) ridge regression: ``(K + ridge I) a = Y`` for a PSD Gram matrix ``K``.

The solve scikit-learn's ``_solve_cholesky_kernel`` does, with two additions a robotics fit needs:

- Round-off can leave a small ridge short of positive definiteness (repeated rows): the Cholesky
  factorisation is retried with a jitter of up to ``1e-10`` of the mean diagonal.
- Without a ridge, or when even the jittered factorisation fails, the minimum-norm solution
  ``K^+ Y`` (eigendecomposition, cut-off ``rtol`` of the largest eigenvalue) is returned, with an
  :class:`~kbm_torch.exceptions.UnderdeterminedWarning` when there are fewer samples than
  parameters and a :class:`~kbm_torch.exceptions.RankDeficientWarning` when a ridge was asked for
  but the system was still singular.

Used by the DBM's kernel route and the KBM's minimum-norm fit of fewer samples than parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..exceptions import FitStatus
from .normal_equations import default_rtol, pinv_eigh_apply, warn_rank_deficient_design, warn_underdetermined

JITTERS = (0.0, 1e-14, 1e-12, 1e-10)


@dataclass
class KernelSolveInfo:
    """What :func:`solve_kernel` did.

    Attributes:
        method: ``"cholesky"`` or ``"eigh"`` (minimum-norm pseudo-inverse).
        rank: numerical rank of the (regularised) Gram matrix (``n`` after a Cholesky solve).
        jitter: relative jitter added to the diagonal for the Cholesky factorisation to succeed.
        status: :attr:`FitStatus.SOLVED` or :attr:`FitStatus.RANK_DEFICIENT`.
    """

    method: str
    rank: int
    jitter: float
    status: FitStatus


def solve_kernel(
    gram: torch.Tensor,
    y: torch.Tensor,
    *,
    ridge: float = 0.0,
    n_parameters: int | None = None,
    rtol: float | None = None,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, KernelSolveInfo]:
    """Solve ``(gram + ridge I) a = y`` (minimum norm where singular).

    Args:
        gram: ``(n, n)`` symmetric positive semi-definite Gram matrix; symmetrised here. Not modified.
        y: ``(n, out)`` targets.
        ridge: value added to the diagonal (absolute, not per sample); ``0`` gives the minimum-norm
            interpolant.
        n_parameters: number of weight-space parameters the kernel stands for (for the
            underdetermined warning and the default cut-off); default ``n``.
        rtol: eigenvalue cut-off of the minimum-norm fallback, relative to the largest eigenvalue;
            default :func:`~kbm_torch.solvers.normal_equations.default_rtol` of ``n_parameters``.
        stacklevel: of the warnings, counted from the caller of this function.

    Returns:
        ``a (n, out)`` and a :class:`KernelSolveInfo`.
    """
    if gram.ndim != 2 or gram.shape[0] != gram.shape[1]:
        raise ValueError(f"gram must be a square (n, n) matrix, got shape {tuple(gram.shape)}")
    if y.ndim != 2 or y.shape[0] != gram.shape[0]:
        raise ValueError(f"y must be (n, out) with n = {gram.shape[0]} rows like gram, got shape {tuple(y.shape)}")
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    n = gram.shape[0]
    p = n if n_parameters is None else int(n_parameters)
    k = (gram + gram.T) / 2
    if ridge:
        k.diagonal().add_(ridge)
        scale = float(k.diagonal().mean())
        for jitter in JITTERS:
            kj = k
            if jitter:
                kj = k.clone()
                kj.diagonal().add_(jitter * scale)
            chol, info = torch.linalg.cholesky_ex(kj)
            if int(info) == 0:
                return torch.cholesky_solve(y, chol), KernelSolveInfo("cholesky", n, jitter, FitStatus.SOLVED)
    if ridge:
        warn_rank_deficient_design(n, p, stacklevel=stacklevel + 1)
    elif n < p:
        warn_underdetermined(n, p, stacklevel=stacklevel + 1)
    coef, rank = pinv_eigh_apply(k, y, default_rtol(p, k.dtype) if rtol is None else rtol)
    status = FitStatus.RANK_DEFICIENT if (ridge or rank < n or n < p) else FitStatus.SOLVED
    return coef, KernelSolveInfo("eigh", rank, 0.0, status)
