"""DH calibration: recovery of the truth from noise-free data, robustness to joint noise, identifiability."""

import math

import pytest
import torch

from kbm_torch.baselines import PANDA_MODIFIED_DH, DHCalibration, dh_positions, perturbed
from kbm_torch.data import joint_noise, sample_extra, sample_intra
from kbm_torch.robots import from_dh, panda, thesis_arm

pytest.importorskip("scipy")

KEYS = ("a", "alpha", "d", "offset")
DELTA = math.radians(45)


def setup(dof=6, seed=0):
    """Datasheet = the thesis arm; the real robot differs by ~5 mm / ~1 deg per parameter."""
    nominal = thesis_arm(dof, dtype=torch.float64)
    truth = perturbed(nominal.dh, 0.005, math.radians(1), generator=torch.Generator().manual_seed(seed))
    robot = from_dh(*(truth[k] for k in KEYS), dtype=torch.float64)
    return nominal, truth, robot


def test_recovers_the_truth_from_noise_free_data():
    nominal, truth, robot = setup()
    g = torch.Generator().manual_seed(1)
    theta = sample_intra(200, 6, DELTA, generator=g, dtype=torch.float64)
    model = DHCalibration(nominal).fit(theta, robot.position(theta))
    test = sample_extra(500, 6, DELTA, generator=g, dtype=torch.float64)  # also outside the training box
    assert float((model.predict(test) - robot.position(test)).norm(dim=-1).max()) < 1e-9
    assert float((model.nominal_positions(test) - robot.position(test)).norm(dim=-1).mean()) > 1e-2
    ident = model.params_["identifiability"]
    # the last twist never moves the end effector: the only unidentifiable parameter, kept at nominal
    assert ident["rank"] == ident["n_parameters"] - 1 == 23
    assert list(ident["unidentifiable_directions"][0]) == ["alpha[5]"]
    assert float(model.parameters_["alpha"][5]) == pytest.approx(math.pi / 2, abs=1e-12)
    for k in KEYS:
        err = (model.parameters_[k] - truth[k]).abs()
        if k == "alpha":
            err = err[:5]
        assert float(err.max()) < 1e-9, (k, err)


def test_base_and_tool_redundancies_are_reported_and_harmless():
    nominal, truth, robot = setup(dof=4, seed=2)
    g = torch.Generator().manual_seed(3)
    base = torch.eye(4, dtype=torch.float64)
    base[:3, 3] = torch.tensor([0.004, -0.003, 0.002], dtype=torch.float64)
    tool = torch.tensor([0.003, 0.002, 0.004], dtype=torch.float64)
    theta = sample_intra(150, 4, DELTA, generator=g, dtype=torch.float64)
    x = dh_positions(theta, *(truth[k] for k in KEYS), base=base, tool=tool)
    model = DHCalibration(nominal, fit_base=True, fit_tool=True).fit(theta, x)
    test = sample_extra(300, 4, DELTA, generator=g, dtype=torch.float64)
    ref = dh_positions(test, *(truth[k] for k in KEYS), base=base, tool=tool)
    assert float((model.predict(test) - ref).norm(dim=-1).max()) < 1e-9
    ident = model.params_["identifiability"]
    assert ident["n_parameters"] == 16 + 6 + 3
    assert ident["rank"] == ident["n_parameters"] - 6  # d_1, offset_1 ~ base z; 4 last-link ~ tool
    involved = set().union(*ident["unidentifiable_directions"])
    assert {"d[0]", "base_t[z]", "offset[0]", "base_r[z]", "alpha[3]", "tool[x]"} <= involved


def test_beats_the_nominal_model_with_joint_noise():
    nominal, _, robot = setup(seed=4)
    g = torch.Generator().manual_seed(5)
    theta = sample_intra(729, 6, DELTA, generator=g, dtype=torch.float64)
    x = robot.position(joint_noise(theta, math.radians(2), generator=g))
    model = DHCalibration(nominal).fit(theta, x)
    test = sample_intra(1000, 6, DELTA, generator=g, dtype=torch.float64)
    calibrated = float((model.predict(test) - robot.position(test)).norm(dim=-1).mean())
    uncalibrated = float((model.nominal_positions(test) - robot.position(test)).norm(dim=-1).mean())
    assert calibrated < 0.25 * uncalibrated
    assert model.params_["rms_position_error_m"] < model.params_["nominal_rms_position_error_m"]


