"""The record every inverse-dynamics loader returns."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


@dataclass(frozen=True)
class DynamicsData:
    """Rows of an inverse-dynamics data set, ``tau = f(q, qd, qdd)``, in time order.

    Attributes:
        q: ``(n, dof)`` joint positions [rad].
        qd: ``(n, dof)`` joint velocities [rad/s].
        qdd: ``(n, dof)`` joint accelerations [rad/s^2] (given, or estimated by the loader).
        tau: ``(n, dof)`` joint torques [N m, as recorded].
        trajectory: ``(n,)`` int64 id of the trajectory each row belongs to (all 0 for a single recording).
        dt: sample period in seconds (estimated from the data where the file does not state it), or
            None where the rows are not a uniformly sampled sequence.
        name: short name of the set (``"sarcos"``, ``"ur10"``, ``"kuka"``, ``"baxter"``).
        joint_names: names of the joints, base first, where the source gives them; else None.
        source: file the rows were read from.
        info: what the loader computed or decided (dt estimate and its residual, rows dropped, ...).
    """

    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    tau: torch.Tensor
    trajectory: torch.Tensor
    dt: float | None
    name: str
    joint_names: tuple[str, ...] | None
    source: str
    info: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of rows."""
        return self.q.shape[0]

    @property
    def dof(self) -> int:
        """Number of joints."""
        return self.q.shape[1]

    @property
    def n_trajectories(self) -> int:
        """Number of distinct trajectory ids."""
        return int(torch.unique(self.trajectory).numel())

    def subset(self, index: torch.Tensor) -> DynamicsData:
        """The rows ``index`` (``(m,)`` int or ``(n,)`` bool tensor), everything else unchanged."""
        index = torch.as_tensor(index)
        if index.dtype == torch.bool:
            if index.shape != (self.n,):
                raise ValueError(f"expected a boolean mask of shape ({self.n},), got {tuple(index.shape)}")
        elif index.dtype not in (torch.int64, torch.int32) or index.ndim != 1:
            raise TypeError(f"expected a 1-D int64 index or a boolean mask, got {index.dtype} {tuple(index.shape)}")
        index = index.to(self.q.device)
        return replace(
            self,
            q=self.q[index],
            qd=self.qd[index],
            qdd=self.qdd[index],
            tau=self.tau[index],
            trajectory=self.trajectory[index],
        )

    def to(self, dtype=None, device=None) -> DynamicsData:
        """A copy with the float tensors in ``dtype`` and all tensors on ``device``."""
        f = dict(dtype=dtype, device=device)
        return replace(
            self,
            q=self.q.to(**f),
            qd=self.qd.to(**f),
            qdd=self.qdd.to(**f),
            tau=self.tau.to(**f),
            trajectory=self.trajectory.to(device=device),
        )

    def __repr__(self) -> str:
        return (
            f"DynamicsData({self.name!r}, n={self.n}, dof={self.dof}, trajectories={self.n_trajectories}, "
            f"dt={self.dt}, source={self.source!r})"
        )
