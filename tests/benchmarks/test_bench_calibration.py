"""The calibration test bed (benchmarks/bench_calibration.py) runs end to end in its --quick setting."""

import json

import pytest

from conftest import load_benchmark

pytest.importorskip("pinocchio")
pytest.importorskip("scipy")


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    bench = load_benchmark("bench_calibration")
    out = tmp_path_factory.mktemp("bench_calibration") / "calibration_quick"
    bench.main(["--quick", "--threads", "1", "--out", str(out)])
    rec = json.loads(out.with_name("calibration_quick.json").read_text())
    return rec, out.with_name("calibration_quick.md").read_text(), out.with_name("calibration_quick.png")


def test_quick_record_is_complete(record):
    rec, md, png = record
    cfg = rec["settings"]
    assert rec["quick"] and set(rec["results"]) == {"panda/geometric", "panda/elastic"}
    for entry in rec["results"].values():
        assert list(entry["sizes"]) == [str(n) for n in cfg["sizes"]]
        for per in entry["sizes"].values():
            assert list(per["rows"]) == cfg["rows"]
            for r in per["rows"].values():
                assert "error" not in r, r.get("error")
                assert 0 < r["inside"]["mean_mm"] <= r["inside"]["max_mm"] and r["fit_s"] > 0
    assert "## Targets" in md and "| n | row |" in md and ("**OK**" in md or "**MISS**" in md)
    assert len(rec["checks"]) == 4 and all(isinstance(c["ok"], bool) for c in rec["checks"])
    if rec["plot"] is not None:
        assert png.stat().st_size > 1000


def test_quick_results_order_the_methods_as_physics_says(record):
    rec = record[0]
    n = str(max(rec["settings"]["sizes"]))
    geo = rec["results"]["panda/geometric"]["sizes"][n]["rows"]
    ela = rec["results"]["panda/elastic"]["sizes"][n]["rows"]
    # geometric errors only: the DH calibration's model class holds the truth, so it reaches the noise
    # level (0.5 mm per axis), far below the registered nominal (mm of DH error)
    assert geo["dh_calibration"]["inside"]["mean_mm"] < 1.0
    assert geo["nominal_registered"]["inside"]["mean_mm"] > 5 * geo["dh_calibration"]["inside"]["mean_mm"]
    # elasticity is outside the DH model: its error grows; the order-2 residual takes part of it back
    assert ela["dh_calibration"]["inside"]["mean_mm"] > 2 * geo["dh_calibration"]["inside"]["mean_mm"]
    assert ela["dh_kbm_order2"]["inside"]["mean_mm"] < ela["dh_calibration"]["inside"]["mean_mm"]
    # the robust handling: the outliers were rejected by every row
    for rows in (geo, ela):
        assert all(r["outliers_kept"] == 0 for r in rows.values())


def test_a_residual_on_the_dh_calibration_does_not_overfit():
    """The residual of a good geometric calibration is mostly noise: the evidence of the kernel route
    has an overfitting basin next to the right one (noise 10x too small; 1.21 mm against the DH
    calibration's 0.17 mm with one start), which the second start of the optimisation avoids."""
    import torch

    from kbm_torch import KBM

    bench = load_benchmark("bench_calibration")
    cfg = bench.settings(True)
    nominal, dh = bench.nominal_robot("panda")
    real = bench.real_robot(nominal, dh, "geometric", cfg, 0)
    q = real.sample(300)
    x = real.measure(q)
    fits = bench.fit_rows(nominal, dh, q, x, ["dh_calibration"], lambda *a: None)
    dh_predict, keep = fits["dh_calibration"]["predict"], fits["dh_calibration"]["inliers"]
    test = real.sample(300)
    truth = real.true_position(test)
    dh_error = bench.error_mm(dh_predict, test, truth)["mean_mm"]
    model = KBM(7, 3, dtype=torch.float64).fit(q[keep], x[keep], method="bayes", prior_mean=dh_predict)
    assert model.fit_info_.route == "kernel"
    assert bench.error_mm(model.predict, test, truth)["mean_mm"] < 1.05 * dh_error
    assert float(model.fit_info_.hyper.noise.min()) > 2e-4  # the simulated noise is 5e-4 per axis
