"""KBM_NOTES §1: revolute serial chains lie exactly in the KBM function space."""

import math

import pytest
import torch

from kbm_torch import KBM
from kbm_torch.data import sample_intra
from kbm_torch.robots import thesis_arm

F64 = torch.float64


@pytest.fixture(scope="module")
def arm():
    return thesis_arm(6, dtype=F64)


@pytest.fixture(scope="module")
def train(arm):
    g = torch.Generator().manual_seed(0)
    theta = sample_intra(3 * 3**6, 6, math.radians(45), generator=g, dtype=F64)
    return theta, arm.pose(theta)


@pytest.fixture(scope="module")
def far(arm):
    g = torch.Generator().manual_seed(1)
    return sample_intra(3000, 6, math.radians(160), generator=g, dtype=F64)


def test_positions_exact_far_outside_training_box(arm, train, far):
    theta, pose = train
    model = KBM(6, 3, dtype=F64).fit(theta, pose[..., :3, 3])
    assert model.fit_info_.method == "cholesky"
    err = (model.predict(far) - arm.position(far)).abs().max()
    assert err < 1e-6


def test_rotation_entries_exact(arm, train, far):
    theta, pose = train
    model = KBM(6, 9, dtype=F64).fit(theta, pose[..., :3, :3].reshape(-1, 9))
    err = (model.predict(far) - arm.pose(far)[..., :3, :3].reshape(-1, 9)).abs().max()
    assert err < 1e-6


def test_pose_model_gives_proper_se3(arm, train, far):
    theta, pose = train
    model = KBM(6, 12, dtype=F64).fit(theta, pose[..., :3, :].reshape(-1, 12))
    pred = model.pose(far)
    torch.testing.assert_close(pred, arm.pose(far), atol=1e-6, rtol=0)
    r = pred[..., :3, :3]
    torch.testing.assert_close(r @ r.transpose(-1, -2), torch.eye(3, dtype=F64).expand_as(r), atol=1e-12, rtol=0)
    assert torch.allclose(torch.linalg.det(r), torch.ones(r.shape[0], dtype=F64))


def test_spline_variant_exact_on_full_circle(arm):
    g = torch.Generator().manual_seed(2)
    theta = sample_intra(3 * 3**6, 6, math.pi, generator=g, dtype=F64)
    test = sample_intra(3000, 6, math.pi, generator=g, dtype=F64)
    model = KBM(6, 3, variant="spline", dtype=F64).fit(theta, arm.position(theta))
    assert (model.predict(test) - arm.position(test)).abs().max() < 1e-9


@pytest.mark.parametrize("alpha", [0.3, math.pi / 4, 1.2])
def test_lstsq_prediction_does_not_depend_on_alpha(alpha, train, far):
    theta, pose = train
    ref = KBM(6, 3, dtype=F64).fit(theta[:800], pose[:800, :3, 3])
    other = KBM(6, 3, alpha=alpha, dtype=F64).fit(theta[:800], pose[:800, :3, 3])
    torch.testing.assert_close(other.predict(far[:100]), ref.predict(far[:100]), atol=1e-7, rtol=0)


def test_init_from_robot_is_exact(arm, far):
    model = KBM(6, 3, dtype=F64).init_from(arm.position)
    assert (model.predict(far) - arm.position(far)).abs().max() < 1e-10


def test_jacobian_of_exact_model_is_robot_linear_jacobian(arm, train, far):
    theta, pose = train
    model = KBM(6, 3, dtype=F64).fit(theta, pose[..., :3, 3])
    pts = far[:50]
    torch.testing.assert_close(model.jacobian(pts), arm.position_jacobian(pts), atol=1e-6, rtol=0)


def test_panda_pose_exact_from_samples_within_joint_limits():
    """A real 7-dof URDF arm (example-robot-data's Panda): learned from samples inside its joint
    limits, the 12-output KBM reproduces the full pose on the whole circle."""
    from kbm_torch.data import sample_uniform
    from kbm_torch.robots import panda
    from kbm_torch.transforms import pose_to_features

    try:
        robot = panda(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data not installed")
    g = torch.Generator().manual_seed(3)
    lim = robot.joint_limits
    theta = sample_uniform(2 * 3**7, lim[:, 0], lim[:, 1], generator=g, dtype=F64)
    model = KBM(7, 12, dtype=F64).fit(theta, pose_to_features(robot.pose(theta)))
    test = sample_intra(500, 7, math.pi, generator=g, dtype=F64)
    assert (model.predict(test) - pose_to_features(robot.pose(test))).abs().max() < 1e-8
    torch.testing.assert_close(
        model.jacobian(test[:20])[:, [3, 7, 11]], robot.position_jacobian(test[:20]), atol=1e-8, rtol=0
    )


@pytest.mark.parametrize("variant", ["bezier", "spline"])
def test_exact_at_plus_minus_pi(arm, train, variant):
    """The thesis's tan(theta/2) parameter blows up at +-pi; the trig form used here does not."""
    theta, pose = train
    model = KBM(6, 3, variant=variant, dtype=F64).fit(theta, pose[..., :3, 3])
    corners = torch.tensor([[math.pi] * 6, [-math.pi] * 6, [math.pi, -math.pi] * 3], dtype=F64)
    pred = model.predict(corners)
    assert torch.isfinite(pred).all()
    assert (pred - arm.position(corners)).abs().max() < 1e-6
