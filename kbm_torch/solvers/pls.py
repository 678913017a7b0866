"""PLS-1 regression from the normal-equation statistics (thesis ch. 4.2, Alg. 6/7).

NIPALS on the data matrix (the thesis's Alg. 6) and the "improved kernel algorithm #1" of
Dayal & MacGregor (1997) give the same regression coefficients; the kernel form needs only
``F^T F`` and ``F^T x``, so it streams like LLMS. As the thesis does, the data is not mean-centred
(the KBM basis sums to one, so the constant is in the span). One output dimension at a time.

The stopping rule uses the root-mean-square training residual per output, ``sqrt(SSE_k / n)``,
which the statistics give exactly (the thesis's ``e_k`` is the mean absolute residual; RMS >= mean
absolute, so this stops no later than the thesis would for the same threshold).
With ``e_max = 0`` all components are taken and the result is the LLMS solution.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..exceptions import FitStatus
from .normal_equations import NormalEquations


@dataclass
class PLSInfo:
    """Per output: number of components and RMS training residual after each component.

    ``status`` is :attr:`FitStatus.SOLVED`: PLS-1 is a direct solve that stops by design (``e_max``,
    an exhausted Krylov space), not at an iteration limit.
    """

    n_components: list[int] = field(default_factory=list)
    rms_history: list[list[float]] = field(default_factory=list)
    status: FitStatus = FitStatus.SOLVED
    method: str = "pls"


def pls1(
    stats: NormalEquations, *, e_max: float = 0.0, max_components: int | None = None, rtol: float | None = None
) -> tuple[torch.Tensor, PLSInfo]:
    """PLS-1 for every output column of ``stats``.

    Args:
        stats: accumulated normal equations (``P`` features, ``out`` outputs).
        e_max: stop once the RMS training residual of an output is <= e_max.
        max_components: cap on components (default ``P``).
        rtol: stop when the deflated covariance is below ``rtol`` of its start (exhausted
            Krylov space; default ``sqrt(eps)``-scaled, see code).

    Returns:
        coefficients ``(P, out)`` and a :class:`PLSInfo`.
    """
    if stats.count == 0:
        raise ValueError("no samples accumulated: call update() before pls1()")
    if e_max < 0:
        raise ValueError(f"e_max must be >= 0, got {e_max}")
    gram, n = stats.gram, stats.count
    p = stats.n_features
    k_max = p if max_components is None else int(max_components)
    eps = torch.finfo(gram.dtype).eps
    rtol = eps * p if rtol is None else rtol
    coeffs = torch.zeros_like(stats.moment)
    info = PLSInfo()
    scale = float(gram.diagonal().max())
    for o in range(stats.n_outputs):
        h = stats.moment[:, o].clone()  # deflated F^T x
        sse = float(stats.sq[o])
        rs = gram.new_zeros(p, k_max)  # weight vectors r_k (columns)
        ps = gram.new_zeros(p, k_max)  # loadings p_k = G r_k / ||F r_k||^2
        k = 0
        history = [(sse / n) ** 0.5]
        h0 = float(h.norm())
        while k < k_max:
            if history[-1] <= e_max or float(h.norm()) <= rtol * max(h0, 1e-300):
                break
            r = h / h.norm()
            # Make the score F r orthogonal to the previous ones (r_j^T G r = 0); classical
            # Gram-Schmidt twice, since the plain recurrence loses orthogonality like Lanczos does.
            for _ in range(2):
                r = r - rs[:, :k] @ (ps[:, :k].T @ r)
            gr = gram @ r
            tt = float(r @ gr)  # ||F r||^2, squared norm of the score vector
            if tt <= rtol * scale * float(r @ r):
                break
            q = float(r @ h) / tt
            rs[:, k] = r
            ps[:, k] = gr / tt
            h = h - (tt * q) * ps[:, k]
            coeffs[:, o] += q * r
            k += 1
            sse = max(sse - q * q * tt, 0.0)
            history.append((sse / n) ** 0.5)
        info.n_components.append(k)
        info.rms_history.append(history)
    return coeffs, info
