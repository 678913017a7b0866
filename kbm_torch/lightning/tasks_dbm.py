"""LightningModule for a Dynamic Bezier Map: closed-form batch fit of the inverse dynamics."""

from __future__ import annotations

import math

import torch

from .._validation import dtype_from_name
from ..models import DBM
from ._base import UpdateCounting, require_validation_at_epoch_end
from ._dist import gather_rows


class DBMBatchFit(UpdateCounting):
    """Closed-form fit of a :class:`~kbm_torch.DBM` on batches ``(q, qd, qdd, tau)``.

    The DBM's fit works on the samples (a streamed QR factor per group of torques, or a kernel
    solve that keeps them), not on mergeable statistics, so each process keeps its batches and at
    the end of the epoch the samples of all processes are gathered (rank 0's first) and every
    process solves the same problem once: N DDP processes give the model of one process on the same
    samples (to rounding: the rows arrive in another order). Logs ``{stage}/{split}_error``, the mean
    Euclidean norm of the torque error per sample (N m), and ``train/total_samples``.

    Args:
        dof, structure, friction, alpha, dtype: of the :class:`~kbm_torch.DBM`.
        method, ridge, e_max: passed to ``DBM.fit``.
    """

    def __init__(
        self,
        dof: int,
        structure: str = "full",
        friction: bool = False,
        alpha: float = math.pi / 4,
        dtype: str = "float64",
        method: str = "lstsq",
        ridge: float = 0.0,
        e_max: float | None = None,
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        self.save_hyperparameters()
        self.model = DBM(dof, structure=structure, friction=friction, alpha=alpha, dtype=dt)
        self._batches: list[torch.Tensor] = []
        self._pending = False
        self._fitted_on = 0

    def forward(self, q, qd, qdd):
        return self.model(q, qd, qdd)

    def _batch_error(self, batch):
        q, qd, qdd, tau = batch
        return (self.model(q, qd, qdd) - tau).norm(dim=-1).mean(), q.shape[0]

    def predict_step(self, batch, batch_idx, dataloader_idx=0):
        return self.model.predict(*batch[:3])

    def on_train_epoch_start(self):
        require_validation_at_epoch_end(self.trainer, "DBMBatchFit")
        self._batches = []
        self._pending = True

    def training_step(self, batch, batch_idx):
        rows = torch.cat([t.detach().to(torch.float64) for t in batch], dim=1)  # (n, 4 dof): q, qd, qdd, tau
        self._batches.append(rows)
        self._count_update()

    # Lightning runs the epoch-end validation before on_train_epoch_end: solve at whichever comes first.
    def on_validation_epoch_start(self):
        self._solve()

    def on_train_epoch_end(self):
        self._solve()
        self.log("train/total_samples", float(self._fitted_on))

    def _solve(self):
        if not self._pending:
            return
        self._pending = False
        dof = self.hparams.dof
        local = torch.cat(self._batches) if self._batches else torch.zeros(0, 4 * dof, dtype=torch.float64)
        self._batches = []
        rows = gather_rows(self.trainer, local.to(self.device))
        if rows.shape[1] != 4 * dof:
            raise ValueError(
                f"DBMBatchFit(dof={dof}) expects batches (q, qd, qdd, tau) of {dof} columns each, "
                f"got {rows.shape[1]} columns in all: set the model's dof to the robot's"
            )
        if rows.shape[0] == 0:
            raise ValueError("DBMBatchFit got no training samples: the datamodule's training set is empty")
        q, qd, qdd, tau = rows.to(self.model.alpha.dtype).split(
            dof, dim=1
        )  # gathered in float64; back to the model's dtype
        h = self.hparams
        self.model.fit(q, qd, qdd, tau, method=h.method, ridge=h.ridge, e_max=h.e_max)
        self._fitted_on = rows.shape[0]
