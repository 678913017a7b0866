"""Jacobians by the product rule (eq. 5.10): vs autograd, finite differences and the robot."""

import copy
import math

import pytest
import torch

from kbm_torch.data import sample_extra, sample_intra
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.robots import thesis_arm

F64 = torch.float64
DELTA = math.radians(45)


@pytest.fixture(scope="module")
def arm():
    return thesis_arm(6, dtype=F64)


@pytest.fixture(scope="module")
def exact(arm):
    model = ComposedKBM(6, (2, 2, 2), dtype=F64)
    return model.fit_independent(arm, 3**2 + 6, delta=DELTA, generator=torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def perturbed(exact):
    # parts that are not exact rotations: the projection's derivative matters
    model = ComposedKBM(6, (2, 2, 2), dtype=F64)
    model.load_state_dict(exact.state_dict())
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parts:
            p.control_points.add_(0.05 * torch.randn(p.control_points.shape, generator=g, dtype=F64))
        model.gauge_left[1] = exact.pose(torch.full((6,), 0.3, dtype=F64))  # a non-trivial gauge as well
    return model


def angles(n, seed=2):
    return sample_extra(n, 6, DELTA, generator=torch.Generator().manual_seed(seed), dtype=F64)


def test_matches_the_robot_jacobian(arm, exact):
    theta = angles(200)
    assert (exact.jacobian(theta) - arm.position_jacobian(theta)).abs().max() < 1e-9
    assert (exact.pose_jacobian(theta) - arm.pose_jacobian(theta)).abs().max() < 1e-9


@pytest.mark.parametrize("which", ["exact", "perturbed"])
def test_matches_autograd_of_position(which, exact, perturbed):
    model = exact if which == "exact" else perturbed
    theta = angles(20)
    auto = torch.stack([torch.autograd.functional.jacobian(model.position, t) for t in theta])  # (20, 3, 6)
    assert (model.jacobian(theta) - auto).abs().max() < 1e-11


def test_matches_jacrev_and_jacfwd(perturbed):
    theta = angles(1)[0]
    jac = perturbed.jacobian(theta)
    assert torch.allclose(torch.func.jacrev(perturbed.position)(theta), jac, atol=1e-11)
    assert torch.allclose(torch.func.jacfwd(perturbed.position)(theta), jac, atol=1e-11)


@pytest.mark.parametrize("which", ["exact", "perturbed"])
def test_matches_central_differences(which, exact, perturbed):
    model = exact if which == "exact" else perturbed
    theta = angles(10)
    h = 1e-6
    eye = h * torch.eye(6, dtype=F64)
    fd = (model.position(theta[:, None] + eye) - model.position(theta[:, None] - eye)) / (2 * h)  # (10, 6, 3)
    assert (model.jacobian(theta) - fd.transpose(-1, -2)).abs().max() < 1e-8


def test_perturbed_parts_are_not_rotations(perturbed):
    # so the tests above check the derivative of the projection too, not only the product rule
    theta = angles(10)
    raw = []
    for p, sl in zip(perturbed.parts, perturbed.slices):
        f = p.predict(theta[:, sl]).reshape(-1, 3, 4)
        raw.append(torch.cat((f, torch.tensor([0.0, 0, 0, 1], dtype=F64).expand(10, 1, 4)), 1))
    proj = perturbed.part_poses(theta)
    assert max(float((a - b).abs().max()) for a, b in zip(raw, proj)) > 1e-3  # not rotations any more


def test_pose_jacobian_angular_part_matches_finite_differences(perturbed):
    theta = angles(5)
    h = 1e-6
    eye = h * torch.eye(6, dtype=F64)
    r = perturbed.pose(theta)[..., :3, :3]  # (5, 3, 3)
    dr = (perturbed.pose(theta[:, None] + eye)[..., :3, :3] - perturbed.pose(theta[:, None] - eye)[..., :3, :3]) / (
        2 * h
    )
    w = dr @ r[:, None].transpose(-1, -2)  # (5, 6, 3, 3), skew
    omega = torch.stack((w[..., 2, 1], w[..., 0, 2], w[..., 1, 0]), -1).transpose(-1, -2)  # (5, 3, 6)
    assert (perturbed.pose_jacobian(theta)[:, 3:] - omega).abs().max() < 1e-8


def test_gradcheck_of_position(perturbed):
    theta = angles(3).requires_grad_()
    assert torch.autograd.gradcheck(perturbed.position, (theta,))


def test_float32_jacobian_close_to_float64(exact):
    model = copy.deepcopy(exact).to(torch.float32)
    theta = sample_intra(50, 6, DELTA, generator=torch.Generator().manual_seed(3), dtype=F64)
    assert model.jacobian(theta.float()).dtype == torch.float32
    assert (model.jacobian(theta.float()).double() - exact.jacobian(theta)).abs().max() < 1e-4
