"""What every task shares: metric names per validation set, the coefficient summary, update counting."""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import nn

from .callbacks import summary_callbacks

# names of validation / test dataloaders 0, 1 without a datamodule that names them (``split_names``)
SPLITS = ("interp", "extrap")


class TaskBase(L.LightningModule):
    """Logging of ``{stage}/{split}_error`` per validation / test dataloader.

    The split names come from the datamodule's ``split_names`` (``SimulatedRobotDataModule``:
    ``("interp", "extrap")``; ``FileDataModule``: ``("random",)``), else :data:`SPLITS`; a
    dataloader past the names is ``set<i>``. A subclass sets ``self.model`` (with a ``fitted`` flag,
    or overrides ``_eval_ready``) and implements ``_batch_error(batch) -> (error, batch size)``.

    The unit the final errors are printed in (:class:`~.callbacks.FinalErrors`) is the datamodule's
    ``error_unit``, ``(name, factor)``: the simulated robots' positions are in metres and print in mm
    (``("mm", 1000.0)``), their torques in N m; a file's targets have no known unit and print as logged
    (``("target units", 1.0)``).
    """

    @property
    def error_unit(self) -> tuple[str, float]:
        """``(name, factor)`` for printing the logged errors: the datamodule's ``error_unit``, else ``("", 1.0)``."""
        dm = self._trainer.datamodule if self._trainer is not None else None
        return tuple(getattr(dm, "error_unit", ("", 1.0)))  # type: ignore[return-value]

    def _split_names(self) -> tuple[str, ...]:
        dm = self._trainer.datamodule if self._trainer is not None else None
        return tuple(getattr(dm, "split_names", SPLITS))

    def _eval_ready(self) -> bool:
        """Whether the model has been fitted (evaluation before that, e.g. Lightning's sanity check, logs nothing)."""
        return bool(self.model.fitted)

    def _eval_step(self, batch, dataloader_idx, stage):
        if not self._eval_ready():
            return None
        names = self._split_names()
        name = names[dataloader_idx] if dataloader_idx < len(names) else f"set{dataloader_idx}"
        err, n = self._batch_error(batch)
        self.log(f"{stage}/{name}_error", err, add_dataloader_idx=False, batch_size=n, sync_dist=True)
        return err

    def validation_step(self, batch, batch_idx, dataloader_idx=0):
        return self._eval_step(batch, dataloader_idx, "val")

    def test_step(self, batch, batch_idx, dataloader_idx=0):
        return self._eval_step(batch, dataloader_idx, "test")

    def configure_callbacks(self):
        return summary_callbacks(self)


def require_validation_at_epoch_end(trainer: L.Trainer, task: str) -> None:
    """Refuse validation in the middle of a training epoch for a task that solves once per epoch.

    A closed-form task solves its statistics when the epoch's data is all in: a validation after
    ``val_check_interval`` batches would see a fit of part of the epoch, and the batches after it
    would never be solved.
    """
    every, batches = trainer.val_check_batch, trainer.num_training_batches
    if every is not None and math.isfinite(every) and math.isfinite(batches) and every < batches:
        raise ValueError(
            f"{task} solves its closed-form fit once per epoch, when all the epoch's batches are in; "
            f"validation every {every} of the {batches} batches (val_check_interval="
            f"{trainer.val_check_interval}) would see a fit of part of the epoch and drop the rest: "
            "set trainer.val_check_interval to 1.0 (KBMIncremental logs validation errors as it learns)"
        )


class UpdateCounting(TaskBase):
    """Base of the tasks that learn without gradients (manual optimization).

    Each training step is one update of the model; it is reported to Lightning through the no-op
    optimizer of an empty parameter, so ``trainer.global_step``, ``max_steps`` and
    ``ModelCheckpoint`` behave as for any other run. The empty parameter also lets torch's
    DistributedDataParallel wrap the task (it refuses modules without a trainable parameter).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)  # cooperative: e.g. the KBM tasks' constructor arguments
        self.automatic_optimization = False
        self._update_anchor = nn.Parameter(torch.zeros(0))

    def configure_optimizers(self):
        return torch.optim.SGD([self._update_anchor], lr=0.0)

    def _count_update(self):
        self.optimizers().step()
