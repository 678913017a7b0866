"""The result of an inverse-kinematics solve."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class IKSolution:
    """Best configuration per target, and every restart's outcome.

    ``...`` is the batch shape of the targets, ``R`` the number of starts per target (given seeds
    first, then random restarts).

    Attributes:
        theta: ``(..., dof)`` best configuration per target: the converged start with the smallest
            residual, else the start with the smallest residual.
        converged: ``(...,)`` bool, position (and rotation) error below the tolerances.
        position_error: ``(...,)`` Euclidean position error of ``theta`` on the model (units of the model).
        rotation_error: ``(...,)`` rotation angle of the error in radians (zeros for position targets).
        iterations: ``(...,)`` iterations the winning start took.
        restart: ``(...,)`` index of the winning start in ``0 .. R-1``.
        all_theta: ``(..., R, dof)``; all_converged, all_position_error, all_rotation_error: ``(..., R)``.
        position_only: whether the targets were positions.
    """

    theta: torch.Tensor
    converged: torch.Tensor
    position_error: torch.Tensor
    rotation_error: torch.Tensor
    iterations: torch.Tensor
    restart: torch.Tensor
    all_theta: torch.Tensor
    all_converged: torch.Tensor
    all_position_error: torch.Tensor
    all_rotation_error: torch.Tensor
    position_only: bool

    @property
    def success_rate(self) -> float:
        """Fraction of targets solved."""
        return float(self.converged.double().mean()) if self.converged.numel() else float("nan")

    def __repr__(self) -> str:
        n = self.converged.numel()
        return (
            f"IKSolution({int(self.converged.sum())}/{n} converged, "
            f"max position error {float(self.position_error.max()) if n else float('nan'):.3g}, "
            f"max rotation error {float(self.rotation_error.max()) if n else float('nan'):.3g} rad)"
        )
