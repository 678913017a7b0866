"""The DBM experiments of thesis ch. 6.2 (Fig. 6.9a/b, 6.10): the samplers, metrics, IK path and
spectral derivatives, and the --quick runs with the physics they must show."""

import json
import math

import pytest
import torch

pytest.importorskip("roboticstoolbox")
pytest.importorskip("pinocchio")

from kbm_torch.robots import from_dh  # noqa: E402
from train.experiments import EXPERIMENTS, compare, fig6_9, fig6_10  # noqa: E402  # noqa: E402

NAMES = ("fig6_9a", "fig6_9b", "fig6_10")


def _strict(path):
    def refuse(token):
        raise ValueError(f"non-standard JSON constant {token} in {path}")

    with open(path) as f:
        return json.load(f, parse_constant=refuse)


# ---------------------------------------------------------------- fig6_9 pieces
def test_sample_states_follow_the_thesis_ranges():
    g = torch.Generator().manual_seed(0)
    q, qd, qdd = fig6_9.sample_states(4000, "interpolation", g)
    assert q.shape == qd.shape == qdd.shape == (4000, 4) and q.dtype == torch.float64
    assert q.abs().max() <= math.radians(45) and qd.abs().max() <= 0.25 and qdd.abs().max() <= 1.0
    assert q.abs().max() > math.radians(44) and qd.abs().max() > 0.24 and qdd.abs().max() > 0.99  # fills the box
    q, qd, qdd = fig6_9.sample_states(4000, "extrapolation", g)
    for x, w in ((q, math.radians(45)), (qd, 0.25), (qdd, 1.0)):
        outside = x.abs() > w
        assert bool((outside.sum(dim=1) == 1).all())  # eq. 6.5: exactly one entry in the shell
        assert x.abs().max() <= 3 * w + 1e-12
    q, _, _ = fig6_9.sample_states(4000, "extrapolation_90", g)
    assert bool(((q.abs() > math.radians(90)).sum(dim=1) == 1).all()) and q.abs().max() <= math.radians(270) + 1e-12
    q, qd, qdd = fig6_9.sample_states(500, "extrapolation_qd_only", g)
    assert q.abs().max() <= math.radians(45) and qdd.abs().max() <= 1.0 and bool(((qd.abs() > 0.25).sum(1) == 1).all())
    with pytest.raises(ValueError, match="unknown region"):
        fig6_9.sample_states(10, "outside", g)


def test_torque_errors_metrics():
    g = torch.Generator().manual_seed(1)
    truth = torch.randn(1000, 4, generator=g, dtype=torch.float64) * torch.tensor([1.0, 10.0, 5.0, 0.01])
    exact = fig6_9.torque_errors(truth.clone(), truth)
    assert exact["rmse"] == 0 and exact["nmse"] == 0
    mean = fig6_9.torque_errors(truth.mean(0).expand_as(truth), truth)
    assert mean["nmse"] == pytest.approx(999 / 1000)  # predicting the mean: nMSE = (n - 1) / n per joint
    assert mean["nmse_per_joint"] == pytest.approx([0.999] * 4)
    off = fig6_9.torque_errors(truth + torch.tensor([0.0, 2.0, 0.0, 0.0]), truth)
    assert off["rmse"] == pytest.approx(1.0) and off["rmse_per_joint"] == pytest.approx([0, 2, 0, 0])


def test_torque_noise_is_5_percent_of_each_joints_range():
    ranges = fig6_9.torque_ranges(0)
    assert ranges.shape == (4,) and bool((ranges > 0).all())
    assert ranges[1] > ranges[2] > ranges[0] > ranges[3]  # shoulder carries most, the wrist roll least
    ref = fig6_9.noise_reference(0.05 * ranges, fig6_9.test_sets(200, torch.Generator().manual_seed(2)))
    assert ref["sigma_per_joint"] == pytest.approx((0.05 * ranges).tolist())
    assert ref["rms"] == pytest.approx(float((0.05 * ranges).pow(2).mean().sqrt()))


