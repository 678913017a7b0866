"""KBMBatchFit with plain LLMS (ridge 0) streams a QR factor: gathered over processes and
refactorised, it must give the one-process control points (factors do not sum)."""

import os
import subprocess
import sys

import pytest
import torch

pytest.importorskip("lightning")

HERE = os.path.dirname(os.path.abspath(__file__))


def _ddp_fit(tmp_path, devices, *extra):
    out = tmp_path / f"qr{devices}{''.join(extra)}.pt"
    cmd = [
        sys.executable,
        os.path.join(HERE, "ddp_fit_script.py"),
        "--devices",
        str(devices),
        "--out",
        str(out),
        "--ridge",
        "0",
        *extra,
    ]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True, timeout=300)
    return torch.load(out)


def test_ddp_qr_factor_two_processes_equal_one(tmp_path):
    outs = {devices: _ddp_fit(tmp_path, devices, "--train-size", "601") for devices in (1, 2)}
    assert outs[1]["count"] == outs[2]["count"] == 601
    torch.testing.assert_close(outs[2]["control_points"], outs[1]["control_points"], atol=1e-10, rtol=0)
