"""The robust-fitting benchmark (benchmarks/bench_robust.py) runs end to end in its --quick setting."""

import json

import pytest

from conftest import load_benchmark


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    bench = load_benchmark("bench_robust")
    out = tmp_path_factory.mktemp("bench_robust") / "robust_quick"
    bench.main(["--quick", "--threads", "1", "--out", str(out)])
    return json.loads(out.with_name("robust_quick.json").read_text()), out.with_name("robust_quick.md").read_text()


def test_quick_record_is_complete_and_the_robust_learners_resist_outliers(record):
    rec, md = record
    res = rec["run"]["results"]
    assert rec["quick"] and set(res) == {"batch_plain", "batch_huber", "batch_tukey", "nlms_plain", "nlms_huber"}
    for per in res.values():
        assert set(per) == {"clean", "one", "all"} and all(e["mean_m"] > 0 for e in per.values())
    # the outliers break the plain learners (> 10x), the robust ones stay within 2x of the plain clean fit
    for plain in ("batch_plain", "nlms_plain"):
        assert res[plain]["one"]["mean_m"] > 10 * res[plain]["clean"]["mean_m"]
    assert len(rec["checks"]) == 6 and all(c["ok"] and c["ratio"] <= 2 for c in rec["checks"])
    assert all(res[k][m]["converged"] for k in ("batch_huber", "batch_tukey") for m in ("clean", "one", "all"))
    assert "## Targets" in md and "**PASS**" in md and "| learner | data |" in md
