"""Bayesian linear regression in weight space on tensor-product trigonometric features.

Features ``t(theta) = kron_j (1, cos theta_j, sin theta_j)`` (P = 3**dof), one output at a time:

    w ~ N(mu0, s * S),   S = kron_j diag(1, r_j, r_j),     x = t^T w + N(0, noise^2)

The implied kernel is ``k(theta, theta') = s * prod_j (1 + r_j cos(theta_j - theta'_j))`` (a GP with this
kernel and this model are the same thing, computed here in weight space: O(P^3), no N x N matrices).
Everything is computed from the normal-equation statistics of ``t``: ``G = T^T T``, ``h = T^T x``,
``sq = x^T x``, ``n``. Hyperparameters: per-joint ratios ``r_j`` (shared by the outputs), per-output
scale ``s_o`` and noise ``noise_o``.

The evidence is maximised by Newton's method with closed-form gradient and Hessian
(:func:`evidence_and_gradient`, :func:`optimise_evidence`): the prior is diagonal in these
coordinates, so every derivative needs only the posterior mean and covariance of one Cholesky
factorisation per output, and a handful of steps suffices (dof 7 in ~20 s instead of ~5 min).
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
        n_iter: iterations of the optimisation (Newton steps, or L-BFGS iterations; 0 for given
            hyperparameters).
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


def prior_exponents(dof: int, like: torch.Tensor) -> torch.Tensor:
    """``(P, dof)`` 0/1: whether feature ``i`` carries a (cos, sin) factor of joint ``j``, i.e. the power of
    ``r_j`` in :func:`prior_shape` (``log S = E @ log r``)."""
    two = torch.full((dof,), 2.0, dtype=like.dtype, device=like.device)
    cols = [prior_shape(torch.where(torch.arange(dof, device=like.device) == j, two, 1.0)).log2() for j in range(dof)]
    return torch.stack(cols, dim=1).round()


def _triangular_inverse(chol: torch.Tensor) -> torch.Tensor:
    """``L^-1`` of a lower triangular factor (one triangular solve with the identity)."""
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device)
    return torch.linalg.solve_triangular(chol, eye, upper=False)


def _inverse_diagonal(chol: torch.Tensor) -> torch.Tensor:
    """``diag((L L^T)^-1)`` of a lower Cholesky factor: the squared column norms of ``L^-1``."""
    return _triangular_inverse(chol).square_().sum(0)


def _chol_solve(rhs: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """``(L L^T)^-1 rhs`` by two triangular solves (``torch.cholesky_solve`` is ~30x slower for a few
    right-hand sides at P = 2187 on the CPU, torch 2.13)."""
    return torch.linalg.solve_triangular(chol.mT, torch.linalg.solve_triangular(chol, rhs, upper=False), upper=True)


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
    chol = None
    for o in range(stats.n_outputs):
        if chol is None or not torch.equal(penalty[o], penalty[o - 1]):  # one factor for equal penalties
            a = stats.gram.clone()
            a.diagonal().add_(penalty[o])
            chol, bad = torch.linalg.cholesky_ex(a)
            del a
            if int(bad) != 0:
                return None
        means.append(_chol_solve(stats.moment[:, o : o + 1], chol)[:, 0])
    mean = torch.stack(means, dim=1)
    return EvidenceReference(penalty, mean, stats.sq - (stats.moment * mean).sum(0))


def log_evidence(
    stats: NormalEquations,
    hyper: BayesHyper,
    *,
    reference: EvidenceReference | None = None,
    chol: list[torch.Tensor] | torch.Tensor | None = None,
) -> torch.Tensor:
    """Log marginal likelihood per output, ``(out,)``; differentiable in the hyperparameters.

    ``log N(x; 0, noise^2 I + T (s S) T^T)`` by the matrix determinant lemma and Woodbury:
    ``-1/2 [sq/noise^2 - h^T A^-1 h / noise^4 + log|A| + log|s S| + n log(2 pi noise^2)]``.
    With a ``reference`` (:func:`evidence_reference`) the data term is taken from it without the
    cancellation of the first two terms (the value differs by a constant rounding offset; smooth
    in the hyperparameters, for optimisation). ``chol``: ``(out, P, P)`` the Cholesky factors of the
    precisions at ``hyper`` where already computed (:class:`EvidenceEvaluation`; not differentiable).
    """
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    out = []
    for o in range(stats.n_outputs):
        s, nz = hyper.scale[o].to(stats.gram), hyper.noise[o].to(stats.gram)
        factor = _precision_chol(stats.gram, shape, s, nz) if chol is None else chol[o]
        h = stats.moment[:, o]
        if reference is None:
            z = torch.linalg.solve_triangular(factor, h[:, None], upper=False)[:, 0]
            quad = stats.sq[o] / nz**2 - (z @ z) / nz**4
        else:
            m = _chol_solve(h[:, None], factor)[:, 0] / nz**2  # (G + Lambda)^-1 h
            penalty = nz**2 / (s * shape)  # Lambda
            quad = (reference.residual[o] + reference.mean[:, o] @ ((penalty - reference.penalty[o]) * m)) / nz**2
        logdet_a = 2 * factor.diagonal().log().sum()
        logdet_prior = (torch.log(s) * shape.numel()) + shape.log().sum()
        out.append(-0.5 * (quad + logdet_a + logdet_prior + stats.count * torch.log(2 * math.pi * nz**2)))
    return torch.stack(out)


@dataclass
class EvidenceEvaluation:
    """:func:`evidence_and_gradient` at one point.

    Attributes:
        loss: the negative total log evidence (the objective of :func:`optimise_evidence`).
        gradient: ``[d/d log r (dof,), d/d log s (out,), d/d u (out,)]`` of ``loss``, with the noise
            ``floor + exp(u)`` (empty for ``order=0``).
        log_evidence: ``(out,)`` per output (from the reference where one is given).
        chol: per output the Cholesky factor of the posterior precision, ``(P, P)``.
        hessian: ``(dof + 2 out, dof + 2 out)`` second derivatives of ``loss`` in the order of
            ``gradient`` (``order=2``), else None.
        covariance: per output the posterior covariance ``A^-1`` (``order=2``), else empty.
    """

    loss: torch.Tensor
    gradient: list[torch.Tensor]
    log_evidence: torch.Tensor
    chol: list[torch.Tensor]
    hessian: torch.Tensor | None = None
    covariance: list[torch.Tensor] = field(default_factory=list)


def _symmetric_inverse(chol: torch.Tensor) -> torch.Tensor:
    """``(L L^T)^-1 = L^-T L^-1`` of a lower Cholesky factor, by two triangular solves (symmetrised).

    Not ``torch.cholesky_inverse`` (LAPACK ``potri``, fewer flops): with MKL on 2 threads of a loaded
    machine it took 45 s at P = 2187 against 0.7 s on one thread (torch 2.13), where the triangular
    solves take 0.8 s at either thread count. Nor SciPy's ``dpotri``: a second BLAS thread pool
    (OpenBLAS beside torch's MKL / OpenMP) whose threads contend with torch's."""
    inv = _triangular_inverse(chol)
    full = torch.linalg.solve_triangular(chol.mT, inv, upper=True)
    return full.add_(full.mT.clone()).mul_(0.5)


@torch.no_grad()
def evidence_and_gradient(
    stats: NormalEquations,
    log_ratio: torch.Tensor,
    log_scale: torch.Tensor,
    log_excess: torch.Tensor,
    floor: torch.Tensor,
    *,
    reference: EvidenceReference | None = None,
    exponents: torch.Tensor | None = None,
    order: int = 1,
    chol: list[torch.Tensor] | None = None,
) -> EvidenceEvaluation:
    """The negative total log evidence and its analytic gradient (and Hessian) in the optimiser's coordinates.

    The same value as ``-log_evidence(stats, hyper, reference=reference).sum()`` at
    ``hyper = (exp(log_ratio), exp(log_scale), floor + exp(log_excess))``; the gradient is what autograd
    gives for it, computed in closed form per output from one Cholesky factor ``L`` of the precision
    ``A = D + beta G`` (``D = (s S)^-1``, ``beta = noise^-2``), the posterior mean ``m`` and
    ``Sigma = A^-1``. With ``f = -2 log evidence``, ``a_i = log D_i`` and ``b = log beta``:

    - ``df / da_i = D_i (m_i^2 + Sigma_ii) - 1``, so ``df / d log s = -sum_i (.)`` and
      ``df / d log r_j = -sum_i E_ij (.)`` (:func:`prior_exponents`, summed over the outputs);
    - ``df / db = beta |x - T m|^2 + beta tr(Sigma G) - n`` with ``|x - T m|^2 = R - m^T Lambda m``
      (``R = sq - h^T m`` from the reference, ``Lambda = D / beta``) and
      ``beta tr(Sigma G) = P - sum_i D_i Sigma_ii`` (``Sigma A = I``): no ``G`` product;
    - (``order=2``) ``d2f / da_i da_k = delta_ik D_i (m_i^2 + Sigma_ii) - 2 D_i D_k m_i m_k Sigma_ik
      - D_i D_k Sigma_ik^2``, ``d2f / da_i db = D_i [2 m_i (Sigma D m)_i - Sigma_ii + (Sigma D Sigma)_ii]``,
      ``d2f / db2 = beta |x - T m|^2 - 2 (D m)^T Sigma (D m) + sum_i D_i Sigma_ii - D^T (Sigma o Sigma) D``
      (from ``dm / da_k = -Sigma_:k D_k m_k``, ``dm / db = Sigma D m``, ``dA / db = A - D``).

    ``order=0`` gives the value alone (one Cholesky factorisation, ``P^3 / 3`` flops per output),
    ``order=1`` adds ``diag(Sigma)`` (one triangular inverse, ``P^3 / 3``), ``order=2`` the full
    ``Sigma`` (``2 P^3 / 3``) and ``O(P^2)`` contractions. ``chol``: the factors of an ``order=0``
    evaluation at the same point, to extend it without refactorising.

    Raises:
        torch.linalg.LinAlgError: a precision matrix is not positive definite.
    """
    gram = stats.gram
    dt = gram.dtype
    p = stats.n_features
    dof, n_out = log_ratio.numel(), stats.n_outputs
    if exponents is None:
        exponents = prior_exponents(dof, gram)
    shape = prior_shape(log_ratio.to(dt).exp())
    log_shape_sum = shape.log().sum()
    g_ratio = torch.zeros(dof, dtype=dt, device=gram.device)
    g_scale = torch.zeros(n_out, dtype=dt, device=gram.device)
    g_excess = torch.zeros(n_out, dtype=dt, device=gram.device)
    k = dof + 2 * n_out
    hess = torch.zeros(k, k, dtype=dt, device=gram.device) if order >= 2 else None
    # E with a column of ones: the derivatives of a = log D in (log r, log s_o) are -[E, 1]
    ext = torch.cat((exponents, torch.ones(p, 1, dtype=dt, device=gram.device)), dim=1)
    evidences, chols, covs = [], [], []
    n = stats.count
    for o in range(n_out):
        s = log_scale[o].to(dt).exp()
        excess = log_excess[o].to(dt).exp()
        nz = floor[o] + excess
        beta = 1.0 / nz**2
        prec = 1.0 / (s * shape)  # D
        if chol is None:
            a = gram / nz**2
            a.diagonal().add_(prec)
            factor, bad = torch.linalg.cholesky_ex(a)
            del a
            if int(bad) != 0:
                raise torch.linalg.LinAlgError(f"the posterior precision of output {o} is not positive definite")
        else:
            factor = chol[o]
        h = stats.moment[:, o]
        m = _chol_solve(h[:, None], factor)[:, 0] / nz**2  # posterior mean = (G + Lambda)^-1 h
        penalty = nz**2 / (s * shape)  # Lambda
        if reference is None:
            resid = stats.sq[o] - h @ m
        else:
            resid = reference.residual[o] + reference.mean[:, o] @ ((penalty - reference.penalty[o]) * m)
        logdet_a = 2 * factor.diagonal().log().sum()
        logdet_prior = torch.log(s) * p + log_shape_sum
        f = resid / nz**2 + logdet_a + logdet_prior + n * torch.log(2 * math.pi * nz**2)
        evidences.append(-0.5 * f)
        chols.append(factor)
        if order < 1:
            continue
        cov = None
        if order >= 2:
            cov = _symmetric_inverse(factor)
            sigma = cov.diagonal()
            covs.append(cov)
        else:
            sigma = _inverse_diagonal(factor)
        data_b = beta * (resid - m @ (penalty * m))  # beta |x - T m|^2
        d_a = prec * (m * m + sigma) - 1.0
        g_scale[o] = -0.5 * d_a.sum()
        g_ratio -= 0.5 * (exponents.T @ d_a)
        d_b = data_b + (p - (prec * sigma).sum()) - n
        b1 = -2.0 * excess / nz  # db/du, b = log beta = -2 log(floor + exp(u))
        g_excess[o] = 0.5 * d_b * b1
        if hess is None or cov is None:
            continue
        dm = prec * m  # D m
        w = dm[:, None] * ext  # diag(D m) [E, 1]; its last column is D m
        wd = prec[:, None] * ext  # diag(D) [E, 1]; its last column is D
        cov_w = cov @ w
        cov_dm = cov_w[:, -1]  # Sigma D m
        sq_wd = torch.mul(cov, cov) @ wd
        sq_d = sq_wd[:, -1]  # (Sigma o Sigma) D = diag(Sigma D Sigma)
        # a-a block contracted with [E, 1] on both sides
        h_aa = (ext * (prec * (m * m + sigma))[:, None]).T @ ext - 2 * w.T @ cov_w - wd.T @ sq_wd
        h_ab = prec * (2 * m * cov_dm - sigma + sq_d)  # (P,)
        h_bb = data_b - 2 * dm @ cov_dm + (prec * sigma).sum() - prec @ sq_d
        u_idx = dof + n_out + o
        idx = torch.tensor([*range(dof), dof + o], device=gram.device)  # (log r, log s_o)
        hess[idx[:, None], idx[None, :]] += 0.5 * h_aa
        cross = -(ext.T @ h_ab) * b1  # (dof + 1,)
        hess[idx, u_idx] += 0.5 * cross
        hess[u_idx, idx] += 0.5 * cross
        hess[u_idx, u_idx] += 0.5 * (h_bb * b1**2 + d_b * (b1 + 0.5 * b1**2))
    ev = torch.stack(evidences)
    grad = [g_ratio, g_scale, g_excess] if order >= 1 else []
    return EvidenceEvaluation(-ev.sum(), grad, ev, chols, hess, covs)


def posterior(
    stats: NormalEquations,
    hyper: BayesHyper,
    *,
    chol: list[torch.Tensor] | torch.Tensor | None = None,
    covariance: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior mean ``(P, out)`` and covariance ``(out, P, P)`` of the coefficients (zero prior mean;
    for a prior mean, pass the statistics of the residual, :func:`residual_statistics`). ``chol``: the
    Cholesky factors of the precisions at ``hyper`` where already computed, per output; ``covariance``
    (with ``chol``): their inverses, likewise (:class:`EvidenceEvaluation`)."""
    _check(stats, hyper)
    shape = prior_shape(hyper.ratio.to(stats.gram))
    means, covs = [], []
    for o in range(stats.n_outputs):
        s, nz = hyper.scale[o].to(stats.gram), hyper.noise[o].to(stats.gram)
        factor = _precision_chol(stats.gram, shape, s, nz) if chol is None else chol[o]
        means.append(_chol_solve(stats.moment[:, o : o + 1], factor)[:, 0] / nz**2)
        covs.append(_symmetric_inverse(factor) if chol is None or not covariance else covariance[o])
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
    optimiser: str = "auto",
) -> tuple[BayesHyper, BayesInfo]:
    """Choose the hyperparameters by maximising the total log evidence (Newton on log-parameters).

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
        max_iter: cap on Newton steps (L-BFGS iterations).
        tolerance: stop when the predicted remaining gain of the log evidence (Newton decrement;
            L-BFGS: its change between iterations) is below this (nats): differences of a few
            hundredths of a nat do not matter for the posterior.
        min_noise: absolute lower bound of the noise standard deviation; the bound used is the larger
            of this and 1e-6 times the RMS of each output (keeps noiseless data well posed).
        two_starts: also optimise from :func:`noise_start` and keep the better optimum.
        optimiser: ``"newton"`` (:func:`_newton`), ``"lbfgs"`` (L-BFGS with the analytic gradient:
            the same path as before, to rounding) or ``"lbfgs-autograd"`` (the implementation before
            issue 17: L-BFGS through autograd, kept as the reference); ``"auto"`` (default): Newton
            with at least as many samples as parameters, else ``"lbfgs"``: with fewer the default is
            the function-space route, whose L-BFGS (:mod:`kbm_torch.solvers.kernel_bayes`) then
            reaches the same optimum as a weight-space fit forced with ``route="weight"``.

    Speed (issue 17 item 4): every evaluation is ``O(P^3)`` (Cholesky factors of the ``P x P``
    precisions), so the cost is their number and kind. The default evaluates the derivatives in
    closed form (:func:`evidence_and_gradient`: no autograd graph; the Hessian from ``m`` and
    ``Sigma`` in ``O(P^2)``) and takes Newton steps from :func:`initial_hyper` with the noise of the
    least-squares residual (:func:`_residual_noise_start`): 4-6 evaluations of one Cholesky factor and
    one inverse per output, where L-BFGS through autograd took 30-40 evaluations of several ``P^3``
    each (dof 7, P = 2187, n = 2P: ``KBM.fit`` 20-23 s on a shared 2-core machine against 316-500 s,
    benchmarks/results/bench_bayes_dof7.md). Optimum: compared with L-BFGS through autograd
    converged to 1e-8 nats at dof 4-5 (tests/solvers/test_bayes_fast_evidence.py), the log evidence
    agrees within 0.03 nats and the hyperparameters within 3 % (log-parameters within 0.03; for
    noiseless data, noise at its floor, the evidence only: there its rounding noise of ~0.01 nats
    leaves the flattest ratio undetermined); the L-BFGS run of
    ``"lbfgs-autograd"`` at the default tolerance stops up to ~0.5 nats short of that optimum (up to
    ~40 % off in the flat directions of the ratios), so the new result is at least as good as the old
    one to within 0.03 nats.

    The objective is evaluated from a reference at the noise floor (:class:`EvidenceReference`):
    the plain formula's rounding noise exceeds ``tolerance`` for nearly noiseless data, which
    made the result depend on the targets' units at the 1e-3 level.

    Returns:
        the best evaluated :class:`BayesHyper` and a :class:`BayesInfo` (a
        :class:`~kbm_torch.exceptions.ConvergenceWarning` when it stopped at ``max_iter`` (L-BFGS:
        or at its evaluation limit), or a step failed).
    """
    hyper, info, _ = _optimise_evidence(
        stats,
        dof,
        init=init,
        max_iter=max_iter,
        tolerance=tolerance,
        min_noise=min_noise,
        two_starts=two_starts,
        stacklevel=stacklevel + 1,
        optimiser=optimiser,
    )
    return hyper, info


