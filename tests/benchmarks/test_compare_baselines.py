"""benchmarks/compare_baselines.py (formerly kbm_torch.baselines.compare) on a shrunken task."""

import json

from conftest import load_benchmark


def test_compare_baselines_writes_every_learner_with_position_errors_in_mm(tmp_path, capsys):
    compare = load_benchmark("compare_baselines")
    out = tmp_path / "compare.json"
    summary = compare.main(
        ["--samples", "800", "--test-samples", "200", "--only", "mlp", "--mlp-seconds", "1", "--out", str(out)]
    )
    assert json.loads(out.read_text()) == json.loads(json.dumps(summary))
    learners = summary["learners"]
    assert set(learners) == {"KBM LLMS", "KBM ridge (trig, 1e-4)", "mlp"}
    for r in learners.values():
        for t in ("interpolation", "extrapolation"):
            assert set(r[t]) == {"mean", "rms", "max"} and 0 < r[t]["mean"] <= r[t]["rms"] <= r[t]["max"]
    # 2 deg of joint noise on a 6R arm with 200 mm links: tens of mm inside the box for the KBM
    assert learners["KBM ridge (trig, 1e-4)"]["interpolation"]["mean"] < 100
    assert "end-effector position error [mm]" in capsys.readouterr().out
