"""The laser-tracker benchmark (benchmarks/bench_laser_tracker.py): its nominal FANUC model against the
authors' identified tracker frame, and its --quick run end to end."""

import json
import math
import pathlib

import numpy as np
import pytest
import torch

from conftest import load_benchmark

EXTERNAL = pathlib.Path(__file__).resolve().parents[2].parent / "shared" / "data" / "external"
FOLDER = EXTERNAL / "laser_tracker_boby_klimchik"
pytestmark = pytest.mark.skipif(not (FOLDER / "N1N2N3Jval.csv").is_file(), reason=f"real data not present at {FOLDER}")


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_laser_tracker")


def test_nominal_robot_is_the_measured_one(bench):
    """Registered on all 36 poses, the catalogue FANUC R-2000iC/165F with the elbow coupling fits every
    target to < 1 mm RMS, and its tracker frame is the one the authors identified (TransTractoWorld0.csv)
    to 3 mm and 0.2 deg (measured: 1.5 mm, 0.09 deg); a chain without the coupling does not fit (> 10 mm)."""
    from kbm_torch.calibration import register
    from kbm_torch.datasets import load_laser_tracker
    from kbm_torch.robots import Robot, dh_to_urdf

    d = load_laser_tracker(EXTERNAL)
    robot = bench.nominal_robot()
    authors = torch.from_numpy(np.loadtxt(FOLDER / "TransTractoWorld0.csv"))  # (3, 4) [R | t mm]
    for k in range(3):
        reg = register(robot, d.theta, d.targets[:, k])
        assert reg.rms < 1e-3
        assert float((reg.base[:3, 3] - authors[:, 3] / 1000).norm()) < 3e-3
        cos = (float(torch.trace(reg.base[:3, :3].T @ authors[:, :3])) - 1) / 2
        assert math.degrees(math.acos(min(1.0, cos))) < 0.2  # measured: 0.08-0.09 deg
    nd = bench.NOMINAL_DH
    uncoupled = Robot(
        dh_to_urdf(nd["a"], nd["alpha"], nd["d"], nd["offset"]), "ee_link", "base_link", dtype=torch.float64
    )
    assert register(uncoupled, d.theta, d.targets[:, 0]).rms > 1e-2
    assert torch.allclose(robot.pose(d.theta), uncoupled.pose(d.theta @ bench.elbow_coupling().T), atol=1e-12)


def test_folds_partition_the_poses(bench):
    from kbm_torch.datasets import load_laser_tracker

    d = load_laser_tracker(EXTERNAL)
    for scheme, count in (("loo", 36), ("kfold6", 6), ("loso", 6)):
        held = bench.folds(d, scheme)
        assert len(held) == count and sorted(torch.cat(held).tolist()) == list(range(36))
    assert all(len(set(d.sweep[h].tolist())) == 1 for h in bench.folds(d, "loso"))
    assert all(len(set(d.sweep[h].tolist())) == 6 for h in bench.folds(d, "kfold6"))
    with pytest.raises(ValueError, match="scheme"):
        bench.folds(d, "random")


@pytest.fixture(scope="module")
def record(bench, tmp_path_factory):
    out = tmp_path_factory.mktemp("laser_tracker") / "lt_quick"
    bench.main(["--quick", "--threads", "1", "--root", str(EXTERNAL), "--out", str(out)])
    return json.loads(out.with_name("lt_quick.json").read_text()), out.with_name("lt_quick.md").read_text()


def test_quick_record_is_complete_and_ordered(record):
    rec, md = record
    assert rec["quick"] and rec["markers"] == [0] and set(rec["runs"]) == {"kfold6", "loso"}
    kbm = rec["kbm_rows_not_run"] is None
    names = {"mean", "nominal", "dh_calibration"} | (
        {"kbm_bayes", "kbm_bayes_nominal", "kernel_kbm2_nominal", "kbm_bayes_dh"} if kbm else set()
    )
    for run in rec["runs"].values():
        assert set(run["results"]) == names and run["n_folds"] == 2
        assert all(r["n_errors"] == 12 and r["mean_mm"] > 0 for r in run["results"].values())
    k, s = rec["runs"]["kfold6"]["results"], rec["runs"]["loso"]["results"]
    # a held-out pose of a seen sweep: the registered nominal is mm-accurate, far below the mean predictor,
    # and the geometric calibration improves on it
    assert k["nominal"]["mean_mm"] < 2 and k["mean"]["mean_mm"] > 100 * k["nominal"]["mean_mm"]
    assert k["dh_calibration"]["mean_mm"] < k["nominal"]["mean_mm"]
    ident = rec["identification"]["measured_mm"]
    assert ident["upper_arm"] == pytest.approx(1075, abs=2) and ident["j1_j2_offset"] == pytest.approx(312, abs=2)
    assert "| learner |" in md and "## Which robot" in md and "## Targets" in md
    if kbm:
        assert k["kbm_bayes_nominal"]["mean_mm"] < k["nominal"]["mean_mm"]
        # an unseen joint (J1, J2 sweeps held out): without a prior the KBM cannot know the motion
        assert s["kbm_bayes"]["mean_mm"] > 20 * s["kbm_bayes_nominal"]["mean_mm"]
        assert s["kbm_bayes_nominal"]["mean_mm"] < 2 * s["nominal"]["mean_mm"]
        for name in ("kbm_bayes", "kbm_bayes_nominal", "kernel_kbm2_nominal"):
            assert math.isfinite(k[name]["mean_predictive_std_mm"]) and k[name]["mean_predictive_std_mm"] > 0
