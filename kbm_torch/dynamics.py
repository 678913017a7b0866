"""The dynamics contract: what every inverse-dynamics model in kbm_torch offers, with one meaning.

A :class:`DynamicsModel` maps joint states ``q, qd, qdd (..., dof)`` (rad, rad/s, rad/s^2; metres
and their derivatives for prismatic joints) to joint torques ``(..., dof)`` (thesis ch. 3.2.2):

    tau = M(q) qdd + C(q, qd) qd + g(q) + friction(qd)

Implemented by :class:`kbm_torch.robots.Robot` (the rigid-body model, Pinocchio; no friction),
:class:`kbm_torch.DBM` and :class:`kbm_torch.LagrangianDBM` (learned).

Meanings (identical in every implementer):

- ``predict(q, qd, qdd) -> (..., dof)``: the inverse dynamics, the sum of the four terms below.
- ``mass_matrix(q) -> (..., dof, dof)``: ``M(q)``, entry ``[i, j]`` the coefficient of ``qdd_j``
  in torque ``i`` (symmetric for the Robot and the LagrangianDBM; a DBM learns each torque on its
  own, so its ``M`` is symmetric only as far as the data make it so).
- ``gravity(q) -> (..., dof)``: ``g(q)``, the torques that hold the arm still at ``q``.
- ``coriolis(q, qd) -> (..., dof)``: the Coriolis and centripetal torques, the vector ``C(q, qd) qd``.
- ``friction_torque(qd) -> (..., dof)``: the friction torques (zero for rigid-body models).

Every method takes any number of leading batch dimensions and returns the inputs' dtype and device;
the inputs of one call share one shape. An unfitted learned model raises
:class:`~kbm_torch.exceptions.NotFittedError`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["DynamicsModel", "torques_from_terms", "unit_columns"]


@runtime_checkable
class DynamicsModel(Protocol):
    """Structural type of an inverse-dynamics model (see the module docstring for the meanings)."""

    dof: int

    def predict(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor: ...

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor: ...

    def gravity(self, q: torch.Tensor) -> torch.Tensor: ...

    def coriolis(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor: ...

    def friction_torque(self, qd: torch.Tensor) -> torch.Tensor: ...


def torques_from_terms(model: DynamicsModel, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
    """``M(q) qdd + C(q, qd) qd + g(q) + friction(qd)`` from the model's terms, ``(..., dof)``.

    The slow, obvious reference of ``model.predict`` (the contract tests assert both agree).

    Args:
        model: any :class:`DynamicsModel`.
        q, qd, qdd: ``(..., dof)`` joint positions, velocities, accelerations.
    """
    qdd = torch.as_tensor(qdd)
    inertial = (model.mass_matrix(q) @ qdd[..., None])[..., 0]  # (..., dof)
    return inertial + model.coriolis(q, qd) + model.gravity(q) + model.friction_torque(qd)


def unit_columns(flat: torch.Tensor) -> torch.Tensor:
    """The ``dof`` unit accelerations of every row, ``(n, dof) -> (dof, n, dof)``: ``out[j, :, j] = 1``.

    Evaluating an inverse-dynamics model at ``qd = 0``, without gravity, on ``out[j]`` gives column
    ``j`` of ``M(q)``.
    """
    dof = flat.shape[-1]
    return torch.eye(dof, dtype=flat.dtype, device=flat.device)[:, None, :].expand(dof, flat.shape[0], dof)
