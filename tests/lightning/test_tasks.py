import os
import subprocess
import sys

import pytest
import torch

from conftest import quiet_trainer

L = pytest.importorskip("lightning")

from kbm_torch.lightning import FileDataModule, KBMBatchFit, KBMIncremental, KBMResidualNet, SimulatedRobotDataModule  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


trainer = quiet_trainer


def _ddp_fit(tmp_path, devices, *extra):
    out = tmp_path / f"cp{devices}{''.join(extra)}.pt"
    cmd = [
        sys.executable,
        os.path.join(HERE, "ddp_fit_script.py"),
        "--devices",
        str(devices),
        "--out",
        str(out),
        *extra,
    ]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True, timeout=300)
    return torch.load(out)


def test_ddp_two_processes_equal_one_streaming(tmp_path):
    """Statistics of streamed batches merged over 2 gloo processes give the one-process control points."""
    outs = [_ddp_fit(tmp_path, devices, "--streaming") for devices in (1, 2)]
    assert outs[0]["count"] == outs[1]["count"] == 600
    torch.testing.assert_close(outs[1]["control_points"], outs[0]["control_points"], atol=1e-10, rtol=0)


def test_ddp_prime_sized_map_data_equals_one_process(tmp_path):
    """A map-style training set of prime size (601) on 2 and 3 processes: no sample is repeated to pad
    the split (torch's DistributedSampler would), so the fit equals one process's to 1e-10."""
    outs = {devices: _ddp_fit(tmp_path, devices, "--train-size", "601") for devices in (1, 2, 3)}
    for devices in (2, 3):
        assert outs[devices]["count"] == 601
        torch.testing.assert_close(outs[devices]["control_points"], outs[1]["control_points"], atol=1e-10, rtol=0)


def test_batch_fit_exact_logs_errors_and_checkpoint_restores(tmp_path):
    dm = SimulatedRobotDataModule(dof=4, train_size=300, val_size=200, test_size=200, noise_deg=0.0, batch_size=64)
    task = KBMBatchFit(4)
    t = trainer()
    t.fit(task, dm)
    m = t.callback_metrics
    assert float(m["val/interp_error"]) < 1e-9 and float(m["val/extrap_error"]) < 1e-9
    assert float(m["train/total_samples"]) == 300
    test = t.test(task, dm, verbose=False)
    assert test[1]["test/extrap_error"] < 1e-9
    ckpt = tmp_path / "batch.ckpt"
    t.save_checkpoint(ckpt)
    back = KBMBatchFit.load_from_checkpoint(ckpt)
    theta = torch.randn(20, 4, dtype=torch.float64)
    torch.testing.assert_close(back.model.predict(theta), task.model.predict(theta), rtol=0, atol=0)
    preds = t.predict(task, dm)
    assert preds[0][0].shape == (200, 3)


def test_incremental_nlms_learns_and_logs_validation(tmp_path):
    class Record(L.Callback):
        def __init__(self):
            self.errors = []

        def on_validation_epoch_end(self, trainer, module):
            if "val/interp_error" in trainer.callback_metrics:
                self.errors.append(float(trainer.callback_metrics["val/interp_error"]))

    rec = Record()
    dm = SimulatedRobotDataModule(dof=3, train_size=2000, val_size=300, test_size=100, noise_deg=0.0, batch_size=20)
    task = KBMIncremental(3, lr=0.5)
    t = trainer(max_epochs=2, val_check_interval=25, callbacks=[rec], num_sanity_val_steps=0)
    t.fit(task, dm)
    assert len(rec.errors) >= 6
    assert rec.errors[-1] < 0.2 * rec.errors[0]
    assert "train/prequential_error_epoch" in t.callback_metrics
    ckpt = tmp_path / "inc.ckpt"
    t.save_checkpoint(ckpt)
    back = KBMIncremental.load_from_checkpoint(ckpt)
    torch.testing.assert_close(back.model.control_points, task.model.control_points, rtol=0, atol=0)


