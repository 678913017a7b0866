"""The device benchmark (benchmarks/bench_gpu.py) runs end to end with --device cpu --quick."""

import json
import math

import pytest

from conftest import load_benchmark

pytest.importorskip("pytorch_kinematics")


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    try:
        from kbm_torch.robots import panda

        panda()
    except FileNotFoundError:
        pytest.skip("example-robot-data (the Panda URDF) is not installed")
    bench = load_benchmark("bench_gpu")
    out = tmp_path_factory.mktemp("bench_gpu") / "gpu_cpu_quick"
    # one thread: on a shared CI machine the batched small solves otherwise wait on OpenMP (benchmarks/README.md)
    bench.main(["--device", "cpu", "--quick", "--threads", "1", "--out", str(out)])
    return json.loads(out.with_name(out.name + ".json").read_text()), out.with_name(out.name + ".md").read_text()


def positive(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def check_time(t, repeats):
    assert positive(t["median"]) and t["min"] <= t["median"] <= t["max"] and len(t["all"]) == repeats


def test_environment_names_the_device(record):
    rec, md = record
    env = rec["environment"]
    assert rec["quick"] and env["device"] == "cpu" and env["torch_num_threads"] == 1
    assert env["device_name"] == env["cpu"] and env["device_name"] in md


def test_predict_rows_and_kbm_matches_pk_fk(record):
    rec, _ = record
    cfg = rec["settings"]
    rows = {(r["dtype"], r["n"]): r for r in rec["predict"]}
    assert set(rows) == {(d, n) for d in ("float32", "float64") for n in cfg["predict_sizes"]}
    for (dtype, _), r in rows.items():
        check_time(r["kbm_s"], cfg["repeats"])
        check_time(r["pk_s"], cfg["repeats"])
        assert all(positive(r[k]) for k in ("kbm_per_s", "pk_per_s", "ratio"))
        assert r["ratio"] == pytest.approx(r["kbm_s"]["median"] / r["pk_s"]["median"])
        # the exact KBM reproduces pk's FK: to its float32-rounded URDF origins (~2e-8 m) in float64,
        # to float32 rounding of the 2187 control points (measured 2e-4) in float32
        assert 0 <= r["max_abs_error"] < (1e-6 if dtype == "float64" else 2e-3)


def test_fit_and_incremental_rows(record):
    rec, _ = record
    cfg = rec["settings"]
    assert {(r["dof"], r["dtype"]) for r in rec["fit"]} == {
        (d, t) for d in cfg["fit_dofs"] for t in ("float32", "float64")
    }
    for r in rec["fit"]:
        check_time(r["fit_s"], cfg["fit_repeats"])
        assert r["n"] == cfg["fit_samples"] and positive(r["samples_per_s"])
        assert r["heldout_max_error_m"] < (1e-9 if r["dtype"] == "float64" else 1e-3)  # exact fits
    keys = {(r["dof"], r["dtype"], r["method"]) for r in rec["incremental"]}
    assert keys == {(d, t, m) for d in cfg["incremental_dofs"] for t in ("float32", "float64") for m in ("nlms", "rls")}
    for r in rec["incremental"]:
        assert r["calls"] == cfg["incremental_calls"]
        assert positive(r["median_us"]) and r["median_us"] <= r["p99_us"] <= r["max_us"]


def test_ik_rows(record):
    rec, _ = record
    ik = rec["ik"]
    rows = {r["solver"]: r for r in ik["rows"]}
    assert set(rows) == {"PseudoInverseIK", "solve_ik Robot", "solve_ik KBM(7, 12)"}
    for r in rows.values():
        check_time(r["time_s"], rec["settings"]["repeats"])
        assert positive(r["ratio"]) and 0 <= r["success_true"] <= 1
    assert rows["PseudoInverseIK"]["ratio"] == 1.0
    # the exact model solves what the robot solves (at most one target apart: a start may end near the threshold)
    assert abs(rows["solve_ik KBM(7, 12)"]["n_success"] - rows["solve_ik Robot"]["n_success"]) <= 1
    assert rows["solve_ik Robot"]["success_true"] >= 0.6


def test_dbm_rows(record):
    pytest.importorskip("pinocchio")
    rec, _ = record
    dbm, cfg = rec["dbm"], rec["settings"]
    assert positive(dbm["pinocchio_s_per_sample"]) and dbm["dof"] == cfg["dbm_dof"]
    assert {f["dtype"] for f in dbm["fits"]} == {"float32", "float64"}
    for f in dbm["fits"]:
        assert positive(f["fit_s"]) and f["heldout_max_rel_error"] < (1e-9 if f["dtype"] == "float64" else 1e-4)
    assert {(r["dtype"], r["n"]) for r in dbm["rows"]} == {
        (d, n) for d in ("float32", "float64") for n in cfg["dbm_sizes"]
    }
    for r in dbm["rows"]:
        check_time(r["predict_s"], cfg["repeats"])
        assert positive(r["per_s"]) and positive(r["ratio_vs_pinocchio"])


def test_markdown_and_checks(record):
    rec, md = record
    for heading in (
        "## Predict",
        "## Fit",
        "## One-sample partial_fit latency",
        "## Batched IK",
        "## DBM predict",
        "## Targets",
    ):
        assert heading in md
    assert len(rec["checks"]) == len(rec["predict"]) + 1
    for c in rec["checks"]:
        assert isinstance(c["ok"], bool) and f"**{'OK' if c['ok'] else 'MISS'}** {c['target']}" in md
    assert positive(rec["total_s"])
