"""``kbm reproduce`` and ``train/make_results.py`` end to end, and the registry's input checks."""

import json
import os
import re
import subprocess
import sys

import pytest

from train.experiments import EXPERIMENTS, command_line, run
from train.experiments.reproduce import expected_seconds, format_seconds, list_experiments, main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def python(*args, cwd):
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def listed_rows(out: str) -> list[str]:
    """The experiment rows of ``kbm reproduce --list``: between the header and the blank line."""
    lines = out.splitlines()
    assert lines[0].split() == ["name", "run", "time", "what", "it", "shows"]
    return lines[1 : lines.index("")]


def test_list_names_every_experiment(capsys):
    assert main(["--list"]) == 0
    listed = [line.split()[0] for line in listed_rows(capsys.readouterr().out)]
    assert listed == list(EXPERIMENTS)
    assert {
        "fig6_3a",
        "fig6_3b",
        "fig6_4a",
        "fig6_4b",
        "fig6_6a",
        "fig6_6b",
        "fig6_6c",
        "fig6_7a",
        "fig6_7b",
        "fig6_8",
    } <= set(listed)


def test_list_shows_the_run_time_of_each_committed_full_run(capsys):
    assert main(["--list"]) == 0
    out = capsys.readouterr().out
    results = os.path.join(ROOT, "train", "results")
    for row in listed_rows(out):
        name = row.split()[0]
        with open(os.path.join(results, f"{name}.json")) as f:
            record = json.load(f)
        assert not record["quick"]
        assert row.split()[1:3] == format_seconds(record["wall_seconds"]).split(), row
    assert "run time: the wall time of the full run committed in train/results/<name>.json" in out
    assert format_seconds(5.48) == "5.5 s" and format_seconds(188.4) == "3.1 min" and format_seconds(7200) == "2.0 h"


def test_list_shows_a_question_mark_where_no_full_run_is_committed(tmp_path):
    (tmp_path / "fig6_3a.json").write_text(json.dumps({"name": "fig6_3a", "quick": False, "wall_seconds": 65.0}))
    (tmp_path / "fig6_3b.json").write_text(json.dumps({"name": "fig6_3b", "quick": True, "wall_seconds": 1.0}))
    (tmp_path / "fig6_4a.json").write_text(json.dumps({"name": "fig6_4a", "quick": False}))  # no time
    (tmp_path / "fig6_4b.json").write_text("{not json")
    assert expected_seconds("fig6_3a", str(tmp_path)) == 65.0
    assert [expected_seconds(n, str(tmp_path)) for n in ("fig6_3b", "fig6_4a", "fig6_4b", "fig6_8")] == [None] * 4
    lines = list_experiments(str(tmp_path))
    rows = {line.split()[0]: line.split()[1] for line in lines[1 : lines.index("")]}
    assert rows["fig6_3a"] == "1.1" and lines[1].split()[1:3] == ["1.1", "min"]
    assert all(rows[n] == "?" for n in EXPERIMENTS if n != "fig6_3a")
    assert lines[-1].endswith("; ? where none is committed: " + ", ".join(n for n in EXPERIMENTS if n != "fig6_3a"))


def test_bad_arguments_are_refused_with_the_valid_names(capsys):
    with pytest.raises(SystemExit) as err:
        main(["fig9_9"])
    assert err.value.code == 2
    msg = capsys.readouterr().err
    assert "unknown experiment(s) fig9_9" in msg and "fig6_3a" in msg
    with pytest.raises(SystemExit):
        main([])
    assert "name the experiment" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["fig6_3a", "--seed", "-1"])
    with pytest.raises(ValueError, match="unknown experiment 'nope'"):
        run("nope", quick=True)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        run("fig6_4b", quick=True, seed=-3)


def test_command_line_records_the_options():
    assert command_line("fig6_8", quick=False, seed=0, out=os.path.join("train", "results")) == "kbm reproduce fig6_8"
    assert command_line("fig6_8", quick=True, seed=2, out="/x") == "kbm reproduce fig6_8 --quick --seed 2 --out /x"