def _optimise_evidence(
    stats: NormalEquations,
    dof: int,
    *,
    init: BayesHyper | None,
    max_iter: int,
    tolerance: float,
    min_noise: float,
    two_starts: bool,
    stacklevel: int,
    optimiser: str,
) -> tuple[BayesHyper, BayesInfo, EvidenceEvaluation | None]:
    """:func:`optimise_evidence`, also returning the evaluation at the optimum where kept (its Cholesky
    factors and, after Newton, covariances: for :func:`posterior`)."""
    if optimiser == "auto":
        optimiser = "newton" if stats.count >= stats.n_features else "lbfgs"
    if optimiser not in OPTIMISERS:
        raise ValueError(f"optimiser must be one of {OPTIMISERS + ('auto',)}, got {optimiser!r}")
    if init is not None:
        starts = [init]
    else:
        starts = [initial_hyper(stats, dof)] + ([noise_start(stats, dof)] if two_starts else [])
    runs = [
        _optimise_from(stats, start, max_iter, tolerance, min_noise, optimiser, residual_start=init is None and k == 0)
        for k, start in enumerate(starts)
    ]
    hyper, info, stopped, final = max(runs, key=lambda r: float(r[1].log_evidence.sum()))
    warn_stopped(
        stopped,
        max_iter=max_iter,
        evaluations=len(info.history),
        tolerance=tolerance,
        advice="raise max_iter, or pass hyper",
        stacklevel=stacklevel + 1,
        optimiser="Newton" if optimiser == "newton" else "L-BFGS",
    )
    return hyper, info, final


