"""LightningModule for a kinematics decomposition (thesis ch. 5): independent, then concurrent learning."""

from __future__ import annotations

import math

from .._validation import dtype_from_name
from ..decomposition import ComposedKBM
from ..models import KBM
from ..transforms import inverse_se3, pose_to_features
from ._base import UpdateCounting, require_validation_at_epoch_end
from ._dist import merge_statistics


class ComposedKBMFit(UpdateCounting):
    """A :class:`~kbm_torch.decomposition.ComposedKBM` of KBM parts, learned in two phases.

    Epoch 0, independent learning (thesis Alg. 14/15) from the exploration of
    :class:`~kbm_torch.lightning.ComposedRobotDataModule`: each batch ``(theta, poses, part)`` adds
    its samples to the closed-form statistics of their part (targets: the poses for part 1,
    ``k(theta~)^-1`` times them for the others, with the datamodule's ``reference_pose``); at the
    end of the epoch each part's statistics are merged over processes and solved once, as in
    :class:`~kbm_torch.lightning.KBMBatchFit`, so N DDP processes give the parts of one process
    (and of ``ComposedKBM.fit_independent`` on the same exploration). Epochs 1, 2, ...: concurrent
    learning (Alg. 16, ``ComposedKBM.partial_fit``) from arbitrary samples ``(theta, poses)``, batch
    by batch; ``train/prequential_error`` is the position error of each sample before its update.

    Args:
        dof, splits: of the decomposition (the datamodule's ``splits`` must be the same).
        alpha, dtype: of the KBM parts.
        method, ridge, ridge_space, e_max: the independent fit, passed to each part's
            ``KBM.fit_from_statistics`` (plain LLMS streams an exact QR factor, the others the
            normal equations, as in :class:`~kbm_torch.lightning.KBMBatchFit`).
        lr, ratio, learn_parts, chunk: concurrent learning: ``ComposedKBM.partial_fit``'s ``lr``,
            ``ratio``, ``parts`` and ``chunk``.
    """

    def __init__(
        self,
        dof: int,
        splits: list[int] | int | None = None,
        alpha: float = math.pi / 4,
        dtype: str = "float64",
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        lr: float = 0.5,
        ratio: str | float | list[float] | None = "auto",
        learn_parts: list[int] | None = None,
        chunk: int = 1,
    ):
        super().__init__()
        dt = dtype_from_name(dtype)
        self.save_hyperparameters()
        self.model = ComposedKBM(dof, splits, alpha=alpha, dtype=dt)
        self._solver = "qr" if method == "lstsq" and ridge == 0 else "normal"
        self._stats: list = []
        self._pending = False

    def forward(self, theta):
        return self.model(theta)

    def _batch_error(self, batch):
        theta, x = batch
        return (self.model(theta) - x).norm(dim=-1).mean(), theta.shape[0]

    def _eval_ready(self) -> bool:
        return all(bool(part.fitted) for part in self.model.parts)  # buffers: restored from checkpoints too

    def predict_step(self, batch, batch_idx, dataloader_idx=0):
        return self.model.predict(batch[0])

    def on_fit_start(self):
        dm = self.trainer.datamodule
        splits = tuple(getattr(dm, "splits", ()))
        if splits != self.model.splits:
            raise ValueError(
                f"ComposedKBMFit has splits {self.model.splits}, the datamodule's exploration {splits or 'none'}: "
                "give both the same splits (ComposedKBMFit needs a ComposedRobotDataModule or one like it)"
            )

    def on_train_epoch_start(self):
        if self.trainer.current_epoch > 0:
            return
        require_validation_at_epoch_end(self.trainer, "ComposedKBMFit (epoch 0, independent learning)")
        dm = self.trainer.datamodule
        low, high = dm.joint_box
        for part in self.model.parts:  # the same map in every process
            part.set_feature_map_box(low, high)
        self._reference_pose = dm.reference_pose.to(self.model.reference)
        self._reference = dm.exploration.reference.to(self.model.reference)
        self._stats = [None] * self.model.n_parts
        self._pending = True

    def training_step(self, batch, batch_idx):
        independent = self.trainer.current_epoch == 0
        if len(batch) != (3 if independent else 2):
            raise ValueError(
                f"epoch {self.trainer.current_epoch} expects {'(theta, poses, part)' if independent else '(theta, poses)'} "
                f"batches, got {len(batch)} tensors: the datamodule's loaders change with the epoch, so set "
                "trainer.reload_dataloaders_every_n_epochs=1"
            )
        if independent:
            self._accumulate(*batch)
        else:
            h = self.hparams
            theta, poses = batch
            if theta.shape[0]:
                self.model.partial_fit(theta, poses, lr=h.lr, ratio=h.ratio, parts=h.learn_parts, chunk=h.chunk)
                err = self.model.fit_info_.position_error.mean()
                self.log("train/prequential_error", err, batch_size=theta.shape[0], on_step=True, on_epoch=True)
        self._count_update()

    def _accumulate(self, theta, poses, part):
        inv_ref = inverse_se3(self._reference_pose)
        for i, (kbm, sl) in enumerate(zip(self.model.parts, self.model.slices)):
            rows = part == i
            if bool(rows.any()):
                target = poses[rows] if i == 0 else inv_ref @ poses[rows]
                features = pose_to_features(target)
                self._stats[i] = kbm.fit_statistics(theta[rows][:, sl], features, self._stats[i], solver=self._solver)

    # Lightning runs the epoch-end validation before on_train_epoch_end: solve at whichever comes first.
    def on_validation_epoch_start(self):
        self._solve()

    def on_train_epoch_end(self):
        self._solve()

    def _solve(self):
        if not self._pending:
            return
        self._pending = False
        h, total = self.hparams, 1  # the reference pose is one sample of the exploration
        for i, kbm in enumerate(self.model.parts):
            assert isinstance(kbm, KBM)
            shape = (kbm.n_parameters, kbm.out_features)
            stats = merge_statistics(self.trainer, self._stats[i], shape, self._solver, self.device)
            kbm.fit_from_statistics(stats, method=h.method, ridge=h.ridge, ridge_space=h.ridge_space, e_max=h.e_max)
            total += stats.count
        self.model.reset_gauge()
        self.model.reference.copy_(self._reference)
        self.model.trained = [True] * self.model.n_parts
        self.log("train/exploration_samples", float(total))
