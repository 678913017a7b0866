"""Input checks shared by the dynamics models (DBM, LagrangianDBM)."""
from __future__ import annotations

import math

import torch

from .._validation import as_tensor, check_finite, check_last_dim


def check_dof(dof) -> None:
    if not isinstance(dof, int) or isinstance(dof, bool) or dof < 1:
        raise ValueError(f"dof must be a positive int, got {dof!r}")


def check_dtype(dtype) -> torch.dtype:
    """The model dtype (default ``torch.get_default_dtype()``); refuses non-floating dtypes."""
    dtype = dtype or torch.get_default_dtype()
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"expected a floating torch dtype such as torch.float64, got {dtype!r}")
    return dtype


def check_coulomb_width(width) -> float:
    if not (isinstance(width, (int, float)) and width > 0):
        raise ValueError(f"coulomb_width must be > 0 (rad/s), got {width!r}")
    return float(width)


def check_ridge(ridge) -> None:
    if not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be a finite number >= 0, got {ridge!r}")


def check_lr(lr) -> None:
    if not (isinstance(lr, (int, float)) and 0 < lr <= 1):
        raise ValueError(f"lr must be in (0, 1], got {lr!r}")


def joint_states(arrays, names, *, like: torch.Tensor, dof: int) -> list[torch.Tensor]:
    """Validate ``(..., dof)`` joint arrays of one shape, in ``like``'s dtype and device."""
    out = []
    for x, name in zip(arrays, names):
        x = as_tensor(x, name=name, like=like)
        check_last_dim(x, dof, name, "one value per joint")
        check_finite(x, name)
        out.append(x)
    for x, name in zip(out[1:], names[1:]):
        if x.shape != out[0].shape:
            raise ValueError(
                f"{names[0]} and {name} must have the same shape (..., {dof}), "
                f"got {tuple(out[0].shape)} and {tuple(x.shape)}"
            )
    return out
