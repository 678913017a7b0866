"""Every notebook's code cells run top to bottom here (a fresh run with exec: the stored outputs play no part in
it), each notebook's numbers say what its text says, and the committed notebooks hold the outputs of a
top-to-bottom run of exactly their code by notebooks/execute.py: printed text where a cell prints, a PNG where it
plots, no errors (regenerate them with `python notebooks/execute.py [names...]`, see notebooks/README.md)."""

import copy
import glob
import importlib.util
import json
import logging
import os
import warnings

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NOTEBOOKS = sorted(glob.glob(os.path.join(ROOT, "notebooks", "*.ipynb")))
_spec = importlib.util.spec_from_file_location("notebooks_execute", os.path.join(ROOT, "notebooks", "execute.py"))
EXECUTE = importlib.util.module_from_spec(_spec)  # notebooks/execute.py: output_kinds, committed_problems
_spec.loader.exec_module(EXECUTE)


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


def check_dynamics(scope, out):
    text = " ".join(_markdown("03_dynamics.ipynb").split())
    bezier = ("thesis DBM", "serial DBM", "Lagrangian DBM")
    # 1. parameter and sample counts
    n_params, n_samples = scope["n_params"], scope["n_samples"]
    assert "1,831 parameters per torque, 7,324 in all" in text and scope["thesis"].n_parameters == 1831
    assert n_params["thesis DBM"] == 7324 and n_samples["thesis DBM"] == 5493 == n_samples["MLP 2x128"]
    assert "the serial DBM 2,666 in all (1,070 for joint 0 down to 450 for joint 3)" in text
    assert n_params["serial DBM"] == 2666 and scope["serial"].n_parameters_per_torque == [1070, 644, 502, 450]
    assert n_samples["serial DBM"] == 3210 and "(3,210)" in text
    assert "154 for its 410 parameters (616 equations)" in text
    assert n_params["Lagrangian DBM"] == 410 and n_samples["Lagrangian DBM"] == 154
    assert "fewer than a quarter of one torque's thesis basis" in text and 4 * 410 < 1831
    assert "The MLP has 18,692 weights" in text and n_params["MLP 2x128"] == 18692
    assert "a short budget of 60 epochs" in text and scope["mlp"].epochs_run == 60
    # 2. error against the extrapolation factor s
    factors, err, tau_max = scope["factors"], scope["max_err"], scope["tau_max"]
    assert factors[0] == 0.5 and factors[-1] == 4.0
    inside = [i for i, s in enumerate(factors) if s <= 1]
    outside = [i for i, s in enumerate(factors) if s >= 1]
    assert "Inside the training ranges (s ≤ 1) the three Bézier models' worst error is below 1e-10 N m" in text
    assert all(err[m][i] < 1e-10 for m in bezier for i in inside)
    assert "the fits reproduce them to < 1e-10 N m on an open set of inputs" in text
    assert "the MLP's is above 0.05 N m" in text and all(err["MLP 2x128"][i] > 0.05 for i in inside)
    assert "the Bézier models' error grows with s, but stays below 1e-4 N m at s = 4" in text
    for m in bezier:
        e = [err[m][i] for i in outside]
        assert all(b > a for a, b in zip(e, e[1:])), (m, e)
        assert e[-1] < 1e-4
    assert "against torques of about 50 N m" in text and 40 < tau_max[-1] < 65
    assert "From s = 1.5 on, the serial DBM" in text and "has the smallest error of the three" in text
    assert all(
        err["serial DBM"][i] < min(err["thesis DBM"][i], err["Lagrangian DBM"][i])
        for i, s in enumerate(factors)
        if s >= 1.5
    )
    assert "from s = 2.5 on its worst error is more than 40 % of the largest torque" in text
    assert all(err["MLP 2x128"][i] > 0.4 * tau_max[i] for i, s in enumerate(factors) if s >= 2.5)
    assert scope["ax_s"].get_yscale() == "log" and len(scope["ax_s"].lines) == 5
    # 3. the learned components
    ierr, asym, gerr = scope["inertia_err"], scope["asymmetry"], scope["gravity_err"]
    assert "exactly symmetric" in text and asym["Lagrangian DBM", "training box"] == 0
    assert asym["Lagrangian DBM", "full circle"] == 0
    assert "equals `robot.mass_matrix` to < 1e-10 in the training box and to < 1e-4 kg m² over the full circle" in text
    assert ierr["Lagrangian DBM", "training box"] < 1e-10 and ierr["Lagrangian DBM", "full circle"] < 1e-4
    assert "to < 1e-11 in the training box, to < 1e-4 over the full circle" in text
    assert asym["thesis DBM", "training box"] < 1e-11 and asym["thesis DBM", "full circle"] < 1e-4
    assert "all three learned gravity torques match `robot.gravity` to < 1e-11 N m" in text
    assert set(gerr) == set(bezier) and all(e < 1e-11 for e in gerr.values())
    assert "joint 0's and joint 3's gravity torques are zero" in text
    g_true = scope["g_true"]
    assert float(g_true[:, [0, 3]].abs().max()) < 1e-12 < float(g_true[:, [1, 2]].abs().max())
    # 4. 5 % torque noise, ridge fits against the MLP
    nf, nerr, noise = scope["noisy_factors"], scope["noisy_err"], scope["noise_nmse"]
    assert nf == [1.0, 1.5, 2.0] and scope["NOISE"] == 0.05 and scope["RIDGE"] == 1e-6
    assert "ridge, 1e-6, for all three" in text and "5 % of each joint's torque std" in text
    std = scope["tau_std"]
    assert "the torque scales differ by a factor of 5,000" in text and 4000 < float(std.max() / std.min()) < 6000
    assert "below that of the noise itself (2.5e-3)" in text and noise == pytest.approx(0.0025, rel=0.1)
    assert all(e[0] < noise for e in nerr.values())
    assert "the three Bézier models are more accurate than the MLP" in text
    assert all(nerr[m][0] < nerr["MLP 2x128"][0] for m in bezier)
    assert "the Lagrangian DBM" in text and "is the most accurate" in text
    assert nerr["Lagrangian DBM"][0] == min(e[0] for e in nerr.values())
    assert "at s = 1.5 and s = 2 only the serial DBM is more accurate than the MLP" in text
    assert "the thesis DBM and the Lagrangian DBM are less accurate than the MLP there" in text
    for i in (1, 2):
        assert nerr["serial DBM"][i] < nerr["MLP 2x128"][i]
        assert nerr["thesis DBM"][i] > nerr["MLP 2x128"][i] and nerr["Lagrangian DBM"][i] > nerr["MLP 2x128"][i]
    assert "at s = 2 no learner's nMSE is below 0.05" in text and all(e[2] > 0.05 for e in nerr.values())
    assert "notebook ran in" in out


