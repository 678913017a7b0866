"""The ``kbm`` command end to end: Lightning's fit / validate on the shipped configs, the quickstart, help."""

import csv
import glob
import importlib.util
import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from conftest import quiet_trainer

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONFIGS = os.path.join(ROOT, "train", "configs")
needs_lightning = pytest.mark.skipif(importlib.util.find_spec("lightning") is None, reason="needs the lightning extra")
QUIET = ["--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false"]


def kbm(*args, cwd, timeout=180, python=("-m", "kbm_torch.cli")):
    """Run ``python -m kbm_torch.cli ARGS`` in a fresh process group (a hung DDP run is killed whole)."""
    proc = subprocess.Popen(
        [sys.executable, *python, *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def ok(res):
    assert res.returncode == 0, f"{res.args}\nstdout:\n{res.stdout[-3000:]}\nstderr:\n{res.stderr[-3000:]}"
    return res


def fit(config, root, *extra, command="fit"):
    return ok(
        kbm(
            command,
            "--config",
            os.path.join(CONFIGS, config),
            "--trainer.default_root_dir",
            str(root),
            *QUIET,
            *extra,
            cwd=root,
        )
    )


def metrics(run_dir):
    """Columns of a CSVLogger's metrics.csv, empty cells dropped: {name: [(step, value), ...]}."""
    cols: dict = {}
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                if k not in ("epoch", "step") and v != "":
                    cols.setdefault(k, []).append((int(row["step"]), float(v)))
    return cols


def printed_errors(stdout, unit="mm"):
    """The table ``kbm fit`` prints at the end: {metric: value in unit}."""
    head = f"final validation errors ({unit}):"
    assert head in stdout, stdout[-2000:]
    rows = [r.split() for r in stdout.split(head, 1)[1].splitlines()]
    return {r[0]: float(r[1]) for r in rows if r and r[0].startswith("val/")}


@needs_lightning
def test_help_lists_the_commands(tmp_path):
    top = ok(kbm("--help", cwd=tmp_path)).stdout
    for command in ("quickstart", "fit", "validate", "test", "predict"):
        assert f"\n  {command} " in top
    sub = ok(kbm("fit", "--help", cwd=tmp_path)).stdout
    assert "--model" in sub and "--data" in sub and "--config" in sub and "--ckpt_path" in sub
    assert "--optimizer" not in sub  # the tasks configure their own (KBMBatchFit: none)
    bad = kbm("frobnicate", cwd=tmp_path)
    assert bad.returncode == 2 and "unknown command 'frobnicate'" in bad.stderr


@needs_lightning
def test_fit_quickstart_config_then_validate_from_checkpoint(tmp_path):
    res = fit("quickstart.yaml", tmp_path)
    run = tmp_path / "quickstart" / "version_0"
    m = metrics(run)
    assert m["train/total_samples"][-1][1] == 2187
    interp, extrap = m["val/interp_error"][-1][1], m["val/extrap_error"][-1][1]
    # 2 deg joint noise causes ~51 mm mean position error (KBM_NOTES sec. 5); ridge learns through it
    assert 0 < interp < 0.030, interp
    assert interp < extrap < 0.15, extrap
    assert printed_errors(res.stdout) == pytest.approx(
        {"val/interp_error": 1000 * interp, "val/extrap_error": 1000 * extrap}, abs=1e-4
    )
    assert os.listdir(run / "checkpoints") == ["last.ckpt"]  # one checkpoint per run
    ckpt = run / "checkpoints" / "last.ckpt"

    res = fit("quickstart.yaml", tmp_path, "--ckpt_path", str(ckpt), command="validate")
    v = metrics(tmp_path / "quickstart" / "version_1")
    # the restored control points reproduce the fit's validation errors on the same (seeded) sets
    assert v["val/interp_error"][-1][1] == pytest.approx(interp, rel=1e-9, abs=0)
    assert v["val/extrap_error"][-1][1] == pytest.approx(extrap, rel=1e-9, abs=0)
    assert "val/interp_error" in res.stdout  # Lightning's results table

    # issue 13 case 4: a checkpoint with altered matrices used to validate with exit code 0 and a 3 m error
    bad = torch.load(ckpt, weights_only=False)
    bad["state_dict"]["model.matrices"] *= 7
    torch.save(bad, tmp_path / "bad.ckpt")
    res = kbm(
        "validate",
        "--config",
        os.path.join(CONFIGS, "quickstart.yaml"),
        "--trainer.default_root_dir",
        str(tmp_path),
        *QUIET,
        "--ckpt_path",
        str(tmp_path / "bad.ckpt"),
        cwd=tmp_path,
    )
    assert res.returncode != 0 and "corrupt checkpoint" in res.stderr, res.stderr[-2000:]


@needs_lightning
def test_fit_nlms_tool_config_logs_a_decreasing_learning_curve(tmp_path):
    fit(
        "thesis_fig6_8_nlms_tool.yaml",
        tmp_path,
        "--data.init_args.train_size",
        "1000",
        "--data.init_args.val_size",
        "500",
        "--trainer.val_check_interval",
        "5",
    )
    m = metrics(tmp_path / "thesis_fig6_8_nlms_tool" / "version_0")
    curve = [e for _, e in m["val/interp_error"]]  # after 250, 500, 750, 1000 samples
    assert len(curve) == 4
    assert curve[-1] < 0.75 * curve[0], curve
    assert all(b < a for a, b in zip(curve, curve[1:])), curve
    assert "train/prequential_error_step" in m
    assert (tmp_path / "thesis_fig6_8_nlms_tool" / "version_0" / "checkpoints" / "last.ckpt").exists()


@needs_lightning
def test_fit_ddp_config_two_processes_equal_one(tmp_path):
    """2 gloo processes (streamed batches 3 + 2, padded to equal steps) give the control points of one."""
    import yaml

    from kbm_torch.lightning import KBMBatchFit, SimulatedRobotDataModule

    fit("ddp_cpu_2proc.yaml", tmp_path)
    run = tmp_path / "ddp_cpu_2proc" / "version_0"
    assert metrics(run)["train/total_samples"][-1][1] == 2187
    ddp = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]["model.control_points"]

    cfg = yaml.safe_load(open(os.path.join(CONFIGS, "ddp_cpu_2proc.yaml")))
    task = KBMBatchFit(**cfg["model"]["init_args"])
    quiet_trainer(num_sanity_val_steps=0).fit(task, SimulatedRobotDataModule(**cfg["data"]["init_args"]))
    torch.testing.assert_close(ddp, task.model.control_points, atol=1e-10, rtol=0)


def one_process(cfg, **trainer_kw):
    """Fit a config's model on its data in this process (devices=1), the reference of the DDP runs."""

    from kbm_torch import lightning as kl

    model = getattr(kl, cfg["model"]["class_path"].rsplit(".", 1)[1])(**cfg["model"]["init_args"])
    data = getattr(kl, cfg["data"]["class_path"].rsplit(".", 1)[1])(**cfg["data"]["init_args"])
    quiet_trainer(**{"num_sanity_val_steps": 0, **trainer_kw}).fit(model, data)
    return model


def config(name, **data):
    import yaml

    cfg = yaml.safe_load(open(os.path.join(CONFIGS, name)))
    cfg["data"]["init_args"].update(data)
    return cfg


@needs_lightning
def test_fit_composed_config_ddp_equals_one_process(tmp_path):
    """composed_thesis.yaml (fewer samples) on 2 gloo processes: the independent phase splits the
    exploration (batches 3 + 2), the concurrent epoch runs on every process; the parts equal a
    one-process fit, and the concurrent epoch lowers the error of the noisy independent fit."""
    small = ["--data.init_args.train_size", "200", "--data.init_args.val_size", "100"]
    ddp = ["--trainer.strategy", "ddp", "--trainer.devices", "2"]
    res = fit("composed_thesis.yaml", tmp_path, *small, *ddp)
    run = tmp_path / "composed_thesis" / "version_0"
    m = metrics(run)
    assert m["train/exploration_samples"][-1][1] == 1 + 2 * 243
    curve = [e for _, e in m["val/interp_error"]]  # after the independent fit, after the concurrent epoch
    assert len(curve) == 2 and curve[1] < curve[0] < 0.05, curve
    assert "train/prequential_error_epoch" in m
    assert printed_errors(res.stdout)["val/interp_error"] == pytest.approx(1000 * curve[1], abs=1e-4)
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    cfg = config("composed_thesis.yaml", train_size=200, val_size=100)
    ref = one_process(cfg, max_epochs=2, reload_dataloaders_every_n_epochs=1).model
    for i, part in enumerate(ref.parts):
        torch.testing.assert_close(state[f"model.parts.{i}.control_points"], part.control_points, atol=1e-9, rtol=0)


@needs_lightning
def test_fit_dbm_config_two_processes_equal_one(tmp_path):
    """dbm_batch.yaml for 3 joints on 2 gloo processes (801 samples: batches 4 + 3): the samples are
    gathered and both processes solve the one-process fit; kbm fit prints the torque errors in N m."""
    pytest.importorskip("pinocchio")
    pytest.importorskip("roboticstoolbox")
    small = ["--model.init_args.dof", "3", "--data.init_args.dof", "3", "--data.init_args.train_size", "801"]
    small += ["--data.init_args.batch_size", "128", "--data.init_args.val_size", "200"]
    res = fit("dbm_batch.yaml", tmp_path, *small, "--trainer.strategy", "ddp", "--trainer.devices", "2")
    run = tmp_path / "dbm_batch" / "version_0"
    m = metrics(run)
    assert m["train/total_samples"][-1][1] == 801
    assert m["val/interp_error"][-1][1] < 1e-8 and m["val/extrap_error"][-1][1] < 1e-7  # rigid-body: exact
    assert set(printed_errors(res.stdout, "N m")) == {"val/interp_error", "val/extrap_error"}
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    cfg = config("dbm_batch.yaml", dof=3, train_size=801, batch_size=128, val_size=200)
    cfg["model"]["init_args"]["dof"] = 3
    ref = one_process(cfg).model
    torch.testing.assert_close(state["model.weights_0"], ref.weights_0, atol=1e-8, rtol=1e-8)


def test_quickstart_command_runs_without_lightning_and_without_gpytorch(tmp_path):
    blocked = (
        "import sys\n"
        "sys.modules['lightning'] = sys.modules['pytorch_lightning'] = sys.modules['gpytorch'] = None\n"
        "from kbm_torch.cli import main\n"
        "sys.exit(main())\n"
    )
    res = ok(
        kbm(
            "quickstart",
            "--mlp-seconds",
            "1",
            "--no-plot",
            "--out",
            str(tmp_path / "qs"),
            cwd=tmp_path,
            python=("-c", blocked),
        )
    )
    assert "(b) skipped GP (GPyTorch, ARD RBF): it needs gpytorch: pip install 'kbm_torch[gp]'" in res.stdout
    summary = json.loads((tmp_path / "qs.json").read_text())
    assert summary["noise_free"]["learners"]["KBM LLMS (thesis)"]["extrapolation"]["max"] < 1e-3  # mm
    noisy = summary["noisy"]
    assert "skipped" in noisy["learners"]["GP (GPyTorch, ARD RBF)"]
    assert {v["baseline"] for v in noisy["verdicts"]} == {"MLP 2x128"}  # only what ran is compared
    noise = noisy["noise_induced_error_mm"]["mean"]
    assert noisy["learners"]["KBM ridge (trig, 1e-4)"]["interpolation"]["mean"] < 0.5 * noise
    assert "one_joint_sweep_mean_error_mm" not in noisy and not glob.glob(str(tmp_path / "*.png"))


def test_lightning_commands_say_how_to_install_the_extra(tmp_path):
    blocked = "import sys\nsys.modules['lightning'] = None\nfrom kbm_torch.cli import main\nmain(['fit'])\n"
    res = kbm(cwd=tmp_path, python=("-c", blocked))
    assert res.returncode == 1 and "pip install 'kbm_torch[lightning]'" in res.stderr
