"""The quaternion benchmark (benchmarks/bench_quaternion.py) runs end to end in its --quick setting."""

import importlib
import json

import pytest

from conftest import load_benchmark


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    bench = load_benchmark("bench_quaternion")
    out = tmp_path_factory.mktemp("bench_quaternion") / "quaternion_quick"
    bench.main(["--quick", "--threads", "1", "--out", str(out)])
    path = out.with_name("quaternion_quick.json")
    return json.loads(path.read_text()), out.with_name("quaternion_quick.md").read_text(), path


def test_quick_record_is_complete_and_shows_the_claim_fails(record):
    rec, md, _ = record
    assert rec["quick"] and [r["robot"] for r in rec["robots"]] == rec["settings"]["robots"]
    for r in rec["robots"]:
        assert set(r["tests"]) == {"interpolation", "full_circle", "two_turns"}
        assert all(v > 0 for v in r["fit_s"].values())
        for t in r["tests"].values():
            assert t["half_angle"]["quaternion_max"] < 1e-9 and t["half_angle"]["rotation_deg_max"] < 1e-6
            assert t["half_angle"]["position_m_max"] < 1e-7  # 4e-9 m at +-360 deg from +-45 deg samples
        # the KBM's quaternion is far off over the full circle, while its rotation-matrix entries are exact
        assert r["tests"]["full_circle"]["kbm_quaternion"]["quaternion_max"] > 0.1
        assert r["tests"]["full_circle"]["kbm_rotation_entries"]["rotation_deg_max"] < 1e-3
    assert rec["checks"] and all(c["ok"] for c in rec["checks"])
    assert "| robot | samples | test range | model |" in md and "## Targets" in md


def test_results_md_section_quotes_the_json(record):
    rec, _, path = record
    make_results = importlib.import_module("train.make_results")
    text = "\n".join(make_results.quaternion_section(str(path)))
    assert text.startswith("## Exact quaternions: the thesis's claim fails for its own basis")
    full = rec["robots"][-1]["tests"]["full_circle"]
    assert f"{full['kbm_quaternion']['quaternion_max']:.3g} / {full['kbm_quaternion']['quaternion_mean']:.3g}" in text
    assert f"{full['half_angle']['quaternion_max']:.3g}" in text and "--quick" in text
    assert make_results.quaternion_section(str(path) + ".missing") == []
