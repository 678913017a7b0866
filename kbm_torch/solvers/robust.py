"""Robust fitting: Huber / Tukey losses for batch fits (IRLS) and a clipped NLMS step.

Real marker data has mislabelled frames: a few targets off by metres. Squared error lets one such
frame pull the whole fit. Both learners here judge a sample by the *norm of its residual row*
``|r_i| = ||x_i - f_i^T W||`` (a position error is a 3-vector: a mislabelled frame is downweighted
as a whole, not coordinate by coordinate).

**Batch: iteratively reweighted least squares on streamed statistics** (:func:`irls`). Start from the
ordinary least-squares fit; per iteration, one pass over the samples (in chunks) computes the residual
norms of the current solution, a robust scale ``s = 1.4826 * median(|r|)`` (MAD about zero; or the
fixed ``loss_scale``), the threshold ``c = k s`` (``k = 1.345`` Huber, ``4.685`` Tukey) and the
weights ``w_i = psi(|r_i|) / |r_i|``; a second pass accumulates the weighted normal equations
``F^T W F``, ``F^T W X`` (:class:`~kbm_torch.solvers.NormalEquations` of ``sqrt(w) f``, memory
O(P^2)), which are solved. It stops when the largest change of the solution is at most ``tol`` times
its largest entry, else after ``max_iter`` iterations with a :class:`ConvergenceWarning`.

- Huber: ``w = min(1, c / |r|)`` (convex: a unique minimiser, IRLS converges from any start).
- Tukey biweight: ``w = (1 - (|r| / c)^2)^2`` for ``|r| < c``, else 0 (redescending: gross outliers
  get weight 0; non-convex, hence started from the Huber solution rather than from plain LS).

With 3-vector residuals the MAD scale is that of the residual *norm* (for isotropic Gaussian noise
of std ``sigma``: ``median |r| = 1.538 sigma``, so ``s = 2.28 sigma`` and the Huber threshold
``c = 3.07 sigma``: clean samples are rarely downweighted).

**Incremental: clipped (Huber) NLMS** (:func:`robust_nlms_sequence`). The a-priori error ``e`` of each
sample is scaled by ``min(1, c / |e|)`` before the NLMS step, so one sample moves the prediction at
that sample by at most ``lr * c``. ``c = k * 1.4826 * m`` with ``m`` a running median of ``|e|``
(:class:`RunningScale`: the exact median of the first ``warmup`` error norms, then an exponentially
weighted quantile update ``log m += rate * sign(|e| - m)``, which does not care how large an outlier
is), or a fixed ``loss_scale``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch

from .._typing import Device
from ..exceptions import ConvergenceWarning, FitStatus
from .normal_equations import NormalEquations

LOSSES = ("squared", "huber", "tukey")
# Tuning constants (95 % efficiency under Gaussian noise) times the scale.
HUBER_K = 1.345
TUKEY_K = 4.685
MAD_CONSISTENCY = 1.4826  # 1 / Phi^-1(3/4)
DEFAULT_MAX_ITER = 50
DEFAULT_TOL = 1e-6


@dataclass
class RobustInfo:
    """What :func:`irls` did.

    Attributes:
        loss: ``"huber"`` or ``"tukey"``.
        scale: robust scale ``s`` of the final iteration (MAD of the residual norms, or ``loss_scale``).
        threshold: ``c = k s``.
        n_iter: reweighting iterations run (0: the plain LS fit had no residual beyond ``c``).
        converged: whether the convergence test passed (else a :class:`ConvergenceWarning` was given).
        weights: ``(n,)`` final per-sample weights in [0, 1], in sample order (small: suspect frames).
        n_downweighted: samples with weight < 1.
        n_samples, n_parameters: as in :class:`~kbm_torch.solvers.SolveInfo`.
        rms_residual: ``(out,)`` root mean squared residual per output of the final solution
            (unweighted, all samples, outliers included).
        method: ``"irls"``.
        status: :attr:`FitStatus.CONVERGED`, or :attr:`FitStatus.MAX_ITERATIONS` (with the warning).
    """

    loss: str
    scale: float
    threshold: float
    n_iter: int
    converged: bool
    weights: torch.Tensor
    n_downweighted: int
    n_samples: int
    n_parameters: int
    rms_residual: torch.Tensor
    method: str = "irls"
    status: FitStatus | None = None

    def __post_init__(self) -> None:
        if self.status is None:
            self.status = FitStatus.CONVERGED if self.converged else FitStatus.MAX_ITERATIONS


def check_robust_options(
    loss: str, loss_scale: float | None = None, max_iter: int | None = None, tol: float | None = None
) -> None:
    """Raise a ``ValueError`` for an unknown loss, a non-finite / non-positive scale or bad limits."""
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if loss_scale is not None:
        try:
            s = float(loss_scale)
        except (TypeError, ValueError):
            raise ValueError(f"loss_scale must be a positive finite number or None, got {loss_scale!r}") from None
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"loss_scale must be a positive finite number (or None: estimated by MAD), got {s}")
        if loss == "squared":
            raise ValueError("loss_scale applies to loss='huber' or 'tukey' only")
    if max_iter is not None and (not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1):
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive finite number, got {tol!r}")


def tuning_constant(loss: str) -> float:
    """``k`` of ``c = k * scale``: 1.345 (Huber) or 4.685 (Tukey)."""
    if loss == "huber":
        return HUBER_K
    if loss == "tukey":
        return TUKEY_K
    raise ValueError(f"loss must be 'huber' or 'tukey' for a threshold, got {loss!r}")


def mad_scale(norms: torch.Tensor) -> float:
    """Robust scale of residual norms: ``1.4826 * median(|r|)`` (MAD about zero)."""
    return MAD_CONSISTENCY * float(norms.abs().median())


def robust_weights(norms: torch.Tensor, loss: str, threshold: float) -> torch.Tensor:
    """IRLS weights ``psi(|r|) / |r|`` of residual norms ``(n,)`` for the threshold ``c``."""
    r = norms.abs()
    if loss == "squared":
        return torch.ones_like(r)
    if loss == "huber":
        return torch.where(r > threshold, threshold / r.clamp_min(torch.finfo(r.dtype).tiny), torch.ones_like(r))
    if loss == "tukey":
        u = (r / threshold).clamp_max(1.0)
        return (1 - u * u) ** 2
    raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


def clip_factor(norm: float, threshold: float) -> float:
    """Huber clip of one error: ``min(1, c / |e|)``."""
    return 1.0 if norm <= threshold else threshold / norm


Chunks = Callable[[], Iterable[tuple[torch.Tensor, torch.Tensor]]]


def _default_solve(stats: NormalEquations) -> torch.Tensor:
    return stats.solve()[0]


def irls(
    chunks: Chunks,
    *,
    n_features: int,
    n_outputs: int,
    loss: str = "huber",
    loss_scale: float | None = None,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
    start: torch.Tensor | None = None,
    solve: Callable[[NormalEquations], torch.Tensor] = _default_solve,
    dtype: torch.dtype = torch.float64,
    device: Device = None,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, RobustInfo]:
    """Robust linear fit ``X ~ F W`` by IRLS on streamed, weighted normal equations.

    Args:
        chunks: called once per pass; yields ``(rows (m, P), targets (m, out))`` chunks covering all
            samples in the same order every time (e.g. basis rows computed chunk by chunk).
        n_features, n_outputs: P and out.
        loss: ``"huber"`` or ``"tukey"`` (``"squared"``: the plain LS fit, no iterations).
        loss_scale: fixed scale ``s`` of the residual norms (threshold ``k s``); None: the MAD
            ``1.4826 median(|r|)`` of the current residual norms, re-estimated every iteration.
        max_iter: reweighting iterations at most (Tukey: shared by its Huber start and itself).
        tol: convergence when ``max |W_new - W| <= tol * max |W_new|``.
        start: ``(P, out)`` initial solution; default the ordinary LS fit of the chunks.
        solve: maps accumulated (weighted) :class:`NormalEquations` to the solution ``(P, out)``.
        dtype, device: of the statistics.
        stacklevel: of the :class:`ConvergenceWarning`, counted from the caller of this function.

    Returns:
        ``W (P, out)`` and a :class:`RobustInfo`.
    """
    check_robust_options(loss, loss_scale, max_iter, tol)

    def accumulate(weights: torch.Tensor | None) -> NormalEquations:
        stats = NormalEquations(n_features, n_outputs, dtype=dtype, device=device)
        i = 0
        for rows, targets in chunks():
            rows, targets = rows.to(dtype), targets.to(dtype)
            if weights is not None:
                sw = weights[i : i + rows.shape[0]].sqrt()[:, None]
                rows, targets = rows * sw, targets * sw
            stats.update(rows, targets)
            i += rows.shape[0]
        return stats

    def residuals(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        norms, sse = [], torch.zeros(n_outputs, dtype=dtype, device=device)
        for rows, targets in chunks():
            res = targets.to(dtype) - rows.to(dtype) @ w
            norms.append(res.norm(dim=1))
            sse += res.pow(2).sum(0)
        return torch.cat(norms), sse

    if start is None:
        w = solve(accumulate(None))
    else:
        w = start.to(dtype=dtype, device=device).clone()
    norms, sse = residuals(w)
    n = norms.shape[0]
    if n == 0:
        raise ValueError("no samples: irls() needs at least one chunk with rows")
    if loss == "squared":
        return w, _info(loss, 0.0, math.inf, 0, True, torch.ones_like(norms), sse, n, n_features)
    stages = ["huber", "tukey"] if loss == "tukey" else ["huber"]
    n_iter, converged = 0, False
    for stage in stages:
        k = tuning_constant(stage)
        converged = False
        while n_iter < max_iter:
            scale = float(loss_scale) if loss_scale is not None else mad_scale(norms)
            threshold = k * scale
            if not threshold > 0:  # more than half the samples fitted exactly: those are the inliers
                threshold = torch.finfo(dtype).tiny
            weights = robust_weights(norms, stage, threshold)
            if n_iter == 0 and stage == "huber" and bool((weights == 1).all()):
                converged = True  # no residual beyond the threshold: the LS fit is the robust fit
                break
            new = solve(accumulate(weights))
            n_iter += 1
            change = float((new - w).abs().max())
            w = new
            norms, sse = residuals(w)
            if change <= tol * max(float(w.abs().max()), torch.finfo(dtype).tiny):
                converged = True
                break
    scale = float(loss_scale) if loss_scale is not None else mad_scale(norms)
    threshold = tuning_constant(loss) * scale
    weights = robust_weights(norms, loss, threshold) if threshold > 0 else (norms == 0).to(norms.dtype)
    if not converged:
        warnings.warn(
            f"robust fit (loss={loss!r}) stopped at max_iter={max_iter} before the solution settled "
            f"(relative change > tol={tol:g}); raise max_iter or tol",
            ConvergenceWarning,
            stacklevel=stacklevel + 1,
        )
    return w, _info(loss, scale, threshold, n_iter, converged, weights, sse, n, n_features)


def _info(loss, scale, threshold, n_iter, converged, weights, sse, n, p) -> RobustInfo:
    return RobustInfo(
        loss=loss,
        scale=scale,
        threshold=threshold,
        n_iter=n_iter,
        converged=converged,
        weights=weights,
        n_downweighted=int((weights < 1).sum()),
        n_samples=n,
        n_parameters=p,
        rms_residual=(sse / max(n, 1)).sqrt(),
    )


class RunningScale:
    """Running robust scale of error norms for the clipped NLMS step.

    ``median`` tracks the median of ``|e|``: the exact median of the first ``warmup`` values, then
    ``log m += rate * sign(|e| - m)`` (an exponentially weighted quantile estimate: its fixed point is
    the median, and an outlier moves it by the factor ``exp(rate)`` however large it is). With a given
    ``loss_scale`` the scale is fixed. The clip threshold is ``c = k * scale``, ``scale = 1.4826 m``.

    Args:
        loss: ``"huber"`` (k = 1.345) or ``"tukey"`` (k = 4.685: a looser clip; the step is a
            clip either way, never zero).
        loss_scale: fixed scale (None: estimated).
        rate: step of the log-median update (0 < rate < 1).
        warmup: number of first samples whose exact median initialises ``m``.
    """

    def __init__(
        self, loss: str = "huber", loss_scale: float | None = None, *, rate: float = 0.01, warmup: int = 20
    ) -> None:
        check_robust_options(loss, loss_scale)
        if loss == "squared":
            raise ValueError("RunningScale needs loss='huber' or 'tukey'")
        if not (0 < rate < 1):
            raise ValueError(f"rate must lie in (0, 1), got {rate}")
        if not isinstance(warmup, int) or warmup < 1:
            raise ValueError(f"warmup must be a positive int, got {warmup!r}")
        self.loss = loss
        self.k = tuning_constant(loss)
        self.fixed = None if loss_scale is None else float(loss_scale)
        self.rate = rate
        self.warmup = warmup
        self.median: float | None = None
        self.count = 0
        self._first: list[float] = []

    @property
    def scale(self) -> float | None:
        if self.fixed is not None:
            return self.fixed
        return None if self.median is None else MAD_CONSISTENCY * self.median

    @property
    def threshold(self) -> float:
        """Current clip ``c`` (inf before the first sample of an estimated scale)."""
        s = self.scale
        return math.inf if s is None else self.k * s

    def update(self, norm: float) -> None:
        """Take one error norm (call after clipping with the threshold of the samples before it)."""
        self.count += 1
        if self.fixed is not None or not math.isfinite(norm):
            return
        if len(self._first) < self.warmup:
            self._first.append(norm)
            ordered = sorted(self._first)
            self.median = ordered[(len(ordered) - 1) // 2]
            return
        assert self.median is not None  # set during the warmup
        m = self.median if self.median > 0 else max(norm, torch.finfo(torch.float64).tiny)
        self.median = m * math.exp(self.rate if norm > m else -self.rate)

    def state_dict(self) -> dict[str, Any]:
        return dict(
            loss=self.loss,
            fixed=self.fixed,
            rate=self.rate,
            warmup=self.warmup,
            median=self.median,
            count=self.count,
            first=list(self._first),
        )


def robust_nlms_sequence(
    coeffs: torch.Tensor, phis: torch.Tensor, targets: torch.Tensor, scale: RunningScale, lr: float = 1.0
) -> torch.Tensor:
    """Clipped (Huber) NLMS over samples in order; updates ``coeffs`` and ``scale`` in place.

    Per sample: ``e = x - phi^T C``, ``e' = e * min(1, c / |e|)`` with ``c = scale.threshold`` (from the
    samples before it; none before the first), ``C <- C + lr * phi e'^T / (phi^T phi)``, then
    ``scale.update(|e|)``. The prediction at the sample moves by ``lr * |e'| <= lr * c``.

    Args:
        coeffs: ``(P, out)``, modified in place and returned.
        phis: ``(n, P)``.
        targets: ``(n, out)``.
        scale: the running scale (state kept across calls).
        lr: step size.
    """
    gains = lr / (phis * phis).sum(1)  # (n,)
    for i in range(phis.shape[0]):
        phi = phis[i]
        residual = targets[i] - phi @ coeffs
        norm = float(residual.norm())
        factor = clip_factor(norm, scale.threshold)  # 1 before the first sample of an estimated scale
        coeffs.add_(torch.outer(phi * (gains[i] * factor), residual))
        scale.update(norm)
    return coeffs
