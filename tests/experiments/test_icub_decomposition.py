"""The iCub decomposition experiment: its quick run, its claims, and its helpers."""

import math

import pytest
import torch

from kbm_torch.robots import icub_arm
from train.experiments import icub_decomposition as icub

pytest.importorskip("lxml")


@pytest.fixture(scope="module")
def record():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return {"results": icub.run("icub_decomposition", quick=True, seed=0)["results"]}
    finally:
        torch.set_num_threads(threads)


def test_box_inside_the_limits():
    robot = icub_arm(dtype=torch.float64)
    ref, lo, hi = icub.exploration_box(robot)
    lim = robot.joint_limits
    assert bool((lo >= lim[:, 0]).all() and (hi <= lim[:, 1]).all() and (lo <= ref).all() and (ref <= hi).all())
    assert float((hi - lo).max()) <= math.radians(2 * icub.BOX_DEG) + 1e-12
    tests = icub.evaluation_configurations(robot, 50, torch.Generator().manual_seed(0))
    inside, outside = tests["inside"], tests["outside"]
    assert inside.shape == outside.shape == (50, 10)
    assert bool(((inside >= lo) & (inside <= hi)).all())
    assert bool(((outside < lo) | (outside > hi)).any(dim=1).all())  # each one outside the box
    assert bool(((outside >= lim[:, 0]) & (outside <= lim[:, 1])).all())  # but within the joint limits


def test_decomposition_exact_from_end_effector_poses(record):
    clean = record["results"]["by_noise"]["0.0"]
    d = clean["decomposition (3, 3, 4) [10dof]"]
    assert d["poses"] == 1 + 2 * (27 + 27 + 81)  # margin 2 over 3^d per part, plus the reference
    for t in icub.TESTS:
        assert d[t]["pos_max_mm"]["mean"] < 1e-6 and d[t]["rot_max_deg"]["mean"] < 1e-6, t
    single = clean["single KBM [7dof]"]
    assert single["poses"] > 3**7 > 10 * clean["decomposition (3, 4) [7dof]"]["poses"]


def test_noise_degrades_and_single_10dof_not_fitted(record):
    res = record["results"]
    noisy = res["by_noise"]["0.5"]
    d, floor = noisy["decomposition (3, 3, 4) [10dof]"], noisy["noise effect [10dof]"]
    # 0.5 deg of joint noise moves the hand by millimetres; the model stays within a few times that
    assert 1 < floor["inside"]["pos_mean_mm"]["mean"] < 20
    assert 0.1 < d["inside"]["pos_mean_mm"]["mean"] < 3 * floor["inside"]["pos_mean_mm"]["mean"]
    big = res["single_kbm_10dof"]
    assert big["control_points_per_output"] == 59049 and big["gram_bytes"] == 59049**2 * 8


def test_compare_rows(record):
    rows = icub.compare(record)
    assert [r["reproduces"] for r in rows] == ["yes", "n/a", "yes", "yes"]
    assert "27.9 GB" in rows[1]["ours"]