def check_reaching(scope, out):
    text = " ".join(_markdown("04_reaching.ipynb").split())
    errors, stays, last10 = scope["errors"], scope["stays"], scope["last10"]
    n = scope["N_REACHES"]
    assert n == 35 and all(len(e) == n for e in errors.values())
    assert "+3° offsets on joints 2 and 6" in text and "150 mm along the flange's z axis" in text
    # 1. the tool alone
    assert "misses the targets by about the tool's length (median 150 mm)" in text
    assert 140 < scope["R"]._median(errors["no learning"]) < 160
    assert "after 35 reaches it is still more than 50 mm off" in text and last10["KBM, NLMS"] > 50
    assert stays["KBM, NLMS"] is None
    assert "needs at least 27 reaches" in text and "within the first 32 reaches and stays there" in text
    assert stays["(4, 3), RLS n2"] is not None and 27 <= stays["(4, 3), RLS n2"] <= 32
    assert "IK on the true robot is exact to < 0.01 mm" in text and max(errors["exact model"]) < 0.01
    assert scope["ax_err"].get_yscale() == "log" and len(scope["ax_err"].lines) == 5
    # 2. tool and offsets: n2 alone cannot absorb joint 2's offset
    assert "is still more than 10 mm off after 35 reaches" in text and scope["both_last10"] > 10
    # 3. the arm: a tool's length beyond the target at the first reach, on it at the last
    run = scope["run"]
    assert "(about 150 mm) beyond it" in text and 140 < run["position_mm"][0] < 160
    assert "to < 0.1 mm" in text and run["position_mm"][-1] < 0.1
    pts = scope["arm_points"](run["truth"], torch.tensor(run["theta"][-1], dtype=torch.float64))
    assert pts.shape == (10, 3) and float((pts[-1] - pts[-2]).norm()) == pytest.approx(0.15, abs=1e-12)
    assert float((pts[-1] - run["targets"][-1][:3, 3]).norm()) * 1000 == pytest.approx(run["position_mm"][-1], rel=1e-6)
    assert "notebook ran in" in out


def check_calibration(scope, out):
    text = " ".join(_markdown("05_calibration.ipynb").split())
    assert scope["n"] == 36 and scope["raw"].shape == (36, 9)  # the CSV round trip: degrees and mm, 9 columns
    assert torch.allclose(scope["theta"], scope["d"].theta, atol=1e-6)  # CSV rounding: 1e-4 deg
    assert torch.allclose(scope["measured"], scope["d"].targets[:, 0], atol=1e-7)
    # 3. registration
    assert "RMS below 1 mm" in text and scope["nominal_rms_mm"] < 1
    assert "more than a hundred times larger" in text and scope["uncoupled_rms_mm"] > 100 * scope["nominal_rms_mm"]
    assert scope["info"].route == "kernel"
    # 5. held-out errors
    mean, std = scope["mean_mm"], scope["std_mm"]
    assert "less than 60 % of the nominal's mean error" in text
    assert mean["6-fold", "KBM, nominal prior"] < 0.6 * mean["6-fold", "nominal"]
    assert "to within a factor of 2" in text
    assert 0.5 < std["6-fold"] / mean["6-fold", "KBM, nominal prior"] < 2
    assert "misses the unseen joint's sweep by more than 100 mm on average" in text
    assert mean["leave one sweep out", "KBM, no prior"] > 100
    assert "stays within 10 % of the nominal's error or better" in text
    assert mean["leave one sweep out", "KBM, nominal prior"] <= 1.1 * mean["leave one sweep out", "nominal"]
    assert len(scope["results"]["6-fold"][1]) == 36 == len(scope["results"]["leave one sweep out"][1])
    assert torch.equal(scope["sweep"], scope["d"].sweep)  # the CSV's sweeps are the loader's six
    assert "notebook ran in" in out


