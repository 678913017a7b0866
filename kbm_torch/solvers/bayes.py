"""Bayesian linear regression in weight space on tensor-product trigonometric features.

Features ``t(theta) = kron_j (1, cos theta_j, sin theta_j)`` (P = 3**dof), one output at a time:

    w ~ N(mu0, s * S),   S = kron_j diag(1, r_j, r_j),     x = t^T w + N(0, noise^2)

The implied kernel is ``k(theta, theta') = s * prod_j (1 + r_j cos(theta_j - theta'_j))`` (a GP with this
kernel and this model are the same thing, computed here in weight space: O(P^3), no N x N matrices).
Everything is computed from the normal-equation statistics of ``t``: ``G = T^T T``, ``h = T^T x``,
``sq = x^T x``, ``n``. Hyperparameters: per-joint ratios ``r_j`` (shared by the outputs), per-output
scale ``s_o`` and noise ``noise_o``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch

from ..basis.tensor import tensor_product_rows
from ..exceptions import FitStatus
from .evidence_lbfgs import minimise, warn_stopped
from .normal_equations import NormalEquations

if TYPE_CHECKING:
    from typing_extensions import Self


@dataclass
class BayesHyper:
    """Prior and noise hyperparameters (positive), see the module docstring.

    Attributes:
        ratio: ``(dof,)`` variance of the (cos, sin) factor relative to the constant, per joint.
        scale: ``(out,)`` prior variance scale per output.
        noise: ``(out,)`` observation noise standard deviation per output.
    """

    ratio: torch.Tensor
    scale: torch.Tensor
    noise: torch.Tensor

    def to(self, *args: Any, **kwargs: Any) -> Self:
        return type(self)(
            self.ratio.to(*args, **kwargs), self.scale.to(*args, **kwargs), self.noise.to(*args, **kwargs)
        )

    def as_dict(self) -> dict[str, Any]:
        return {"ratio": self.ratio.tolist(), "scale": self.scale.tolist(), "noise": self.noise.tolist()}


@dataclass
class BayesInfo:
    """Result of a Bayesian fit.

    Attributes:
        hyper: the hyperparameters used.
        log_evidence: ``(out,)`` log marginal likelihood per output.
        optimised: whether the hyperparameters were chosen by maximising the evidence.
        history: negative total log evidence per optimiser evaluation.
        status: :attr:`FitStatus.SOLVED` for given hyperparameters; after the evidence
            optimisation :attr:`FitStatus.CONVERGED`, or :attr:`FitStatus.MAX_ITERATIONS` when it
            stopped at its iteration / evaluation limit or on a failed step (with a
            :class:`~kbm_torch.exceptions.ConvergenceWarning`).
        n_iter: L-BFGS iterations of the optimisation (0 for given hyperparameters).
        method: ``"bayes"``.
        route: ``"weight"`` (the ``P x P`` posterior) or ``"kernel"`` (function space, ``n x n``:
            :mod:`kbm_torch.solvers.kernel_bayes`).
    """

    hyper: BayesHyper
    log_evidence: torch.Tensor
    optimised: bool
    history: list[float] = field(default_factory=list)
    status: FitStatus = FitStatus.SOLVED
    n_iter: int = 0
    method: str = "bayes"
    route: str = "weight"


def prior_shape(ratio: torch.Tensor) -> torch.Tensor:
    """Diagonal of ``S = kron_j diag(1, r_j, r_j)`` in the ordering of :func:`tensor_product_rows`, ``(P,)``."""
    per_joint = torch.stack((torch.ones_like(ratio), ratio, ratio), dim=-1)  # (dof, 3)
    return tensor_product_rows(per_joint[None])[0]


def _check(stats: NormalEquations, hyper: BayesHyper) -> None:
    if stats.count == 0:
        raise ValueError("no samples accumulated: a Bayesian fit needs data")
    p = stats.n_features
    if 3 ** hyper.ratio.numel() != p:
        raise ValueError(f"hyper.ratio has {hyper.ratio.numel()} joints but the statistics have {p} features")
    for name in ("scale", "noise"):
        v = getattr(hyper, name)
        if v.numel() != stats.n_outputs:
            raise ValueError(f"hyper.{name} must have one entry per output ({stats.n_outputs}), got {v.numel()}")
    for name in ("ratio", "scale", "noise"):
        v = getattr(hyper, name)
        if not bool(torch.isfinite(v).all()) or bool((v <= 0).any()):
            raise ValueError(f"hyper.{name} must be finite and > 0, got {v.tolist()}")


def _precision_chol(gram, shape, scale_o, noise_o):
    """Cholesky factor of the posterior precision ``(s S)^-1 + G / noise^2`` for one output."""
    a = gram / noise_o**2
    a = a + torch.diag(1.0 / (scale_o * shape))
    return torch.linalg.cholesky(a)


@dataclass
class EvidenceReference:
    """The data term of the evidence at a fixed point, to evaluate it elsewhere without cancellation.

    With ``Lambda = noise^2 (s S)^-1`` the data term is ``[sq - h^T (G + Lambda)^-1 h] / noise^2``:
    for nearly noiseless data a difference of two numbers ~``sq / noise^2`` (~1e14 for 200 samples at
    the noise floor 1e-6 RMS) whose rounding error (~0.05 nats) exceeds the optimiser's tolerance
    and swamps the gradient. From a reference ``Lambda_0`` with ``m_0 = (G + Lambda_0)^-1 h`` and
    ``r_0 = sq - h^T m_0`` (one rounding error, the same at every point),
    ``sq - h^T (G + Lambda)^-1 h = r_0 + m_0^T (Lambda - Lambda_0) m`` exactly, ``m = (G + Lambda)^-1 h``:
    a small correction computed to relative precision.

    Attributes:
        penalty: ``(out, P)`` diagonal of ``Lambda_0`` per output.
        mean: ``(P, out)`` ``m_0``.
        residual: ``(out,)`` ``r_0``.
    """

    penalty: torch.Tensor
    mean: torch.Tensor
    residual: torch.Tensor


@torch.no_grad()
def evidence_reference(stats: NormalEquations, hyper: BayesHyper) -> EvidenceReference | None:
    """The :class:`EvidenceReference` at ``hyper`` (None when its precision matrix is not positive definite)."""
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    penalty = (hyper.noise.to(stats.gram) ** 2)[:, None] / (hyper.scale.to(stats.gram)[:, None] * shape[None])
    means = []
    for o in range(stats.n_outputs):
        chol, bad = torch.linalg.cholesky_ex(stats.gram + torch.diag(penalty[o]))
        if int(bad) != 0:
            return None
        means.append(torch.cholesky_solve(stats.moment[:, o : o + 1], chol)[:, 0])
    mean = torch.stack(means, dim=1)
    return EvidenceReference(penalty, mean, stats.sq - (stats.moment * mean).sum(0))


def log_evidence(
    stats: NormalEquations, hyper: BayesHyper, *, reference: EvidenceReference | None = None
) -> torch.Tensor:
    """Log marginal likelihood per output, ``(out,)``; differentiable in the hyperparameters.

    ``log N(x; 0, noise^2 I + T (s S) T^T)`` by the matrix determinant lemma and Woodbury:
    ``-1/2 [sq/noise^2 - h^T A^-1 h / noise^4 + log|A| + log|s S| + n log(2 pi noise^2)]``.
    With a ``reference`` (:func:`evidence_reference`) the data term is taken from it without the
    cancellation of the first two terms (the value differs by a constant rounding offset; smooth
    in the hyperparameters, for optimisation).
    """
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    out = []
    for o in range(stats.n_outputs):
        s, nz = hyper.scale[o].to(stats.gram), hyper.noise[o].to(stats.gram)
        chol = _precision_chol(stats.gram, shape, s, nz)
        h = stats.moment[:, o]
        if reference is None:
            z = torch.linalg.solve_triangular(chol, h[:, None], upper=False)[:, 0]
            quad = stats.sq[o] / nz**2 - (z @ z) / nz**4
        else:
            m = torch.cholesky_solve(h[:, None], chol)[:, 0] / nz**2  # (G + Lambda)^-1 h
            penalty = nz**2 / (s * shape)  # Lambda
            quad = (reference.residual[o] + reference.mean[:, o] @ ((penalty - reference.penalty[o]) * m)) / nz**2
        logdet_a = 2 * chol.diagonal().log().sum()
        logdet_prior = (torch.log(s) * shape.numel()) + shape.log().sum()
        out.append(-0.5 * (quad + logdet_a + logdet_prior + stats.count * torch.log(2 * math.pi * nz**2)))
    return torch.stack(out)


def posterior(stats: NormalEquations, hyper: BayesHyper) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior mean ``(P, out)`` and covariance ``(out, P, P)`` of the coefficients (zero prior mean;
    for a prior mean, pass the statistics of the residual, :func:`residual_statistics`)."""
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    means, covs = [], []
    for o in range(stats.n_outputs):
        s, nz = hyper.scale[o].to(stats.gram), hyper.noise[o].to(stats.gram)
        chol = _precision_chol(stats.gram, shape, s, nz)
        means.append(torch.cholesky_solve(stats.moment[:, o : o + 1], chol)[:, 0] / nz**2)
        covs.append(torch.cholesky_inverse(chol))
    return torch.stack(means, dim=1), torch.stack(covs)


