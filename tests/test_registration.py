"""kbm_torch.calibration.register: the tracker frame and the marker offset from nominal FK and measured
positions, exact on noiseless data, at the noise level with noise, robust to mislabelled samples."""

import math

import pytest
import torch

from kbm_torch.calibration import kabsch, register
from kbm_torch.exceptions import FitStatus
from kbm_torch.robots import from_dh
from kbm_torch.transforms import so3_exp

F64 = torch.float64


def arm():
    return from_dh(
        [0.0, 0.3, 0.25, 0.0, 0.0, 0.0],
        [math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2, 0.0],
        [0.33, 0.0, 0.0, 0.3, 0.0, 0.08],
        dtype=F64,
    )


def setup(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    theta = (2 * torch.rand(n, 6, generator=g, dtype=F64) - 1) * 2.0
    base = torch.eye(4, dtype=F64)
    base[:3, :3] = so3_exp(torch.tensor([0.4, -1.1, 2.0], dtype=F64))
    base[:3, 3] = torch.tensor([2.1, -0.7, 0.9], dtype=F64)
    marker = torch.tensor([0.03, -0.01, 0.06], dtype=F64)
    robot = arm()
    seen = (base @ robot.pose(theta) @ torch.cat([marker, torch.ones(1, dtype=F64)]))[:, :3]
    return robot, theta, base, marker, seen, g


def test_kabsch_recovers_a_rigid_transform():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(20, 3, generator=g, dtype=F64)
    r = so3_exp(torch.tensor([2.5, 0.3, -0.4], dtype=F64))
    t = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    r_hat, t_hat = kabsch(src, src @ r.T + t)
    assert float((r_hat - r).abs().max()) < 1e-13 and float((t_hat - t).abs().max()) < 1e-13
    assert float(torch.linalg.det(r_hat)) == pytest.approx(1.0)


def test_noiseless_registration_is_exact():
    robot, theta, base, marker, seen, _ = setup(60)
    reg = register(robot, theta, seen)
    assert reg.status == FitStatus.CONVERGED
    assert float((reg.base - base).abs().max()) < 1e-10 and float((reg.marker - marker).abs().max()) < 1e-10
    assert reg.rms < 1e-10
    assert float((reg.apply(robot.pose(theta)) - seen).abs().max()) < 1e-10


def test_with_noise_the_residual_is_the_noise_and_the_unknowns_are_close():
    robot, theta, base, marker, seen, g = setup(300)
    sigma = 0.5e-3  # 0.5 mm per axis
    noisy = seen + sigma * torch.randn(seen.shape, generator=g, dtype=F64)
    reg = register(robot, theta, noisy)
    assert reg.rms == pytest.approx(sigma * math.sqrt(3), rel=0.15)  # RMS distance of 3-D noise
    # 300 samples: the 9 unknowns are known to ~sigma / sqrt(300) * (lever arm factor)
    assert float((reg.base[:3, 3] - base[:3, 3]).abs().max()) < 5 * sigma
    assert float((reg.marker - marker).abs().max()) < 5 * sigma


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_mislabelled_samples_do_not_bias_a_robust_registration(loss):
    robot, theta, base, marker, seen, g = setup(200, seed=2)
    sigma = 0.3e-3
    noisy = seen + sigma * torch.randn(seen.shape, generator=g, dtype=F64)
    bad = torch.arange(0, 200, 20)  # 5 % of the samples swapped with others (mislabelled frames)
    noisy[bad] = noisy[bad.flip(0)] + 0.0
    plain = register(robot, theta, noisy)
    robust = register(robot, theta, noisy, loss=loss)
    err = lambda r: float((r.apply(robot.pose(theta)) - seen).norm(dim=-1).max())
    assert err(robust) < 3 * sigma * math.sqrt(3)  # the clean truth, recovered to the noise
    assert err(plain) > 5 * err(robust)  # where least squares is pulled off
    if loss == "tukey":
        assert bool((robust.weights[bad] == 0).all())  # rejected
    else:
        assert float(robust.weights[bad].max()) < 0.05  # Huber: weight c / |r| of decimetre errors


def test_outliers_a_few_sigma_off_are_rejected_by_tukey():
    """4 mm errors at 0.5 mm noise (8 sigma per axis): the noise scale must be the per-axis sigma (the
    median distance / 1.5382), or the threshold would sit above the outliers."""
    robot, theta, base, marker, seen, g = setup(300, seed=4)
    sigma = 0.5e-3
    noisy = seen + sigma * torch.randn(seen.shape, generator=g, dtype=F64)
    bad = torch.arange(0, 300, 10)  # 10 %
    direction = torch.randn(bad.numel(), 3, generator=g, dtype=F64)
    noisy[bad] += 4e-3 * direction / direction.norm(dim=-1, keepdim=True)
    reg = register(robot, theta, noisy, loss="tukey")
    assert bool((reg.weights[bad] < 0.5).all())
    assert reg.rms == pytest.approx(sigma * math.sqrt(3), rel=0.2)  # the inliers' noise


def test_a_given_loss_scale_at_the_noise_level_works():
    robot, theta, base, marker, seen, g = setup(100, seed=5)
    noisy = seen + 0.5e-3 * torch.randn(seen.shape, generator=g, dtype=F64)
    reg = register(robot, theta, noisy, loss="tukey", loss_scale=0.5e-3)  # a 6 cm marker: far from the start
    assert float((reg.marker - marker).abs().max()) < 3e-3
    with pytest.raises(ValueError, match="raise loss_scale"):
        register(robot, theta, noisy + 1.0 * (torch.arange(100)[:, None] % 2), loss="tukey", loss_scale=1e-9)


def test_a_far_marker_converges_from_the_alternating_start():
    robot, theta, base, _, _, _ = setup(80, seed=6)
    marker = torch.tensor([0.6, -0.5, 0.8], dtype=F64)  # 1.1 m from the flange
    seen = (base @ robot.pose(theta) @ torch.cat([marker, torch.ones(1, dtype=F64)]))[:, :3]
    reg = register(robot, theta, seen)
    assert reg.status == FitStatus.CONVERGED and reg.rms < 1e-10
    assert float((reg.marker - marker).abs().max()) < 1e-10


def test_without_the_marker_needs_positions_only():
    robot, theta, base, _, _, _ = setup(30)
    seen = (robot.position(theta) @ base[:3, :3].T) + base[:3, 3]

    class PositionsOnly:
        def position(self, t):
            return robot.position(t)

    reg = register(PositionsOnly(), theta, seen, marker=False)
    assert float((reg.base - base).abs().max()) < 1e-10 and bool((reg.marker == 0).all())


def test_clear_errors():
    robot, theta, base, marker, seen, _ = setup(30)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        register(robot, theta, seen[:, :2])
    with pytest.raises(ValueError, match="one row per measurement"):
        register(robot, theta[:10], seen)
    bad = seen.clone()
    bad[3, 1] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        register(robot, theta, bad)
    with pytest.raises(ValueError, match="at least 6"):
        register(robot, theta[:5], seen[:5])
    # one fixed orientation: the marker offset cannot be told from the translation
    one_joint = theta.clone()
    one_joint[:, 1:] = 0.3
    one_joint[:, 0] = 0.0
    with pytest.raises(ValueError, match="do not determine"):  # one pose repeated: nothing to align
        register(robot, one_joint, seen)
    with pytest.raises(ValueError, match="collinear"):
        register(robot, one_joint, seen, marker=False)
    with pytest.raises(ValueError, match="loss"):
        register(robot, theta, seen, loss="l1")


def test_a_marker_offset_that_orientations_do_not_determine_is_refused():
    """With one end-effector orientation, a marker offset and a translation of the frame are the same thing."""
    g = torch.Generator().manual_seed(3)
    positions = torch.randn(40, 3, generator=g, dtype=F64)

    class Gantry:  # a pure translation stage: every pose has the same orientation
        def pose(self, t):
            out = torch.eye(4, dtype=F64).repeat(t.shape[0], 1, 1)
            out[:, :3, 3] = t
            return out

    with pytest.raises(ValueError, match="orientations that vary"):
        register(Gantry(), positions, positions + 0.1)
    reg = register(Gantry(), positions, positions + 0.1, marker=False)  # the frame alone is determined
    assert float((reg.base[:3, 3] - 0.1).abs().max()) < 1e-12
