"""Input checks and the memory policy shared by the dynamics models (DBM, LagrangianDBM).

Fit options are checked from one table per model (``name -> check``) by :func:`check_fit_options`;
:func:`choose_fit_method` is the DBM's method choice as a pure function of the problem's sizes.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from .._typing import ArrayLike, DType
from .._validation import as_tensor, check_finite, check_last_dim

# Default bound on the memory of a fit's big float64 matrices (QR factor and work space, or kernel).
MEMORY_BUDGET = 8 * 2**30
# Work space in units of one float64 P x P (or n x n) matrix: the QR update holds the old factor, the
# stacked chunk (~P rows), Q and the new factor; PLS the Gram and two P x k bases; the kernel fit the
# kernel, its symmetrised copy and the Cholesky factor.
QR_WORK, PLS_WORK, KERNEL_WORK = 6, 3, 4


def check_dof(dof: int) -> None:
    if not isinstance(dof, int) or isinstance(dof, bool) or dof < 1:
        raise ValueError(f"dof must be a positive int, got {dof!r}")


def check_dtype(dtype: DType) -> torch.dtype:
    """The model dtype (default ``torch.get_default_dtype()``); refuses non-floating dtypes."""
    dtype = dtype or torch.get_default_dtype()
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"expected a floating torch dtype such as torch.float64, got {dtype!r}")
    return dtype


def check_coulomb_width(width: float) -> float:
    if not (isinstance(width, (int, float)) and width > 0):
        raise ValueError(f"coulomb_width must be > 0 (rad/s), got {width!r}")
    return float(width)


def check_ridge(ridge: float) -> float:
    if not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be a finite number >= 0, got {ridge!r}")
    return ridge


def check_lr(lr: float) -> float:
    if not (isinstance(lr, numbers.Real) and not isinstance(lr, bool) and 0 < lr <= 1):
        raise ValueError(f"lr must be in (0, 1], got {lr!r}")
    return lr


def check_max_memory(max_memory: float) -> float:
    # numbers.Real: numpy integers and floats too, as before the options table
    if not (isinstance(max_memory, numbers.Real) and not isinstance(max_memory, bool) and max_memory > 0):
        raise ValueError(f"max_memory must be a positive number of bytes, got {max_memory!r}")
    return max_memory


def one_of(name: str, choices: tuple[str, ...]) -> Callable[[str], str]:
    """A check that ``name`` is one of ``choices``."""

    def check(value: str) -> str:
        if value not in choices:
            raise ValueError(f"{name} must be one of {choices}, got {value!r}")
        return value

    return check


def check_fit_options(table: Mapping[str, Callable[[Any], Any]], **options: Any) -> dict[str, Any]:
    """Every option through its model's check, in the table's order; returns the checked values."""
    unknown = sorted(set(options) - set(table))
    if unknown:  # a programming error of the model, not of the caller: the signatures list the options
        raise TypeError(f"options {unknown} are not in the fit option table {sorted(table)}")
    return {name: check(options[name]) for name, check in table.items() if name in options}


def joint_states(
    arrays: Sequence[ArrayLike], names: Sequence[str], *, like: torch.Tensor, dof: int
) -> list[torch.Tensor]:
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


# ------------------------------------------------------------------ memory policy
def check_weight_memory(
    model: str, n_weights: int, dtype: torch.dtype, max_memory: float, alternatives: str, *, at_least: bool = False
) -> None:
    """Refuse a model whose weights alone exceed ``max_memory`` bytes, before allocating them.

    Args:
        model: how the model was asked for, e.g. ``"DBM(12, structure='full')"``.
        n_weights: number of weight elements (a Python int: no overflow).
        dtype: of the weights.
        max_memory: bytes allowed (the fits' ``max_memory`` idea, default :data:`MEMORY_BUDGET`).
        alternatives: what to use instead, for the message.
        at_least: ``n_weights`` is a lower bound (the exact count was too costly to compute).

    Raises:
        MemoryError: with the size needed, the bound, and the alternatives.
    """
    check_max_memory(max_memory)
    needed = n_weights * dtype.itemsize
    if needed > max_memory:
        bound = "at least " if at_least else ""
        raise MemoryError(
            f"{model} needs {bound}~{needed / 2**30:.3g} GiB for its weights alone ({bound}{n_weights:.3g} parameters in "
            f"{dtype}), before any fit: more than max_memory = {max_memory / 2**30:.3g} GiB; {alternatives}, "
            "or pass a larger max_memory= if the machine has the memory"
        )


def choose_fit_method(method: str, n: int, p: int, max_memory: float) -> str:
    """The DBM's fit route for ``n`` samples and ``p`` parameters per torque within ``max_memory`` bytes.

    ``"lstsq"`` / ``"pls"`` need ``~QR_WORK`` (``PLS_WORK``) float64 ``p x p`` matrices, ``"kernel"``
    ``~KERNEL_WORK`` float64 ``n x n`` ones; ``"auto"`` takes the smaller that fits (ties: lstsq).

    Returns:
        ``"lstsq"``, ``"kernel"`` or ``"pls"``.

    Raises:
        MemoryError: the asked-for route (or, for ``"auto"``, both) exceeds ``max_memory``.
    """
    dense_bytes = (PLS_WORK if method == "pls" else QR_WORK) * 8 * p * p
    kernel_bytes = KERNEL_WORK * 8 * n * n
    gib = 2**30
    if method in ("pls", "lstsq"):
        if dense_bytes > max_memory:
            raise MemoryError(
                f"method={method!r} with {p} parameters per torque needs ~{dense_bytes / gib:.1f} GiB "
                f"(> max_memory {max_memory / gib:.1f} GiB); use method='kernel' (~{kernel_bytes / gib:.1f} GiB "
                f"for {n} samples), structure='serial', LagrangianDBM, partial_fit, or raise max_memory"
            )
        return method
    if method == "kernel":
        if kernel_bytes > max_memory:
            raise MemoryError(
                f"method='kernel' with {n} samples needs ~{kernel_bytes / gib:.1f} GiB (> max_memory "
                f"{max_memory / gib:.1f} GiB); fit on fewer samples or raise max_memory"
            )
        return method
    if min(dense_bytes, kernel_bytes) > max_memory:
        raise MemoryError(
            f"no fit fits into max_memory = {max_memory / gib:.1f} GiB: lstsq with {p} parameters per torque "
            f"needs ~{dense_bytes / gib:.1f} GiB and the kernel of {n} samples ~{kernel_bytes / gib:.1f} GiB; "
            "subsample, use structure='serial', LagrangianDBM or partial_fit, or raise max_memory"
        )
    if dense_bytes <= max_memory and (dense_bytes <= kernel_bytes or kernel_bytes > max_memory):
        return "lstsq"
    return "kernel"


def check_qr_memory(p: int, max_memory: float, alternatives: str) -> None:
    """Refuse a streamed QR fit of ``p`` unknowns whose factor and work space exceed ``max_memory``."""
    needed = QR_WORK * 8 * p * p
    if needed > max_memory:
        raise MemoryError(
            f"the QR fit of {p} parameters needs ~{needed / 2**30:.1f} GiB > max_memory "
            f"{max_memory / 2**30:.1f} GiB; {alternatives}"
        )
