"""dbm_structures (beyond the thesis): parameter counts against Table 3.1 and the models, the shared
data with fig6_9a, and the quick run's physics (noise-free all exact, the Lagrangian model gets
below the noise with fewer samples)."""

import json
import math
import os

import pytest
import torch

pytest.importorskip("roboticstoolbox")
pytest.importorskip("pinocchio")

from train.experiments import (  # noqa: E402
    EXPERIMENTS,
    compare,
    fig6_9,  # noqa: E402
)
from train.experiments import dbm_structures as ds  # noqa: E402
from train.experiments._common import generator  # noqa: E402

TABLE_3_1 = [5, 34, 252, 1831, 12743, 85104, 549062]


@pytest.fixture
def one_thread():
    """Small solves run faster on one thread than with threads waiting for the shared cores (as in run())."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_registered():
    assert EXPERIMENTS["dbm_structures"][0] == "dbm_structures"


def test_parameter_table_matches_table_3_1_and_shrinks():
    table = ds.parameter_table()
    assert [r["dof"] for r in table] == list(range(1, 8))
    assert [r["full"]["per_torque"] for r in table] == [[p] * d for d, p in enumerate(TABLE_3_1, start=1)]
    for r in table:
        d, full, serial, lag = r["dof"], r["full"], r["serial"], r["lagrangian"]
        assert all(s <= f for s, f in zip(serial["per_torque"], full["per_torque"]))
        assert serial["per_torque"] == sorted(serial["per_torque"], reverse=True)  # distal torques need less
        assert lag["total"] < serial["total"] < full["total"]
        assert lag["samples_to_determine"] == math.ceil(lag["total"] / d) < serial["samples_to_determine"]
    at4 = table[3]
    assert at4["serial"]["per_torque"] == [1070, 644, 502, 450] and at4["lagrangian"]["total"] == 410


@pytest.mark.parametrize("dof", [2, 3])
def test_counts_are_the_models_own(dof):
    from kbm_torch import DBM, LagrangianDBM

    for s in ("full", "serial"):
        model = DBM(dof, structure=s, dtype=torch.float64)
        assert ds.parameter_counts(dof, s)["per_torque"] == model.n_parameters_per_torque
    assert ds.parameter_counts(dof, "lagrangian")["total"] == LagrangianDBM(dof).n_parameters


def test_bad_structure_and_name():
    with pytest.raises(ValueError, match="unknown structure"):
        ds.new_model("diagonal")
    with pytest.raises(ValueError, match="unknown structure"):
        ds.parameter_counts(4, "diagonal")
    with pytest.raises(ValueError, match="dbm_structures"):
        ds.run("fig6_9a", quick=True, seed=0)


def test_full_structure_sees_fig6_9a_data(one_thread):
    ranges = fig6_9.torque_ranges(0)
    tests = fig6_9.test_sets(200, generator(0, "dbm-test", 0))
    ours = ds._condition(300, 0, 0, [0.05], ranges, {t: tests[t] for t in ds.TEST_SETS})
    theirs = fig6_9._condition(300, 0.05, 0, 0, ranges, tests)
    for t in ds.TEST_SETS:
        assert ours["full"]["0.05"]["errors"][t]["rmse"] == pytest.approx(theirs["errors"][t]["rmse"], rel=1e-9)


def test_lagrangian_is_exact_from_few_samples(one_thread):
    g = torch.Generator().manual_seed(3)
    q, qd, qdd = fig6_9.sample_states(160, "interpolation", g)  # 640 equations > 410 parameters
    model, info = ds.fit("lagrangian", q, qd, qdd, fig6_9.torques(q, qd, qdd))
    assert info["warnings"] == [] and info["seconds"] >= 0
    qt, qdt, qddt = fig6_9.sample_states(300, "extrapolation", g)
    err = fig6_9.torque_errors(model.predict(qt, qdt, qddt), fig6_9.torques(qt, qdt, qddt))
    assert err["nmse"] < 1e-12
    _, info = ds.fit("full", q, qd, qdd, fig6_9.torques(q, qd, qdd))  # 160 < 1831: minimum norm, recorded
    assert info["warnings"] == ["UnderdeterminedWarning"]


# ---------------------------------------------------------------- the quick run
def test_quick_run_physics(quick, quick_dir):
    rec = quick("dbm_structures")
    path = os.path.join(quick_dir, "dbm_structures.json")
    with open(path) as f:
        assert (
            json.load(f, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))["name"]
            == "dbm_structures"
        )
    assert os.path.exists(os.path.join(quick_dir, "dbm_structures.png"))
    res = rec["results"]
    ms, big = res["ms"], str(res["ms"][-1])
    assert int(big) > 1831
    # noise-free: every structure exact at the largest m, extrapolation too
    for s in ds.STRUCTURES:
        for t in ds.TEST_SETS:
            assert res["curves"][s]["0.0"][big][t]["nmse"]["max"] < 1e-12, (s, t)
    # 5 % noise: errors grow with the noise; the Lagrangian model gets below the noise first
    for s in ds.STRUCTURES:
        for m in ms:
            assert (
                res["curves"][s]["0.05"][str(m)]["interpolation"]["rmse"]["mean"]
                > res["curves"][s]["0.0"][str(m)]["interpolation"]["rmse"]["mean"]
            )
    lag, full = ds.first_m_below(res, "lagrangian", 0.05), ds.first_m_below(res, "full", 0.05)
    assert lag is not None and lag < (full or math.inf)
    assert ds.first_m_exact(res, "lagrangian") <= 4 * res["parameters"]["lagrangian"]["samples_to_determine"]
    rows = compare(rec)
    assert rows and all(r["reproduces"] in ("yes", "no", "n/a") for r in rows)
    assert rows[0]["reproduces"] == "yes"  # the full structure's counts are Table 3.1's
    by_claim = {r["claim"]: r for r in rows}
    assert by_claim["5 % noise: lagrangian gets below the noise with fewer samples than full"]["reproduces"] == "yes"
