"""Inverse-dynamics data of a simulated robot: ``(q, qd, qdd) -> tau`` from rigid-body dynamics."""

from __future__ import annotations

import math

import lightning as L
import torch
from torch.utils.data import DataLoader, TensorDataset

from .._validation import dtype_from_name
from ..data import sample_extra, sample_intra
from ..robots import Robot, from_urdf
from ._sampling import training_loader


def make_dynamics_robot(
    robot: str = "puma560", dof: int = 4, urdf: str | None = None, end_link: str | None = None, dtype=torch.float64
) -> Robot:
    """A robot with masses and inertias: ``"puma560"`` (its first ``dof`` joints; needs
    roboticstoolbox-python for the parameters), ``"panda"`` (7 joints) or ``"urdf"`` (a file with
    ``<inertial>`` elements). Its torques come from Pinocchio (``Robot.inverse_dynamics``)."""
    if robot == "puma560":
        from ..robots import puma560

        return puma560(dof, dtype=dtype)
    if robot == "panda":
        from ..robots import panda

        return panda(dtype=dtype)
    if robot == "urdf":
        if not urdf or not end_link:
            raise ValueError("robot='urdf' needs urdf=<path> and end_link=<link name>")
        return from_urdf(urdf, end_link, dtype=dtype)
    raise ValueError(f"robot must be 'puma560', 'panda' or 'urdf', got {robot!r}")


class SimulatedDynamicsDataModule(L.LightningDataModule):
    """Thesis ch. 6.2 data for a simulated robot's inverse dynamics, batches ``(q, qd, qdd, tau)``.

    Training inputs uniform in ``q in Theta_intra(q_deg)``, ``qd in [-qd_max, qd_max]``,
    ``qdd in [-qdd_max, qdd_max]`` (per joint); torques from the robot's rigid-body dynamics
    (Pinocchio) plus Gaussian noise of ``noise`` times each joint's torque range over the training
    set (the thesis's 5 %: ``noise=0.05``). Noise-free validation / test sets: ``interp`` (the
    training distribution) and ``extrap`` (eq. 6.5 applied to the angles, velocities and
    accelerations: one entry of each outside its training half-width, up to three times it).

    Args:
        robot, dof, urdf, end_link: see :func:`make_dynamics_robot`.
        train_size, val_size, test_size: numbers of samples.
        q_deg, qd_max, qdd_max: training half-widths (degrees, rad/s, rad/s^2).
        noise: torque noise as a fraction of each joint's torque range (0: none).
        batch_size: samples per batch; seed: everything is generated from it; dtype: of the data.

    Attributes:
        robot: the simulated robot. split_names: ``("interp", "extrap")``.
    """

    split_names = ("interp", "extrap")
    error_unit = ("N m", 1.0)

    def __init__(
        self,
        robot: str = "puma560",
        dof: int = 4,
        urdf: str | None = None,
        end_link: str | None = None,
        train_size: int = 5493,
        val_size: int = 2000,
        test_size: int = 2000,
        q_deg: float = 45.0,
        qd_max: float = 0.25,
        qdd_max: float = 1.0,
        noise: float = 0.0,
        batch_size: int = 1024,
        seed: int = 0,
        dtype: str = "float64",
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        if not (noise >= 0 and math.isfinite(noise)):
            raise ValueError(f"expected noise as a fraction >= 0 of each joint's torque range, got {noise!r}")
        self.save_hyperparameters()
        self.robot = make_dynamics_robot(robot, dof, urdf, end_link, dt)
        self._sets = None

    def _states(self, n: int, sample, g: torch.Generator):
        h, dof, dt = self.hparams, self.robot.dof, self.robot.dtype
        halves = (math.radians(h.q_deg), h.qd_max, h.qdd_max)
        return [sample(n, dof, w, generator=g, dtype=dt) for w in halves]

    def setup(self, stage: str | None = None) -> None:
        if self._sets is not None:
            return
        h = self.hparams
        g = torch.Generator().manual_seed(h.seed)
        q, qd, qdd = self._states(h.train_size, sample_intra, g)
        tau = self.robot.inverse_dynamics(q, qd, qdd)
        if h.noise > 0 and h.train_size > 1:
            spread = tau.max(dim=0).values - tau.min(dim=0).values
            tau = tau + h.noise * spread * torch.randn(tau.shape, generator=g, dtype=tau.dtype)
        sets = {"train": (q, qd, qdd, tau)}
        for name, n in (("val", h.val_size), ("test", h.test_size)):
            sets[name] = []
            for sample in (sample_intra, sample_extra):
                states = self._states(n, sample, g)
                sets[name].append((*states, self.robot.inverse_dynamics(*states)))
        self._sets = sets

    def train_dataloader(self):
        return training_loader(TensorDataset(*self._sets["train"]), self.hparams.batch_size, self.trainer)

    def _eval_loaders(self, name):
        return [DataLoader(TensorDataset(*s), batch_size=4096) for s in self._sets[name]]

    def val_dataloader(self):
        return self._eval_loaders("val")

    def test_dataloader(self):
        return self._eval_loaders("test")

    def predict_dataloader(self):
        return [DataLoader(TensorDataset(*s[:3]), batch_size=4096) for s in self._sets["test"]]
