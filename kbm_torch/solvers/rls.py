"""Recursive least squares / Kalman update of a Gaussian posterior over linear coefficients.

Per output o, posterior ``N(m, S)`` over the coefficients, noise variance ``noise^2``, and (for
forgetting) the prior ``N(w0, S0)``, ``S0 = diag(prior_var)``, the posterior came from. One sample
``(t, x)`` with forgetting factor ``lambda`` is, in information form (``L = S^-1``, ``h = L m``):

    forget:  L <- lambda L + (1 - lambda) S0^-1,   h <- lambda h + (1 - lambda) S0^-1 w0
    update:  L <- L + t t^T / noise^2,             h <- h + t x / noise^2

After n samples, sample i (0-based) has weight ``lambda^(n-1-i)``; the state the call started from
has weight ``lambda^n`` and the prior the rest, ``1 - lambda^n``. With ``lambda = 1`` this is the plain
Kalman / RLS update and the result equals the batch posterior of the same prior and data.

**Anti-windup: stabilised forgetting (forgetting towards the prior).** Plain exponential forgetting
(``S <- S / lambda`` every step, the prior forgotten too) multiplies the covariance of every direction
the data do not excite by ``1/lambda`` per sample: after 6000 samples at ``lambda = 0.9`` that is
``10^274`` (covariance windup); the round-off of the downdate ``S -= k u^T`` grows with it, ``S`` loses
symmetry and positive definiteness and the predictions become NaN. Forgetting the *data* but not the
prior (Kulhavý & Zarrop 1993, "stabilised forgetting") keeps ``L >= S0^-1`` at every step once it holds
at the start (every posterior of that prior satisfies it), i.e. ``S <= S0``: the covariance is bounded
by the prior's, so is the predictive std, and unexcited directions relax to the prior instead of
blowing up. We chose it over directional forgetting (no closed-form batch equivalent, no bound tied to
the prior) and eigenvalue clipping (an eigendecomposition per sample, and ad hoc) because it has an
exact batch equivalent (weighted least squares plus the prior: testable, and ``lambda = 1`` is unchanged)
and a block of samples can be applied at once.

**Numerics.** Blocks (``lambda < 1``, or at least ``P`` samples) are applied in square-root
information form: the least-squares system ``[sqrt(lambda^n) chol(S)^-1; sqrt(1-lambda^n) S0^-1/2;
W^1/2 T / noise] w = [...]`` is solved by QR, and the new covariance is ``R^-1 R^-T``: symmetric
positive definite by construction, no subtraction of nearly equal matrices. Cost ``O(P^3 + n P^2)``
per block and output. Short blocks at ``lambda = 1`` use the per-sample Kalman update in the
symmetric form ``S <- S - u u^T / (noise^2 + t^T u)`` (``u = S t``, exactly symmetric), ``O(P^2)`` per
sample, so single-sample online updates stay cheap.
"""

from __future__ import annotations

import warnings

import torch


def rls_sequence(
    mean: torch.Tensor,
    cov: torch.Tensor,
    rows: torch.Tensor,
    targets: torch.Tensor,
    noise_var: torch.Tensor,
    forgetting: float = 1.0,
    *,
    prior_mean: torch.Tensor | None = None,
    prior_var: torch.Tensor | None = None,
) -> None:
    """Update ``mean (P, out)`` and ``cov (out, P, P)`` in place by the samples in order.

    Args:
        rows: ``(n, P)`` feature rows.
        targets: ``(n, out)``.
        noise_var: ``(out,)`` observation noise variances.
        forgetting: ``lambda`` in (0, 1].
        prior_mean: ``(P, out)`` mean of the prior the posterior came from; needed when ``lambda < 1``.
        prior_var: ``(out, P)`` diagonal of the prior covariance (positive); needed when ``lambda < 1``.
    """
    if not (0 < forgetting <= 1):
        raise ValueError(f"forgetting factor must lie in (0, 1], got {forgetting}")
    if forgetting < 1 and (prior_mean is None or prior_var is None):
        raise ValueError(
            "forgetting < 1 needs the prior (prior_mean, prior_var) the posterior came from: forgetting "
            "relaxes unexcited directions to it and bounds the covariance by it (anti-windup)"
        )
    n, p = rows.shape
    if n == 0:
        return
    if forgetting == 1 and n < p:
        _kalman_samples(mean, cov, rows, targets, noise_var)
    else:
        _block_update(mean, cov, rows, targets, noise_var, forgetting, prior_mean, prior_var)