OPTIMISERS = ("newton", "lbfgs", "lbfgs-autograd")


def _noise_floor(stats: NormalEquations, min_noise: float) -> torch.Tensor:
    """The lower bound of the noise: relative to the data (noiseless data would drive it to zero and the
    precision matrix to overflow) and at least ``min_noise``."""
    rms = (stats.sq / stats.count).sqrt()
    return torch.maximum(1e-6 * rms, torch.as_tensor(min_noise, dtype=stats.gram.dtype, device=stats.gram.device))


def _residual_noise_start(
    stats: NormalEquations, start: BayesHyper, reference: EvidenceReference | None, floor: torch.Tensor
) -> BayesHyper:
    """``start`` with the noise of the (nearly unregularised) least-squares residual ``RSS / (n - P)``,
    ``RSS = r_0`` of the reference at the noise floor (:class:`EvidenceReference`, no further
    factorisation), where there are clearly more samples than parameters (``n >= 1.25 P``); else
    ``start``. Saves the Newton iterations that walk the noise down from :func:`initial_hyper`'s 10 %
    of the RMS."""
    p, n = stats.n_features, stats.count
    if reference is None or n < 1.25 * p:
        return start
    sigma = (reference.residual.clamp_min(0) / (n - p)).sqrt()
    if not bool(torch.isfinite(sigma).all()):
        return start
    return BayesHyper(start.ratio, start.scale, torch.maximum(sigma, 2 * floor))