def residual_statistics(stats: NormalEquations, w0: torch.Tensor) -> NormalEquations:
    """Statistics of ``x - T w0`` from those of ``x`` (for a prior mean ``w0``, ``(P, out)``)."""
    w0 = w0.to(stats.gram)
    out = NormalEquations(stats.n_features, stats.n_outputs, dtype=stats.gram.dtype, device=stats.gram.device)
    gw = stats.gram @ w0
    out.gram = stats.gram
    out.moment = stats.moment - gw
    out.sq = (stats.sq - 2 * (w0 * stats.moment).sum(0) + (w0 * gw).sum(0)).clamp_min(0)
    out.count = stats.count
    return out


def initial_hyper(stats: NormalEquations, dof: int) -> BayesHyper:
    """A data-scaled starting point: r_j = 1, prior variance of the function = mean square of x,
    noise = 10% of the RMS of x."""
    ms = (stats.sq / stats.count).clamp_min(torch.finfo(stats.gram.dtype).tiny)
    dt = stats.gram.dtype
    return BayesHyper(
        ratio=torch.ones(dof, dtype=dt, device=stats.gram.device),
        scale=ms / 2.0**dof,  # k(theta, theta) = s * 2**dof at r = 1
        noise=0.1 * ms.sqrt(),
    )


