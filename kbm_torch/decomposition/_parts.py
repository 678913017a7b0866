"""Sub-models of a decomposition: how the joints are split, how a sub-model is built, evaluated,
differentiated and initialised, whatever learner it is.

A sub-model (a "part") maps its ``d_i`` joint angles to 12 pose features (rows of ``[R | p]``).
The default is ``KBM(d_i, 12)``; any object with ``fit(theta, x)`` and ``predict(theta)`` works
(``partial_fit(theta, x, lr=)`` for concurrent learning). Optional: ``jacobian(theta) ->
(..., 12, d_i)`` (else central differences), ``init_from(fn)`` (else ``fit`` on a grid), being an
``nn.Module`` whose ``forward`` is differentiable (else ``predict`` is used and autograd stops there).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

from ..models import KBM
from ..transforms import FEATURES

GRID_NODES = (-2 * math.pi / 3, 0.0, 2 * math.pi / 3)  # the tensor grid of KBM.init_from


def resolve_splits(dof, splits) -> tuple[int, ...]:
    """Joint counts per part, base first.

    Args:
        dof: total number of joints.
        splits: None (two near-equal halves, the larger at the base), an int m (m near-equal
            parts: the thesis's length ``d_in / m``, Alg. 13) or a sequence of positive ints summing to dof.

    Returns:
        A tuple of at least two positive ints.
    """
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 2:
        raise ValueError(f"expected dof as an int >= 2 (a decomposition needs two parts of >= 1 joint), got {dof!r}")
    if splits is None:
        splits = 2
    if isinstance(splits, int) and not isinstance(splits, bool):
        if not 2 <= splits <= dof:
            raise ValueError(f"expected the number of parts in [2, dof = {dof}], got {splits}")
        base, extra = divmod(dof, splits)
        return tuple(base + (1 if i < extra else 0) for i in range(splits))
    try:
        parts = tuple(splits)
    except TypeError:
        raise TypeError(f"expected splits as None, an int or a sequence of ints, got {type(splits).__name__}") from None
    if any(isinstance(p, bool) or not isinstance(p, int) for p in parts):
        raise TypeError(f"expected splits as ints (joints per part), got {parts!r}")
    if len(parts) < 2:
        raise ValueError(f"a decomposition needs at least two parts, got splits={parts!r}")
    if any(p < 1 for p in parts):
        raise ValueError(f"every part needs at least one joint, got splits={parts!r} (an empty part)")
    if sum(parts) != dof:
        raise ValueError(f"splits {parts!r} sum to {sum(parts)} joints, but dof = {dof}; make them add up to dof")
    return parts


def part_slices(splits: Sequence[int]) -> list[slice]:
    """Contiguous joint ranges of the parts: ``[slice(0, d_0), slice(d_0, d_0 + d_1), ...]``."""
    out, start = [], 0
    for d in splits:
        out.append(slice(start, start + d))
        start += d
    return out


def build_part(factory: Callable | None, dof: int, *, alpha, dtype, device, joint_types=None, stroke=None):
    """The learner of one part: ``factory(dof)`` or ``KBM(dof, 12, alpha=alpha, joint_types=, stroke=)``."""
    if factory is None:
        return KBM(dof, FEATURES, alpha=alpha, joint_types=joint_types, stroke=stroke, dtype=dtype, device=device)
    model = factory(dof)
    missing = [m for m in ("fit", "predict") if not callable(getattr(model, m, None))]
    if missing:
        raise TypeError(
            f"submodel({dof}) returned a {type(model).__name__} without {' and '.join(m + '()' for m in missing)}; a sub-model "
            "needs fit(theta, x) and predict(theta) (and partial_fit(theta, x, lr=) for concurrent learning)"
        )
    return model


def is_fitted(model) -> bool | None:
    """Whether a learner has been fitted (KBM: its ``fitted`` flag; baselines: ``is_fitted``);
    None when the learner does not say."""
    flag = getattr(model, "fitted", None)
    if isinstance(flag, torch.Tensor):
        return bool(flag)
    flag = getattr(model, "is_fitted", None)
    return None if flag is None or callable(flag) else bool(flag)


def evaluate(model, theta: torch.Tensor) -> torch.Tensor:
    """Raw features ``(..., d) -> (..., 12)``; differentiable for an nn.Module (its forward)."""
    out = model(theta) if isinstance(model, nn.Module) else model.predict(theta)
    if not isinstance(out, torch.Tensor) or out.shape != (*theta.shape[:-1], FEATURES):
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(
            f"a sub-model must predict 12 pose features (rows of [R | p]) per sample: expected "
            f"{(*theta.shape[:-1], FEATURES)}, got {got}"
        )
    return out.to(theta)


def jacobian(model, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw features and their Jacobian: ``(..., 12)``, ``(..., 12, d)``.

    Uses ``model.jacobian`` when there is one (KBM: analytic), else central differences of
    ``predict`` with step ``eps**(1/3)`` (a plain difference quotient ``(f(x + h) - f(x)) / h``;
    the thesis's has the wrong sign, KBM_NOTES §4).
    """
    with torch.no_grad():
        value = evaluate(model, theta)
        if callable(getattr(model, "jacobian", None)):
            return value, model.jacobian(theta).to(theta)
        d = theta.shape[-1]
        h = torch.finfo(theta.dtype).eps ** (1 / 3)
        step = h * torch.eye(d, dtype=theta.dtype, device=theta.device)  # (d, d)
        plus = evaluate(model, theta[..., None, :] + step)  # (..., d, 12)
        minus = evaluate(model, theta[..., None, :] - step)
        return value, ((plus - minus) / (2 * h)).transpose(-1, -2)


def grid(dof: int, *, dtype, device) -> torch.Tensor:
    """The tensor grid ``{-2pi/3, 0, 2pi/3}^dof``, ``(3**dof, dof)``."""
    nodes = torch.tensor(GRID_NODES, dtype=dtype, device=device)
    idx = torch.arange(3**dof, device=device)
    return torch.stack([nodes[(idx // 3**j) % 3] for j in range(dof)], dim=1)


@torch.no_grad()
def fit_constant(model, dof: int, features: torch.Tensor) -> None:
    """Make a learner predict the constant ``features (12,)`` (e.g. the identity pose).

    A KBM represents a constant exactly (its basis sums to one): ``init_from``. Another learner is
    fitted on the constant over the grid of :func:`grid`.
    """
    if callable(getattr(model, "init_from", None)):
        model.init_from(lambda t: features.to(t).expand(t.shape[0], FEATURES))
        return
    theta = grid(dof, dtype=features.dtype, device=features.device)
    model.fit(theta, features.expand(theta.shape[0], FEATURES).clone())