# ---------------------------------------------------------------- fig6_10 pieces
def test_spectral_derivatives_of_a_fourier_series():
    n, period = 96, 10.0
    t = torch.arange(n, dtype=torch.float64) * period / n
    w = 2 * math.pi / period
    q = torch.stack([torch.sin(w * t) + 0.3 * torch.cos(3 * w * t), 0.5 + 0 * t], dim=1)  # (n, 2)
    qd, qdd = fig6_10.spectral_derivatives(q, period)
    assert torch.allclose(qd[:, 0], w * torch.cos(w * t) - 0.9 * w * torch.sin(3 * w * t), atol=1e-12)
    assert torch.allclose(qdd[:, 0], -(w**2) * torch.sin(w * t) - 2.7 * w**2 * torch.cos(3 * w * t), atol=1e-12)
    assert qd[:, 1].abs().max() < 1e-13 and qdd[:, 1].abs().max() < 1e-13


def _stand_in_arm():
    # PUMA-like kinematics with an offset last link, so all four joints move the end point (redundant)
    return from_dh(
        [0, 0.4318, 0.0203, 0.2],
        [math.pi / 2, 0, -math.pi / 2, math.pi / 2],
        [0, 0, 0.15005, 0.4318],
        dtype=torch.float64,
    )


def test_ik_path_reaches_targets_and_closes_on_a_closed_curve():
    arm = _stand_in_arm()
    n = 84
    a = -2 * math.pi + 4 * math.pi * torch.arange(n + 1, dtype=torch.float64) / n
    targets = fig6_10.figure_eight(a)
    q = fig6_10.ik_path(
        arm.position,
        lambda x: arm.position_jacobian(x),
        targets,
        torch.tensor([-1.5, 0.3, 0.3, 0.3], dtype=torch.float64),
        stride=4,
    )
    assert (arm.position(q) - targets).abs().max() < 1e-10
    assert (q[-1] - q[0]).abs().max() < 1e-9  # periodic: the nearest-to-rest posture is a function of the target
    # a redundant arm: the path is the constrained minimum, (q - rest) is orthogonal to the self-motion
    jac = arm.position_jacobian(q)
    null = torch.eye(4, dtype=torch.float64) - torch.linalg.pinv(jac) @ jac
    rest = q[0]
    assert (null @ (q - rest)[..., None]).abs().max() < 1e-8