def noise_start(stats: NormalEquations, dof: int) -> BayesHyper:
    """The second start of :func:`optimise_evidence`: the targets mostly noise (90 % of their RMS) and a
    small function (1 % of :func:`initial_hyper`'s prior variance); see
    :func:`kbm_torch.solvers.kernel_bayes.noise_start`."""
    first = initial_hyper(stats, dof)
    return BayesHyper(first.ratio, first.scale * 0.01, 9 * first.noise)


def optimise_evidence(
    stats: NormalEquations,
    dof: int,
    *,
    init: BayesHyper | None = None,
    max_iter: int = 40,
    tolerance: float = 1e-2,
    min_noise: float = 1e-9,
    two_starts: bool = False,
    stacklevel: int = 2,
) -> tuple[BayesHyper, BayesInfo]:
    """Choose the hyperparameters by maximising the total log evidence (L-BFGS on log-parameters).

    From :func:`initial_hyper` (signal, small noise); with ``two_starts`` also from :func:`noise_start`
    (mostly noise), keeping the one of larger evidence. The function-space route
    (:func:`kbm_torch.solvers.kernel_bayes.optimise_evidence`, fewer samples than parameters) always
    takes both: there the residual of a good prior can leave the first start in an overfitting basin
    (noise 10x too small, seen on a DH-calibrated Panda with 300 samples). Here, with at least as many
    samples as parameters, each evaluation costs ``O(P^3)`` and one start is the default.

    Args:
        stats: statistics of the trigonometric features (float64 advised).
        dof: number of joints.
        init: the one starting point (default :func:`initial_hyper`, and :func:`noise_start` with
            ``two_starts``).
        max_iter: cap on L-BFGS iterations.
        tolerance: stop when the negative log evidence changes by less than this (nats): differences
            of a few hundredths of a nat do not matter for the posterior.
        min_noise: absolute lower bound of the noise standard deviation; the bound used is the larger
            of this and 1e-6 times the RMS of each output (keeps noiseless data well posed).
        two_starts: also optimise from :func:`noise_start` and keep the better optimum.

    The objective is evaluated from a reference at the noise floor (:class:`EvidenceReference`):
    the plain formula's rounding noise exceeds ``tolerance`` for nearly noiseless data, which
    made the result depend on the targets' units at the 1e-3 level.

    Returns:
        the best evaluated :class:`BayesHyper` and a :class:`BayesInfo` (a
        :class:`~kbm_torch.exceptions.ConvergenceWarning` when L-BFGS stopped at ``max_iter`` or at
        its evaluation limit, or a step failed).
    """
    if init is not None:
        starts = [init]
    else:
        starts = [initial_hyper(stats, dof)] + ([noise_start(stats, dof)] if two_starts else [])
    runs = [_optimise_from(stats, start, max_iter, tolerance, min_noise) for start in starts]
    hyper, info, stopped = max(runs, key=lambda r: float(r[1].log_evidence.sum()))
    warn_stopped(
        stopped,
        max_iter=max_iter,
        evaluations=len(info.history),
        tolerance=tolerance,
        advice="raise max_iter, or pass hyper",
        stacklevel=stacklevel + 1,
    )
    return hyper, info


