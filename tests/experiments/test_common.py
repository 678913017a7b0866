"""The shared pieces of the experiments: setup, metrics, seeding and JSON against obvious references."""

import json
import math

import numpy as np
import pytest
import torch

from kbm_torch.data import sample_intra
from train.experiments import _common as c


def test_summary_matches_numpy():
    e = torch.tensor([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0], dtype=torch.float64)
    s = c.summary(e)
    a = e.numpy()
    assert s["mean"] == pytest.approx(a.mean()) and s["median"] == pytest.approx(np.median(a))
    assert s["std"] == pytest.approx(a.std(ddof=1)) and s["rms"] == pytest.approx(math.sqrt((a**2).mean()))
    assert s["q25"] == pytest.approx(np.percentile(a, 25)) and s["q75"] == pytest.approx(np.percentile(a, 75))
    assert s["max"] == 9.0 and s["n"] == 8


def test_noise_summary_in_mm():
    truth = torch.tensor([[0.003, 0.004, 0.0], [0.0, 0.0, 0.001]], dtype=torch.float64)
    n = c.noise_summary(truth)
    assert n["mean"] == pytest.approx(3.0) and n["rms"] == pytest.approx(math.sqrt(13.0))
    assert n["per_coordinate_mean_abs"] == pytest.approx(8.0 / 6) and n["per_coordinate_rms"] == pytest.approx(
        math.sqrt(26 / 6)
    )


def test_training_set_follows_eq_6_4():
    """x = f(theta + e), the learner sees theta; the noise is the offset x - f(theta)."""
    ts = c.training_set(50, 45.0, 2.0, c.generator(0, "t"))
    assert ts.theta.shape == (50, 6) and ts.x.shape == (50, 3) and ts.theta.dtype == torch.float64
    assert float(ts.theta.abs().max()) <= math.radians(45.0)
    robot = c.arm()
    assert torch.allclose(ts.x - robot.position(ts.theta), ts.noise)
    # the same stream draws the same angles first, then the noise (sigma 2 deg)
    g = c.generator(0, "t")
    theta = sample_intra(50, 6, math.radians(45.0), generator=g, dtype=torch.float64)
    e = torch.randn(50, 6, generator=g, dtype=torch.float64) * math.radians(2.0)
    assert torch.equal(theta, ts.theta) and torch.allclose(robot.position(theta + e), ts.x)
    clean = c.training_set(20, 45.0, 0.0, c.generator(0, "u"))
    assert float(clean.noise.abs().max()) == 0.0


def test_tool_arm_and_test_sets():
    assert c.arm(0.2).position(torch.zeros(6, dtype=torch.float64)).tolist() == pytest.approx([1.4, 0.0, 0.0])
    sets = c.test_sets(100, 30.0, c.generator(1))
    inside, _ = sets["interpolation"]
    outside, x = sets["extrapolation"]
    d = math.radians(30.0)
    assert float(inside.abs().max()) <= d
    assert bool(((outside.abs() > d).sum(1) == 1).all()) and float(outside.abs().max()) <= 3 * d + 1e-12
    assert torch.allclose(x, c.arm().position(outside))


def test_generator_is_stable_and_keyed():
    a = torch.rand(3, generator=c.generator(5, "train", 729, 0))
    assert torch.equal(a, torch.rand(3, generator=c.generator(5, "train", 729, 0)))
    assert not torch.equal(a, torch.rand(3, generator=c.generator(5, "train", 729, 1)))
    assert not torch.equal(a, torch.rand(3, generator=c.generator(6, "train", 729, 0)))


def test_write_json_is_strict(tmp_path):
    path = tmp_path / "sub" / "r.json"
    c.write_json({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": (2, 3)}}, str(path))
    assert json.loads(path.read_text()) == {"a": None, "b": [1.0, None], "c": {"d": [2, 3]}}


def test_quiet_fit_records_the_minimum_norm_warning():
    from kbm_torch import KBM

    ts = c.training_set(100, 45.0, 1.0, c.generator(0, "few"))
    model = KBM(6, 3, dtype=torch.float64)
    info = c.quiet_fit(model, ts.theta, ts.x)
    assert info["warnings"] == ["UnderdeterminedWarning"] and info["solve"] == "eigh" and info["seconds"] > 0
    assert c.row("claim", "t", "o", None)["reproduces"] == "n/a"
    assert [c.row("x", "t", "o", ok)["reproduces"] for ok in (True, False)] == ["yes", "no"]
