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