def _optimise_from(
    stats: NormalEquations,
    init: BayesHyper,
    max_iter: int,
    tolerance: float,
    min_noise: float,
    optimiser: str = "newton",
    *,
    residual_start: bool = False,
) -> tuple[BayesHyper, BayesInfo, str, EvidenceEvaluation | None]:
    """One run from ``init``; the third result says how it stopped early ("" when converged), the fourth
    is the evaluation at the result where kept (None: recompute). ``residual_start`` (Newton): start
    from the least-squares noise instead (:func:`_residual_noise_start`)."""
    _check(stats, init)
    floor = _noise_floor(stats, min_noise)
    reference = evidence_reference(stats, BayesHyper(init.ratio.to(stats.gram), init.scale.to(stats.gram), floor))
    if residual_start and optimiser == "newton":
        init = _residual_noise_start(stats, init, reference, floor)
    params = [
        init.ratio.to(stats.gram).log().clone(),
        init.scale.to(stats.gram).log().clone(),
        (init.noise.to(stats.gram) - floor).clamp_min(1e-300).log().clone(),
    ]

    def unpack(ps):
        return BayesHyper(ps[0].exp(), ps[1].exp(), floor + ps[2].exp())

    errors = (torch.linalg.LinAlgError, ValueError, RuntimeError)
    exponents = prior_exponents(init.ratio.numel(), stats.gram)
    final: EvidenceEvaluation | None = None
    if optimiser == "newton":
        newton = _newton(stats, params, floor, reference, exponents, max_iter, tolerance, errors)
        if newton is not None:
            result, history, n_iter, stopped, final = newton
            with torch.no_grad():
                hyper = unpack(result)
                ev = log_evidence(stats, hyper, chol=final.chol)
            status = FitStatus.MAX_ITERATIONS if stopped else FitStatus.CONVERGED
            return hyper, BayesInfo(hyper, ev, True, history, status=status, n_iter=n_iter), stopped, final
        optimiser = "lbfgs"  # the start is not well posed: L-BFGS, whose line search backs off
    best: dict[str, Any] = {"loss": math.inf, "params": None, "evaluation": None}
    if optimiser == "lbfgs-autograd":
        params = [q.requires_grad_(True) for q in params]
        run = minimise(
            params,
            lambda ps: -log_evidence(stats, unpack(ps), reference=reference).sum(),
            max_iter=max_iter,
            tolerance=tolerance,
            step_errors=errors,
        )
    else:

        def loss_and_gradient(ps: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
            e = evidence_and_gradient(stats, ps[0], ps[1], ps[2], floor, reference=reference, exponents=exponents)
            value = float(e.loss)
            if math.isfinite(value) and value < best["loss"]:  # the factors of the point minimise keeps
                best.update(loss=value, params=[q.detach().clone() for q in ps], evaluation=e)
            return e.loss, e.gradient

        run = minimise(
            params, loss_and_gradient, max_iter=max_iter, tolerance=tolerance, step_errors=errors, gradient=True
        )
        if best["params"] is not None and all(torch.equal(a, b) for a, b in zip(best["params"], run.params)):
            final = best["evaluation"]
    with torch.no_grad():
        hyper = unpack(run.params)
        ev = log_evidence(stats, hyper, chol=None if final is None else final.chol)
    status = FitStatus.MAX_ITERATIONS if run.stopped else FitStatus.CONVERGED
    info = BayesInfo(hyper, ev, True, run.history, status=status, n_iter=run.n_iter)
    return hyper, info, run.stopped, final


def _newton(
    stats: NormalEquations,
    params: list[torch.Tensor],
    floor: torch.Tensor,
    reference: EvidenceReference | None,
    exponents: torch.Tensor,
    max_iter: int,
    tolerance: float,
    errors: tuple[type[BaseException], ...],
) -> tuple[list[torch.Tensor], list[float], int, str, EvidenceEvaluation] | None:
    """Newton's method with the exact Hessian (:func:`evidence_and_gradient`, ``order=2``) on the
    log-parameters, in a trust region.

    The Hessian is shifted to be positive definite where it is not; a trial step costs one Cholesky
    factorisation per output (``order=0``) and is accepted when it decreases the loss by at least a
    tenth of the quadratic model's prediction (else the region shrinks), after which the factors are
    reused for the derivatives. Converged when the Newton decrement ``g^T H^-1 g / 2`` (the predicted
    remaining decrease, H positive definite) is below ``tolerance`` nats.

    Returns:
        the parameters, the loss per evaluation, the accepted steps, how it stopped ("" when
        converged) and the evaluation at the result; None when the start itself is not well posed.
    """
    dof, n_out = params[0].numel(), params[1].numel()
    sizes = [dof, n_out, n_out]

    def evaluate(x: torch.Tensor, order: int, chol: list[torch.Tensor] | None = None) -> EvidenceEvaluation:
        ratio, scale, excess = torch.split(x, sizes)
        return evidence_and_gradient(
            stats, ratio, scale, excess, floor, reference=reference, exponents=exponents, order=order, chol=chol
        )

    x = torch.cat(params)
    try:
        e = evaluate(x, 2)
    except errors:
        return None
    if not bool(torch.isfinite(e.loss)):
        return None
    assert e.hessian is not None
    history = [float(e.loss)]
    radius, n_iter, stopped = 1.0, 0, ""
    while True:
        g, hess = torch.cat(e.gradient), e.hessian
        if not (bool(torch.isfinite(g).all()) and bool(torch.isfinite(hess).all())):
            stopped = "on a failed step"
            break
        lam, vec = torch.linalg.eigh(0.5 * (hess + hess.T))
        gv = vec.T @ g
        if float(lam[0]) > 0 and float(0.5 * (gv * gv / lam).sum()) < tolerance:
            break  # converged
        if n_iter >= max_iter:
            stopped = "at its iteration limit"
            break
        top = float(lam.abs().max())
        shift = max(0.0, -float(lam[0])) + 1e-8 * top
        accepted = False
        for _ in range(30):
            step = -(vec @ (gv / (lam + shift)))
            norm = float(step.norm())
            if norm > radius:  # on the boundary of the region: more shift, not a truncated step
                lo, hi = shift, shift + float(g.norm()) / radius + top
                for _ in range(60):
                    mid = 0.5 * (lo + hi)
                    if float((gv / (lam + mid)).norm()) > radius:
                        lo = mid
                    else:
                        hi = mid
                step = -(vec @ (gv / (lam + hi)))
                norm = float(step.norm())
            predicted = -float(g @ step + 0.5 * step @ (hess @ step))
            try:
                trial = evaluate(x + step, 0)
                value = float(trial.loss)
            except errors:
                value = math.inf
            history.append(value)
            if math.isfinite(value) and history[-1] < float(e.loss) and float(e.loss) - value >= 0.1 * predicted:
                accepted = True
                if float(e.loss) - value > 0.75 * predicted and norm > 0.9 * radius:
                    radius *= 2.0
                break
            radius = 0.25 * min(radius, norm)
        if not accepted:
            stopped = "on a failed step"
            break
        try:
            e = evaluate(x + step, 2, chol=trial.chol)
        except errors:
            stopped = "on a failed step"
            break
        x = x + step
        n_iter += 1
    return list(torch.split(x, sizes)), history, n_iter, stopped, e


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
    optimiser: str = "auto",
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
        optimiser: of :func:`optimise_evidence`; after Newton the posterior reuses the factors and
            covariances of its last evaluation (no further ``O(P^3)`` work).

    Returns:
        posterior mean ``(P, out)``, covariance ``(out, P, P)``, the hyperparameters and a :class:`BayesInfo`.
    """
    if prior_mean is not None:
        stats = residual_statistics(stats, prior_mean)
    unit = (stats.sq / stats.count).sqrt()
    unit = torch.where((unit > 0) & torch.isfinite(unit), unit, torch.ones_like(unit))
    stats = scaled_statistics(stats, unit)
    final = None
    if hyper is None:
        hyper_u, info, final = _optimise_evidence(
            stats,
            dof,
            init=None,
            max_iter=max_iter,
            tolerance=tolerance,
            min_noise=1e-9,
            two_starts=False,
            stacklevel=stacklevel + 1,
            optimiser=optimiser,
        )
    else:
        hyper = hyper.to(stats.gram)
        hyper_u = BayesHyper(hyper.ratio, hyper.scale / unit**2, hyper.noise / unit)
        with torch.no_grad():
            info = BayesInfo(hyper_u, log_evidence(stats, hyper_u), False)
    with torch.no_grad():
        if final is None:
            mean, cov = posterior(stats, hyper_u)
        else:
            mean, cov = posterior(stats, hyper_u, chol=final.chol, covariance=final.covariance)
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
