"""Every experiment's --quick run completes, writes strict JSON + a PNG, and its numbers show the
thesis's qualitative claims that hold even at quick size."""

import json
import math

import pytest

from kbm_torch.models import kbm as kbm_module
from train.experiments import EXPERIMENTS, compare
from train.experiments.fig6_4 import linearity


def symmetry_available() -> bool:
    return "symmetry" in getattr(kbm_module, "FIT_METHODS", ())


# the kinematics experiments of ch. 6.1 (the registry also holds others, tested beside their modules)
NAMES = ["fig6_3a", "fig6_3b", "fig6_4a", "fig6_4b", "fig6_6a", "fig6_6b", "fig6_6c", "fig6_7a", "fig6_7b", "fig6_8"]
VERDICTS = {"yes", "no", "n/a"}


def _strict(path):
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token} in {path}")

    with open(path) as f:
        return json.load(f, parse_constant=refuse)


def mean(curves, test="interpolation"):
    return curves[test]["mean"]


def test_every_chapter_6_1_experiment_is_registered():
    assert set(NAMES) <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", NAMES)
def test_quick_run_writes_json_and_png(name, quick, quick_dir):
    record = quick(name)
    on_disk = _strict(quick_dir / f"{name}.json")
    assert on_disk["name"] == name and on_disk["quick"] is True and on_disk["seed"] == 0
    assert on_disk["command"] == f"kbm reproduce {name} --quick --out {quick_dir}"
    assert on_disk["figure"] == record["thesis"]["figure"] and on_disk["thesis"]["quotes"]
    assert on_disk["wall_seconds"] > 0 and on_disk["setup"] and on_disk["results"]
    png = quick_dir / f"{name}.png"
    assert on_disk["png"] == png.name
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and 10_000 < len(data) < 150_000
    rows = compare(on_disk, {})
    assert rows and all(r["reproduces"] in VERDICTS and r["claim"] and r["ours"] for r in rows)


def test_fig6_3a_peaks_at_729(quick):
    res = quick("fig6_3a")["results"]
    ms, c = res["m"], res["learners"]["LLMS"]
    i = ms.index(729)
    for test in ("interpolation", "extrapolation"):
        y = mean(c, test)
        assert y[i] > 3 * y[i - 1] and y[i] > 3 * y[i + 1], (test, y)  # the double-descent peak
        assert y[-1] < y[i + 1]  # and it keeps falling beyond
    # 3 deg of joint noise on the 6R arm: ~76 mm mean position error (the thesis's setup, KBM_NOTES §5)
    assert all(70 < v < 85 for v in res["noise"]["mean"])
    assert all(info["warnings"] == ["UnderdeterminedWarning"] for info in c["fit_info"][0])  # m = 400 < 729


def test_fig6_3b_statistics(quick):
    res = quick("fig6_3b")["results"]
    c, ms = res["learners"]["LLMS"], res["m"]
    nu = res["noise"]["mean"]
    assert all(45 < v < 58 for v in nu)  # KBM_NOTES §5: ~51 mm, not the thesis's 63.8
    assert all(r > v for r, v in zip(res["noise"]["rms"], nu))
    interp = c["interpolation"]
    assert all(a > b for a, b in zip(interp["mean"], interp["median"]))  # skewed: mean above median
    assert all(q25 <= med <= q75 for q25, med, q75 in zip(interp["q25"], interp["median"], interp["q75"]))
    assert interp["mean"][ms.index(4374)] < nu[0]  # the noise is compensated inside the box
    assert all(e > i for e, i in zip(mean(c, "extrapolation"), interp["mean"]))


@pytest.mark.parametrize("name", ["fig6_4a", "fig6_4b"])
def test_fig6_4_noise_error_linear_and_exact_without_noise(name, quick):
    res = quick(name)["results"]
    slope, dev = linearity(res["sigma_deg"], res["noise"]["mean"])
    assert dev < 0.05 and slope > 10  # mm per degree
    i0 = res["sigma_deg"].index(0.0)
    for m in res["m"]:
        c = res["learners"]["LLMS"][str(m)]
        assert max(mean(c)[i0], mean(c, "extrapolation")[i0]) < 1e-6  # LLMS is exact on noise-free data
        # with noise, the model error grows with sigma, and extrapolation is worse than interpolation
        assert mean(c)[1:] == sorted(mean(c)[1:])
        assert all(e > i for e, i in zip(mean(c, "extrapolation")[1:], mean(c)[1:]))
    small, big = (res["learners"]["LLMS"][str(m)] for m in (res["m"][0], res["m"][-1]))
    assert all(b < s for b, s in zip(mean(big)[1:], mean(small)[1:]))  # more samples help


