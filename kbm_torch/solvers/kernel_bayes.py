"""Bayesian regression with a product of per-joint harmonic kernels, in function space (``O(n^3)``).

The weight-space model of :mod:`kbm_torch.solvers.bayes` (``w ~ N(0, s S)``, ``S = kron_j diag(1, r_j, r_j)``
on ``kron_j (1, cos, sin)``) is the Gaussian process with kernel

    k(theta, theta') = s * prod_j (1 + sum_h r_jh c_jh(theta_j, theta'_j)),

``c_j1 = cos(theta_j - theta'_j)`` (order 1, the KBM's function space), ``c_j2 = cos 2(theta_j - theta'_j)``
(order 2: features ``cos 2 theta, sin 2 theta`` with variance ``r_j2``); a prismatic joint's
``c_j1 = s s' + s^2 s'^2`` of its stroke coordinate. Here it is computed from the ``n x n`` Gram
matrices of the samples: ``O(n^2 dof)`` to build, ``O(n^3)`` per evidence evaluation, however many
weights (``P = prod_j (1 + 2 order_j)``) the model stands for. Per-joint ratios ``r_jh`` are shared by
the outputs; scale ``s_o`` and noise ``noise_o`` are per output.

Log evidence per output: ``-1/2 [y^T C^-1 y + log|C| + n log 2 pi]``, ``C = s K_r + noise^2 I``.
Its maximisation (L-BFGS on log-parameters, the same start, floor and stopping rule as
:func:`~kbm_torch.solvers.bayes.optimise_evidence`) works in units of each output's RMS, as the
weight-space fit does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..exceptions import FitStatus
from .bayes import BayesHyper
from .evidence_lbfgs import minimise, warn_stopped


class KernelHyper(BayesHyper):
    """Hyperparameters of the product kernel (positive): :class:`~kbm_torch.solvers.BayesHyper` with a
    ratio per joint and harmonic.

    Attributes:
        ratio: ``(dof, h)`` variance of each joint's harmonic ``h`` (1: ``cos, sin``; 2: ``cos 2, sin 2``)
            relative to the constant; entries of harmonics a joint does not have are ignored.
        scale: ``(out,)`` prior variance scale per output.
        noise: ``(out,)`` observation noise standard deviation per output.
    """


@dataclass
class KernelBayesInfo:
    """Result of a function-space Bayesian fit.

    Attributes:
        hyper: the hyperparameters used (in the targets' units).
        log_evidence: ``(out,)`` log marginal likelihood per output.
        optimised: whether the hyperparameters maximised the evidence.
        history: negative total log evidence (in RMS units) per optimiser evaluation.
        status: :attr:`FitStatus.SOLVED` for given hyperparameters, :attr:`FitStatus.CONVERGED` or
            :attr:`FitStatus.MAX_ITERATIONS` after the optimisation.
        n_iter: L-BFGS iterations.
        n_samples: samples of the fit.
        starts: the total log evidence (RMS units) reached from each start of the optimisation.
        method: ``"bayes"``; route: ``"kernel"``.
    """

    hyper: KernelHyper
    log_evidence: torch.Tensor
    optimised: bool
    history: list[float] = field(default_factory=list)
    status: FitStatus = FitStatus.SOLVED
    n_iter: int = 0
    n_samples: int = 0
    starts: list[float] = field(default_factory=list)
    method: str = "bayes"
    route: str = "kernel"


def harmonic_gram(parts: torch.Tensor, ratio: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``K_r = prod_j (1 + sum_h r_jh parts[j, h])`` of per-joint harmonic parts ``(dof, h, n_a, n_b)``.

    ``mask (dof, h)``: the harmonics each joint has (others contribute nothing).
    """
    r = torch.where(mask, ratio.to(parts), torch.zeros((), dtype=parts.dtype, device=parts.device))
    k = parts.new_ones(parts.shape[-2:])
    for j in range(parts.shape[0]):
        k = k * (1 + torch.einsum("h,hab->ab", r[j], parts[j]))
    return k


def _check(y: torch.Tensor, parts: torch.Tensor, hyper: KernelHyper) -> None:
    n = y.shape[0]
    if n == 0:
        raise ValueError("no samples: a Bayesian fit needs data")
    if parts.shape[-1] != n or parts.shape[-2] != n:
        raise ValueError(f"the kernel parts are for {parts.shape[-1]} samples, the targets have {n}")
    for name in ("ratio", "scale", "noise"):
        v = getattr(hyper, name)
        if not bool(torch.isfinite(v).all()) or bool((v <= 0).any()):
            raise ValueError(f"hyper.{name} must be finite and > 0, got {v.tolist()}")
    for name in ("scale", "noise"):
        if getattr(hyper, name).numel() != y.shape[1]:
            raise ValueError(f"hyper.{name} must have one entry per output ({y.shape[1]})")
    if tuple(hyper.ratio.shape) != tuple(parts.shape[:2]):
        raise ValueError(
            f"hyper.ratio must have shape {tuple(parts.shape[:2])} (dof, harmonics), got {tuple(hyper.ratio.shape)}"
        )


def covariance_factors(gram: torch.Tensor, scale: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Cholesky factors ``(out, n, n)`` of ``C_o = scale_o K + noise_o^2 I``."""
    n = gram.shape[0]
    eye = torch.eye(n, dtype=gram.dtype, device=gram.device)
    c = scale[:, None, None] * gram[None] + (noise**2)[:, None, None] * eye
    return torch.linalg.cholesky(c)


def log_evidence_from_factors(chol: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Log evidence ``(out,)`` of targets ``y (n, out)`` under ``N(0, L_o L_o^T)``."""
    z = torch.linalg.solve_triangular(chol, y.T[:, :, None], upper=False)[..., 0]  # (out, n)
    logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return -0.5 * ((z * z).sum(-1) + logdet + y.shape[0] * math.log(2 * math.pi))


def log_evidence(parts: torch.Tensor, mask: torch.Tensor, y: torch.Tensor, hyper: KernelHyper) -> torch.Tensor:
    """Log marginal likelihood per output ``(out,)``; differentiable in the hyperparameters."""
    _check(y, parts, hyper)
    gram = harmonic_gram(parts, hyper.ratio, mask)
    return log_evidence_from_factors(covariance_factors(gram, hyper.scale.to(y), hyper.noise.to(y)), y)


def initial_hyper(parts: torch.Tensor, mask: torch.Tensor, out: int) -> KernelHyper:
    """The start of the optimisation in RMS units: ratios 1 (order-2 harmonics 0.1), prior variance of
    the function 1 at ``theta = theta'`` for revolute joints (``s = 1 / prod_j (1 + sum_h r_jh)``, the
    weight-space start :func:`~kbm_torch.solvers.bayes.initial_hyper`), noise 0.1."""
    dt, dev = parts.dtype, parts.device
    ratio = torch.ones(mask.shape, dtype=dt, device=dev)
    if ratio.shape[1] > 1:
        ratio[:, 1:] = 0.1
    active = torch.where(mask.to(dev), ratio, torch.zeros_like(ratio))
    s = 1.0 / float((1 + active.sum(1)).prod())
    return KernelHyper(
        ratio, torch.full((out,), s, dtype=dt, device=dev), torch.full((out,), 0.1, dtype=dt, device=dev)
    )


def noise_start(parts: torch.Tensor, mask: torch.Tensor, out: int) -> KernelHyper:
    """The second start (RMS units): the targets mostly noise (0.9) and a small function (1 % of
    :func:`initial_hyper`'s prior variance). Residuals of a good prior are often near noise alone, where
    the first start's small noise is a local optimum that overfits (noise 10x too small, seen on a
    DH-calibrated 7-joint arm)."""
    first = initial_hyper(parts, mask, out)
    return KernelHyper(first.ratio, first.scale * 0.01, torch.full_like(first.noise, 0.9))


def optimise_evidence(
    parts: torch.Tensor,
    mask: torch.Tensor,
    y: torch.Tensor,
    *,
    init: KernelHyper | None = None,
    max_iter: int = 40,
    tolerance: float = 1e-2,
    min_noise: float = 1e-9,
    stacklevel: int = 2,
) -> tuple[KernelHyper, KernelBayesInfo]:
    """Maximise the total log evidence over ratios, scales and noises (targets in RMS units).

    Without ``init`` two starts are optimised, :func:`initial_hyper` (signal, small noise) and
    :func:`noise_start` (mostly noise), and the one of larger evidence is kept (``info.starts``
    records both final values): ``O(n^3)`` evaluations are cheap, and the evidence of a residual has
    these two basins.

    Args:
        parts: ``(dof, h, n, n)`` per-joint harmonic Gram parts; mask: ``(dof, h)`` the active ones.
        y: ``(n, out)`` targets (residuals of the prior mean), in units of their RMS.
        init: the one start (default: the two above).
        max_iter, tolerance, min_noise: as :func:`kbm_torch.solvers.bayes.optimise_evidence` (noise floor
            ``max(min_noise, 1e-6 * RMS)``; only the active ratios are optimised), per start.

    Returns:
        the best evaluated hyperparameters and a :class:`KernelBayesInfo` (a
        :class:`~kbm_torch.exceptions.ConvergenceWarning` when the kept start stopped at the iteration
        limit or on a failed step).
    """
    starts = (
        [init.to(y)]
        if init is not None
        else [initial_hyper(parts, mask, y.shape[1]), noise_start(parts, mask, y.shape[1])]
    )
    runs = [_optimise_from(parts, mask, y, s, max_iter, tolerance, min_noise) for s in starts]
    hyper, info, stopped = max(runs, key=lambda r: float(r[1].log_evidence.sum()))
    info.starts = [float(r[1].log_evidence.sum()) for r in runs]
    warn_stopped(
        stopped,
        max_iter=max_iter,
        evaluations=len(info.history),
        tolerance=tolerance,
        advice="raise max_iter, or pass hyper to fix the hyperparameters",
        stacklevel=stacklevel + 1,
    )
    return hyper, info


def _optimise_from(
    parts: torch.Tensor,
    mask: torch.Tensor,
    y: torch.Tensor,
    init: KernelHyper,
    max_iter: int,
    tolerance: float,
    min_noise: float,
) -> tuple[KernelHyper, KernelBayesInfo, str]:
    """One L-BFGS run from ``init``; the third result says how it stopped early ("" when converged)."""
    _check(y, parts, init)
    dt, dev = y.dtype, y.device
    rms = y.pow(2).mean(0).sqrt()
    floor = torch.maximum(1e-6 * rms, torch.as_tensor(min_noise, dtype=dt, device=dev))
    mask = mask.to(dev)
    log_r0 = init.ratio.log()
    params = [
        log_r0[mask].clone().requires_grad_(True),
        init.scale.log().clone().requires_grad_(True),
        (init.noise - floor).clamp_min(1e-300).log().clone().requires_grad_(True),
    ]

    def unpack(ps: list[torch.Tensor]) -> KernelHyper:
        log_r = log_r0.masked_scatter(mask, ps[0])
        return KernelHyper(log_r.exp(), ps[1].exp(), floor + ps[2].exp())

    run = minimise(
        params, lambda ps: -log_evidence(parts, mask, y, unpack(ps)).sum(), max_iter=max_iter, tolerance=tolerance
    )
    with torch.no_grad():
        hyper = unpack(run.params)
        ev = log_evidence(parts, mask, y, hyper)
    status = FitStatus.MAX_ITERATIONS if run.stopped else FitStatus.CONVERGED
    info = KernelBayesInfo(hyper, ev, True, run.history, status=status, n_iter=run.n_iter, n_samples=y.shape[0])
    return hyper, info, run.stopped


@dataclass
class KernelPosterior:
    """A fitted function-space posterior (all in the targets' units).

    Attributes:
        duals: ``(n, out)`` ``alpha_o = C_o^-1 y_o`` (``y`` the residuals of the prior mean): the
            posterior mean of the residual is ``s_o k_r(theta, X) alpha_o``.
        chol: ``(out, n, n)`` Cholesky factors of ``C_o`` (predictive variance).
        hyper: the hyperparameters; info: the :class:`KernelBayesInfo`.
    """

    duals: torch.Tensor
    chol: torch.Tensor
    hyper: KernelHyper
    info: KernelBayesInfo


def fit_kernel_posterior(
    parts: torch.Tensor,
    mask: torch.Tensor,
    y: torch.Tensor,
    *,
    hyper: KernelHyper | None = None,
    max_iter: int = 40,
    tolerance: float = 1e-2,
    stacklevel: int = 2,
) -> KernelPosterior:
    """Posterior of the residuals ``y (n, out)`` (float64 advised), hyperparameters given or by evidence.

    Works in units of each output's RMS (results transformed back, ``p(y) = p(y / u) / u^n``).
    """
    if y.ndim != 2:
        raise ValueError(f"y must be (n, out), got shape {tuple(y.shape)}")
    unit = y.pow(2).mean(0).sqrt() if y.shape[0] else torch.ones(y.shape[1], dtype=y.dtype, device=y.device)
    unit = torch.where((unit > 0) & torch.isfinite(unit), unit, torch.ones_like(unit))
    yu = y / unit
    if hyper is None:
        hyper_u, info = optimise_evidence(
            parts, mask, yu, max_iter=max_iter, tolerance=tolerance, stacklevel=stacklevel + 1
        )
    else:
        hyper = hyper.to(y)
        hyper_u = KernelHyper(hyper.ratio, hyper.scale / unit**2, hyper.noise / unit)
        with torch.no_grad():
            info = KernelBayesInfo(hyper_u, log_evidence(parts, mask, yu, hyper_u), False, n_samples=y.shape[0])
    with torch.no_grad():
        gram = harmonic_gram(parts, hyper_u.ratio, mask)
        chol = covariance_factors(gram, hyper_u.scale, hyper_u.noise)
        duals = torch.cholesky_solve(yu.T[:, :, None], chol)[..., 0].T  # (n, out), RMS units
    hyper_t = KernelHyper(hyper_u.ratio, hyper_u.scale * unit**2, hyper_u.noise * unit)
    info = KernelBayesInfo(
        hyper_t,
        info.log_evidence - y.shape[0] * unit.log(),
        info.optimised,
        info.history,
        status=info.status,
        n_iter=info.n_iter,
        n_samples=y.shape[0],
        starts=info.starts,
    )
    # C = unit^2 C_u: chol scales by unit; alpha = C^-1 y = alpha_u / unit
    return KernelPosterior(duals / unit, chol * unit[:, None, None], hyper_t, info)


def predictive_variance(
    cross: torch.Tensor, prior_diag: torch.Tensor, chol: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """Epistemic variance ``(m, out)``: ``s_o k_r(t, t) - s_o^2 k_r(X, t)^T C_o^-1 k_r(X, t)``.

    Args:
        cross: ``(n, m)`` ``k_r(X, theta)`` (without the scale); prior_diag: ``(m,)`` ``k_r(theta, theta)``.
        chol: ``(out, n, n)`` factors of ``C_o``; scale: ``(out,)``.
    """
    v = torch.linalg.solve_triangular(chol, cross.expand(chol.shape[0], *cross.shape), upper=False)  # (out, n, m)
    var = scale[:, None] * prior_diag[None] - scale[:, None] ** 2 * (v * v).sum(1)
    return var.T.clamp_min(0)
