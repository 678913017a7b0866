"""Recursive least squares / Kalman update of a Gaussian posterior over linear coefficients.

Per output o with covariance ``S_o`` and noise variance ``noise_o^2``, one sample ``(t, x)``:
first the forgetting (Kalman prediction) step ``S <- S / lambda``, then ``u = S t``,
``k = u / (noise^2 + t^T u)``, ``m += k (x - t^T m)``, ``S <- S - k u^T``.
With forgetting factor ``lambda = 1`` the result after n samples equals the batch posterior of the
same prior; ``lambda < 1`` weights sample i of n by ``lambda^(n-1-i)`` and the prior by ``lambda^n``
(a changing body).
"""
from __future__ import annotations

import torch


def rls_sequence(
    mean: torch.Tensor,
    cov: torch.Tensor,
    rows: torch.Tensor,
    targets: torch.Tensor,
    noise_var: torch.Tensor,
    forgetting: float = 1.0,
) -> None:
    """Update ``mean (P, out)`` and ``cov (out, P, P)`` in place, sample by sample in order.

    Args:
        rows: ``(n, P)`` feature rows.
        targets: ``(n, out)``.
        noise_var: ``(out,)`` observation noise variances.
        forgetting: ``lambda`` in (0, 1].
    """
    if not (0 < forgetting <= 1):
        raise ValueError(f"forgetting factor must lie in (0, 1], got {forgetting}")
    for i in range(rows.shape[0]):
        if forgetting != 1.0:
            cov.div_(forgetting)
        t = rows[i]
        u = cov @ t  # (out, P)
        k = u / (noise_var + u @ t)[:, None]  # (out, P)
        mean.add_(k.T * (targets[i] - t @ mean))
        cov.baddbmm_(k[:, :, None], u[:, None, :], alpha=-1.0)
