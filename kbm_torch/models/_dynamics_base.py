"""The public surface shared by the learned dynamics models (:class:`~kbm_torch.DBM`, :class:`~kbm_torch.LagrangianDBM`).

:class:`DynamicsEstimator` implements the :class:`~kbm_torch.dynamics.DynamicsModel` contract once:
input validation, ``forward`` / ``predict``, the terms ``mass_matrix``, ``gravity``, ``coriolis``,
``friction_torque`` (and the deprecated ``inertia``), ``trainable`` and the fit record
:class:`DynamicsFitInfo`. A subclass provides ``_like`` (the tensor whose dtype and device the inputs
take), ``_weight_tensors`` and ``_evaluate(kinds, q, qd, qdd)``, the sum of the selected kinds of
terms (:data:`KINDS`) on flat ``(n, dof)`` inputs.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
from torch import nn

from .._locks import atomic
from .._typing import ArrayLike
from .._validation import check_target_scale, host_readable
from ..dynamics import unit_columns
from ..exceptions import FitStatus, NotFittedError
from ._dynamics_checks import joint_states

# The kinds of terms of a torque: g(q), M(q) qdd, C(q, qd) qd, viscous and Coulomb friction.
KINDS = ("gravity", "inertia", "coriolis", "viscous", "coulomb")
FRICTION = ("viscous", "coulomb")

_Estimator = TypeVar("_Estimator", bound="DynamicsEstimator")


@dataclass
class FitPart:
    """One solve of a fit.

    Attributes:
        outputs: the torques it fitted (a DBM group of torques sharing a basis; all for LagrangianDBM).
        kinds: the kinds of terms it fitted (:data:`KINDS`; a stage of ``DBM.fit_staged``).
        method: the route, ``"lstsq"``, ``"kernel"``, ``"pls"`` or ``"nlms"``.
        solve: the solver's record (:class:`~kbm_torch.solvers.SolveInfo`, ``PLSInfo``), None for NLMS.
        status: :class:`~kbm_torch.exceptions.FitStatus` of this solve.
    """

    outputs: tuple[int, ...]
    kinds: tuple[str, ...]
    method: str
    solve: object
    status: FitStatus


@dataclass
class DynamicsFitInfo:
    """``fit_info_`` of a dynamics model: one record per call of ``fit``, ``fit_staged`` or ``partial_fit``.

    Attributes:
        status: the worst status of the parts (``RANK_DEFICIENT`` if any part was, ``INCREMENTAL``
            after ``partial_fit``).
        n_samples: samples of the call (of its last stage for ``fit_staged``).
        parts: one :class:`FitPart` per solve (per group of torques and stage).
    """

    status: FitStatus
    n_samples: int
    parts: tuple[FitPart, ...]

    @property
    def method(self) -> str:
        """The parts' route if they share one, else ``"mixed"``."""
        methods = {p.method for p in self.parts}
        return methods.pop() if len(methods) == 1 else "mixed"

    @classmethod
    def of(cls, parts: Iterable[FitPart], n_samples: int) -> DynamicsFitInfo:
        parts = tuple(parts)
        statuses = [p.status for p in parts]
        status = FitStatus.RANK_DEFICIENT if FitStatus.RANK_DEFICIENT in statuses else statuses[0]
        return cls(status, int(n_samples), parts)


def solve_status(info: object) -> FitStatus:
    """The status of a solver record: its own ``status``, else rank deficient after a minimum-norm
    solve (``"svd"`` / ``"eigh"``, or a rank below the parameter count), else solved (PLS-1 too)."""
    status = getattr(info, "status", None)
    if status is not None:
        return status
    method, rank, p = getattr(info, "method", None), getattr(info, "rank", None), getattr(info, "n_parameters", None)
    if method in ("svd", "eigh") or (rank is not None and p is not None and rank < p):
        return FitStatus.RANK_DEFICIENT
    return FitStatus.SOLVED


