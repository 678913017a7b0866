"""Input checks for the public boundary: clear messages, no silent garbage.

Validate once where the user hands data in, never in inner loops.
"""
from __future__ import annotations

import torch


def as_tensor(
    x, *, name: str, like: torch.Tensor | None = None, dtype=None, device=None, owner: str = "the model"
) -> torch.Tensor:
    """Turn ``x`` into a floating tensor; refuse a dtype/device that differs from ``like``.

    Args:
        x: array-like or tensor.
        name: argument name used in error messages.
        like: a reference tensor (e.g. the model's control points). A tensor ``x`` on another
            device or of another floating dtype is an error, not a silent cast.
        dtype, device: used to build a tensor from non-tensor input when ``like`` is None.
        owner: what ``like`` belongs to, for messages ("the model", "the robot").
    """
    if like is not None:
        dtype, device = like.dtype, like.device
    if isinstance(x, torch.Tensor):
        if not (x.is_floating_point()):
            x = x.to(dtype or torch.get_default_dtype())
        if like is not None:
            if x.device != like.device:
                raise ValueError(
                    f"{name} is on device {x.device} but {owner} is on {like.device}; "
                    f"move it with {name}.to({str(like.device)!r}) or {owner} with .to()"
                )
            if x.dtype != like.dtype:
                raise TypeError(
                    f"{name} has dtype {x.dtype} but {owner} has dtype {like.dtype}; "
                    f"cast with {name}.to({like.dtype}) or {owner} with .to({x.dtype})"
                )
        return x
    return torch.as_tensor(x, dtype=dtype or torch.get_default_dtype(), device=device)


def check_finite(x: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise ValueError(
            f"{name} contains {n_bad} non-finite value(s) (NaN or inf); "
            f"drop or repair those samples before calling"
        )


def check_last_dim(x: torch.Tensor, size: int, name: str, what: str) -> None:
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(
            f"expected {name} of shape (..., {size}) ({what}), got {tuple(x.shape)}"
        )


def check_same_batch(a: torch.Tensor, b: torch.Tensor, name_a: str, name_b: str) -> None:
    if a.shape[:-1] != b.shape[:-1]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same leading (sample) dimensions, "
            f"got {tuple(a.shape[:-1])} and {tuple(b.shape[:-1])}"
        )