def test_incremental_rls_matches_batch_bayes():
    from kbm_torch import KBM
    from kbm_torch.solvers import BayesHyper

    dm = SimulatedRobotDataModule(dof=2, train_size=60, val_size=50, test_size=50, noise_deg=1.0, batch_size=7)
    task = KBMIncremental(2, method="rls", prior_ratio=1.5, prior_scale=0.01, noise=0.02)
    trainer(num_sanity_val_steps=0).fit(task, dm)
    theta, x = dm._sets["train"]
    d = torch.float64
    hyper = BayesHyper(torch.full((2,), 1.5, dtype=d), torch.full((3,), 0.01, dtype=d), torch.full((3,), 0.02, dtype=d))
    batch = KBM(2, 3, dtype=d).fit(theta, x, method="bayes", hyper=hyper)
    torch.testing.assert_close(task.model.control_points, batch.control_points, atol=1e-10, rtol=0)


def test_residual_net_gradients_flow_and_composite_beats_kbm_alone(tmp_path):
    """Targets with an effect outside the KBM space (a joint-angle-squared offset): KBM + MLP, trained
    end to end, fits them better than the closed-form KBM alone."""
    from torch.utils.data import DataLoader, TensorDataset

    from kbm_torch import KBM
    from kbm_torch.robots import thesis_arm

    g = torch.Generator().manual_seed(0)
    arm = thesis_arm(2, dtype=torch.float64)
    theta = (torch.rand(1500, 2, generator=g, dtype=torch.float64) * 2 - 1) * 2.5
    x = arm.position(theta) + 0.05 * torch.stack((theta[:, 0] ** 2, theta[:, 1] ** 3 / 4, theta[:, 0] * theta[:, 1]), 1)
    train = DataLoader(TensorDataset(theta[:1200], x[:1200]), batch_size=100, shuffle=True, generator=g)
    task = KBMResidualNet(2, hidden=32, lr=1e-2)
    # one manual step: gradients reach both the KBM's control points and the MLP
    loss = ((task(theta[:50]) - x[:50]) ** 2).mean()
    loss.backward()
    assert task.model.control_points.grad.abs().sum() > 0
    assert task.residual[2].weight.grad.abs().sum() > 0
    task.zero_grad()
    trainer(max_epochs=60).fit(task, train)
    kbm_only = KBM(2, 3, dtype=torch.float64).fit(theta[:1200], x[:1200])
    with torch.no_grad():
        err_net = (task(theta[1200:]) - x[1200:]).norm(dim=-1).mean()
    err_kbm = (kbm_only.predict(theta[1200:]) - x[1200:]).norm(dim=-1).mean()
    assert err_net < 0.5 * err_kbm, (float(err_net), float(err_kbm))
    ckpt = tmp_path / "res.ckpt"
    t = trainer(max_epochs=0)
    t.fit(task, train)
    t.save_checkpoint(ckpt)
    back = KBMResidualNet.load_from_checkpoint(ckpt)
    with torch.no_grad():
        torch.testing.assert_close(back(theta[:10]), task(theta[:10]), rtol=0, atol=0)


@pytest.mark.parametrize("ext", [".npz", ".csv", ".mat"])
def test_file_datamodule(tmp_path, ext):
    import numpy as np

    from kbm_torch.robots import thesis_arm

    arm = thesis_arm(3, dtype=torch.float64)
    theta = (torch.rand(400, 3, dtype=torch.float64) * 2 - 1) * 1.2
    table = torch.cat((theta.rad2deg(), arm.position(theta)), 1).numpy()
    path = tmp_path / f"data{ext}"
    if ext == ".npz":
        np.savez(path, table=table)
    elif ext == ".csv":
        np.savetxt(path, table, delimiter=",")
    else:
        from scipy.io import savemat

        savemat(path, {"table": table})
    dm = FileDataModule(str(path), inputs=[0, 1, 2], targets=[3, 4, 5], input_scale=torch.pi / 180, batch_size=128)
    task = KBMBatchFit(3)
    t = trainer()
    t.fit(task, dm)
    # a random share of the rows: named as such, not as an interpolation set
    assert float(t.callback_metrics["val/random_error"]) < 1e-8
    assert "val/interp_error" not in t.callback_metrics
    with pytest.raises(ValueError, match="out of range"):
        FileDataModule(str(path), inputs=[0, 9], targets=[3]).setup()


