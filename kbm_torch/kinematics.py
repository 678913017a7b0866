"""The kinematics contract: what every forward-kinematics model in kbm_torch offers, with one meaning.

A :class:`KinematicsModel` maps joint values ``theta (..., dof)`` (radians; metres for prismatic
joints) to the end effector in the model's base frame. Implemented by
:class:`kbm_torch.robots.Robot` (the true kinematics), :class:`kbm_torch.KBM` (12 outputs: poses;
3 outputs: positions only) and :class:`kbm_torch.decomposition.ComposedKBM`; consumed by
:mod:`kbm_torch.ik`.

Meanings (identical in every implementer):

- ``pose(theta) -> (..., 4, 4)``: proper rigid transforms (rotation on SO(3)).
- ``position(theta) -> (..., 3)``: the translation of ``pose``.
- ``pose_jacobian(theta) -> (..., 6, dof)``: the geometric Jacobian, rows ``(v; w)``: ``v``, the
  linear velocity of the end point, and ``w``, the angular velocity (``vee(dR/dtheta R^T)``), per
  unit joint velocity, both in the base frame (pytorch-kinematics' convention).
- ``position_jacobian(theta) -> (..., 3, dof)``: ``d position / d theta`` (the ``v`` rows).
- ``pose_and_jacobian`` / ``position_and_jacobian``: both at once, sharing the work (IK's inner step).
- ``joint_limits``: ``(dof, 2)`` ``[lower, upper]`` tensor.
- ``has_orientation``: False for position-only models, whose pose methods raise ``ValueError``.

``jacobian`` is *not* part of the contract: on a ``KBM`` it is the raw output Jacobian
``d forward / d theta`` (``(..., out_features, dof)``), which for a 12-output model is the derivative of
the unprojected features, not a geometric Jacobian.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch

from ._typing import ArrayLike, Device, DType

__all__ = ["KinematicsModel", "PoseKinematics", "default_joint_limits", "check_joint_limits"]


@runtime_checkable
class KinematicsModel(Protocol):
    """Structural type of a forward-kinematics model (see the module docstring for the meanings)."""

    dof: int
    joint_limits: torch.Tensor  # (dof, 2)

    @property
    def has_orientation(self) -> bool: ...

    def pose(self, theta: torch.Tensor) -> torch.Tensor: ...

    def position(self, theta: torch.Tensor) -> torch.Tensor: ...

    def pose_jacobian(self, theta: torch.Tensor) -> torch.Tensor: ...

    def position_jacobian(self, theta: torch.Tensor) -> torch.Tensor: ...

    def pose_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def position_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


class _PoseSource(Protocol):
    """What a :class:`PoseKinematics` model implements itself (the mixin's methods' ``self`` type)."""

    def pose(self, theta: torch.Tensor) -> torch.Tensor: ...

    def pose_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


class PoseKinematics:
    """Mixin for models with orientation: the contract's other methods from ``pose`` and
    ``pose_and_jacobian``, which the model implements."""

    has_orientation = True

    def position(self: _PoseSource, theta: torch.Tensor) -> torch.Tensor:
        """End-effector position ``(..., dof) -> (..., 3)``: the translation of :meth:`pose`."""
        return self.pose(theta)[..., :3, 3]

    def pose_jacobian(self: _PoseSource, theta: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian ``(..., dof) -> (..., 6, dof)``, rows ``(v; w)`` in the base frame
        (:mod:`kbm_torch.kinematics`)."""
        return self.pose_and_jacobian(theta)[1]

    def position_and_jacobian(self: _PoseSource, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`position` ``(..., 3)`` and :meth:`position_jacobian` ``(..., 3, dof)`` from one pass."""
        pose, jac = self.pose_and_jacobian(theta)
        return pose[..., :3, 3], jac[..., :3, :]

    def position_jacobian(self: _PoseSource, theta: torch.Tensor) -> torch.Tensor:
        """``d position / d theta``, ``(..., dof) -> (..., 3, dof)``: the ``v`` rows of :meth:`pose_jacobian`."""
        return self.pose_and_jacobian(theta)[1][..., :3, :]


def default_joint_limits(dof: int, *, dtype: DType = None, device: Device = None) -> torch.Tensor:
    """``[-pi, pi]`` per joint, ``(dof, 2)``: the limits of a model that was not told its robot's."""
    row = torch.tensor([-math.pi, math.pi], dtype=dtype or torch.get_default_dtype(), device=device)
    return row.expand(dof, 2).clone()


def check_joint_limits(
    limits: ArrayLike | None, dof: int, *, dtype: DType = None, device: Device = None
) -> torch.Tensor:
    """Validate joint limits: ``(dof, 2)`` finite ``[lower, upper]`` with ``lower <= upper``.

    Args:
        limits: array-like ``(dof, 2)``, or None for :func:`default_joint_limits`.
        dof: number of joints.

    Returns:
        ``(dof, 2)`` tensor in ``dtype`` / ``device``.
    """
    if limits is None:
        return default_joint_limits(dof, dtype=dtype, device=device)
    # non-tensors through float64, so that Python floats are not rounded to the default dtype first
    raw = limits if isinstance(limits, torch.Tensor) else torch.as_tensor(limits, dtype=torch.float64)
    lim = raw.to(dtype=dtype or torch.get_default_dtype(), device=device)
    if lim.shape != (dof, 2):
        raise ValueError(
            f"expected joint_limits of shape ({dof}, 2) ([lower, upper] per joint), got {tuple(lim.shape)}"
        )
    if not bool(torch.isfinite(lim).all()):
        raise ValueError("joint_limits must be finite; use [-pi, pi] (or the stroke) for unlimited joints")
    if bool((lim[:, 0] > lim[:, 1]).any()):
        bad = [j for j in range(dof) if float(lim[j, 0]) > float(lim[j, 1])]
        raise ValueError(f"joint_limits need lower <= upper, violated for joints {bad}: {lim[bad].tolist()}")
    return lim