def _kalman_samples(mean, cov, rows, targets, noise_var) -> None:
    """Per-sample Kalman update without forgetting, symmetric rank-one downdate."""
    for i in range(rows.shape[0]):
        t = rows[i]
        u = cov @ t  # (out, P)
        denom = noise_var + u @ t  # (out,)
        mean.add_(u.T * ((targets[i] - t @ mean) / denom))
        v = u / denom.sqrt()[:, None]
        cov.baddbmm_(v[:, :, None], v[:, None, :], alpha=-1.0)


def _inverse_factor(cov: torch.Tensor) -> torch.Tensor:
    """``G (out, P, P)`` with ``G^T G = cov^-1``: the inverse Cholesky factor.

    Falls back to an eigendecomposition with the non-positive eigenvalues clamped (and a warning)
    for a covariance that round-off (or an older, unstable update) left indefinite.
    """
    sym = (cov + cov.mT) / 2
    chol, info = torch.linalg.cholesky_ex(sym)
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device).expand_as(cov)
    if not bool((info > 0).any()):
        return torch.linalg.solve_triangular(chol, eye, upper=False)
    evals, evecs = torch.linalg.eigh(sym)
    floor = evals.amax(-1, keepdim=True).clamp_min(torch.finfo(cov.dtype).tiny) * torch.finfo(cov.dtype).eps
    warnings.warn(
        f"RLS: the posterior covariance is not positive definite (smallest eigenvalue "
        f"{float(evals.min()):.3g}); eigenvalues below {float(floor.min()):.3g} were raised to that floor",
        RuntimeWarning,
        stacklevel=3,
    )
    return evecs.mT / evals.clamp_min(floor).sqrt()[..., None]


def _block_update(mean, cov, rows, targets, noise_var, lam, prior_mean, prior_var) -> None:
    """All samples at once, square-root information form (see the module docstring)."""
    n, p = rows.shape
    dt = cov.dtype
    age = torch.arange(n - 1, -1, -1, dtype=dt, device=rows.device)
    sw = torch.full((), lam, dtype=dt, device=rows.device).pow(age / 2)  # sqrt(lambda^(n-1-i))
    q_d, r_d = torch.linalg.qr(rows * sw[:, None])  # weighted data, shared by the outputs
    y_d = q_d.mT @ (targets * sw[:, None])  # (k, out)
    sigma = noise_var.sqrt()
    g = _inverse_factor(cov)  # (out, P, P)
    decay = lam**n
    blocks = [decay**0.5 * g, (r_d / sigma[:, None, None])]
    rhs = [decay**0.5 * (g @ mean.T[:, :, None])[..., 0], (y_d / sigma).T]
    if lam < 1:
        inv_sd = prior_var.rsqrt()  # (out, P)
        blocks.append((1 - decay) ** 0.5 * torch.diag_embed(inv_sd))
        rhs.append((1 - decay) ** 0.5 * inv_sd * prior_mean.T)
    q, r = torch.linalg.qr(torch.cat(blocks, dim=1))  # (out, ., P), (out, P, P)
    z = q.mT @ torch.cat(rhs, dim=1)[:, :, None]  # (out, P, 1)
    mean.copy_(torch.linalg.solve_triangular(r, z, upper=True)[..., 0].T)
    eye = torch.eye(p, dtype=dt, device=cov.device).expand_as(cov)
    r_inv = torch.linalg.solve_triangular(r, eye, upper=True)
    new = r_inv @ r_inv.mT
    cov.copy_((new + new.mT) / 2)
