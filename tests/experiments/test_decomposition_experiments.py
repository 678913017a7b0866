"""The decomposition experiments (thesis ch. 6.3: Table 6.1 / Fig. 6.11-6.13, 6.15-6.17): quick runs
complete, write strict JSON, and show the claims that hold even at quick size."""

import json
import math

import pytest

from train.experiments import EXPERIMENTS, compare

NAMES = ("fig6_11", "fig6_13", "fig6_15")


def _strict(path):
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token} in {path}")

    with open(path) as f:
        return json.load(f, parse_constant=refuse)


@pytest.mark.parametrize("name", NAMES)
def test_registered_and_quick_json_valid(name, quick, quick_dir):
    assert name in EXPERIMENTS
    record = quick(name)
    on_disk = _strict(quick_dir / f"{name}.json")
    assert on_disk["quick"] is True and on_disk["results"] == json.loads(json.dumps(record["results"]))
    rows = compare(on_disk, {})
    assert rows and all(r["reproduces"] in {"yes", "no", "n/a"} for r in rows)


def test_fig6_11_kbm_decomposition_exact_from_2_times_81_poses(quick):
    curves = quick("fig6_11")["results"]["curves"]
    dec = {c["n_per_part"]: c for c in curves["KBM decomposition"]}
    assert dec[81]["n_samples"] == 163  # 2 * 3^4 + the shared reference pose
    for t in ("inside", "outside"):
        assert dec[81][t]["max"] < 1e-2  # mm: exact (noise-free), outside the region too
        assert dec[40][t]["mean"] > 100  # underdetermined parts: far off
    single = {c["n_samples"]: c for c in curves["KBM single"]}
    assert single[1000]["inside"]["mean"] > 100 * dec[81]["inside"]["mean"] + 100  # 6x the samples, still far off
    assert single[6561]["inside"]["mean"] < 1.0  # a single KBM(8, 3) is determined only at 3^8


def test_fig6_11_ratio_of_logarithms_near_two(quick):
    needed = quick("fig6_11")["results"]["needed"]["mean"]["inside"]["KBM"]
    row = next(r for r in needed if r["precision_mm"] == 1.0)
    assert (row["n_single"], row["n_decomposed"]) == (6561, 163)
    assert row["ratio_ln_ns_over_ln_half_nd"] == pytest.approx(math.log(6561) / math.log(81.5))
    assert 1.9 < row["ratio_ln_ns_over_ln_half_nd"] < 2.1  # the thesis's ~2 (Table 6.1)


def test_fig6_11_psom_decomposition_improves_with_knots(quick):
    psom = quick("fig6_11")["results"]["curves"]["PSOM decomposition"]
    means = [c["inside"]["mean"] for c in psom]
    assert [c["knots_per_joint"] for c in psom] == sorted(c["knots_per_joint"] for c in psom)
    assert all(b < 0.5 * a for a, b in zip(means, means[1:])), means
    by_n = {c["n_samples"]: c["inside"]["mean"] for c in psom}
    assert 15 < by_n[163] < 150  # thesis Table 6.1: 162 samples -> 40 mm


def test_fig6_13_triple_decomposition_exact_from_3_times_81_poses(quick):
    record = quick("fig6_13")
    dec = {c["n_per_part"]: c for c in record["results"]["curves"]["KBM decomposition"]}
    assert dec[81]["n_samples"] == 244
    assert dec[81]["inside"]["max"] < 1e-2 and dec[81]["outside"]["max"] < 1e-2
    assert dec[40]["inside"]["mean"] > 100
    assert "531441" in record["setup"]["single_kbm"]


def test_fig6_15_adaptation_claims(quick):
    res = quick("fig6_15")["results"]
    cps = res["checkpoints"]
    tool, shift = res["scenarios"]["tool"], res["scenarios"]["shift"]
    last = lambda curve: curve[-1]["mean"]["mean"]  # noqa: E731
    start = tool["single KBM"][0]["mean"]["mean"]
    assert cps[0] == 0 and start == pytest.approx(
        200.0, rel=1e-3
    )  # the tool moves the tip by 200 mm in every configuration
    assert tool["decomposition, both"][0]["mean"]["mean"] == pytest.approx(start, rel=1e-3)  # both start exact
    assert last(tool["decomposition, only n2"]) < 0.2 * start  # n2 absorbs the tool
    assert last(tool["decomposition, only n1"]) > 0.5 * start  # n1 cannot
    assert last(tool["decomposition, both"]) < last(tool["single KBM"])
    assert last(shift["decomposition, both"]) < 0.5 * shift["decomposition, both"][0]["mean"]["mean"]
