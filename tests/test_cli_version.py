"""``kbm --version`` / ``kbm -V`` print ``kbm_torch <version>``; the help names both options."""

import subprocess
import sys

import pytest

import kbm_torch
from kbm_torch import cli


@pytest.mark.parametrize("flag", ["--version", "-V"])
def test_version_flag_prints_the_package_version(flag, capsys):
    assert cli.main([flag]) == 0
    out = capsys.readouterr()
    assert out.out == f"kbm_torch {kbm_torch.__version__}\n" and out.err == ""


def test_version_from_a_fresh_process(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "kbm_torch.cli", "--version"], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"kbm_torch {kbm_torch.__version__}"


def test_help_names_the_version_option(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: kbm [-h] [-V] ")
    assert "-V, --version" in out and "kbm_torch <version>" in out
