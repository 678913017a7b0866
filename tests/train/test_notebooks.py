"""Every notebook's code cells run top to bottom (outputs are not stored, so nothing can go stale)."""
import glob
import json
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_notebook_runs(path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    nb = json.load(open(path))
    scope: dict = {}
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert not cell.get("outputs"), "commit notebooks without outputs"
            exec(compile("".join(cell["source"]), path, "exec"), scope)
    out = capsys.readouterr().out
    assert "max position error" in out
    assert float(out.split("max position error at |theta| <= 160 deg: ")[1].split()[0]) < 1e-6
    errs = scope["errors"]
    assert errs[-1] < 0.2 * errs[0]  # NLMS adapts to the tool
