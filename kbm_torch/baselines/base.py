"""The interface every baseline learner shares, and the checks at its public boundary.

A baseline maps joint angles to outputs like a KBM: ``fit(theta, x) -> self`` with ``theta (n, dof)``
(or any leading batch dims ``(..., dof)``) and ``x (n, out)``, then ``predict(theta) -> (..., out)``
in the dtype and on the device of ``theta``. After ``fit`` it carries ``fit_seconds_`` (wall-clock
seconds of the fit, model selection included) and ``params_`` (the hyperparameters it used or chose,
plain Python values), and ``describe()`` returns both with its ``name``.

The libraries behind the baselines (scikit-learn, gmr, scipy) are optional extras: they are imported
inside the functions that need them through :func:`require`, so ``import kbm_torch`` never loads them.
"""

from __future__ import annotations

import importlib
import time
from typing import Any, Protocol, runtime_checkable

import torch

from .._validation import as_tensor, check_finite, check_last_dim, check_same_batch
from ..models import NotFittedError

INSTALL_HINT = 'pip install "kbm_torch[baselines]"'


@runtime_checkable
class Regressor(Protocol):
    """What the comparison experiments expect of a learner (a KBM adapter or a baseline).

    Attributes:
        name: registry name, e.g. ``"gp"``.
        fit_seconds_: wall-clock seconds of the last ``fit`` (set by ``fit``).
        params_: hyperparameters used / chosen by the last ``fit`` (plain Python values).
    """

    name: str
    fit_seconds_: float
    params_: dict

    def fit(self, theta: torch.Tensor, x: torch.Tensor) -> Regressor:
        """Learn ``theta (n, dof) -> x (n, out)``; returns ``self``."""

    def predict(self, theta: torch.Tensor) -> torch.Tensor:
        """``(..., dof) -> (..., out)`` in the dtype and on the device of ``theta``."""

    def describe(self) -> dict:
        """``{"name": ..., "fit_seconds": ..., "params": {...}}``."""