def _optimise_from(
    stats: NormalEquations, init: BayesHyper, max_iter: int, tolerance: float, min_noise: float
) -> tuple[BayesHyper, BayesInfo, str]:
    """One L-BFGS run from ``init``; the third result says how it stopped early ("" when converged)."""
    _check(stats, init)
    dt, dev = stats.gram.dtype, stats.gram.device
    rms = (stats.sq / stats.count).sqrt()
    # floor of the noise: relative to the data (noiseless data would drive it to zero and the
    # precision matrix to overflow) and at least min_noise
    floor = torch.maximum(1e-6 * rms, torch.as_tensor(min_noise, dtype=dt, device=dev))
    params = [
        init.ratio.to(stats.gram).log().clone().requires_grad_(True),
        init.scale.to(stats.gram).log().clone().requires_grad_(True),
        (init.noise.to(stats.gram) - floor).clamp_min(1e-300).log().clone().requires_grad_(True),
    ]

    def unpack(ps):
        return BayesHyper(ps[0].exp(), ps[1].exp(), floor + ps[2].exp())

    reference = evidence_reference(stats, BayesHyper(init.ratio.to(stats.gram), init.scale.to(stats.gram), floor))
    run = minimise(
        params,
        lambda ps: -log_evidence(stats, unpack(ps), reference=reference).sum(),
        max_iter=max_iter,
        tolerance=tolerance,
        step_errors=(torch.linalg.LinAlgError, ValueError, RuntimeError),
    )
    with torch.no_grad():
        hyper = unpack(run.params)
        ev = log_evidence(stats, hyper)
    status = FitStatus.MAX_ITERATIONS if run.stopped else FitStatus.CONVERGED
    return hyper, BayesInfo(hyper, ev, True, run.history, status=status, n_iter=run.n_iter), run.stopped


def scaled_statistics(stats: NormalEquations, unit: torch.Tensor) -> NormalEquations:
    """Statistics of the targets ``x / unit`` (per output) from those of ``x``."""
    out = NormalEquations(stats.n_features, stats.n_outputs, dtype=stats.gram.dtype, device=stats.gram.device)
    out.gram, out.moment, out.sq, out.count = stats.gram, stats.moment / unit, stats.sq / unit**2, stats.count
    return out


def prior_variances(hyper: BayesHyper, like: torch.Tensor) -> torch.Tensor:
    """Diagonal of the prior covariance ``s_o S``, ``(out, P)``."""
    return hyper.scale.to(like)[:, None] * prior_shape(hyper.ratio.to(like))[None]


def fit_posterior(
    stats: NormalEquations,
    dof: int,
    *,
    hyper: BayesHyper | None = None,
    prior_mean: torch.Tensor | None = None,
    max_iter: int = 40,
    tolerance: float = 1e-2,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, BayesHyper, BayesInfo]:
    """Posterior of the trigonometric coefficients, with the hyperparameters given or maximising the evidence.

    Works in units of each output's RMS: the evidence optimisation has absolute tolerances and a
    noise floor, so targets in nanometres or at 1e90 otherwise give garbage (issue 13 case 11).
    Results are transformed back (``p(x) = p(x / u) / u^n`` per output).

    Args:
        stats: statistics of the plain trigonometric features ``kron_j (1, cos, sin)``.
        dof: number of joints.
        hyper: the hyperparameters (None: :func:`optimise_evidence`).
        prior_mean: ``(P, out)`` prior mean ``w0`` of the coefficients (None: zero).

    Returns:
        posterior mean ``(P, out)``, covariance ``(out, P, P)``, the hyperparameters and a :class:`BayesInfo`.
    """
    if prior_mean is not None:
        stats = residual_statistics(stats, prior_mean)
    unit = (stats.sq / stats.count).sqrt()
    unit = torch.where((unit > 0) & torch.isfinite(unit), unit, torch.ones_like(unit))
    stats = scaled_statistics(stats, unit)
    if hyper is None:
        hyper_u, info = optimise_evidence(stats, dof, max_iter=max_iter, tolerance=tolerance, stacklevel=stacklevel + 1)
    else:
        hyper = hyper.to(stats.gram)
        hyper_u = BayesHyper(hyper.ratio, hyper.scale / unit**2, hyper.noise / unit)
        with torch.no_grad():
            info = BayesInfo(hyper_u, log_evidence(stats, hyper_u), False)
    with torch.no_grad():
        mean, cov = posterior(stats, hyper_u)
    hyper = BayesHyper(hyper_u.ratio, hyper_u.scale * unit**2, hyper_u.noise * unit)
    info = BayesInfo(
        hyper,
        info.log_evidence - stats.count * unit.log(),
        info.optimised,
        info.history,
        status=info.status,
        n_iter=info.n_iter,
    )
    mean, cov = mean * unit, cov * (unit**2)[:, None, None]
    if prior_mean is not None:
        mean = mean + prior_mean.to(mean)
    return mean, cov, hyper, info