def test_file_datamodule_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        FileDataModule(str(tmp_path / "none.npz"), inputs=[0], targets=[1]).setup()
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ValueError, match="unsupported"):
        FileDataModule(str(tmp_path / "x.json"), inputs=[0], targets=[1]).setup()


def test_default_model_checkpoint_saves_and_steps_count(tmp_path):
    """Each closed-form / NLMS update counts as a step, so Lightning's default ModelCheckpoint saves."""
    dm = SimulatedRobotDataModule(dof=3, train_size=200, val_size=50, test_size=50, noise_deg=0.0, batch_size=50)
    for task in (KBMBatchFit(3), KBMIncremental(3, lr=0.5)):
        t = L.Trainer(
            accelerator="cpu",
            devices=1,
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            max_epochs=1,
            default_root_dir=tmp_path / type(task).__name__,
        )
        t.fit(task, dm)
        assert t.global_step == 4
        ckpts = list((tmp_path / type(task).__name__).rglob("*.ckpt"))
        assert len(ckpts) == 1
        back = type(task).load_from_checkpoint(ckpts[0])
        torch.testing.assert_close(back.model.control_points, task.model.control_points, rtol=0, atol=0)
    limited = KBMIncremental(3, lr=0.5)
    L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        max_steps=2,
    ).fit(limited, dm)
    assert limited.trainer.global_step == 2


def test_incremental_init_robot_starts_from_the_datamodules_robot_without_its_tool():
    from kbm_torch import KBM
    from kbm_torch.robots import thesis_arm

    dm = SimulatedRobotDataModule(dof=3, tool=0.2, train_size=100, val_size=50, test_size=50, noise_deg=0.0)
    task = KBMIncremental(3, init="robot")
    assert not bool(task.model.fitted)  # nothing to start from before the fit knows the datamodule
    trainer(max_epochs=0).fit(task, dm)  # setup only
    nominal = KBM(3, 3, dtype=torch.float64).init_from(thesis_arm(3, dtype=torch.float64).position)
    torch.testing.assert_close(task.model.control_points, nominal.control_points, atol=1e-12, rtol=0)
    # then it adapts to the 200 mm tool
    t = trainer(num_sanity_val_steps=0)
    t.validate(task, dm, verbose=False)
    before = float(t.callback_metrics["val/interp_error"])
    assert before == pytest.approx(0.2, rel=1e-6)  # the nominal model misses the tool everywhere
    t.fit(task, dm)
    assert float(t.callback_metrics["val/interp_error"]) < 0.5 * before
    with pytest.raises(ValueError, match="robot has 3 joints"):
        trainer(max_epochs=0).fit(KBMIncremental(4, init="robot"), dm)


def test_model_summary_counts_the_control_points():
    from lightning.pytorch.callbacks import ModelSummary

    from kbm_torch.lightning import CoefficientSummary
    from kbm_torch.lightning.callbacks import _CoefficientModelSummary

    dm = SimulatedRobotDataModule(dof=3, train_size=100, val_size=50, test_size=50)
    task = KBMBatchFit(3)
    assert _CoefficientModelSummary(task, max_depth=1).total_parameters == 27 * 3  # Lightning's own: 0
    t = trainer(enable_model_summary=True)
    t.fit(task, dm)
    summaries = [cb for cb in t.callbacks if isinstance(cb, ModelSummary)]
    assert len(summaries) == 1 and type(summaries[0]) is CoefficientSummary
    t = trainer()  # enable_model_summary=False: no summary at all
    t.fit(KBMBatchFit(3), dm)
    assert not [cb for cb in t.callbacks if isinstance(cb, ModelSummary)]


def test_final_errors_table_in_mm():
    from kbm_torch.lightning.callbacks import final_errors_table

    table = final_errors_table({"val/interp_error": torch.tensor(0.0125), "train/mse": 1.0}, ("mm", 1000.0))
    assert table.splitlines() == ["final validation errors (mm):", "  val/interp_error       12.5000 mm"]
    assert "none logged" in final_errors_table({}, ("mm", 1000.0))