def require(module: str, feature: str):
    """Import an optional dependency, or fail with the install command.

    Args:
        module: importable name, e.g. ``"sklearn.gaussian_process"``.
        feature: what needs it, for the message (``"the GP baseline"``).

    Returns:
        The imported module.

    Raises:
        ImportError: the package is not installed; the message says ``pip install "kbm_torch[baselines]"``.
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{feature} needs the package that provides {module!r}, which is not installed; "
            f"install the baseline extras with: {INSTALL_HINT}"
        ) from err


class BaselineRegressor:
    """Shared plumbing: input checks, flattening of batch dims, timing, ``describe()``.

    Subclasses set ``name`` and implement ``_fit(theta, x)`` on validated ``(n, dof)`` / ``(n, out)``
    tensors (same dtype and device) and ``_predict(theta)`` on ``(n, dof)`` returning ``(n, out)``;
    :meth:`fit` and :meth:`predict` wrap them. ``min_samples(dof, out)`` is the fewest samples a fit
    accepts.
    """

    name = "baseline"

    def __init__(self):
        self.dof_: int | None = None
        self.out_: int | None = None
        self.fit_seconds_: float | None = None
        self.params_: dict = {}

    # ---------------------------------------------------------------- public API
    def fit(self, theta, x) -> BaselineRegressor:
        """Learn the map from joint angles to outputs.

        Args:
            theta: ``(n, dof)`` joint angles in radians (or ``(..., dof)``: leading dims are flattened).
            x: ``(n, out)`` targets (``(..., out)`` with the same leading dims), same dtype and device.

        Returns:
            ``self``, with ``fit_seconds_`` and ``params_`` set.
        """
        theta, x = self._check_fit_inputs(theta, x)
        self.fit_seconds_ = None  # a fit that fails half-way leaves the model unfitted, not half-old
        self.dof_, self.out_ = theta.shape[1], x.shape[1]
        start = time.perf_counter()
        self._fit(theta, x)
        self.fit_seconds_ = time.perf_counter() - start
        return self

    def predict(self, theta) -> torch.Tensor:
        """Predict ``(..., dof) -> (..., out)``, in the dtype and on the device of ``theta``."""
        theta = self._check_predict_input(theta)
        flat = theta.reshape(-1, self.dof_)
        if flat.shape[0] == 0:
            out = flat.new_zeros(0, self.out_)
        else:
            out = self._predict(flat).to(dtype=theta.dtype, device=theta.device)
        return out.reshape(*theta.shape[:-1], self.out_)

    def describe(self) -> dict:
        """``{"name", "fit_seconds", "params"}`` of the last fit (None / {} before a fit)."""
        return {"name": self.name, "fit_seconds": self.fit_seconds_, "params": dict(self.params_)}

    def __repr__(self) -> str:
        state = f"dof={self.dof_}, out={self.out_}" if self.dof_ is not None else "not fitted"
        return f"{type(self).__name__}({state})"

    # ---------------------------------------------------------------- subclass hooks
    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _predict(self, theta: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def min_samples(self, dof: int, out: int) -> int:
        """Fewest samples :meth:`fit` accepts."""
        return 2

    # ---------------------------------------------------------------- checks
    @property
    def is_fitted(self) -> bool:
        return self.fit_seconds_ is not None

    def _require_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(f"{type(self).__name__} is not fitted yet: call fit(theta, x) first")

    def _check_fit_inputs(self, theta, x) -> tuple[torch.Tensor, torch.Tensor]:
        theta = as_tensor(theta, name="theta")
        x = as_tensor(x, name="x", dtype=theta.dtype, device=theta.device)
        if theta.ndim < 2 or x.ndim < 2:
            raise ValueError(
                "expected theta of shape (n, dof) (joint angles in radians) and x of shape (n, out) "
                f"(targets), got {tuple(theta.shape)} and {tuple(x.shape)}; reshape a single joint or "
                "output with .reshape(-1, 1)"
            )
        check_same_batch(theta, x, "theta", "x")
        if x.device != theta.device:
            raise ValueError(f"theta is on {theta.device} but x is on {x.device}; move both to one device")
        if x.dtype != theta.dtype:
            raise TypeError(f"theta has dtype {theta.dtype} but x has {x.dtype}; cast both to one dtype")
        if theta.shape[-1] == 0 or x.shape[-1] == 0:
            raise ValueError(
                f"expected at least one joint and one output, got theta {tuple(theta.shape)}, x {tuple(x.shape)}"
            )
        theta = theta.reshape(-1, theta.shape[-1])
        x = x.reshape(-1, x.shape[-1])
        check_finite(theta, "theta")
        check_finite(x, "x")
        need = self.min_samples(theta.shape[1], x.shape[1])
        if theta.shape[0] < need:
            raise ValueError(
                f"{type(self).__name__} needs at least {need} samples for dof={theta.shape[1]}, "
                f"out={x.shape[1]}, got {theta.shape[0]}; collect more samples"
            )
        return theta, x

    def _check_predict_input(self, theta) -> torch.Tensor:
        self._require_fitted()
        theta = as_tensor(theta, name="theta")
        check_last_dim(theta, self.dof_, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta


def check_choice(value, choices, name: str):
    """``value`` if it is one of ``choices``, else a ValueError naming them."""
    if value not in choices:
        raise ValueError(f"expected {name} as one of {tuple(choices)}, got {value!r}")
    return value


def check_int(value, name: str, minimum: int) -> int:
    """``value`` if it is an int >= ``minimum``, else a ValueError."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"expected {name} as an int >= {minimum}, got {value!r}")
    return value


def check_fraction(value, name: str) -> float:
    """``value`` as a float in the open interval (0, 1), else a ValueError."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"expected {name} as a number in (0, 1), got {type(value).__name__}") from None
    if not 0.0 < v < 1.0:
        raise ValueError(f"expected {name} in (0, 1), got {value!r}")
    return v


def plain(value: Any):
    """Tensors / numpy values to plain Python (lists, floats) for ``params_``."""
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def validation_split(n: int, fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A seeded random split of ``range(n)``: ``(train_index, val_index)``, both non-empty for n >= 2."""
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g)
    n_val = min(max(1, int(round(fraction * n))), n - 1)
    return perm[n_val:], perm[:n_val]
