"""The main job runs end to end and its numbers say what the README says they say."""

import json
import math
import os
import re
import subprocess
import sys

import pytest

from kbm_torch import quickstart

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_quickstart_runs_and_reports(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out = tmp_path / "qs"
    summary = quickstart.main(["--out", str(out), "--mlp-seconds", "5"])
    printed = capsys.readouterr().out
    assert "position error caused by the noise itself" in printed
    assert (tmp_path / "qs.png").stat().st_size > 10_000
    on_disk = json.loads((tmp_path / "qs.json").read_text())
    assert on_disk["learners"].keys() == summary["learners"].keys()
    r = summary["learners"]
    noise = summary["noise_induced_error_mm"]["mean"]
    # KBM_NOTES §5: 2 deg joint noise on the 6R arm causes ~51 mm mean position error
    assert 45 < noise < 58
    # the learners compensate the noise inside the box; ridge (trig) extrapolates far better than LLMS
    assert r["KBM ridge (trig, 1e-4)"]["interpolation"]["mean"] < 0.5 * noise
    assert r["KBM ridge (trig, 1e-4)"]["extrapolation"]["mean"] < 0.5 * r["KBM LLMS"]["extrapolation"]["mean"]
    assert r["KBM LLMS"]["interpolation"]["mean"] < noise
    assert all(math.isfinite(v["interpolation"]["mean"]) for v in r.values())


def test_readme_usage_block_runs():
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python usage block"
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)
    assert tuple(scope["J"].shape) == (4, 3, 6)
    assert tuple(scope["x"].shape) == (3,)


def test_readme_dynamics_block_runs():
    pytest.importorskip("pinocchio")
    pytest.importorskip("roboticstoolbox")
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split("## Learning inverse dynamics", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)  # its asserts check the exactness claims
    assert tuple(scope["M"].shape) == (500, 4, 4) and bool((scope["M"] == scope["M"].transpose(-1, -2)).all())


def test_readme_quickstart_has_two_single_line_bash_commands():
    text = open(os.path.join(ROOT, "README.md")).read()
    assert text.split("\n## ")[1].startswith("Quickstart")
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2 and all(b.strip().count("\n") == 0 for b in blocks)
    assert "pytest" in blocks[1]
    assert blocks[0].strip().endswith("kbm quickstart")  # the console script of [project.scripts]


def test_train_wrapper_runs_the_packaged_main_job(tmp_path):
    """``python train/quickstart.py`` from a clone is the same program as ``kbm quickstart``, from any directory."""
    res = subprocess.run(
        [sys.executable, os.path.join(ROOT, "train", "quickstart.py"), "--help"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    assert res.stdout.startswith("usage: kbm quickstart") and "--mlp-seconds" in res.stdout


def test_readme_ik_block_runs():
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split("## Acting with a learned model", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) >= 1
    scope: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), scope)  # its asserts check the claims
    assert int(scope["follow"].iterations.max()) == 0