CHECKS = {
    "tour.ipynb": (check_tour, ()),
    "01_kbm_vs_mlp.ipynb": (check_kbm_vs_mlp, ("matplotlib",)),
    "02_lightning_training.ipynb": (check_lightning_training, ("lightning",)),
    "03_dynamics.ipynb": (check_dynamics, ("matplotlib",)),
    "04_reaching.ipynb": (check_reaching, ("matplotlib",)),
    "05_calibration.ipynb": (check_calibration, ("matplotlib",)),
}
# notebooks that read real data from shared/data/external beside the checkout: skipped where it is missing
NEEDS_DATA = {
    "05_calibration.ipynb": os.path.join(
        os.path.dirname(ROOT), "shared", "data", "external", "laser_tracker_boby_klimchik"
    ),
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
    data = NEEDS_DATA.get(os.path.basename(path))
    if data is not None and not os.path.isdir(data):
        pytest.skip(f"{os.path.basename(path)} needs the data in {data}")
    with open(path) as f:
        cells = EXECUTE.code_cells(json.load(f))
    scope: dict = {}
    out, shown = [], []  # per code cell: what it printed, and whether it made a figure
    lightning_logger = logging.getLogger("lightning.pytorch")
    level = lightning_logger.level
    try:
        with warnings.catch_warnings():  # the notebooks' warning filters (and log level, below) stay theirs
            for cell in cells:
                exec(compile("".join(cell["source"]), path, "exec"), scope)
                out.append(capsys.readouterr().out)
                shown.append(bool(plt.get_fignums()))
                plt.close("all")  # as the inline backend does at the end of a cell
    finally:
        plt.close("all")
        lightning_logger.setLevel(level)
    check(scope, "".join(out))
    # the committed outputs are those of this code: printed text where it prints, a figure where it plots
    for i, (cell, printed, plotted) in enumerate(zip(cells, out, shown)):
        kinds = EXECUTE.output_kinds(cell)
        assert ("stdout" in kinds) == bool(printed), f"code cell {i}: committed {kinds}, printed {printed[:200]!r}"
        assert ("image/png" in kinds) == plotted, f"code cell {i}: committed {kinds}, made a figure: {plotted}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=os.path.basename)
def test_committed_notebook_has_the_outputs_of_its_code(path):
    """Executed by notebooks/execute.py from exactly this code, top to bottom, without errors; with a figure;
    small enough to browse."""
    with open(path) as f:
        nb = json.load(f)
    problems = EXECUTE.committed_problems(nb)
    name = os.path.basename(path)
    assert not problems, f"{name}: " + "; ".join(problems) + f" -- run `python notebooks/execute.py {name}`"
    cells = EXECUTE.code_cells(nb)
    assert any(c["outputs"] for c in cells)
    assert any("image/png" in EXECUTE.output_kinds(c) for c in cells), "every notebook here plots"
    assert os.path.getsize(path) < 400_000, f"{name}: {os.path.getsize(path)} bytes, keep the figures small"


def test_committed_problems_finds_stale_and_broken_outputs():
    """The check above is not vacuous: it finds edited code, a cell run out of order, errors and paths."""
    with open(os.path.join(ROOT, "notebooks", "tour.ipynb")) as f:
        nb = json.load(f)
    assert EXECUTE.committed_problems(nb) == []
    edited = copy.deepcopy(nb)
    EXECUTE.code_cells(edited)[1]["source"].append("\nprint(1)")
    assert any("code changed" in p for p in EXECUTE.committed_problems(edited))
    rerun = copy.deepcopy(nb)
    EXECUTE.code_cells(rerun)[0]["execution_count"] = len(EXECUTE.code_cells(nb)) + 1
    assert any("execution counts" in p for p in EXECUTE.committed_problems(rerun))
    broken = copy.deepcopy(nb)
    outputs = EXECUTE.code_cells(broken)[1]["outputs"]
    outputs.append({"output_type": "error", "ename": "ValueError", "evalue": "x", "traceback": ["ValueError: x"]})
    outputs.append({"output_type": "stream", "name": "stdout", "text": [f"wrote {ROOT}/x.csv\n"]})
    found = EXECUTE.committed_problems(broken)
    assert any("error output" in p for p in found) and any("absolute path" in p for p in found)
