"""DBMBatchFit on SimulatedDynamicsDataModule: the closed-form DBM fit of a PUMA-560's inverse dynamics."""

import pytest
import torch

from conftest import quiet_trainer

L = pytest.importorskip("lightning")
pytest.importorskip("pinocchio")
pytest.importorskip("roboticstoolbox")

from kbm_torch import DBM  # noqa: E402
from kbm_torch.lightning import DBMBatchFit, SimulatedDynamicsDataModule  # noqa: E402


def test_batch_fit_equals_dbm_fit_and_checkpoint_restores(tmp_path):
    dm = SimulatedDynamicsDataModule(dof=3, train_size=600, val_size=200, test_size=100, batch_size=128)
    task = DBMBatchFit(3)
    t = quiet_trainer()
    t.fit(task, dm)
    m = t.callback_metrics
    assert float(m["train/total_samples"]) == 600
    assert t.global_step == 5
    # rigid-body torques lie in the DBM's function space: exact inside and outside the training ranges
    assert float(m["val/interp_error"]) < 1e-9 and float(m["val/extrap_error"]) < 1e-8
    q, qd, qdd, tau = dm._sets["train"]
    ref = DBM(3, dtype=torch.float64).fit(q, qd, qdd, tau, method="lstsq")
    for a, b in zip(task.model.control_points(), ref.control_points()):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    ckpt = tmp_path / "dbm.ckpt"
    t.save_checkpoint(ckpt)
    back = DBMBatchFit.load_from_checkpoint(ckpt)
    torch.testing.assert_close(back.model.predict(q, qd, qdd), task.model.predict(q, qd, qdd), atol=0, rtol=0)
    preds = t.predict(task, dm)
    assert preds[0][0].shape == (100, 3)


def test_torque_noise_is_a_fraction_of_the_torque_range():
    clean = SimulatedDynamicsDataModule(dof=2, train_size=500, val_size=10, test_size=10)
    noisy = SimulatedDynamicsDataModule(dof=2, train_size=500, val_size=10, test_size=10, noise=0.05)
    clean.setup()
    noisy.setup()
    tau = clean._sets["train"][3]
    spread = tau.max(0).values - tau.min(0).values
    ratio = (noisy._sets["train"][3] - tau).std(0) / spread
    assert torch.allclose(ratio, torch.full_like(ratio, 0.05), rtol=0.15), ratio
    with pytest.raises(ValueError, match="fraction >= 0"):
        SimulatedDynamicsDataModule(dof=2, noise=-1.0)


def test_float32_task_fits_on_float32_data():
    dm = SimulatedDynamicsDataModule(dof=2, train_size=300, val_size=50, test_size=10, batch_size=100, dtype="float32")
    task = DBMBatchFit(2, dtype="float32")
    quiet_trainer().fit(task, dm)
    q, qd, qdd, tau = dm._sets["train"]
    assert q.dtype == torch.float32
    pred = task.model.predict(q, qd, qdd)
    assert pred.dtype == torch.float32 and bool(task.model.fitted)
    assert float((pred - tau).abs().max()) < 1e-2 * float(tau.abs().max())  # float32 rounding of a fit exact in float64


def test_validation_in_the_middle_of_the_epoch_is_refused():
    """The closed-form fit is solved once per epoch: a mid-epoch validation would fit part of the data."""
    dm = SimulatedDynamicsDataModule(dof=2, train_size=600, val_size=50, test_size=10, batch_size=100)
    with pytest.raises(ValueError, match="val_check_interval to 1.0"):
        quiet_trainer(val_check_interval=0.5).fit(DBMBatchFit(2), dm)