class DynamicsEstimator(nn.Module):
    """Shared surface of the learned inverse-dynamics models (module docstring); not used on its own."""

    dof: int
    friction: bool
    n_parameters: int
    fitted: torch.Tensor  # a bool buffer: registered by the subclass

    # ------------------------------------------------------------- subclass hooks
    @property
    def _like(self) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _weight_tensors(self) -> list[torch.Tensor]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _evaluate(
        self, kinds: Sequence[str], q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
    ) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """``M(q)`` of flat ``(n, dof)`` positions, ``(n, dof, dof)``: column ``j`` is the inertia term at ``qdd = e_j``."""
        n = q.shape[0]
        units = unit_columns(q).reshape(-1, self.dof)  # (dof * n, dof)
        cols = self._evaluate(("inertia",), q.repeat(self.dof, 1), torch.zeros_like(units), units)
        return cols.reshape(self.dof, n, self.dof).permute(1, 2, 0)

    # ------------------------------------------------------------- state
    def extra_repr(self) -> str:
        return f"dof={self.dof}, friction={self.friction}, n_parameters={self.n_parameters}"

    @atomic
    def trainable(self: _Estimator, mode: bool = True) -> _Estimator:
        """Let gradient-based optimisers update the weights (``mode=True``) or freeze them.

        In gradient mode the model is an ordinary differentiable layer starting from its current
        weights (zeros for a new model), so it counts as fitted, as a trainable KBM does.

        Args:
            mode: True: the weights get gradients; False: frozen again (the fits write them in place).

        Returns:
            ``self``.
        """
        for w in self._weight_tensors():
            w.requires_grad_(mode)
        if mode:
            self.fitted.fill_(True)
        return self

    # ------------------------------------------------------------- validation
    def _inputs(self, *arrays: ArrayLike, names: Sequence[str]) -> list[torch.Tensor]:
        return joint_states(arrays, names, like=self._like, dof=self.dof)

    def _require_fitted(self) -> None:
        """Raise :class:`NotFittedError` for an unfitted model; skipped while compiling or exporting, where
        the buffer's value cannot be read (:func:`~kbm_torch._validation.host_readable`)."""
        if host_readable(self.fitted) and not bool(self.fitted):
            raise NotFittedError(
                f"{type(self).__name__} is not fitted yet: call fit(), partial_fit() or trainable() first"
            )

    def _samples(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, tau: ArrayLike) -> list[torch.Tensor]:
        """Validated training samples, flat ``(n, dof)`` each, ``n >= 1``."""
        q, qd, qdd, tau = self._inputs(q, qd, qdd, tau, names=("q", "qd", "qdd", "tau"))
        check_target_scale(tau, "tau")
        out = [x.reshape(-1, self.dof) for x in (q, qd, qdd, tau)]
        if out[0].shape[0] == 0:
            raise ValueError("no samples given: q has zero rows")
        return out

    def _terms(self, kinds: Sequence[str], **given: ArrayLike) -> torch.Tensor:
        """The selected kinds of terms at the given states (the others zero), ``(..., dof)``."""
        self._require_fitted()
        names = tuple(given)
        arrays = self._inputs(*given.values(), names=names)
        shape = arrays[0].shape
        flat = dict(zip(names, (x.reshape(-1, self.dof) for x in arrays)))
        zero = torch.zeros_like(flat[names[0]])
        out = self._evaluate(kinds, flat.get("q", zero), flat.get("qd", zero), flat.get("qdd", zero))
        return out.reshape(shape)

    # ------------------------------------------------------------- prediction
    def forward(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> torch.Tensor:
        """Predicted joint torques, differentiable in the inputs and, when :meth:`trainable`, the weights.

        Args:
            q, qd, qdd: ``(..., dof)`` joint positions (rad), velocities and accelerations.

        Returns:
            ``(..., dof)`` torques in the units of the training targets.
        """
        return self._terms(KINDS, q=q, qd=qd, qdd=qdd)

    @atomic
    @torch.no_grad()
    def predict(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> torch.Tensor:
        """:meth:`forward` without autograd: ``(..., dof)`` each -> ``(..., dof)`` torques."""
        return self.forward(q, qd, qdd)

    @torch.no_grad()
    def gravity(self, q: ArrayLike) -> torch.Tensor:
        """The learned gravity torques ``g(q)``: ``(..., dof) -> (..., dof)``."""
        return self._terms(("gravity",), q=q)

    @torch.no_grad()
    def coriolis(self, q: ArrayLike, qd: ArrayLike) -> torch.Tensor:
        """The learned Coriolis and centripetal torques ``C(q, qd) qd``: ``(..., dof)`` each."""
        return self._terms(("coriolis",), q=q, qd=qd)

    @torch.no_grad()
    def friction_torque(self, qd: ArrayLike) -> torch.Tensor:
        """The learned friction torques, viscous ``qd`` and Coulomb ``tanh(qd / coulomb_width)``
        (zero without ``friction=True``): ``(..., dof) -> (..., dof)``."""
        return self._terms(FRICTION, qd=qd)

    @torch.no_grad()
    def mass_matrix(self, q: ArrayLike) -> torch.Tensor:
        """The learned joint-space inertia matrix ``M(q)``: ``(..., dof) -> (..., dof, dof)``.

        Entry ``[i, j]`` is the coefficient of ``qdd_j`` in torque ``i``.
        """
        self._require_fitted()
        (q,) = self._inputs(q, names=("q",))
        return self._mass_matrix(q.reshape(-1, self.dof)).reshape(*q.shape, self.dof)

    def inertia(self, q: ArrayLike) -> torch.Tensor:
        """Deprecated alias of :meth:`mass_matrix` (the dynamics contract's name)."""
        warnings.warn(
            f"{type(self).__name__}.inertia is deprecated: use {type(self).__name__}.mass_matrix",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.mass_matrix(q)
