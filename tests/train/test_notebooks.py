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


def _markdown(name):
    """The markdown text of a notebook, for checking that its claims are the ones the checks test."""
    with open(os.path.join(ROOT, "notebooks", name)) as f:
        return "".join("".join(c["source"]) for c in json.load(f)["cells"] if c["cell_type"] == "markdown")


def check_kbm_vs_mlp(scope, out):
    text = " ".join(_markdown("01_kbm_vs_mlp.ipynb").split())
    e = scope["errors"]
    ridge, llms, mlp = e["KBM ridge"], e["KBM LLMS"], e["MLP 2x128"]
    # 1. inside the box the ridge KBM beats the MLP and averages the 2 deg noise out (~51 mm, KBM_NOTES sec. 5)
    assert "more accurate than the MLP" in text and "below the error that the noise itself causes" in text
    assert ridge["interp"] < mlp["interp"] and ridge["interp"] < scope["noise_mm"]
    assert 40 < scope["noise_mm"] < 65
    assert "by more than a factor of 3" in text and ridge["extrap"] * 3 < llms["extrap"]
    assert "mean error is at most half the MLP's" in text and ridge["extrap"] <= 0.5 * mlp["extrap"]
    # 2. one joint over the full circle, then the error against the distance from the box
    assert "worst error is less than a tenth of the MLP's" in text
    for j in (0, 1):
        assert scope["sweep_max_mm"][j, "KBM ridge"] < 0.1 * scope["sweep_max_mm"][j, "MLP 2x128"]
    dist, curve = scope["dist_deg"], scope["curve_mm"]
    assert dist[0] == 0 and dist[-1] == 135
    assert "From 60° outside the box on, the ridge KBM's error is less than half the MLP's" in text
    far = [i for i, d in enumerate(dist) if d >= 60]
    assert far and all(curve["KBM ridge"][i] < 0.5 * curve["MLP 2x128"][i] for i in far)
    assert "more than 100 times the ridge KBM's" in text and curve["KBM LLMS"][-1] > 100 * curve["KBM ridge"][-1]
    # 3. the torus: exact on the full circle, net corners on the surface, convex hull, the rest off it
    assert "exact to < 1e-9 m on the full circle" in text and scope["exact_err"] < 1e-9
    printed = float(out.split("max position error over the full circle of both joints ")[1].split()[0])
    assert printed == pytest.approx(scope["exact_err"], rel=0.06, abs=0)  # printed with 2 digits
    assert "to < 1e-12 m" in text and scope["corner_err"] < 1e-12
    assert "inside the net's bounding box" in text and scope["in_hull_box"]
    off = scope["off_surface_mm"]
    corners = [0, 2, 6, 8]  # [i_0, i_1] in {0, 2}^2
    assert "each more than 10 mm from it" in text
    assert float(off[corners].max()) < 1e-9 and float(off[[1, 3, 4, 5, 7]].min()) > 10  # mm
    assert scope["ax"].name == "3d"
    assert "notebook ran in" in out


CHECKS = {
    "tour.ipynb": (check_tour, ()),
    "01_kbm_vs_mlp.ipynb": (check_kbm_vs_mlp, ("matplotlib",)),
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
