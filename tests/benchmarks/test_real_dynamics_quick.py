"""The real-data inverse-dynamics benchmark runs end to end in its --quick setting."""

import json
import math
import pathlib
from types import SimpleNamespace

import pytest
import torch

from conftest import load_benchmark

REPO = pathlib.Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
EXTERNAL = SHARED / "data" / "external"


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    if not EXTERNAL.is_dir():
        pytest.skip(f"real data not present at {EXTERNAL}")
    pytest.importorskip("pinocchio")
    pytest.importorskip("gpytorch")
    bench = load_benchmark("bench_real_dynamics")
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


def test_dbm_rows_with_friction_in_every_set(record):
    rec, md = record
    cfg = rec["settings"]
    for s in rec["sets"]:
        res = {r["model"]: r for r in s["results"]}
        for label, n, ridges in (
            ("DBM serial + friction (kernel)", cfg["dbm_n"], cfg["friction_ridges"]),
            ("DBM full + friction (kernel)", cfg["full_n"], cfg["full_ridges"]),
            ("DBM (serial, kernel ridge)", cfg["dbm_n"], cfg["ridges"]),
        ):
            r = res[label]
            assert r["n_train"] == min(n, s["n_train"])
            # every candidate ridge scored on validation, the best one kept
            scores = {float(k): v for k, v in r["validation_mean_nmse"].items()}
            assert sorted(scores) == sorted(ridges) and r["ridge"] == min(scores, key=scores.get)
            assert f"{label}: {r['n_train']} train rows" in md
        # friction adds 2 columns per joint to every torque's model
        assert res["DBM serial + friction (kernel)"]["n_parameters"] > res["DBM (serial, kernel ridge)"]["n_parameters"]
        # the Lagrangian fit costs minutes: not in --quick
        assert ("LagrangianDBM + friction" in res) == (s["set"] in cfg["lagrangian_sets"])


def _two_link(n, seed):
    """A planar two-link arm (unit masses and lengths, rods) with viscous and Coulomb friction: exact rigid-body torques."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd, qdd = (torch.randn(n, 2, generator=g, dtype=torch.float64) for _ in range(2))
    inertia, lc, grav = 1 / 12, 0.5, 9.81
    c2, s2 = torch.cos(q[:, 1]), torch.sin(q[:, 1])
    m11 = 2 * inertia + lc**2 + 1 + lc**2 + 2 * lc * c2
    m12 = inertia + lc**2 + lc * c2
    m22 = torch.full_like(c2, inertia + lc**2)
    h = -lc * s2
    g1 = (lc + 1) * grav * torch.cos(q[:, 0]) + lc * grav * torch.cos(q[:, 0] + q[:, 1])
    g2 = lc * grav * torch.cos(q[:, 0] + q[:, 1])
    tau = torch.stack(
        [
            m11 * qdd[:, 0] + m12 * qdd[:, 1] + h * qd[:, 1] ** 2 + 2 * h * qd[:, 0] * qd[:, 1] + g1,
            m12 * qdd[:, 0] + m22 * qdd[:, 1] - h * qd[:, 0] ** 2 + g2,
        ],
        1,
    )
    tau = tau + 0.3 * qd + 0.2 * torch.sign(qd)
    return SimpleNamespace(q=q, qd=qd, qdd=qdd, tau=tau, dof=2)


@pytest.mark.parametrize("learner", ["run_lagrangian", "run_dbm_full_friction", "run_dbm_serial_friction"])
def test_friction_learners_recover_an_exact_rigid_body_arm(learner):
    """On torques the models can represent (up to tanh vs sign), every variant is nearly exact on held-out rows."""
    bench = load_benchmark("bench_real_dynamics")
    d = _two_link(900, seed=3)
    train, val, test = torch.arange(0, 600), torch.arange(600, 700), torch.arange(700, 900)
    cfg = dict(
        val_max=100,
        ridges=[1e-8, 1.0],
        friction_ridges=[1e-8, 1.0],
        full_ridges=[1e-8, 1.0],
        full_n=600,
        dbm_n=600,
        dbm_val_n=300,
        lagrangian_n=600,
        lagrangian_ridges=[1e-8, 1.0],
    )
    r = getattr(bench, learner)(d, train, val, test, cfg, torch.Generator().manual_seed(0), lambda s: None)
    assert r["ridge"] == 1e-8  # the heavy ridge visibly hurts on validation
    assert r["validation_mean_nmse"][1.0] > 10 * r["validation_mean_nmse"][1e-8]
    assert r["mean_nmse"] < 1e-4 and r["n_test"] == 200


def test_residual_row_and_ratios_in_every_set(record):
    """The DBM + residual row with every choice from validation, and the same-run ratios (floor, best baseline)."""
    rec, md = record
    bench = load_benchmark("bench_real_dynamics")
    assert "## Summary: best DBM-family row vs best baseline row" in md
    for s in rec["sets"]:
        res = {r["model"]: r for r in s["results"]}
        r = res[bench.RESIDUAL_LABEL]
        full = res["DBM full + friction (kernel)"]
        assert r["prior_ridge"] == full["ridge"] and r["n_train"] == s["n_train"] and r["n_folds"] == 3
        assert len(r["choice"]) == s["dof"] and sorted(r["stack_coef"]) == ["GP", "GP blend", "MLP", "MLP blend"]
        for j, c in enumerate(r["choice"]):
            assert c in (None, "simplex")
            assert (
                all(w[j] >= 0 for w in r["stack_coef"].values())
                and sum(w[j] for w in r["stack_coef"].values()) <= 1 + 1e-9
            )
            assert (c is None) == all(w[j] == 0.0 for w in r["stack_coef"].values())
            # the chosen combination is never worse than the prior alone on validation
            assert r["validation_nmse"][j] <= r["prior_validation_nmse"][j]
        sm = s["summary"]
        floor = res["training mean (reference)"]["mean_nmse"]
        assert sm["vs_floor"][r["model"]] == pytest.approx(r["mean_nmse"] / floor)
        dbm = min(v["mean_nmse"] for k, v in res.items() if bench.is_dbm_family(k))
        base = min(
            v["mean_nmse"] for k, v in res.items() if not bench.is_dbm_family(k) and not k.startswith("training mean")
        )
        assert sm["ratio_best_dbm_family_over_best_baseline"] == pytest.approx(dbm / base)
        assert sm["verdict"] == ("OK" if dbm <= base else "MISS")
        assert f"| {s['set']} | {sm['best_dbm_family']} |" in md
        sh = s["shift"]
        assert len(sh["tau_mean_shift_in_train_std"]) == s["dof"]
        assert all(0.0 <= v <= 1.0 for v in sh["q_test_outside_train_range"])