def test_panda_modified_dh():
    try:
        urdf = panda(dtype=torch.float64)
    except FileNotFoundError:
        pytest.skip("example-robot-data is not installed")
    g = torch.Generator().manual_seed(6)
    truth = perturbed(PANDA_MODIFIED_DH, 0.005, math.radians(1), generator=g)
    lo, hi = urdf.joint_limits[:, 0], urdf.joint_limits[:, 1]
    theta = lo + (hi - lo) * torch.rand(300, 7, generator=g, dtype=torch.float64)
    tool = torch.tensor(PANDA_MODIFIED_DH["tool"], dtype=torch.float64)
    x = dh_positions(theta, *(truth[k] for k in KEYS), convention="modified", tool=tool)
    model = DHCalibration("panda").fit(theta, x)
    assert model.convention == "modified"
    test = lo + (hi - lo) * torch.rand(300, 7, generator=g, dtype=torch.float64)
    ref = dh_positions(test, *(truth[k] for k in KEYS), convention="modified", tool=tool)
    assert float((model.predict(test) - ref).norm(dim=-1).max()) < 1e-9
    # the nominal model is the URDF robot itself
    torch.testing.assert_close(model.nominal_positions(test), urdf.position(test), rtol=0, atol=1e-12)


def test_clear_errors():
    nominal, _, robot = setup(dof=2)
    theta = sample_intra(20, 2, DELTA, dtype=torch.float64)
    model = DHCalibration(nominal)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        model.fit(theta, robot.position(theta)[:, :2])
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        model.fit(torch.cat((theta, theta), 1), robot.position(theta))
    with pytest.raises(ValueError, match="robot.dh is None"):
        DHCalibration(panda(dtype=torch.float64))
    with pytest.raises(ValueError, match="rotation matrix"):
        DHCalibration(nominal, base=2 * torch.eye(4))
    with pytest.raises(ValueError, match="residuals"):
        DHCalibration(nominal, prior_weight=0.0).fit(theta[:2], robot.position(theta[:2]))


def test_a_dh_from_robot_dict_with_its_4x4_tool():
    from kbm_torch.robots import dh_from_robot

    tool = torch.eye(4, dtype=torch.float64)
    tool[:3, :3] = torch.linalg.matrix_exp(
        torch.tensor([[0.0, -0.3, 0.2], [0.3, 0.0, -0.1], [-0.2, 0.1, 0.0]], dtype=torch.float64)
    )
    tool[:3, 3] = torch.tensor([0.05, 0.02, 0.1])
    robot = from_dh(
        [0.1, 0.2, 0.15], [1.0, -0.5, 0.3], [0.1, 0.0, 0.05], [0.1, 0.2, 0.3], tool=tool, dtype=torch.float64
    )
    model = DHCalibration(dh_from_robot(robot))  # tool (4, 4): its point [:3, 3] in the flange frame
    theta = sample_intra(20, 3, DELTA, dtype=torch.float64)
    assert float((model.nominal_positions(theta) - robot.position(theta)).abs().max()) < 1e-12


def test_a_dict_nominal_with_a_prismatic_joint_is_refused():
    from kbm_torch.robots import dh_from_robot

    kinds = ["revolute", "prismatic", "revolute"]
    robot = from_dh([0.1, 0.0, 0.2], [1.0, -0.5, 0.3], [0.1, 0.1, 0.05], joint_types=kinds, dtype=torch.float64)
    params = dh_from_robot(robot)
    params["tool"] = params["tool"][:3, 3]
    with pytest.raises(ValueError, match="revolute joints only, but nominal joint_types"):
        DHCalibration(params)


def test_fixed_frame_keys_may_be_any_integer_type():
    import numpy as np

    shift = torch.eye(4, dtype=torch.float64)
    shift[:3, 3] = torch.tensor([0.0, 0.05, 0.02])
    base = {"a": [0.1, 0.2], "alpha": [0.3, 0.0], "d": [0.0, 0.1]}
    model = DHCalibration({**base, "fixed": {np.int64(0): shift}})
    robot = from_dh(base["a"], base["alpha"], base["d"], fixed={0: shift}, dtype=torch.float64)
    theta = sample_intra(20, 2, DELTA, dtype=torch.float64)
    assert float((model.nominal_positions(theta) - robot.position(theta)).abs().max()) < 1e-12
    with pytest.raises(ValueError, match="0-based DH rows"):
        DHCalibration({**base, "fixed": {1.0: shift}})
