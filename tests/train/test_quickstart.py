"""The main job runs end to end and its numbers say what the README says they say."""

import json
import os
import re
import subprocess
import sys

import pytest

from kbm_torch import quickstart

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def table_rows(printed: str, title: str) -> dict:
    """``{learner: [cells]}`` of the printed table whose title line starts with ``title``."""
    block = printed.split("\n" + title, 1)[1].split("\n\n", 1)[0].splitlines()
    assert block[2].startswith("---")
    return {line[:30].strip(): line[30:].split() for line in block[3:]}


def cells(r: dict) -> list[str]:
    return [f"{r['fit_seconds']:.2f}"] + [
        quickstart.fmt(r[t][k]) for t in ("interpolation", "extrapolation") for k in ("mean", "rms", "max")
    ]


def test_quickstart_tells_the_noise_free_and_the_noisy_story(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    pytest.importorskip("gpytorch")
    out = tmp_path / "qs"
    summary = quickstart.main(["--out", str(out), "--mlp-seconds", "2"])
    printed = capsys.readouterr().out
    assert (tmp_path / "qs.png").stat().st_size > 10_000
    on_disk = json.loads((tmp_path / "qs.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))

    # (a) noise-free: the KBM is exact inside and outside the box, from all 2187 samples and from the
    # first 3^6 = 729; the MLP trained on the same samples is not (errors in mm: 1e-3 mm = 1e-6 m)
    a = summary["noise_free"]["learners"]
    assert list(a) == ["KBM LLMS (thesis)", "KBM LLMS, first 729 = 3^6", "MLP 2x128"]
    for name in ("KBM LLMS (thesis)", "KBM LLMS, first 729 = 3^6"):
        assert a[name]["interpolation"]["max"] < 1e-3 and a[name]["extrapolation"]["max"] < 1e-3, name
        assert max(summary["noise_free"]["one_joint_sweep_mean_error_mm"][name].values()) < 1e-3
    assert a["MLP 2x128"]["interpolation"]["mean"] > 1.0 and a["MLP 2x128"]["extrapolation"]["mean"] > 10.0

    # (b) 2 deg joint noise: ~51 mm position error from the noise itself (KBM_NOTES §5); ridge and the
    # Bayesian KBM stay far below it inside the box, LLMS fits the noise, and outside the box the
    # Bayesian KBM beats both the MLP and the GP
    b = summary["noisy"]["learners"]
    noise = summary["noisy"]["noise_induced_error_mm"]["mean"]
    assert 45 < noise < 58
    bayes, ridge, llms = b["KBM Bayes (evidence)"], b["KBM ridge (trig, 1e-4)"], b["KBM LLMS (thesis)"]
    assert bayes["interpolation"]["mean"] < 0.4 * noise and ridge["interpolation"]["mean"] < 0.4 * noise
    assert llms["extrapolation"]["mean"] > 3 * bayes["extrapolation"]["mean"]
    for base in ("MLP 2x128", "GP (GPyTorch, ARD RBF)"):
        assert bayes["extrapolation"]["mean"] < 0.7 * b[base]["extrapolation"]["mean"], base
    assert b["GP (GPyTorch, ARD RBF)"]["n_train"] == 2187  # the GP gets all the samples, as the KBM

    # what is printed is what the JSON holds: the tables, the noise floor and the verdicts
    rows = table_rows(printed, "(a) noise-free")
    assert list(rows) == list(a) and all(rows[n] == cells(r) for n, r in a.items())
    rows = table_rows(printed, "(b) training angles with 2 deg joint noise")
    assert rows.pop("(the joint noise itself)") == [
        quickstart.fmt(noise),
        *(quickstart.fmt(summary["noisy"]["noise_induced_error_mm"][k]) for k in ("rms", "max")),
    ]
    assert list(rows) == list(b) and all(rows[n] == cells(r) for n, r in b.items())
    verdicts = summary["noisy"]["verdicts"]
    assert len(verdicts) == 8  # (Bayes, ridge) x (MLP, GP) x (inside, outside)
    lines = [line for line in printed.splitlines() if line.startswith("  KBM ") and " vs " in line]
    assert len(lines) == len(verdicts)
    for v, line in zip(verdicts, lines):
        assert v["beats"] == (v["kbm_mm"] < v["baseline_mm"])
        assert v["kbm_mm"] == b[v["kbm"]][v["test"]]["mean"] and v["baseline_mm"] == b[v["baseline"]][v["test"]]["mean"]
        assert line.split()[:3] == v["kbm"].split()[:3] and v["baseline"].split()[0] in line
        assert f"{quickstart.fmt(v['kbm_mm'])} vs {quickstart.fmt(v['baseline_mm']).rjust(7)}" in line
        assert line.endswith(": beats it" if v["beats"] else ": does NOT beat it")
    assert summary["setup"]["torch_threads"] == 1 and summary["wall_seconds"] > 0


def test_every_quickstart_option_has_help_text():
    parser = quickstart._parser()
    options = [a for a in parser._actions if a.option_strings and a.dest != "help"]
    assert {a.dest for a in options} >= {"out", "samples", "noise_deg", "seed", "mlp_seconds", "no_gp", "no_plot"}
    assert all(a.help and len(a.help) > 10 for a in options), [a.dest for a in options if not a.help]
    text = parser.format_help()
    assert all(a.help.split("(")[0].strip()[:20] in " ".join(text.split()) for a in options)


def test_quickstart_refuses_a_noisy_case_without_noise_and_a_negative_seed(capsys):
    for bad, msg in (
        (["--noise-deg", "0"], "--noise-deg must be a finite standard deviation > 0"),
        (["--seed", "-1"], "--seed must be >= 0"),
    ):
        with pytest.raises(SystemExit) as err:
            quickstart.main(bad + ["--no-plot"])
        assert err.value.code == 2
        out = capsys.readouterr()
        assert msg in out.err and "fitting" not in out.out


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
