"""Data for a kinematics decomposition: the exploration of independent learning, then arbitrary samples."""

from __future__ import annotations

import math

import lightning as L
import torch
from torch.utils.data import DataLoader, TensorDataset

from .._validation import dtype_from_name
from ..data import joint_noise, sample_extra, sample_intra
from ..decomposition import exploration_sets
from ..robots import check_kbm_representable
from ._sampling import training_loader
from .data import make_robot


class ComposedRobotDataModule(L.LightningDataModule):
    """End-effector poses of a simulated robot for :class:`~kbm_torch.lightning.ComposedKBMFit`.

    Training epoch 0 is the exploration of independent learning (thesis Alg. 14/15,
    :func:`~kbm_torch.decomposition.exploration_sets`): per part, its joints uniform in
    ``Theta_intra(delta)`` (or a ``grid``) with the other joints at the reference (the centre of the
    box); batches ``(theta, poses, part)`` split over the processes without repeats. The pose at the
    reference is :attr:`reference_pose` (every process needs it for the targets of parts >= 2).
    Epochs 1, 2, ... are arbitrary samples uniform in ``Theta_intra(delta)``, batches ``(theta, poses)``
    for concurrent learning (Alg. 16), which is sequential: every process gets all of them, in the
    same order, so the processes stay identical. The loaders change with the epoch: the trainer
    needs ``reload_dataloaders_every_n_epochs=1`` when ``max_epochs > 1`` (checked).

    Validation / test sets: noise-free end-effector positions in ``Theta_intra(delta)`` (``interp``)
    and ``Theta_extra(delta)`` (``extrap``), as :class:`~kbm_torch.lightning.SimulatedRobotDataModule`.

    Args:
        robot, dof, urdf, end_link, root_link, tool: see :func:`~kbm_torch.lightning.make_robot`.
        splits: joints per part (a list summing to ``dof``, a number of parts, or None: two halves);
            the task's must be the same.
        n_per_part: exploration samples per part (``3**d`` determine a KBM part of ``d`` joints).
        grid: instead of ``n_per_part``, a lattice of ``grid`` nodes per joint (``grid**d`` per part).
        train_size: arbitrary samples per concurrent epoch.
        val_size, test_size: numbers of samples per validation / test set.
        delta_deg: half-width of the box in degrees; noise_deg: Gaussian joint noise (degrees) of the
            measured poses (exploration and samples).
        batch_size: samples per batch; seed: everything is generated from it; dtype: of the data.

    Attributes:
        robot: the simulated robot. exploration: the :class:`~kbm_torch.decomposition.ExplorationSets`.
        reference_pose: ``(4, 4)`` measured pose at ``exploration.reference``.
        joint_box: ``(-delta, delta)``. split_names: ``("interp", "extrap")``.
    """

    split_names = ("interp", "extrap")
    error_unit = ("mm", 1000.0)  # positions in metres, final errors printed in mm

    def __init__(
        self,
        robot: str = "thesis_arm",
        dof: int = 8,
        urdf: str | None = None,
        end_link: str | None = None,
        root_link: str | None = None,
        tool: float = 0.0,
        splits: list[int] | int | None = None,
        n_per_part: int | None = 81,
        grid: int | None = None,
        train_size: int = 2000,
        val_size: int = 2000,
        test_size: int = 2000,
        delta_deg: float = 45.0,
        noise_deg: float = 0.0,
        batch_size: int = 256,
        seed: int = 0,
        dtype: str = "float64",
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        self.save_hyperparameters()
        self.robot = make_robot(robot, dof, urdf, end_link, root_link, dt, tool)
        check_kbm_representable(self.robot)
        self.delta, self.noise = math.radians(delta_deg), math.radians(noise_deg)
        n = None if grid is not None else n_per_part
        self.exploration = exploration_sets(
            self.robot,
            splits,
            n,
            grid=grid,
            delta=self.delta,
            generator=torch.Generator().manual_seed(seed),
            dtype=self.robot.dtype,
        )
        self._sets = None

    @property
    def joint_box(self) -> tuple[float, float]:
        return (-self.delta, self.delta)

    @property
    def splits(self) -> tuple[int, ...]:
        return self.exploration.splits

    def _measure(self, theta: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        return self.robot.pose(joint_noise(theta, self.noise, generator=g) if self.noise > 0 else theta)

    def setup(self, stage: str | None = None) -> None:
        if self._sets is not None:
            return
        h, dt, dof = self.hparams, self.robot.dtype, self.robot.dof
        g = torch.Generator().manual_seed(h.seed + 1)  # the exploration's draws used seed itself
        poses = self._measure(self.exploration.theta, g)
        self.reference_pose = poses[0]
        part = torch.cat([torch.full((n,), i) for i, n in enumerate(self.exploration.counts)])
        explore = (self.exploration.theta[1:], poses[1:], part)
        theta = sample_intra(h.train_size, dof, self.delta, generator=g, dtype=dt)
        samples = (theta, self._measure(theta, g))
        evals = {}
        for name, n in (("val", h.val_size), ("test", h.test_size)):
            intra = sample_intra(n, dof, self.delta, generator=g, dtype=dt)
            extra = sample_extra(n, dof, self.delta, generator=g, dtype=dt)
            evals[name] = [(intra, self.robot.position(intra)), (extra, self.robot.position(extra))]
        self._sets = {"explore": explore, "samples": samples, **evals}

    def train_dataloader(self):
        t, h = self.trainer, self.hparams
        if t is not None and t.max_epochs != 1 and t.reload_dataloaders_every_n_epochs != 1:
            raise ValueError(
                "ComposedRobotDataModule gives the exploration in epoch 0 and arbitrary samples in the later epochs: "
                f"set trainer.reload_dataloaders_every_n_epochs=1 (got {t.reload_dataloaders_every_n_epochs}) "
                f"or max_epochs=1 (got {t.max_epochs}) for independent learning only"
            )
        if t is None or t.current_epoch == 0:
            return training_loader(TensorDataset(*self._sets["explore"]), h.batch_size, t)
        # concurrent learning is sequential: every process learns every sample (rank 0 of 1, no split)
        return training_loader(TensorDataset(*self._sets["samples"]), h.batch_size)

    def _eval_loaders(self, name):
        return [DataLoader(TensorDataset(*s), batch_size=4096) for s in self._sets[name]]

    def val_dataloader(self):
        return self._eval_loaders("val")

    def test_dataloader(self):
        return self._eval_loaders("test")

    def predict_dataloader(self):
        return [DataLoader(TensorDataset(s[0]), batch_size=4096) for s in self._sets["test"]]
