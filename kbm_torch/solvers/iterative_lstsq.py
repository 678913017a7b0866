"""Preconditioned conjugate gradients on (ridge-regularised) normal equations, matrix-free.

For least-squares problems whose design ``A`` (``m x p``) is too large to store, or whose Gram
matrix ``A^T A`` (``p x p``) is, :func:`pcg_normal_equations` solves

    (A^T A + ridge I) x = A^T y

given only the product ``x -> A^T (A x)`` (one pass over the rows, built chunk by chunk by the
caller) and the right-hand side ``A^T y``. A preconditioner ``z -> M^{-1} z`` (symmetric positive
definite, e.g. block-Jacobi or Kronecker-factored blocks of the normal matrix) sets the number of
iterations. Everything is accumulated in the dtype of ``rhs`` (float64 by the models' choice).
Memory: five vectors of ``p`` plus what the callbacks use.

The test is ``||r_k|| <= tol * ||A^T y||`` on the recursively updated residual ``r_k``; at the end
the true residual is recomputed once (one more product) and recorded, so a drift of the recursion
shows in :attr:`IterativeSolveInfo.relative_residual`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from ..exceptions import ConvergenceWarning, FitStatus

__all__ = ["IterativeSolveInfo", "pcg_normal_equations"]


@dataclass
class IterativeSolveInfo:
    """What :func:`pcg_normal_equations` did.

    Attributes:
        method: ``"cg"`` (preconditioned CG on the normal equations).
        iterations: products ``A^T A x`` taken by the iteration (the final residual check adds one).
        relative_residual: true ``||A^T y - (A^T A + ridge I) x|| / ||A^T y||`` at the returned ``x``.
        recursive_residual: the iteration's own estimate of it when it stopped.
        tol, max_iter: the options used.
        ridge: the penalty added to the normal matrix's diagonal.
        n_parameters: unknowns.
        status: :attr:`FitStatus.CONVERGED`, or :attr:`FitStatus.MAX_ITERATIONS` (a
            :class:`~kbm_torch.exceptions.ConvergenceWarning` was issued).
        history: relative recursive residual after every iteration.
        preconditioner: its name as the caller gave it (``""``: none given).
    """

    method: str
    iterations: int
    relative_residual: float
    recursive_residual: float
    tol: float
    max_iter: int
    ridge: float
    n_parameters: int
    status: FitStatus
    history: list[float] = field(default_factory=list, repr=False)
    preconditioner: str = ""

    @property
    def converged(self) -> bool:
        return self.status is FitStatus.CONVERGED


def check_tol(tol: float) -> float:
    """A relative tolerance in (0, 1)."""
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and math.isfinite(tol) and 0 < tol < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    return float(tol)


def check_max_iter(max_iter: int | None) -> int | None:
    """A positive int, or None (the solver's default)."""
    if max_iter is None:
        return None
    if not (isinstance(max_iter, int) and not isinstance(max_iter, bool) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive int or None, got {max_iter!r}")
    return max_iter


def pcg_normal_equations(
    normal: Callable[[torch.Tensor], torch.Tensor],
    rhs: torch.Tensor,
    *,
    ridge: float = 0.0,
    precondition: Callable[[torch.Tensor], torch.Tensor] | None = None,
    tol: float = 1e-10,
    max_iter: int | None = None,
    x0: torch.Tensor | None = None,
    preconditioner_name: str = "",
) -> tuple[torch.Tensor, IterativeSolveInfo]:
    """Solve ``(A^T A + ridge I) x = A^T y`` by preconditioned conjugate gradients.

    Args:
        normal: ``x -> A^T (A x)``, ``(p,) -> (p,)`` (without the ridge).
        rhs: ``A^T y``, ``(p,)``; its dtype and device are the iteration's.
        ridge: ``>= 0`` added to the normal matrix's diagonal.
        precondition: ``r -> M^{-1} r`` for a symmetric positive definite ``M`` close to the
            (ridged) normal matrix; default the identity.
        tol: relative residual test, in (0, 1).
        max_iter: iteration limit (default ``max(100, min(2 p, 1000))``: CG in exact arithmetic
            ends within ``p`` iterations; a problem that needs more than ~1000 wants a better
            preconditioner or a ridge more than more iterations).
        x0: starting point (default zeros: for a singular problem and ``ridge = 0`` the iterates
            then stay in the row space and converge to the minimum-norm solution).
        preconditioner_name: recorded in the info.

    Returns:
        ``(x, info)``: the last iterate and an :class:`IterativeSolveInfo`.

    Warns:
        ConvergenceWarning: the limit was reached before the test passed (the last iterate is returned).
    """
    tol = check_tol(tol)
    max_iter = check_max_iter(max_iter)
    p = rhs.numel()
    limit = max(100, min(2 * p, 1000)) if max_iter is None else max_iter
    apply = (lambda v: normal(v) + ridge * v) if ridge else normal
    pre = precondition if precondition is not None else (lambda v: v)
    b_norm = float(torch.linalg.vector_norm(rhs))
    x = torch.zeros_like(rhs) if x0 is None else x0.to(rhs).clone()
    if b_norm == 0.0 and x0 is None:
        info = IterativeSolveInfo(
            "cg", 0, 0.0, 0.0, tol, limit, float(ridge), p, FitStatus.CONVERGED, preconditioner=preconditioner_name
        )
        return x, info
    r = rhs - apply(x) if x0 is not None else rhs.clone()
    b_norm = b_norm or 1.0
    z = pre(r)
    d = z.clone()
    rz = float(r @ z)
    rel = float(torch.linalg.vector_norm(r)) / b_norm
    history: list[float] = []
    it = 0
    while rel > tol and it < limit:
        ad = apply(d)
        dad = float(d @ ad)
        if not dad > 0:  # the direction has no curvature: a singular problem met at its solution
            break
        alpha = rz / dad
        x.add_(d, alpha=alpha)
        r.sub_(ad, alpha=alpha)
        it += 1
        rel = float(torch.linalg.vector_norm(r)) / b_norm
        history.append(rel)
        if rel <= tol:
            break
        z = pre(r)
        rz_new = float(r @ z)
        d.mul_(rz_new / rz).add_(z)
        rz = rz_new
    true_rel = float(torch.linalg.vector_norm(rhs - apply(x))) / b_norm
    status = FitStatus.CONVERGED if rel <= tol else FitStatus.MAX_ITERATIONS
    if status is FitStatus.MAX_ITERATIONS and it >= limit:
        warnings.warn(
            f"conjugate gradients stopped at max_iter = {limit} with relative residual {rel:.3g} > tol = {tol:g}; "
            "the last iterate is returned (raise max_iter, loosen tol, or add a ridge)",
            ConvergenceWarning,
            stacklevel=2,
        )
    elif status is FitStatus.MAX_ITERATIONS:
        warnings.warn(
            f"conjugate gradients broke down after {it} iterations at relative residual {rel:.3g} > tol = {tol:g} "
            "(the normal matrix is numerically singular there); the last iterate is returned",
            ConvergenceWarning,
            stacklevel=2,
        )
    info = IterativeSolveInfo(
        "cg", it, true_rel, rel, tol, limit, float(ridge), p, status, history, preconditioner_name
    )
    return x, info
