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
    fit("quickstart.yaml", tmp_path)
    run = tmp_path / "quickstart" / "version_0"
    m = metrics(run)
    assert m["train/total_samples"][-1][1] == 2187
    interp, extrap = m["val/interp_error"][-1][1], m["val/extrap_error"][-1][1]
    # 2 deg joint noise causes ~51 mm mean position error (KBM_NOTES sec. 5); ridge learns through it
    assert 0 < interp < 0.030, interp
    assert interp < extrap < 0.15, extrap
    ckpt = run / "checkpoints" / "last.ckpt"
    assert ckpt.exists()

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
    import lightning as L
    import yaml

    from kbm_torch.lightning import KBMBatchFit, SimulatedRobotDataModule

    fit("ddp_cpu_2proc.yaml", tmp_path)
    run = tmp_path / "ddp_cpu_2proc" / "version_0"
    assert metrics(run)["train/total_samples"][-1][1] == 2187
    ddp = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]["model.control_points"]

    cfg = yaml.safe_load(open(os.path.join(CONFIGS, "ddp_cpu_2proc.yaml")))
    task = KBMBatchFit(**cfg["model"]["init_args"])
    L.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    ).fit(task, SimulatedRobotDataModule(**cfg["data"]["init_args"]))
    torch.testing.assert_close(ddp, task.model.control_points, atol=1e-10, rtol=0)


def test_quickstart_command_runs_without_lightning(tmp_path):
    blocked = (
        "import sys\n"
        "sys.modules['lightning'] = sys.modules['pytorch_lightning'] = None\n"
        "from kbm_torch.cli import main\n"
        "sys.exit(main())\n"
    )
    res = ok(
        kbm(
            "quickstart",
            "--mlp-seconds",
            "2",
            "--no-plot",
            "--out",
            str(tmp_path / "qs"),
            cwd=tmp_path,
            python=("-c", blocked),
        )
    )
    assert "position error caused by the noise itself" in res.stdout
    summary = json.loads((tmp_path / "qs.json").read_text())
    noise = summary["noise_induced_error_mm"]["mean"]
    assert summary["learners"]["KBM ridge (trig, 1e-4)"]["interpolation"]["mean"] < 0.5 * noise
    assert not glob.glob(str(tmp_path / "*.png"))


def test_lightning_commands_say_how_to_install_the_extra(tmp_path):
    blocked = "import sys\nsys.modules['lightning'] = None\nfrom kbm_torch.cli import main\nmain(['fit'])\n"
    res = kbm(cwd=tmp_path, python=("-c", blocked))
    assert res.returncode == 1 and "pip install 'kbm_torch[lightning]'" in res.stderr
