"""LightningModules that train a KBM: closed-form batch fit, incremental NLMS / RLS, gradient mode.

The logged error ``{stage}/{split}_error`` is the mean Euclidean distance between prediction and
target (metres for positions) on each validation / test set, named by the datamodule's
``split_names`` (:class:`~kbm_torch.lightning.SimulatedRobotDataModule`: ``interp``, ``extrap``;
:class:`~kbm_torch.lightning.FileDataModule`: ``random``); see :mod:`kbm_torch.lightning._base`.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .._validation import dtype_from_name
from ..models import KBM
from ..solvers import NormalEquations, StreamingQR
from ._base import SPLITS, TaskBase, UpdateCounting, require_validation_at_epoch_end
from ._dist import merge_statistics

__all__ = ["SPLITS", "KBMBatchFit", "KBMIncremental", "KBMResidualNet"]


class _KBMTask(TaskBase):
    """A KBM task: construction, evaluation (mean Euclidean distance, metres for positions)."""

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        alpha: float = math.pi / 4,
        variant: str = "bezier",
        dtype: str = "float64",
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        self.model = KBM(dof, out_features, alpha=alpha, variant=variant, dtype=dt)

    def forward(self, theta):
        return self.model(theta)

    def _error(self, theta, x):
        return (self.model(theta) - x).norm(dim=-1).mean()

    def _batch_error(self, batch):
        theta, x = batch
        return self._error(theta, x), theta.shape[0]

    def predict_step(self, batch, batch_idx, dataloader_idx=0):
        return self.model.predict(batch[0])


class _UpdateCountingTask(UpdateCounting, _KBMTask):
    """A KBM task that learns without gradients (see :class:`~kbm_torch.lightning._base.UpdateCounting`)."""


class KBMBatchFit(_UpdateCountingTask):
    """Closed-form fit: no gradients (only the no-op update counter). Every training step adds its batch
    to the statistics; at the end of the epoch they are combined over processes and solved once, so N
    DDP processes give the control points of one process. Plain LLMS (``method="lstsq"``, ``ridge=0``)
    streams a QR factor (exact, ``KBM.fit_statistics(..., solver="qr")``), all-gathered and
    refactorised; the other methods stream the normal equations, summed by ``all_reduce``.

    Args:
        dof, out_features, alpha, variant, dtype: of the :class:`~kbm_torch.KBM`.
        method, ridge, ridge_space, e_max: passed to ``KBM.fit_from_statistics``.
        feature_box: ``(low, high)`` joint box for the preconditioner (radians); default: the
            datamodule's ``joint_box`` if it has one, else the full circle. It must be the same in
            every process, which a fixed box guarantees.
    """

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        alpha: float = math.pi / 4,
        variant: str = "bezier",
        dtype: str = "float64",
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        feature_box: tuple[float, float] | None = None,
    ):
        super().__init__(dof, out_features, alpha, variant, dtype)
        self.save_hyperparameters()
        self._stats: NormalEquations | StreamingQR | None = None
        self._solver = "qr" if method == "lstsq" and ridge == 0 else "normal"
        self._pending = False  # statistics accumulated this epoch and not yet solved
        self._fitted_on = 0

    def on_train_epoch_start(self):
        require_validation_at_epoch_end(self.trainer, "KBMBatchFit")
        box = self.hparams.feature_box
        if box is None and self.trainer.datamodule is not None:
            box = getattr(self.trainer.datamodule, "joint_box", None)
        if box is not None:
            self.model.set_feature_map_box(*box)
        self._stats = None
        self._pending = True

    def training_step(self, batch, batch_idx):
        theta, x = batch
        self._stats = self.model.fit_statistics(theta, x, self._stats, solver=self._solver)
        self._count_update()
        self.log("train/samples", float(self._stats.count), reduce_fx="max", on_step=True, on_epoch=False)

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
        shape = (self.model.n_parameters, self.model.out_features)
        total = merge_statistics(self.trainer, self._stats, shape, self._solver, self.device)
        h = self.hparams
        self.model.fit_from_statistics(total, method=h.method, ridge=h.ridge, ridge_space=h.ridge_space, e_max=h.e_max)
        self._fitted_on = total.count


class KBMIncremental(_UpdateCountingTask):
    """Incremental learning, batch by batch in order (manual optimization): the delta rule / NLMS
    (thesis eq. 4.9) or, with ``method="rls"``, exact recursive Bayesian updates (the prior is
    set from ``prior_ratio`` / ``prior_scale`` / ``noise`` when the model has no posterior yet).

    Logs the prequential error (on each batch before it is learned) and, with the trainer's
    ``val_check_interval``, validation errors as it learns. Sequential by nature: one process.

    Args:
        lr, passes: NLMS step size and sweeps per batch.
        method: ``"nlms"`` or ``"rls"``; forgetting: RLS forgetting factor.
        init: where the model starts: ``"zeros"``; ``"robot"``: the datamodule's nominal kinematics
            (its ``nominal_robot``, e.g. :class:`~kbm_torch.lightning.SimulatedRobotDataModule`'s robot
            without the ``tool``, else its ``robot``), set when ``fit`` starts on an unfitted model,
            e.g. to adapt the ideal model to a tool (thesis Fig. 6.8) for any robot the datamodule
            simulates; ``"thesis_arm"``: the ideal thesis arm with ``dof`` joints, whatever the data.
    """

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        alpha: float = math.pi / 4,
        variant: str = "bezier",
        dtype: str = "float64",
        lr: float = 1.0,
        passes: int = 1,
        method: str = "nlms",
        forgetting: float = 1.0,
        prior_ratio: float = 1.0,
        prior_scale: float = 1e-3,
        noise: float = 0.01,
        init: str = "zeros",
    ):
        super().__init__(dof, out_features, alpha, variant, dtype)
        self.save_hyperparameters()
        if init == "thesis_arm":
            from ..robots import thesis_arm

            self.model.init_from(thesis_arm(dof, dtype=self.model.control_points.dtype).position)
        elif init not in ("zeros", "robot"):
            raise ValueError(f"init must be 'zeros', 'robot' or 'thesis_arm', got {init!r}")

    def setup(self, stage: str) -> None:
        # before Lightning restores a checkpoint (fit(ckpt_path=...)), which then overwrites this start
        if stage == "fit" and self.hparams.init == "robot" and not bool(self.model.fitted):
            robot = self._init_robot()
            self.model.init_from(lambda t: robot.position(t.to(robot.dtype)).to(t.dtype))

    def _init_robot(self):
        dm = self.trainer.datamodule
        robot = getattr(dm, "nominal_robot", None)
        robot = getattr(dm, "robot", None) if robot is None else robot
        if robot is None:
            raise ValueError(
                "KBMIncremental(init='robot') starts from the datamodule's robot, but the fit has no datamodule "
                f"with a robot ({type(dm).__name__ if dm is not None else 'no datamodule'}): use a "
                "SimulatedRobotDataModule, or init='thesis_arm' / 'zeros'"
            )
        if robot.dof != self.hparams.dof:
            raise ValueError(
                f"KBMIncremental(init='robot'): the model has dof={self.hparams.dof} but the datamodule's robot has "
                f"{robot.dof} joints; set the model's dof to {robot.dof}"
            )
        return robot

    def on_train_start(self):
        if self.trainer.world_size > 1:
            raise RuntimeError("incremental learning is sequential: run KBMIncremental on one process (devices=1)")
        h = self.hparams
        if h.method == "rls" and not self.model.has_posterior:
            from ..solvers import BayesHyper

            dt = torch.float64
            self.model.set_prior(
                BayesHyper(
                    torch.full((h.dof,), h.prior_ratio, dtype=dt),
                    torch.full((h.out_features,), h.prior_scale, dtype=dt),
                    torch.full((h.out_features,), h.noise, dtype=dt),
                )
            )

    def training_step(self, batch, batch_idx):
        theta, x = batch
        if bool(self.model.fitted):
            self.log(
                "train/prequential_error", self._error(theta, x), batch_size=theta.shape[0], on_step=True, on_epoch=True
            )
        h = self.hparams
        if h.method == "rls":
            self.model.partial_fit(theta, x, method="rls", forgetting=h.forgetting)
        else:
            self.model.partial_fit(theta, x, lr=h.lr, passes=h.passes)
        self._count_update()


class KBMResidualNet(_KBMTask):
    """Gradient mode: a KBM layer (control points are ``nn.Parameter``) plus a small MLP residual
    for effects outside the KBM's function space, trained end to end by Adam on the mean squared
    error. ``init_fit=True`` starts the KBM from a closed-form fit of the first training batch.

    Args:
        hidden: width of the residual MLP (0: KBM only).
        lr: Adam step size.
    """

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        alpha: float = math.pi / 4,
        variant: str = "bezier",
        dtype: str = "float64",
        hidden: int = 32,
        lr: float = 1e-2,
        init_fit: bool = True,
    ):
        super().__init__(dof, out_features, alpha, variant, dtype)
        self.save_hyperparameters()
        self.model.trainable()
        dt = dtype_from_name(dtype)
        self.residual = (
            nn.Sequential(nn.Linear(dof, hidden, dtype=dt), nn.Tanh(), nn.Linear(hidden, out_features, dtype=dt))
            if hidden > 0
            else None
        )
        if self.residual is not None:
            nn.init.zeros_(self.residual[2].weight)
            nn.init.zeros_(self.residual[2].bias)

    def forward(self, theta):
        y = self.model(theta)
        return y if self.residual is None else y + self.residual(theta)

    def _error(self, theta, x):
        return (self(theta) - x).norm(dim=-1).mean()

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)

    def training_step(self, batch, batch_idx):
        theta, x = batch
        n = theta.shape[0]
        if self.hparams.init_fit and self.global_step == 0 and batch_idx == 0 and n > 0:
            self.model.fit(theta, x)
        sq = (self(theta) - x) ** 2
        if n == 0:
            # A process's padding under DDP (lightning/_sampling.py): a zero loss tied to every parameter (the
            # KBM short-cuts an empty batch), so the gradient all-reduce still happens on every process.
            return sq.sum() + sum(p.sum() for p in self.parameters() if p.requires_grad) * 0.0
        loss = sq.mean()
        self.log("train/mse", loss, batch_size=n, on_step=True, on_epoch=True)
        return loss

    def predict_step(self, batch, batch_idx, dataloader_idx=0):
        with torch.no_grad():
            return self(batch[0])
