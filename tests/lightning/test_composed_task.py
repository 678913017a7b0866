"""ComposedKBMFit on ComposedRobotDataModule: independent learning in epoch 0, concurrent afterwards."""

import warnings

import pytest
import torch

from conftest import quiet_trainer

L = pytest.importorskip("lightning")

from kbm_torch.decomposition import ComposedKBM  # noqa: E402
from kbm_torch.lightning import ComposedKBMFit, ComposedRobotDataModule  # noqa: E402


def trainer(**kw):
    return quiet_trainer(**{"num_sanity_val_steps": 0, **kw})


class Record(L.Callback):
    """The validation errors after each epoch."""

    def __init__(self):
        self.errors = []

    def on_validation_epoch_end(self, trainer, module):
        self.errors.append(float(trainer.callback_metrics["val/interp_error"]))


def test_independent_epoch_equals_fit_independent_and_restores(tmp_path):
    dm = ComposedRobotDataModule(dof=6, splits=[3, 3], n_per_part=27, train_size=10, val_size=200, test_size=50)
    task = ComposedKBMFit(6, [3, 3])
    t = trainer()
    t.fit(task, dm)
    m = t.callback_metrics
    assert float(m["train/exploration_samples"]) == 1 + 2 * 27
    assert float(m["val/interp_error"]) < 1e-9 and float(m["val/extrap_error"]) < 1e-8  # noise-free: exact
    # the same parts as ComposedKBM.fit_independent on the same exploration and poses
    ref = ComposedKBM(6, (3, 3), dtype=torch.float64)
    ref.fit_independent(dm.exploration, torch.cat((dm.reference_pose[None], dm._sets["explore"][1])))
    theta = (torch.rand(100, 6, dtype=torch.float64) * 2 - 1) * 2
    torch.testing.assert_close(task.model.pose(theta), ref.pose(theta), atol=1e-9, rtol=0)
    ckpt = tmp_path / "composed.ckpt"
    t.save_checkpoint(ckpt)
    back = ComposedKBMFit.load_from_checkpoint(ckpt)
    torch.testing.assert_close(back.model.pose(theta), task.model.pose(theta), atol=0, rtol=0)
    res = trainer().validate(back, dm, verbose=False)  # restored parts count as fitted
    assert res[0]["val/interp_error"] < 1e-9


def test_concurrent_epochs_lower_the_error_of_an_underdetermined_exploration():
    """15 poses per 3-joint part (27 coefficients): the independent fit is poor; concurrent learning
    from arbitrary samples (Alg. 16) then lowers the validation error."""
    dm = ComposedRobotDataModule(
        dof=6, splits=[3, 3], n_per_part=15, train_size=300, val_size=200, test_size=50, batch_size=50
    )
    task = ComposedKBMFit(6, [3, 3], lr=0.5)
    rec = Record()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the underdetermined parts' minimum-norm warning
        t = trainer(max_epochs=3, reload_dataloaders_every_n_epochs=1, callbacks=[rec])
        t.fit(task, dm)
    assert len(rec.errors) == 3
    assert rec.errors[0] > 1e-3, rec.errors  # the exploration does not determine the parts
    assert rec.errors[2] < rec.errors[1] < 0.7 * rec.errors[0], rec.errors
    assert "train/prequential_error_epoch" in t.callback_metrics
    assert t.global_step == 1 + 2 * 6  # 1 exploration batch (30 poses), then 6 batches of samples per epoch


def test_clear_errors_for_mismatched_splits_and_missing_reload():
    dm = ComposedRobotDataModule(dof=6, splits=[2, 4], n_per_part=9, train_size=10, val_size=10, test_size=10)
    with pytest.raises(ValueError, match="same splits"):
        trainer().fit(ComposedKBMFit(6, [3, 3]), dm)
    dm = ComposedRobotDataModule(dof=6, splits=[3, 3], n_per_part=27, train_size=10, val_size=10, test_size=10)
    with pytest.raises(ValueError, match="reload_dataloaders_every_n_epochs=1"):
        trainer(max_epochs=2).fit(ComposedKBMFit(6, [3, 3]), dm)
