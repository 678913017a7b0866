"""Joint-offset calibration (kbm_torch.baselines.calibration.OffsetCalibration) on the simulated Panda:
registration, then the offsets, the base and the tool point."""

import math

import pytest
import torch

from kbm_torch.baselines.calibration import DHCalibration, OffsetCalibration
from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
from kbm_torch.calibration import RealRobot, register
from kbm_torch.robots import panda

F64 = torch.float64
pytest.importorskip("scipy")


def calibrate(cls, real, q, x):
    """Register the nominal, then calibrate from that start (base = frame, tool point = flange + marker)."""
    reg = register(real.nominal, q, x)
    tool = real.nominal_dh["tool"]
    start = dict(base=reg.base @ real.nominal_dh["base"], tool=tool[:3, :3] @ reg.marker + tool[:3, 3])
    table = {k: real.nominal_dh[k] for k in ("a", "alpha", "d", "offset", "convention")}
    return cls(table, fit_base=True, fit_tool=True, **start).fit(q, x)


@pytest.fixture(scope="module")
def arm():
    return panda(dtype=F64)


def test_offsets_frame_and_marker_are_recovered_exactly(arm):
    real = RealRobot(
        arm,
        PANDA_MODIFIED_DH,
        generator=torch.Generator().manual_seed(0),
        length_std=0.0,
        angle_std=0.0,
        offset_std=math.radians(0.5),
        noise_std=0.0,
        outlier_fraction=0.0,
    )
    q = real.sample(60)
    model = calibrate(OffsetCalibration, real, q, real.measure(q))
    assert model.parameter_names()[:7] == [f"offset[{j}]" for j in range(7)] and len(model.parameter_names()) == 16
    # the base rotation about z duplicates offset[0], the tool point turned about z_7 offset[6]
    # (identifiability): compare the predictions, and the other offsets
    test = real.sample(200, "outside")
    assert float((model.predict(test) - real.true_position(test)).norm(dim=-1).max()) < 1e-9
    offsets = real.true_dh["offset"] - real.nominal_dh["offset"]
    torch.testing.assert_close(model.parameters_["offset"][1:6], offsets[1:6], atol=1e-9, rtol=0)
    for key in ("a", "alpha", "d"):  # stay nominal
        assert torch.equal(model.parameters_[key], real.nominal_dh[key])
    assert model.params_["identifiability"]["rank"] == 14  # 16 unknowns, two duplicates


def test_length_errors_stay_in_the_offset_model_but_not_in_the_full_calibration(arm):
    real = RealRobot(
        arm,
        PANDA_MODIFIED_DH,
        generator=torch.Generator().manual_seed(1),
        length_std=1e-3,
        angle_std=math.radians(0.3),
        offset_std=math.radians(0.5),
        noise_std=0.0,
        outlier_fraction=0.0,
    )
    q = real.sample(200)
    x = real.measure(q)
    test = real.sample(300)
    errors = {}
    for cls in (OffsetCalibration, DHCalibration):
        model = calibrate(cls, real, q, x)
        errors[cls.__name__] = float((model.predict(test) - real.true_position(test)).norm(dim=-1).mean())
    assert errors["DHCalibration"] < 1e-8  # noise-free, exact geometric model class
    assert errors["OffsetCalibration"] > 2e-4  # the lengths and twists are not in its model


def test_offset_calibration_checks_its_input():
    model = OffsetCalibration("panda")
    with pytest.raises(ValueError, match=r"shape \(n, 7\)"):
        model.fit(torch.zeros(10, 6, dtype=F64), torch.zeros(10, 3, dtype=F64))