def test_kbm_reproduce_from_the_console_and_the_train_wrapper(tmp_path):
    pytest.importorskip("matplotlib")
    res = python("-m", "kbm_torch.cli", "reproduce", "fig6_4b", "--quick", "--out", str(tmp_path / "a"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    progress = [line for line in res.stderr.splitlines() if line.startswith("[fig6_4b] ")]
    assert len(progress) == 6 and progress[-1].startswith("[fig6_4b] 6/6 sigma=4 deg, m=2187")
    assert (tmp_path / "a" / "fig6_4b.png").stat().st_size > 10_000
    first = json.loads((tmp_path / "a" / "fig6_4b.json").read_text())
    # the wrapper from another directory: the same program, the same numbers for the same seed
    res = python(
        os.path.join(ROOT, "train", "reproduce.py"), "fig6_4b", "--quick", "--out", str(tmp_path / "b"), cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    again = json.loads((tmp_path / "b" / "fig6_4b.json").read_text())
    curves = lambda r: (
        r["noise"],
        {
            m: {t: c[t] for t in ("interpolation", "extrapolation")}  # noqa: E731
            for m, c in r["learners"]["LLMS"].items()
        },
    )
    assert curves(again["results"]) == curves(first["results"])  # fit_info differs: it holds fit times
    other = run("fig6_4b", quick=True, out=str(tmp_path / "c"), seed=1)
    assert other["results"]["noise"]["mean"] != first["results"]["noise"]["mean"]
    assert other["command"].endswith("--seed 1 --out " + str(tmp_path / "c"))


def test_make_results_on_quick_outputs(quick, quick_dir, tmp_path):
    for name in ("fig6_3a", "fig6_3b", "fig6_4a", "fig6_4b", "fig6_7a", "fig6_8"):
        quick(name)
    out = tmp_path / "RESULTS.md"
    res = python(
        os.path.join(ROOT, "train", "make_results.py"), "--results", str(quick_dir), "--out", str(out), cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    assert text.startswith("# Thesis kinematics experiments")
    for name in ("fig6_3a", "fig6_4b", "fig6_8"):
        assert f"## {name}: " in text
        assert f"Made by `kbm reproduce {name} --quick --out {quick_dir}`" in text
        link = re.search(rf"!\[[^\]]*\]\(([^)]*{name}\.png)\)", text).group(1)
        assert (tmp_path / link).resolve() == (quick_dir / f"{name}.png").resolve()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "**" in line]
    assert rows and all(re.search(r"\*\*(yes|no|n/a)\*\*", line) for line in rows)
    assert "| interpolation error peaks at m = 3^6 = 729 | peak at 729 | argmax m = 729" in text
    assert "63.8 mm" in text and "KBM_NOTES" in text  # the thesis's noise error and our differing value
    summary = re.search(r"\| fig6_3a \| Fig\. 6\.3a \| (\d+) \| (\d+) \| (\d+) \|", text)
    assert summary and int(summary.group(1)) >= 3
    missing = [n for n in EXPERIMENTS if not (quick_dir / f"{n}.json").exists()]
    for name in missing:
        assert f"Not run yet: `kbm reproduce {name}`" in text


def test_make_results_refuses_an_empty_directory(tmp_path):
    res = python(
        os.path.join(ROOT, "train", "make_results.py"),
        "--results",
        str(tmp_path),
        "--out",
        str(tmp_path / "R.md"),
        cwd=tmp_path,
    )
    assert res.returncode == 2 and "no experiment JSON" in res.stderr


def test_the_reproductions_are_no_part_of_the_package():
    import importlib.util

    import kbm_torch

    assert importlib.util.find_spec("kbm_torch.experiments") is None
    package = os.path.dirname(kbm_torch.__file__)
    for folder, _, files in os.walk(package):
        for name in files:
            if name.endswith(".py"):
                with open(os.path.join(folder, name)) as f:
                    text = f.read()
                assert not re.search(r"^\s*(from train[. ]|import train\b)", text, re.M), name


def test_kbm_reproduce_finds_the_checkout_from_the_package_or_the_working_directory(monkeypatch, tmp_path):
    from kbm_torch import cli

    assert os.path.realpath(cli.checkout_root()) == os.path.realpath(ROOT)  # the checkout kbm_torch came from
    # an installed kbm_torch (no train/ beside it) run inside the clone, here from a subdirectory
    monkeypatch.setattr(cli, "__file__", str(tmp_path / "site-packages" / "kbm_torch" / "cli.py"))
    monkeypatch.chdir(os.path.join(ROOT, "train", "configs"))
    assert os.path.realpath(cli.checkout_root()) == os.path.realpath(ROOT)


def test_kbm_reproduce_outside_a_checkout_says_where_to_run_it(monkeypatch, tmp_path, capsys):
    from kbm_torch import cli

    monkeypatch.setattr(cli, "__file__", str(tmp_path / "site-packages" / "kbm_torch" / "cli.py"))
    monkeypatch.chdir(tmp_path)
    assert cli.checkout_root() is None
    with pytest.raises(SystemExit) as err:
        cli.main(["reproduce", "--list"])
    assert (
        "kbm reproduce runs the thesis reproductions from a source checkout: cd into the kbm_torch repository"
        in str(err.value.code)
    )


def test_kbm_reproduce_list_through_the_kbm_command(capsys):
    from kbm_torch import cli

    assert cli.main(["reproduce", "--list"]) == 0
    assert [line.split()[0] for line in listed_rows(capsys.readouterr().out)] == list(EXPERIMENTS)
