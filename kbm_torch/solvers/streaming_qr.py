"""Least squares by a streamed QR factorisation (no squared condition number).

The normal equations square the condition number of the design matrix. That is harmless for a KBM
on well-spread angles, but a Dynamic Bézier Map on the thesis's ranges (|q| <= 45 deg, products of
velocities) has design condition numbers near 1e7, so ``F^T F`` loses every digit in float64
while a QR factorisation keeps about nine. This accumulator keeps only ``R`` (``P x P``) and
``Q^T X``: each chunk of rows is stacked under ``R`` and refactorised (TSQR), so memory stays that of
the normal equations and the work is about three times theirs when chunks have ~P rows.
"""
from __future__ import annotations

import warnings

import torch

from .normal_equations import RankDeficientWarning, SolveInfo, default_rtol, warn_underdetermined


class StreamingQR:
    """Accumulate ``R`` and ``Q^T X`` of a tall design ``F`` chunk by chunk.

    Args:
        n_features: P, number of columns of F.
        n_outputs: number of columns of X.
        dtype, device: of the factor (float64 advised).

    Example:
        >>> qr = StreamingQR(3, 1, dtype=torch.float64)
        >>> f = torch.randn(10, 3, dtype=torch.float64)
        >>> _ = qr.update(f[:4], f[:4].sum(1, keepdim=True)).update(f[4:], f[4:].sum(1, keepdim=True))
        >>> w, info = qr.solve()
        >>> bool(torch.allclose(w, torch.ones(3, 1, dtype=torch.float64)))
        True
    """

    def __init__(self, n_features: int, n_outputs: int, *, dtype=torch.float64, device=None):
        self.r = torch.zeros(0, n_features, dtype=dtype, device=device)
        self.qty = torch.zeros(0, n_outputs, dtype=dtype, device=device)
        self.sq = torch.zeros(n_outputs, dtype=dtype, device=device)
        self.count = 0

    @property
    def n_features(self) -> int:
        return self.r.shape[1]

    def update(self, features: torch.Tensor, targets: torch.Tensor) -> "StreamingQR":
        """Add a chunk of rows; returns ``self``.

        Args:
            features: ``(n, P)``.
            targets: ``(n, out)``.
        """
        f = features.to(self.r.dtype)
        x = targets.to(self.r.dtype)
        q, r = torch.linalg.qr(torch.cat([self.r, f]), mode="reduced")
        self.qty = q.T @ torch.cat([self.qty, x])
        self.r = r
        self.sq += (x * x).sum(0)
        self.count += f.shape[0]
        return self

    def solve(self, penalty: float | None = None, *, rtol: float | None = None, warn: bool = True):
        """Minimise ``||F W - X||^2 + penalty ||W||^2``.

        Back substitution when ``R`` is well conditioned; otherwise (fewer samples than unknowns
        without a penalty, or a numerically singular ``R``) the minimum-norm solution by an SVD of
        ``R``, with an :class:`UnderdeterminedWarning` / :class:`RankDeficientWarning`.

        Returns:
            ``W (P, out)`` and a :class:`SolveInfo` (rms_residual from the factor).
        """
        if self.count == 0:
            raise ValueError("no samples accumulated: call update() before solve()")
        p = self.n_features
        r, qty = self.r, self.qty
        if penalty:
            eye = torch.eye(p, dtype=r.dtype, device=r.device) * float(penalty) ** 0.5
            q2, r = torch.linalg.qr(torch.cat([r, eye]), mode="reduced")
            qty = q2.T @ torch.cat([qty, qty.new_zeros(p, qty.shape[1])])
        rtol = default_rtol(p, r.dtype) if rtol is None else rtol  # on singular values: QR does not square them
        if r.shape[0] == p:
            diag = r.diagonal().abs()
            if float(diag.min()) > rtol * float(diag.max()):
                w = torch.linalg.solve_triangular(r, qty, upper=True)
                return w, self._info("qr", p, w)
        if warn:
            if self.count < p and not penalty:
                warn_underdetermined(self.count, p, stacklevel=3)
            else:
                warnings.warn(
                    f"rank-deficient fit: the {p}-column design is numerically singular ({self.count} samples); "
                    "returning the minimum-norm solution (spread the samples wider or set ridge > 0)",
                    RankDeficientWarning,
                    stacklevel=3,
                )
        u, s, vh = torch.linalg.svd(r, full_matrices=False)
        keep = s > rtol * s.max().clamp_min(torch.finfo(r.dtype).tiny)
        inv = torch.where(keep, 1.0 / torch.where(keep, s, torch.ones_like(s)), torch.zeros_like(s))
        w = vh.T @ (inv[:, None] * (u.T @ qty))
        return w, self._info("svd", int(keep.sum()), w)

    def _info(self, method: str, rank: int, w: torch.Tensor) -> SolveInfo:
        fit = self.r @ w
        sse = (self.sq - 2 * (fit * self.qty).sum(0) + (fit * fit).sum(0)).clamp_min(0)
        return SolveInfo(method, rank, self.count, self.n_features, (sse / max(self.count, 1)).sqrt())
