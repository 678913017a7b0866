"""Delta rule / normalised least mean squares (thesis eq. 4.9).

For one sample with basis vector ``phi`` and target ``x``: ``r = x - phi^T C`` and
``C <- C + nu * phi r^T / (phi^T phi)``. With ``nu = 1`` the model reproduces the sample exactly
after the update.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..exceptions import FitStatus


@dataclass
class IncrementalInfo:
    """``fit_info_`` after ``partial_fit`` (NLMS or RLS updates): the coefficients are no longer the
    batch fit's solution, so the status says so; the batch record they started from is kept.

    Attributes:
        method: ``"nlms"`` or ``"rls"`` (of the last call).
        n_samples: samples of the ``partial_fit`` calls since the last batch fit.
        passes: sweeps of the last call over its samples (NLMS; 1 for RLS).
        loss: ``"squared"``, ``"huber"`` or ``"tukey"`` (NLMS's clipped step) of the last call.
        previous: the batch fit's record (e.g. the :class:`~kbm_torch.solvers.BayesInfo` whose prior
            RLS updates), or None. Attributes not found here are looked up there
            (``fit_info_.hyper`` after ``fit(method="bayes")`` + RLS updates).
        status: :attr:`FitStatus.INCREMENTAL`.
    """

    method: str
    n_samples: int
    passes: int = 1
    loss: str = "squared"
    previous: object = None
    status: FitStatus = FitStatus.INCREMENTAL

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "previous" or "previous" not in self.__dict__:
            raise AttributeError(name)
        previous = self.__dict__["previous"]
        if previous is None:
            raise AttributeError(f"{type(self).__name__} has no attribute {name!r} (no batch fit before the updates)")
        return getattr(previous, name)

    @classmethod
    def after(
        cls, info: object, method: str, n_samples: int, passes: int = 1, loss: str = "squared"
    ) -> IncrementalInfo:
        """The record after updates on ``n_samples`` samples, given the current ``fit_info_`` ``info``."""
        if isinstance(info, cls):
            return cls(method, info.n_samples + n_samples, passes, loss, info.previous)
        return cls(method, n_samples, passes, loss, info)


def nlms_step(coeffs: torch.Tensor, phi: torch.Tensor, target: torch.Tensor, lr: float = 1.0) -> torch.Tensor:
    """One NLMS update; returns the new coefficients (the input is not modified).

    Args:
        coeffs: ``(P, out)``.
        phi: ``(P,)`` basis vector of the sample.
        target: ``(out,)``.
        lr: step size ``nu``, ``0 < nu <= 1`` for a stable, non-overshooting update.
    """
    residual = target - phi @ coeffs  # (out,)
    return coeffs + (lr / (phi @ phi)) * torch.outer(phi, residual)


def nlms_sequence(coeffs: torch.Tensor, phis: torch.Tensor, targets: torch.Tensor, lr: float = 1.0) -> torch.Tensor:
    """NLMS over samples in order (each update sees the previous ones); updates ``coeffs`` in place.

    Args:
        coeffs: ``(P, out)``, modified in place and returned.
        phis: ``(n, P)``.
        targets: ``(n, out)``.
    """
    gains = lr / (phis * phis).sum(1)  # (n,)
    for i in range(phis.shape[0]):
        phi = phis[i]
        residual = targets[i] - phi @ coeffs
        coeffs.add_(torch.outer(phi * gains[i], residual))
    return coeffs