def test_fig6_4b_extrapolates_worse_than_fig6_4a(quick):
    a, b = quick("fig6_4a"), quick("fig6_4b")
    verdicts = {r["claim"]: r["reproduces"] for r in compare(b, {"fig6_4a": a})}
    assert verdicts["vs delta = 90 deg: interpolation mainly unaffected, extrapolation much worse"] == "yes"


def test_fig6_7a_pls_without_threshold_equals_llms(quick):
    record = quick("fig6_7a")
    res = record["results"]
    L, ms = res["learners"], res["m"]
    for i, m in enumerate(ms):
        for test in ("interpolation", "extrapolation"):
            a, b = mean(L["LLMS"], test)[i], mean(L["PLS-1 e_max=0"], test)[i]
            if m >= 729:
                assert abs(a - b) < 1e-3 * a, (m, test, a, b)
    i = ms.index(729)
    pls38 = L["PLS-1 e_max=38 mm (mean abs.)"]
    assert mean(pls38)[i] < 0.01 * mean(L["LLMS"])[i]  # no overfitting peak
    assert all(info["mean_components"] < 100 for per_m in pls38["fit_info"] for info in per_m)
    ref = res["reference_noise"]
    assert abs(ref["per_coordinate_mean_abs"] - 38.0) < 2.0  # the thesis's 38 mm per coordinate
    assert record["setup"]["e_max_rms_mm"] == pytest.approx(
        38.0 * ref["per_coordinate_rms"] / ref["per_coordinate_mean_abs"]
    )


def test_fig6_7b_pls_beats_llms_with_few_samples(quick):
    res = quick("fig6_7b")["results"]
    m0 = str(res["m"][0])
    pls, llms = res["learners"]["PLS-1"][m0], res["learners"]["LLMS"][m0]
    for i, s in enumerate(res["sigma_deg"]):
        if s > 0:
            assert mean(pls)[i] < 0.5 * mean(llms)[i]
            assert mean(pls)[i] < res["noise"]["mean"][i]
            e_max = pls["fit_info"][i][0]["e_max_mm"]
            assert e_max == pytest.approx(res["noise"]["per_coordinate_rms"][i], rel=0.1)
        else:
            assert pls["fit_info"][i][0]["e_max_mm"] == 0.0 and mean(pls)[i] < 0.1  # e_max = 0: LLMS, ~exact


def test_fig6_8_nlms_adapts_to_the_tool(quick):
    res = quick("fig6_8")["results"]
    for delta in res["deltas_deg"]:
        d = res["per_delta"][str(delta)]
        single = [p["mean"] for p in d["single pass"]["interpolation"]]
        # the tool-less model is off by exactly the 200 mm tool everywhere: a6 grows along its own x axis
        assert single[0] == pytest.approx(200.0, abs=1e-6)
        assert single[-1] < 0.5 * single[0]
        assert sum(b < a for a, b in zip(single, single[1:])) >= len(single) - 2  # falls (noise allows a bump)
        minib = [p["mean"] for p in d["mini-batch"]["interpolation"]]
        assert minib[1] < single[1]  # repeated passes over 27 samples: faster at first
    ends = [res["per_delta"][str(d)]["single pass"]["interpolation"][-1]["mean"] for d in res["deltas_deg"]]
    assert ends[0] < ends[-1]  # smaller regions are learned faster


@pytest.mark.skipif(not symmetry_available(), reason="KBM.fit(method='symmetry') is not available yet")
def test_fig6_6_symmetry_fit(quick):
    a, c = quick("fig6_6a")["results"], quick("fig6_6c")["results"]
    for res in (a, c):
        assert linearity(res["sigma_deg"], res["noise"]["mean"])[1] < 0.05
    i = a["sigma_deg"].index(3.0)
    for m in a["m"]:
        sym, llms = a["learners"]["symmetry"][str(m)], a["learners"]["LLMS"][str(m)]
        for test in ("interpolation", "extrapolation"):
            assert mean(sym, test)[i] < mean(llms, test)[i]  # from the LLMS start, the net's symmetry helps
        info = sym["fit_info"][i][0]
        assert 0 < info["iterations"] <= 8 and info["objective_end"] < info["objective_start"]
    i0 = c["sigma_deg"].index(0.0)
    assert all(mean(c["learners"]["symmetry"][str(m)])[i0] > 1.0 for m in c["m"])  # linear start: not exact yet
    assert all(math.isfinite(v) for m in c["m"] for v in mean(c["learners"]["symmetry"][str(m)]))