def test_ik_path_errors():
    arm = _stand_in_arm()
    jac = lambda x: arm.position_jacobian(x)  # noqa: E731
    q0 = torch.zeros(4, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        fig6_10.ik_path(arm.position, jac, torch.zeros(5, 2, dtype=torch.float64), q0)
    with pytest.raises(ValueError, match="stride"):
        fig6_10.ik_path(arm.position, jac, torch.zeros(5, 3, dtype=torch.float64), q0, stride=0)
    with pytest.raises(RuntimeError, match="out of reach"):
        fig6_10.ik_path(arm.position, jac, torch.tensor([[3.0, 0.0, 0.0]], dtype=torch.float64), q0, max_iter=30)


def test_recorded_motion_follows_the_figure_eight():
    motion = fig6_10.recorded_motion(2)
    robot = fig6_10.robots()[0]
    assert motion["q"].shape == (84, 4) and motion["closing_gap"] < 1e-10
    assert motion["train"].tolist() == [k % 2 == 0 for k in range(84)]  # alternate train / test
    assert torch.equal(motion["q"][:42], motion["q"][42:])  # the same phases every period
    assert (robot.position(motion["q"]) - motion["x"]).abs().max() < 1e-10
    # velocities: J qd equals the analytic derivative of g(a(t)), a = -2 pi + 4 pi t / T
    a = -2 * math.pi + 4 * math.pi * motion["t"] / fig6_10.PERIOD_S
    da = 4 * math.pi / fig6_10.PERIOD_S
    xd = torch.stack([0.4 * torch.cos(a) * da, 0 * a, -0.2 * torch.sin(a / 2) * da], dim=-1)
    jac = robot.position_jacobian(motion["q"])
    assert (jac @ motion["qd"][..., None])[..., 0].sub(xd).abs().max() < 1e-9
    # accelerations: J qdd + (dJ/dt) qd equals the second derivative (dJ/dt by a central difference along qd)
    xdd = torch.stack([-0.4 * torch.sin(a) * da**2, 0 * a, -0.1 * torch.cos(a / 2) * da**2], dim=-1)
    h = 1e-5
    djac = (
        robot.position_jacobian(motion["q"] + h * motion["qd"])
        - robot.position_jacobian(motion["q"] - h * motion["qd"])
    ) / (2 * h)
    acc = (jac @ motion["qdd"][..., None] + djac @ motion["qd"][..., None])[..., 0]
    assert (acc - xdd).abs().max() < 1e-7


# ---------------------------------------------------------------- the quick runs
@pytest.mark.parametrize("name", NAMES)
def test_quick_run_writes_json_and_png(name, quick, quick_dir):
    assert name in EXPERIMENTS
    record = quick(name)
    on_disk = _strict(quick_dir / f"{name}.json")
    assert on_disk["name"] == name and on_disk["quick"] is True and on_disk["thesis"]["quotes"]
    assert on_disk["results"] == json.loads(json.dumps(record["results"]))
    data = (quick_dir / f"{name}.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    rows = compare(on_disk, {})
    assert rows and all(r["reproduces"] in {"yes", "no", "n/a"} and r["claim"] and r["ours"] for r in rows)


def test_fig6_9a_noise_is_absorbed_with_enough_samples(quick):
    res = quick("fig6_9a")["results"]
    assert res["n_parameters"] == 1831
    ms = res["ms"]
    rmse = [res["curves"][str(m)][0]["interpolation"]["rmse"]["mean"] for m in ms]
    noise = res["noise"]["0.05"]["rms"]
    i = ms.index(1831)
    assert rmse[i] > 10 * rmse[i - 1] and rmse[i] > 10 * rmse[i + 1]  # the interpolation peak at m = P
    assert all(b < a for a, b in zip(rmse[i:], rmse[i + 1 :]))  # and it falls beyond
    assert rmse[ms.index(4 * 1831)] < noise  # 4 P samples: more accurate than the sensor
    assert res["curves"]["1000"][0]["fit_info"][0]["warnings"] == ["UnderdeterminedWarning"]  # m < P: minimum norm
    for m in ms[i + 1 :]:  # extrapolating costs accuracy
        point = res["curves"][str(m)][0]
        assert point["extrapolation"]["rmse"]["mean"] > point["interpolation"]["rmse"]["mean"]


def test_fig6_9b_exact_without_noise_and_error_grows_with_noise(quick):
    res = quick("fig6_9b")["results"]
    levels = res["noise_levels"]
    assert levels[0] == 0.0
    for m in res["ms"]:
        pts = res["curves"][str(m)]
        for t in fig6_9.TEST_SETS:  # noise-free: rigid-body dynamics are in the DBM's span, extrapolation too
            assert pts[0][t]["nmse"]["mean"] < 1e-12, (m, t, pts[0][t]["nmse"])
        assert pts[0]["interpolation"]["max_abs"] < 1e-7  # N m
        for t in fig6_9.TEST_SETS:
            errs = [p[t]["rmse"]["mean"] for p in pts]
            assert all(b > a for a, b in zip(errs, errs[1:])), (t, errs)
        # the same noise draws scaled: LLMS error exactly proportional to the level
        ratio = [pts[i]["interpolation"]["rmse"]["mean"] / lv for i, lv in enumerate(levels) if lv > 0]
        assert max(ratio) == pytest.approx(min(ratio), rel=1e-6)
    sig = res["noise"]["0.05"]["sigma_per_joint"]
    assert sig == pytest.approx([0.05 * r for r in res["torque_range_per_joint"]])


def test_fig6_10_nlms_absorbs_the_tool(quick):
    res = quick("fig6_10")["results"]
    assert res["prior"]["max_abs_on_motion"] < 1e-9  # the prior DBM is exact for the tool-less arm
    assert res["closing_gap_rad"] < 1e-10 and len(res["t"]) == 42 * 2
    assert res["tool_effect_rms"] > 1.0  # a 2.5 kg tool: N m, mostly on joints 2 and 3
    per_joint = res["tool_effect_per_joint_rms"]
    assert per_joint[1] > per_joint[2] > per_joint[0] > per_joint[3]
    assert per_joint[3] < 1e-4  # the tool lies on joint 4's axis (the forearm axis with q5 = q6 = 0)
    for lr in res["learn_rates"]:
        c = res["curves"][str(lr)]
        assert len(c["rmse"]) == 1 + 42  # before and after each of the 2 x 21 training samples
        assert c["rmse"][0] == pytest.approx(res["curves"][str(res["learn_rates"][0])]["rmse"][0])  # same start
        assert c["rmse"][-1] < 0.5 * c["rmse"][0], (lr, c["rmse"])  # NLMS lowers the error
        assert len(c["online"]) == 42
