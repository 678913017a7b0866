"""scikit-learn estimators around :class:`~kbm_torch.KBM` and :class:`~kbm_torch.DBM` (NumPy in, NumPy out).

:class:`KBMRegressor` learns forward kinematics ``X = joint angles (n, dof) -> y (n, out)``,
:class:`DBMRegressor` inverse dynamics ``X = [q, qd, qdd] (n, 3 dof) -> y = torques (n, dof)``.
Both are ordinary scikit-learn regressors: ``get_params`` / ``set_params``, ``clone``,
``GridSearchCV`` (e.g. over ``ridge``), ``Pipeline``, ``cross_val_score``; ``score`` is the
coefficient of determination R^2, averaged uniformly over the outputs. The number of joints is taken
from ``X`` at ``fit``, the number of outputs from ``y`` (a 1-d ``y`` gives 1-d predictions).
The fitted torch model is ``model_``.

Needs scikit-learn >= 1.6 (the ``pip install "kbm_torch[sklearn]"`` extra); ``import kbm_torch``
does not import this module.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import sklearn
import torch
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted

from ._validation import DTYPE_NAMES, dtype_from_name
from .models import DBM, KBM
from .models._dynamics_checks import MEMORY_BUDGET

try:
    from sklearn.utils.validation import validate_data
except ImportError:  # pragma: no cover - depends on the installed scikit-learn
    raise ImportError(
        f"kbm_torch.sklearn needs scikit-learn >= 1.6 (validate_data, __sklearn_tags__), found {sklearn.__version__}; "
        'upgrade with pip install -U "scikit-learn>=1.6"'
    ) from None

__all__ = ["KBMRegressor", "DBMRegressor"]


def _torch_dtype(dtype: str | torch.dtype) -> torch.dtype:
    """The model dtype from ``"float32"`` / ``"float64"`` (or the torch dtype itself)."""
    if isinstance(dtype, torch.dtype) and dtype in DTYPE_NAMES.values():
        return dtype
    return dtype_from_name(dtype, note=" (or the torch dtype)")


class _TorchRegressor(RegressorMixin, BaseEstimator):
    """What both estimators share: NumPy <-> torch, the 1-d target convention and the tags."""

    model_: Any
    n_outputs_: int
    _y_1d: bool

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True  # several outputs (pose entries, torques) is the normal case
        tags.target_tags.single_output = True
        return tags

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        if not a.flags.writeable:  # e.g. a read-only memmap: torch would share memory it may not write
            a = a.copy()
        return torch.as_tensor(a, dtype=_torch_dtype(self.dtype), device=self.device)

    def _validated(self, X: Any, y: Any) -> tuple[np.ndarray, np.ndarray, bool]:
        """``X (n, features)``, ``y (n, outputs)`` float64, and whether ``y`` came 1-d; forgets the previous
        fit first (a fit that fails leaves the estimator unfitted, never a stale model with new metadata)."""
        for name in ("model_", "n_outputs_", "_y_1d"):
            self.__dict__.pop(name, None)
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        return X, y.reshape(y.shape[0], -1), y.ndim == 1

    def _fitted(self, model: Any, n_outputs: int, y_1d: bool) -> None:
        """Record a successful fit."""
        self.model_, self.n_outputs_, self._y_1d = model, n_outputs, y_1d

    def _inputs(self, X: Any) -> np.ndarray:
        check_is_fitted(self, "model_")
        return validate_data(self, X, reset=False, dtype=np.float64)

    def _output(self, out: torch.Tensor) -> np.ndarray:
        out_np = out.detach().cpu().numpy()
        return out_np[:, 0] if self._y_1d else out_np


class KBMRegressor(_TorchRegressor):
    """A :class:`~kbm_torch.KBM` as a scikit-learn regressor: joint angles ``(n, dof)`` -> ``(n, out)``.

    ``dof`` is the number of columns of ``X`` at :meth:`fit` (at most 12: ``3**dof`` control points per
    output), ``out`` the number of columns of ``y`` (e.g. 3 for positions, 12 for the rows of
    ``[R | p]``). The parameters are :class:`~kbm_torch.KBM`'s and :meth:`KBM.fit <kbm_torch.KBM.fit>`'s,
    stored unchanged (``clone`` / ``GridSearchCV`` friendly).

    Args:
        alpha: opening angle of the Bézier variant (radians, scalar or per joint).
        variant: ``"bezier"`` or ``"spline"``.
        joint_limits, joint_types, stroke: as in :class:`~kbm_torch.KBM` (None: all revolute, ``[-pi, pi]``).
        method: ``"lstsq"`` (default), ``"pls"``, ``"bayes"`` or ``"symmetry"``.
        ridge: penalty per sample (``method="lstsq"``), >= 0; the hyperparameter to search.
        ridge_space: ``"trig"`` (default) or ``"bezier"``.
        e_max: RMS residual at which PLS-1 stops (``method="pls"``).
        loss, loss_scale: ``"squared"`` (default), ``"huber"`` or ``"tukey"`` and its scale (robust fits).
        dtype: ``"float64"`` (default) or ``"float32"``, of the model; the fit accumulates in float64.
        device: torch device of the model (``"cpu"``, ``"cuda"``); inputs and outputs stay NumPy.

    Attributes:
        model_: the fitted :class:`~kbm_torch.KBM`.
        n_features_in_: number of joints seen at fit.
        n_outputs_: number of outputs.

    Example:
        >>> import numpy as np
        >>> from kbm_torch.sklearn import KBMRegressor
        >>> X = np.random.default_rng(0).uniform(-1, 1, (100, 2))
        >>> y = np.stack([np.cos(X[:, 0]) + np.cos(X.sum(1)), np.sin(X[:, 0]) + np.sin(X.sum(1))], 1)
        >>> round(KBMRegressor().fit(X, y).score(X, y), 9)
        1.0
    """

    def __init__(
        self,
        *,
        alpha: float = math.pi / 4,
        variant: str = "bezier",
        joint_limits: Any = None,
        joint_types: Any = None,
        stroke: Any = None,
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        loss: str = "squared",
        loss_scale: float | None = None,
        dtype: str = "float64",
        device: str = "cpu",
    ) -> None:
        self.alpha = alpha
        self.variant = variant
        self.joint_limits = joint_limits
        self.joint_types = joint_types
        self.stroke = stroke
        self.method = method
        self.ridge = ridge
        self.ridge_space = ridge_space
        self.e_max = e_max
        self.loss = loss
        self.loss_scale = loss_scale
        self.dtype = dtype
        self.device = device

    def fit(self, X: Any, y: Any) -> KBMRegressor:
        """Fit a new ``KBM(n_features, n_outputs)`` to joint angles ``X (n, dof)`` and targets ``y``.

        Args:
            X: ``(n, dof)`` joint angles (radians; prismatic joints in metres).
            y: ``(n,)`` or ``(n, out)`` targets.

        Returns:
            ``self``.
        """
        X, y, y_1d = self._validated(X, y)
        model = KBM(
            X.shape[1],
            y.shape[1],
            alpha=self.alpha,
            variant=self.variant,
            joint_limits=self.joint_limits,
            joint_types=self.joint_types,
            stroke=self.stroke,
            dtype=_torch_dtype(self.dtype),
            device=self.device,
        )
        model.fit(
            self._tensor(X),
            self._tensor(y),
            method=self.method,
            ridge=self.ridge,
            ridge_space=self.ridge_space,
            e_max=self.e_max,
            loss=self.loss,
            loss_scale=self.loss_scale,
        )
        self._fitted(model, y.shape[1], y_1d)
        return self

    def predict(self, X: Any) -> np.ndarray:
        """Predictions ``(n, out)`` (``(n,)`` after a fit to a 1-d ``y``) at joint angles ``X (n, dof)``."""
        X = self._inputs(X)
        return self._output(self.model_.predict(self._tensor(X)))


class DBMRegressor(_TorchRegressor):
    """A :class:`~kbm_torch.DBM` as a scikit-learn regressor: ``[q, qd, qdd] (n, 3 dof)`` -> torques ``(n, dof)``.

    ``X`` holds joint positions, velocities and accelerations side by side: columns ``0:dof`` are
    ``q``, ``dof:2 dof`` are ``qd``, ``2 dof:3 dof`` are ``qdd`` (``np.hstack([q, qd, qdd])``); ``dof``
    is a third of its columns. ``y`` holds one torque per joint, ``(n, dof)`` (``(n,)`` for one joint).
    Parameters: :class:`~kbm_torch.DBM`'s and :meth:`DBM.fit <kbm_torch.DBM.fit>`'s, stored unchanged.

    Args:
        alpha: opening angle of the Bézier functions (NLMS metric only).
        structure: ``"full"`` (the thesis's basis) or ``"serial"`` (smaller, exact for serial chains).
        friction: add viscous and Coulomb friction columns.
        coulomb_width: rad/s, the smooth sign of the Coulomb columns.
        method: ``"auto"`` (default), ``"lstsq"``, ``"kernel"`` or ``"pls"``.
        ridge: penalty per sample on the trigonometric coefficients, >= 0.
        e_max: RMS residual at which PLS-1 stops (``method="pls"``).
        max_memory: bytes the model's weights and the fit's matrices may take (default 8 GiB).
        dtype: ``"float64"`` (default) or ``"float32"``.
        device: torch device of the model.

    Attributes:
        model_: the fitted :class:`~kbm_torch.DBM`.
        n_features_in_: ``3 * dof``.
        n_outputs_: ``dof``.
    """

    def __init__(
        self,
        *,
        alpha: float = math.pi / 4,
        structure: str = "full",
        friction: bool = False,
        coulomb_width: float = 1e-2,
        method: str = "auto",
        ridge: float = 0.0,
        e_max: float | None = None,
        max_memory: float = MEMORY_BUDGET,
        dtype: str = "float64",
        device: str = "cpu",
    ) -> None:
        self.alpha = alpha
        self.structure = structure
        self.friction = friction
        self.coulomb_width = coulomb_width
        self.method = method
        self.ridge = ridge
        self.e_max = e_max
        self.max_memory = max_memory
        self.dtype = dtype
        self.device = device

    def _split(self, X: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, qd, qdd = np.split(X, 3, axis=1)
        return self._tensor(q), self._tensor(qd), self._tensor(qdd)

    def fit(self, X: Any, y: Any) -> DBMRegressor:
        """Fit a new ``DBM(dof)`` to ``X = [q, qd, qdd] (n, 3 dof)`` and torques ``y (n, dof)``.

        Returns:
            ``self``.

        Raises:
            ValueError: when ``X``'s columns are not a multiple of 3 or ``y`` has not ``dof`` columns.
        """
        X, y, y_1d = self._validated(X, y)
        if X.shape[1] % 3:
            raise ValueError(
                f"DBMRegressor expects X = [q, qd, qdd] with 3 * dof columns, got {X.shape[1]} columns "
                "(not a multiple of 3); build X with np.hstack([q, qd, qdd])"
            )
        dof = X.shape[1] // 3
        if y.shape[1] != dof:
            raise ValueError(
                f"DBMRegressor expects one torque per joint: y with {dof} columns for X of {X.shape[1]} = 3 * {dof} "
                f"columns, got {y.shape[1]}"
            )
        model = DBM(
            dof,
            alpha=self.alpha,
            structure=self.structure,
            friction=self.friction,
            coulomb_width=self.coulomb_width,
            dtype=_torch_dtype(self.dtype),
            device=self.device,
            max_memory=self.max_memory,
        )
        model.fit(
            *self._split(X),
            self._tensor(y),
            method=self.method,
            ridge=self.ridge,
            e_max=self.e_max,
            max_memory=self.max_memory,
        )
        self._fitted(model, y.shape[1], y_1d)
        return self

    def predict(self, X: Any) -> np.ndarray:
        """Torques ``(n, dof)`` (``(n,)`` after a fit to a 1-d ``y``) at ``X = [q, qd, qdd] (n, 3 dof)``."""
        X = self._inputs(X)
        return self._output(self.model_.predict(*self._split(X)))
