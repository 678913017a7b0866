"""Samplers of thesis ch. 6.1 (eq. 6.2, 6.5), box sampling and joint noise (eq. 6.4)."""

import math

import pytest
import torch

from kbm_torch.data import joint_noise, sample_extra, sample_intra, sample_uniform
from kbm_torch.robots import thesis_arm

DTYPES = [torch.float32, torch.float64]


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("dtype", DTYPES)
def test_intra_box(dtype):
    delta = math.radians(30)
    theta = sample_intra(20000, 6, delta, generator=gen(), dtype=dtype)
    assert theta.shape == (20000, 6) and theta.dtype == dtype
    assert bool((theta.abs() <= delta).all())
    # fills the box: extremes near +-delta, mean ~0, variance of U(-d, d) = d^2 / 3
    assert theta.max() > 0.99 * delta and theta.min() < -0.99 * delta
    assert theta.mean(0).abs().max() < 0.02 * delta
    torch.testing.assert_close(
        theta.var(0).double(), torch.full((6,), delta**2 / 3, dtype=torch.float64), atol=0, rtol=0.05
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_extra_region_eq_6_5(dtype):
    delta, dof, n = 0.3, 6, 30000
    theta = sample_extra(n, dof, delta, generator=gen(1), dtype=dtype)
    assert theta.shape == (n, dof) and theta.dtype == dtype
    mag = theta.abs()
    outer = (mag > delta) & (mag <= 3 * delta)
    assert bool((outer.sum(1) == 1).all())  # exactly one joint in delta < |theta_i| <= 3 delta
    assert bool((mag[~outer] <= delta).all())  # all others inside the training box
    # uniform over the union: each joint is the outer one ~n/dof times, |theta_i| ~ U(delta, 3 delta), both signs
    counts = outer.sum(0).double()
    assert bool(((counts - n / dof).abs() < 5 * math.sqrt(n / dof)).all())
    assert abs(float(mag[outer].double().mean()) - 2 * delta) < 0.02 * delta
    assert abs(float((theta[outer] > 0).double().mean()) - 0.5) < 0.02
    inner = theta[~outer].double()
    assert abs(float(inner.var()) - delta**2 / 3) < 0.05 * delta**2 / 3


@pytest.mark.parametrize("sampler", [sample_intra, sample_extra])
def test_seeded_reproducibility(sampler):
    a = sampler(100, 4, 0.5, generator=gen(7))
    b = sampler(100, 4, 0.5, generator=gen(7))
    c = sampler(100, 4, 0.5, generator=gen(8))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_sample_uniform_joint_limits():
    robot = thesis_arm(3, dtype=torch.float64)
    low, high = torch.tensor([-1.0, 0.0, 2.0], dtype=torch.float64), torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)
    theta = sample_uniform(5000, low, high, generator=gen(2))
    assert theta.shape == (5000, 3) and theta.dtype == torch.float64
    assert bool(((theta >= low) & (theta <= high)).all())
    assert bool((theta[:, 2] == 2.0).all())
    assert theta[:, 0].min() < -0.99 and theta[:, 0].max() > 0.99
    limits = sample_uniform(100, robot.joint_limits[:, 0], robot.joint_limits[:, 1], generator=gen(3))
    assert bool((limits.abs() <= math.pi).all())
    assert torch.equal(
        sample_uniform(10, [0.0, 1.0], [1.0, 2.0], generator=gen(4)),
        sample_uniform(10, [0.0, 1.0], [1.0, 2.0], generator=gen(4)),
    )
    assert sample_uniform(3, [0.0], [1.0], dtype=torch.float64).dtype == torch.float64


@pytest.mark.parametrize("batch", [(), (10,), (4, 5)])
def test_noise_shape_and_new_tensor(batch):
    theta = torch.rand(*batch, 6, generator=gen(5), dtype=torch.float64)
    noisy = joint_noise(theta, 0.0, generator=gen(6))
    assert noisy.shape == theta.shape and noisy.dtype == theta.dtype
    assert torch.equal(noisy, theta) and noisy is not theta
    assert not torch.equal(joint_noise(theta, 0.01, generator=gen(6)), theta)


@pytest.mark.parametrize("dtype", DTYPES)
def test_noise_statistics(dtype):
    theta = torch.ones(50000, 3, dtype=dtype)
    sigma = math.radians(2)
    e = joint_noise(theta, sigma, generator=gen(9)) - theta
    torch.testing.assert_close(e.double().std(0), torch.full((3,), sigma, dtype=torch.float64), atol=0, rtol=0.02)
    assert float(e.double().mean(0).abs().max()) < 5 * sigma / math.sqrt(50000)
    per_joint = torch.tensor([0.0, 0.01, 0.1], dtype=dtype)
    e = joint_noise(theta, per_joint, generator=gen(10)) - theta
    assert bool((e[:, 0] == 0).all())
    torch.testing.assert_close(e[:, 1:].double().std(0), per_joint[1:].double(), atol=0, rtol=0.02)
    assert torch.equal(
        joint_noise(theta, per_joint, generator=gen(10)), joint_noise(theta, per_joint, generator=gen(10))
    )


def test_sampler_argument_errors():
    with pytest.raises(ValueError, match=r"expected n as an int >= 0, got -1"):
        sample_intra(-1, 3, 0.1)
    with pytest.raises(ValueError, match=r"expected n as an int >= 0, got 2.5"):
        sample_extra(2.5, 3, 0.1)
    with pytest.raises(ValueError, match=r"expected dof as an int >= 1, got 0"):
        sample_intra(5, 0, 0.1)
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"expected delta > 0 and finite"):
            sample_extra(5, 3, bad)
    with pytest.raises(
        ValueError, match=r"expected low <= high for every joint, but high < low at joint index\(es\) \[1\]"
    ):
        sample_uniform(5, [0.0, 1.0], [1.0, 0.5])
    with pytest.raises(ValueError, match=r"expected low and high of one shape \(dof,\)"):
        sample_uniform(5, [0.0, 1.0], [1.0])
    with pytest.raises(ValueError, match=r"low contains 1 non-finite"):
        sample_uniform(5, [float("nan")], [1.0])
    assert sample_intra(0, 3, 0.1).shape == (0, 3)


def test_noise_argument_errors():
    theta = torch.zeros(4, 3)
    with pytest.raises(ValueError, match=r"expected sigma >= 0"):
        joint_noise(theta, -0.1)
    with pytest.raises(ValueError, match=r"expected sigma as a scalar or of shape \(3,\)"):
        joint_noise(theta, [0.1, 0.2])
    with pytest.raises(ValueError, match=r"sigma contains 1 non-finite"):
        joint_noise(theta, float("nan"))
    with pytest.raises(ValueError, match=r"theta contains 1 non-finite"):
        joint_noise(torch.tensor([[0.0, float("inf"), 0.0]]), 0.1)
