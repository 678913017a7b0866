"""The IK benchmark (benchmarks/bench_ik.py) runs end to end in its --quick setting."""

import json
import math
import pathlib

import pytest

from conftest import load_benchmark

REPO = pathlib.Path(__file__).resolve().parents[2]

pytest.importorskip("pytorch_kinematics")


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    try:
        from kbm_torch.robots import panda

        panda()
    except FileNotFoundError:
        pytest.skip("example-robot-data (the Panda URDF) is not installed")
    bench = load_benchmark("bench_ik")
    out = tmp_path_factory.mktemp("bench_ik") / "ik"
    # one thread: on a shared CI machine the batched small solves otherwise wait on OpenMP (README)
    bench.main(["--quick", "--threads", "1", "--out", str(out)])
    rec = json.loads(out.with_name("ik.json").read_text())
    return rec, out.with_name("ik.md").read_text()


SOLVERS = [
    "PseudoInverseIK",
    "PseudoInverseIK clamp_to_limits",
    "solve_ik Robot",
    "solve_ik KBM(7, 12) exact",
    "solve_ik KBM(7, 12) 2 deg noise",
    "solve_ik ComposedKBM(7, (4, 3)) exact",
    "solve_ik ComposedKBM(7, (4, 3)) 2 deg noise",
]


def test_every_solver_has_a_complete_row(record):
    rec, _ = record
    cfg = rec["settings"]
    assert rec["quick"] and cfg["n_targets"] == 50 and cfg["restarts"] == 2 and cfg["max_iter"] == 100
    rows = {(r["restarts"], r["solver"]): r for r in rec["rows"]}
    assert {s for (_, s) in rows} == set(SOLVERS)
    for r in rec["rows"]:
        for key in ("success_true", "converged_own", "within_limits"):
            assert 0.0 <= r[key] <= 1.0
        assert r["n_success_true"] == round(r["success_true"] * cfg["n_targets"])
        assert 0 <= r["median_iterations"] <= cfg["max_iter"]
        t = r["time_s"]
        assert t["median"] > 0 and len(t["all"]) == cfg["repeats"] and t["min"] <= t["median"] <= t["max"]
        assert math.isfinite(r["time_ratio_vs_pk"]) and r["time_ratio_vs_pk"] > 0
        for err in ("true_position_mm", "true_rotation_deg"):
            q = r[err]
            assert 0 <= q["median"] <= q["p95"] <= q["max"]
        assert r["deterministic"]  # the timed calls returned what the warm-up returned
    assert rows[(cfg["restarts"], "PseudoInverseIK")]["time_ratio_vs_pk"] == pytest.approx(1.0)
    assert rec["environment"]["torch_num_threads"] == 1


def test_solve_ik_on_the_robot_solves_most_targets(record):
    rec, _ = record
    r = {x["solver"]: x for x in rec["rows"] if x["restarts"] == rec["settings"]["restarts"]}
    robot = r["solve_ik Robot"]
    # R = 2 random starts: 86 % of the quick targets (72 % with the clamped steps before b1fc75f); a broken solver gets few
    assert robot["success_true"] >= 0.6
    # its own flag (tolerances 1e-4 m, 0.1 deg) implies success on the true robot (1 mm, 1 deg)
    assert robot["success_true"] >= robot["converged_own"]
    assert robot["within_limits"] == 1.0  # solve_ik projects onto the joint limits
    # the models learned without noise reproduce the robot: the same targets are solved
    for name in ("solve_ik KBM(7, 12) exact", "solve_ik ComposedKBM(7, (4, 3)) exact"):
        assert r[name]["n_success_true"] == robot["n_success_true"]


def test_learned_models_and_checks(record):
    rec, md = record
    models = {m["name"]: m for m in rec["models"]}
    assert set(models) == {
        "KBM(7, 12) exact",
        "KBM(7, 12) 2 deg noise",
        "ComposedKBM(7, (4, 3)) exact",
        "ComposedKBM(7, (4, 3)) 2 deg noise",
    }
    for m in models.values():
        assert m["fit_s"] > 0 and m["n_samples"] > 0
        err = m["heldout_error"]["position_mm"]
        if m["noisy"]:
            assert err["median"] > 1e-3  # 2 deg of joint noise cannot be learned away to a micrometre
        else:
            assert err["max"] < 1e-3  # exact: below a micrometre everywhere inside the limits
    assert models["KBM(7, 12) exact"]["n_samples"] >= 3**7
    assert len(rec["checks"]) == 6 and all(isinstance(c["ok"], bool) for c in rec["checks"])
    assert "| solver | R | success (true robot) |" in md and "## Learned models" in md
    for c in rec["checks"]:
        assert f"**{'OK' if c['ok'] else 'MISS'}** {c['target']}" in md
