"""Every notebook's code cells run top to bottom (outputs are not stored, so nothing can go stale), and
each notebook's numbers say what its text says."""
import glob
import importlib.util
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))


def check_tour(scope, out):
    assert "max position error" in out
    assert float(out.split("max position error at |theta| <= 160 deg: ")[1].split()[0]) < 1e-6
    errs = scope["errors"]
    assert errs[-1] < 0.2 * errs[0]  # NLMS adapts to the tool


def check_lightning_training(scope, out):
    # batch fit: 2 deg joint noise causes ~51 mm mean error (KBM_NOTES sec. 5); ridge learns through it
    assert 0 < scope["batch_val"]["val/interp_error"] < 0.030
    assert scope["batch_val"]["val/extrap_error"] < 0.15
    # incremental: the learning curve read back from the CSVLogger's metrics.csv
    samples, errors = scope["samples"], scope["errors_mm"]
    assert samples[0] == 0 and samples[-1] == 2000 and len(samples) == len(errors) >= 6
    assert errors[0] == pytest.approx(200.0, rel=1e-6)  # the untrained model misses the 200 mm tool everywhere
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.1 * errors[0]
    assert scope["extrap_mm"][-1] < 0.5 * scope["extrap_mm"][0]
    assert "val error [mm]:" in out


CHECKS = {
    "tour.ipynb": (check_tour, ()),
    "02_lightning_training.ipynb": (check_lightning_training, ("lightning",)),
}


def test_there_are_notebooks_and_each_has_its_checks():
    assert NOTEBOOKS
    assert {os.path.basename(p) for p in NOTEBOOKS} == set(CHECKS)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs(path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check, needs = CHECKS[os.path.basename(path)]
    for module in needs:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{os.path.basename(path)} needs {module}")
    nb = json.load(open(path))
    scope: dict = {}
    try:
        for cell in nb["cells"]:
            if cell["cell_type"] == "code":
                assert not cell.get("outputs"), "commit notebooks without outputs"
                exec(compile("".join(cell["source"]), path, "exec"), scope)
    finally:
        plt.close("all")
    check(scope, capsys.readouterr().out)
