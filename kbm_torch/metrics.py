"""Error measures of the experiments: end-effector position error and the normalised mean squared error.

One definition each, shared by the quickstart, the baseline comparison, the dataset protocol and the
thesis reproductions (``train/experiments``), so that "mean error [mm]" and "nMSE" mean the same
number everywhere.
"""

from __future__ import annotations

import torch

__all__ = ["position_error", "position_error_mm", "error_summary", "nmse"]


def _check_pair(pred: torch.Tensor, target: torch.Tensor, what: str) -> None:
    if not (isinstance(pred, torch.Tensor) and isinstance(target, torch.Tensor)):
        raise TypeError(f"expected pred and target as tensors, got {type(pred).__name__} and {type(target).__name__}")
    if pred.shape != target.shape or pred.ndim < 1:
        raise ValueError(
            f"expected pred and target of the same shape {what}, got {tuple(pred.shape)} and {tuple(target.shape)}"
        )


def position_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between predicted and true positions, per sample.

    Args:
        pred: ``(..., d)`` predicted positions (``d = 3`` for an end effector), any unit.
        target: ``(..., d)`` true positions, same shape as ``pred``.

    Returns:
        ``(...,)`` the distances ``||pred - target||``, in the unit of the inputs.

    Example:
        >>> position_error(torch.tensor([[3.0, 4.0, 0.0]]), torch.zeros(1, 3))
        tensor([5.])
    """
    _check_pair(pred, target, "(..., d)")
    return (pred - target).norm(dim=-1)


def position_error_mm(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:func:`position_error` of positions in metres, in millimetres.

    Args:
        pred: ``(..., d)`` predicted positions (m).
        target: ``(..., d)`` true positions (m), same shape as ``pred``.

    Returns:
        ``(...,)`` the distances in mm.
    """
    return position_error(pred, target) * 1000.0


def error_summary(err: torch.Tensor) -> dict:
    """Mean, RMS and maximum of per-sample errors.

    Args:
        err: ``(...)`` non-empty errors (e.g. from :func:`position_error_mm`), pooled over all dims.

    Returns:
        ``{"mean", "rms", "max"}`` as Python floats, in the unit of ``err``.
    """
    if not isinstance(err, torch.Tensor) or err.numel() == 0:
        raise ValueError(f"expected a non-empty tensor of errors, got {err!r}")
    return {"mean": float(err.mean()), "rms": float(err.pow(2).mean().sqrt()), "max": float(err.max())}


def nmse(
    pred: torch.Tensor, target: torch.Tensor, var: torch.Tensor | None = None, *, correction: int = 0
) -> torch.Tensor:
    """Normalised mean squared error per output: ``mean_i (pred_ij - target_ij)^2 / var_j``.

    Args:
        pred: ``(n, out)`` predictions (cast to ``target``'s dtype).
        target: ``(n, out)`` targets, same shape as ``pred``.
        var: ``(out,)`` normaliser; default the variance of ``target`` over its rows (the test
            variance; 1.0 means no better than predicting the test mean).
        correction: the default variance's degrees-of-freedom correction, as in
            :meth:`torch.Tensor.var`: 0 (population variance, the dataset protocol) or 1 (sample
            variance, the thesis's dynamics figures 6.9 and 6.10).

    Returns:
        ``(out,)`` nMSE per output.

    Raises:
        ValueError: shapes differ or are not ``(n, out)``, fewer than two rows without ``var``,
            non-finite inputs, or a zero (or negative) variance.
    """
    _check_pair(pred, target, "(n, out)")
    if pred.ndim != 2:
        raise ValueError(
            f"expected pred and target of the same shape (n, out), got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    if correction not in (0, 1):
        raise ValueError(f"expected correction 0 (population) or 1 (sample variance), got {correction!r}")
    if pred.shape[0] < 2 and var is None:
        raise ValueError("the test variance needs at least two rows; pass var explicitly")
    if not (bool(torch.isfinite(pred).all()) and bool(torch.isfinite(target).all())):
        raise ValueError("pred or target contains NaN or inf")
    pred = pred.to(target.dtype)
    if var is None:
        var = target.var(0, correction=correction)  # (out,)
    else:
        var = torch.as_tensor(var, dtype=target.dtype, device=target.device)
        if var.shape != (target.shape[1],):
            raise ValueError(f"expected var of shape ({target.shape[1]},), got {tuple(var.shape)}")
    if bool((var <= 0).any()):
        raise ValueError("a target column has zero variance: its nMSE is undefined; pass var")
    return ((pred - target) ** 2).mean(0) / var
