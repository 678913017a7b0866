"""The real-data inverse-dynamics benchmark runs end to end in its --quick setting."""
import importlib.util
import json
import math
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
EXTERNAL = SHARED / "data" / "external"

pytestmark = pytest.mark.skipif(not EXTERNAL.is_dir(), reason=f"real data not present at {EXTERNAL}")


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    pytest.importorskip("pinocchio")
    pytest.importorskip("gpytorch")
    spec = importlib.util.spec_from_file_location("bench_real_dynamics", REPO / "benchmarks" / "bench_real_dynamics.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path_factory.mktemp("real_dynamics") / "quick"
    bench.main(["--quick", "--root", str(EXTERNAL), "--out", str(out)])
    on_disk = json.loads(pathlib.Path(str(out) + ".json").read_text())
    return on_disk, pathlib.Path(str(out) + ".md").read_text()


def test_every_set_and_learner_has_finite_per_joint_nmse(record):
    rec, _ = record
    assert [s["set"] for s in rec["sets"]] == ["sarcos", "ur10", "kuka", "baxter"]
    for s in rec["sets"]:
        models = [r["model"] for r in s["results"]]
        assert any(m.startswith("DBM") for m in models) and any(m.startswith("MLP") for m in models)
        assert any(m.startswith("GP") for m in models)
        for r in s["results"]:
            assert len(r["nmse"]) == s["dof"] and all(math.isfinite(v) and v >= 0 for v in r["nmse"])
            assert r["mean_nmse"] == pytest.approx(sum(r["nmse"]) / s["dof"])
        assert s["n_train"] + s["n_validation"] + s["n_test_blocks_rows"] <= s["n_rows"]


def test_rigid_body_rows_only_where_a_urdf_exists(record):
    rec, _ = record
    by = {s["set"]: s for s in rec["sets"]}
    for name in ("sarcos", "kuka"):
        assert "skipped" in by[name]["rigid_body"]
        assert not any("URDF" in r["model"] for r in by[name]["results"])
    for name in ("ur10", "baxter"):
        res = {r["model"]: r for r in by[name]["results"]}
        ident = [r for m, r in res.items() if m.startswith("rigid-body ID")]
        nominal = [r for m, r in res.items() if m.startswith("URDF nominal (")]
        assert len(ident) == 1 and nominal
        assert 0 < ident[0]["rank"] < ident[0]["n_parameters"]
        # identification from the data beats the URDF's own parameters on the held-out rows
        assert ident[0]["mean_nmse"] < min(r["mean_nmse"] for r in nominal)
    # Baxter's arms are mirror images: their joint-space dynamics agree
    assert by["baxter"]["rigid_body"]["arms_max_abs_torque_difference_on_500_test_rows"] < 1e-6


def test_held_out_trajectories_and_table(record):
    rec, md = record
    by = {s["set"]: s for s in rec["sets"]}
    for name in ("kuka", "baxter"):
        assert len(by[name]["test_trajectories"]) == 2
        assert abs(by[name]["dt"] - 0.01) < 1e-4
    for name in by:
        assert f"## {name} (" in md
    assert "| model | train rows | mean nMSE |" in md
