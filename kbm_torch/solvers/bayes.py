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

import torch

from ..basis.tensor import tensor_product_rows
from .normal_equations import NormalEquations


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

    def to(self, *args, **kwargs) -> "BayesHyper":
        return BayesHyper(self.ratio.to(*args, **kwargs), self.scale.to(*args, **kwargs), self.noise.to(*args, **kwargs))

    def as_dict(self) -> dict:
        return {"ratio": self.ratio.tolist(), "scale": self.scale.tolist(), "noise": self.noise.tolist()}


@dataclass
class BayesInfo:
    """Result of a Bayesian fit.

    Attributes:
        hyper: the hyperparameters used.
        log_evidence: ``(out,)`` log marginal likelihood per output.
        optimised: whether the hyperparameters were chosen by maximising the evidence.
        history: negative total log evidence per optimiser evaluation.
    """

    hyper: BayesHyper
    log_evidence: torch.Tensor
    optimised: bool
    history: list[float] = field(default_factory=list)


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


def log_evidence(stats: NormalEquations, hyper: BayesHyper) -> torch.Tensor:
    """Log marginal likelihood per output, ``(out,)``; differentiable in the hyperparameters.

    ``log N(x; 0, noise^2 I + T (s S) T^T)`` by the matrix determinant lemma and Woodbury:
    ``-1/2 [sq/noise^2 - h^T A^-1 h / noise^4 + log|A| + log|s S| + n log(2 pi noise^2)]``.
    """
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    out = []
    for o in range(stats.n_outputs):
        s, nz = hyper.scale[o].to(stats.gram), hyper.noise[o].to(stats.gram)
        chol = _precision_chol(stats.gram, shape, s, nz)
        h = stats.moment[:, o]
        z = torch.linalg.solve_triangular(chol, h[:, None], upper=False)[:, 0]
        quad = stats.sq[o] / nz**2 - (z @ z) / nz**4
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


def optimise_evidence(
    stats: NormalEquations,
    dof: int,
    *,
    init: BayesHyper | None = None,
    max_iter: int = 40,
    tolerance: float = 1e-2,
    min_noise: float = 1e-9,
) -> tuple[BayesHyper, BayesInfo]:
    """Choose the hyperparameters by maximising the total log evidence (L-BFGS on log-parameters).

    Args:
        stats: statistics of the trigonometric features (float64 advised).
        dof: number of joints.
        init: starting point (default :func:`initial_hyper`).
        max_iter: cap on L-BFGS iterations.
        tolerance: stop when the negative log evidence changes by less than this (nats): differences
            of a few hundredths of a nat do not matter for the posterior.
        min_noise: absolute lower bound of the noise standard deviation; the bound used is the larger
            of this and 1e-6 times the RMS of each output (keeps noiseless data well posed).

    Returns:
        the best evaluated :class:`BayesHyper` and a :class:`BayesInfo`.
    """
    init = initial_hyper(stats, dof) if init is None else init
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

    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=max_iter, tolerance_change=tolerance, tolerance_grad=1e-5, line_search_fn="strong_wolfe"
    )
    history: list[float] = []
    best = {"loss": float("inf"), "params": [p.detach().clone() for p in params]}

    def closure():
        opt.zero_grad()
        bad = torch.tensor(float("inf"), dtype=dt, device=dev)
        if not all(bool(torch.isfinite(p).all()) for p in params):
            history.append(float("inf"))
            return bad
        try:
            loss = -log_evidence(stats, unpack(params)).sum()
        except (torch.linalg.LinAlgError, ValueError):  # a trial step left the well-posed region
            history.append(float("inf"))
            return bad
        if not bool(torch.isfinite(loss)):
            history.append(float("inf"))
            return bad
        loss.backward()
        value = float(loss.detach())
        history.append(value)
        if value < best["loss"]:
            best["loss"], best["params"] = value, [p.detach().clone() for p in params]
        return loss

    try:
        opt.step(closure)
    except (torch.linalg.LinAlgError, ValueError, RuntimeError):
        pass  # keep the best point evaluated so far
    with torch.no_grad():
        hyper = unpack(best["params"])
        ev = log_evidence(stats, hyper)
    return hyper, BayesInfo(hyper, ev, True, history)
