"""HalfAngleKBM: exact quaternions (and positions) of revolute chains, the sign rule, Jacobians, errors."""

import math

import pytest
import torch

from kbm_torch import HalfAngleKBM, NotFittedError
from kbm_torch.basis import half_angle_grid
from kbm_torch.kinematics import KinematicsModel
from kbm_torch.models import consistent_quaternion_signs
from kbm_torch.robots import from_dh
from kbm_torch.transforms import matrix_to_quaternion, quaternion_distance, twist_jacobian

F64 = torch.float64
EXACT = 1e-9


def _random_6r():
    gen = torch.Generator().manual_seed(1234)
    a = torch.rand(6, generator=gen, dtype=F64) * 0.4 - 0.1
    alpha = (torch.rand(6, generator=gen, dtype=F64) * 2 - 1) * math.pi
    d = torch.rand(6, generator=gen, dtype=F64) * 0.3 - 0.1
    offset = (torch.rand(6, generator=gen, dtype=F64) * 2 - 1) * math.pi
    return from_dh(a.tolist(), alpha.tolist(), d.tolist(), offset.tolist(), dtype=F64)


def _panda():
    from kbm_torch.robots import panda

    try:
        return panda(dtype=F64)
    except FileNotFoundError:
        pytest.skip("example-robot-data (the Panda URDF) is not installed")


@pytest.fixture(scope="module", params=["random_6r", "panda"])
def robot(request):
    return _random_6r() if request.param == "random_6r" else _panda()


@pytest.fixture(scope="module")
def posed(robot):
    """A HalfAngleKBM with the position part, fitted on the 3-per-joint grid (3**dof poses)."""
    theta = half_angle_grid(robot.dof, points=3, dtype=F64)
    return robot, HalfAngleKBM(robot.dof, dtype=F64).fit(theta, poses=robot.pose(theta))


def _uniform(n, dof, half_range, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(n, dof, generator=gen, dtype=F64) - 1) * half_range


def _random_signs(q, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return q * (torch.randint(0, 2, (*q.shape[:-1], 1), generator=gen).to(q.dtype) * 2 - 1)


# ---------------------------------------------------------------------------- exactness
def test_quaternion_exact_from_2_pow_dof_grid_samples_with_random_signs(robot):
    theta = half_angle_grid(robot.dof, dtype=F64)  # 2**dof samples
    assert theta.shape == (2**robot.dof, robot.dof)
    q_data = _random_signs(matrix_to_quaternion(robot.pose(theta)[..., :3, :3]))
    model = HalfAngleKBM(robot.dof, position=False, dtype=F64).fit(theta, quaternions=q_data)
    assert model.fit_info_.sign_flips > 0 and model.fit_info_.rank_quaternion == 2**robot.dof
    test = _uniform(2000, robot.dof, math.pi)
    assert float((model.rotation(test) - robot.pose(test)[..., :3, :3]).abs().max()) < EXACT
    far = _uniform(2000, robot.dof, 2 * math.pi, seed=1)  # the quaternion up to sign, beyond one turn
    q_true = matrix_to_quaternion(robot.pose(far)[..., :3, :3])
    assert float(quaternion_distance(model.quaternion(far), q_true).max()) < EXACT
    q = model.quaternion(far)
    assert float((q.norm(dim=-1) - 1).abs().max()) < 1e-12


def test_quaternion_changes_sign_over_one_turn_of_a_joint(robot):
    theta = half_angle_grid(robot.dof, dtype=F64)
    model = HalfAngleKBM(robot.dof, position=False, dtype=F64).fit(theta, rotations=robot.pose(theta)[..., :3, :3])
    test = _uniform(50, robot.dof, math.pi)
    for j in range(robot.dof):
        shifted = test.clone()
        shifted[:, j] += 2 * math.pi
        torch.testing.assert_close(model.quaternion(shifted), -model.quaternion(test), atol=1e-10, rtol=0)


def test_quaternion_exact_from_rotation_matrices(robot):
    theta = half_angle_grid(robot.dof, dtype=F64)
    model = HalfAngleKBM(robot.dof, position=False, dtype=F64).fit(theta, rotations=robot.pose(theta)[..., :3, :3])
    test = _uniform(1000, robot.dof, math.pi, seed=2)
    assert float((model.rotation(test) - robot.pose(test)[..., :3, :3]).abs().max()) < EXACT


def test_scattered_samples_use_the_close_rule(robot):
    """Random (non-grid) samples: signs linked by the sum |Delta| < 0.9 pi rule, still exact."""
    theta = _uniform(3 * 2**robot.dof, robot.dof, math.radians(40), seed=3)
    q_data = _random_signs(matrix_to_quaternion(robot.pose(theta)[..., :3, :3]), seed=3)
    model = HalfAngleKBM(robot.dof, position=False, dtype=F64).fit(theta, quaternions=q_data)
    test = _uniform(500, robot.dof, math.pi, seed=4)
    assert float((model.rotation(test) - robot.pose(test)[..., :3, :3]).abs().max()) < 1e-7


def test_pose_exact_over_the_full_circle_and_se3(posed):
    robot, model = posed
    assert model.fit_info_.n_samples == 3**robot.dof
    test = _uniform(2000, robot.dof, math.pi, seed=5)
    pose = model.pose(test)
    assert pose.shape == (2000, 4, 4)
    assert float((pose - robot.pose(test)).abs().max()) < EXACT
    rot = pose[..., :3, :3]
    assert float((rot.transpose(-1, -2) @ rot - torch.eye(3, dtype=F64)).abs().max()) < 1e-12
    assert float((torch.linalg.det(rot) - 1).abs().max()) < 1e-12
    torch.testing.assert_close(pose[..., 3, :], torch.tensor([0.0, 0, 0, 1], dtype=F64).expand(2000, 4), atol=0, rtol=0)
    torch.testing.assert_close(model.position(test), pose[..., :3, 3], atol=0, rtol=0)
    out = model(test)
    assert out.shape == (2000, 7)
    torch.testing.assert_close(out[..., :4], model.quaternion(test), atol=0, rtol=0)


def test_batched_leading_shape(posed):
    robot, model = posed
    theta = _uniform(6, robot.dof, math.pi).reshape(2, 3, robot.dof)
    assert model.pose(theta).shape == (2, 3, 4, 4)
    assert model.quaternion(theta).shape == (2, 3, 4)
    pose, jac = model.pose_and_jacobian(theta)
    assert pose.shape == (2, 3, 4, 4) and jac.shape == (2, 3, 6, robot.dof)
    assert model.quaternion(theta[:0]).shape == (0, 3, 4)


def test_float32_model():
    robot = _random_6r()
    theta = half_angle_grid(6, points=3, dtype=F64)
    poses = robot.pose(theta).float()
    model = HalfAngleKBM(6, dtype=torch.float32).fit(theta.float(), poses=poses)
    assert model.quaternion_coefficients.dtype == torch.float32
    test = _uniform(200, 6, math.pi, seed=6)
    err = (model.pose(test.float()).double() - robot.pose(test)).abs().max()
    assert float(err) < 1e-4


# ---------------------------------------------------------------------------- jacobians
def test_geometric_jacobian_matches_autograd_and_the_robot(posed):
    robot, model = posed
    theta = _uniform(5, robot.dof, math.pi, seed=7)
    pose, jac = model.pose_and_jacobian(theta)
    auto = torch.autograd.functional.jacobian(model.pose, theta)  # (B, 4, 4, B, dof)
    dpose = torch.stack([auto[b, :, :, b] for b in range(len(theta))]).permute(0, 3, 1, 2)  # (B, dof, 4, 4)
    torch.testing.assert_close(pose, model.pose(theta), atol=1e-14, rtol=0)
    torch.testing.assert_close(jac, twist_jacobian(pose, dpose), atol=1e-10, rtol=0)
    torch.testing.assert_close(jac, robot.pose_jacobian(theta), atol=1e-9, rtol=0)
    torch.testing.assert_close(model.pose_jacobian(theta), jac, atol=0, rtol=0)
    torch.testing.assert_close(model.position_jacobian(theta), jac[:, :3], atol=0, rtol=0)
    p, _ = model.position_and_jacobian(theta)
    torch.testing.assert_close(p, pose[:, :3, 3], atol=0, rtol=0)


def test_quaternion_jacobian_matches_autograd(posed):
    robot, model = posed
    theta = _uniform(4, robot.dof, 2 * math.pi, seed=8)
    q, dq = model.quaternion_and_jacobian(theta)
    auto = torch.autograd.functional.jacobian(model.quaternion, theta)  # (4, 4, 4, dof)
    auto = torch.stack([auto[i, :, i] for i in range(4)])
    torch.testing.assert_close(q, model.quaternion(theta), atol=1e-15, rtol=0)
    torch.testing.assert_close(dq, auto, atol=1e-12, rtol=0)


def test_kinematics_contract(posed):
    _, model = posed
    assert isinstance(model, KinematicsModel) and model.has_orientation
    assert model.joint_limits.shape == (model.dof, 2)


# ---------------------------------------------------------------------------- state
def test_state_dict_round_trip(posed):
    robot, model = posed
    other = HalfAngleKBM(robot.dof, dtype=F64)
    other.load_state_dict(model.state_dict())
    test = _uniform(20, robot.dof, math.pi, seed=9)
    torch.testing.assert_close(other.pose(test), model.pose(test), atol=0, rtol=0)
    with pytest.raises(ValueError, match="position"):
        HalfAngleKBM(robot.dof, position=False, dtype=F64).load_state_dict(model.state_dict(), strict=False)
    with pytest.raises((ValueError, RuntimeError)):
        HalfAngleKBM(robot.dof - 1, dtype=F64).load_state_dict(model.state_dict())


# ---------------------------------------------------------------------------- errors
def test_errors_for_bad_input():
    robot = _random_6r()
    theta = half_angle_grid(6, points=3, dtype=F64)
    poses = robot.pose(theta)
    model = HalfAngleKBM(6, dtype=F64)
    with pytest.raises(NotFittedError):
        model.pose(theta)
    with pytest.raises(ValueError, match=r"at least 729 samples, got 728"):
        model.fit(theta[:-1], poses=poses[:-1])
    with pytest.raises(ValueError, match=r"at least 64 samples, got 63"):
        HalfAngleKBM(6, position=False, dtype=F64).fit(theta[:63], poses=poses[:63])
    bad = poses.clone()
    bad[3, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        model.fit(theta, poses=bad)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        model.fit(theta[:, :5], poses=poses)
    with pytest.raises(ValueError, match="leading dimensions"):
        model.fit(theta, poses=poses[:-1])
    q = matrix_to_quaternion(poses[:, :3, :3])
    with pytest.raises(ValueError, match="unit norm"):
        HalfAngleKBM(6, position=False, dtype=F64).fit(theta, quaternions=2 * q)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
        HalfAngleKBM(6, position=False, dtype=F64).fit(theta, quaternions=q[:, :3])
    with pytest.raises(ValueError, match="exactly one way"):
        model.fit(theta, poses=poses, quaternions=q)
    with pytest.raises(ValueError, match="learns positions too"):
        model.fit(theta, quaternions=q)
    with pytest.raises(ValueError, match="proper rotation"):
        HalfAngleKBM(6, position=False, dtype=F64).fit(theta, rotations=1.1 * poses[:, :3, :3])
    with pytest.raises(ValueError, match="signs"):
        model.fit(theta, poses=poses, signs="upper")
    with pytest.raises(TypeError, match="dtype"):
        model.fit(theta.float(), poses=poses)
    with pytest.raises(ValueError, match="dof"):
        HalfAngleKBM(0)
    rot_only = HalfAngleKBM(6, position=False, dtype=F64).fit(theta, poses=poses)
    with pytest.raises(ValueError, match="position=False"):
        rot_only.pose(theta)
    with pytest.raises(ValueError, match="position=False"):
        rot_only.fit(theta, quaternions=q, positions=poses[:, :3, 3])


def test_disconnected_samples_raise_and_given_signs_bypass():
    robot = _random_6r()
    theta = _uniform(64, 6, math.pi, seed=10)  # scattered over the whole circle: no edges
    q = matrix_to_quaternion(robot.pose(theta)[..., :3, :3])
    with pytest.raises(ValueError, match="add samples in between.*signs='given'"):
        HalfAngleKBM(6, position=False, dtype=F64).fit(theta, quaternions=q)
    HalfAngleKBM(6, position=False, dtype=F64).fit(theta, quaternions=q, signs="given")  # trusted, no error


def test_sign_rule_one_joint_apart_by_more_than_pi():
    """Two samples one joint apart by 1.5 pi: the true dot is cos(0.75 pi) < 0, the rule flips accordingly."""
    robot = _random_6r()
    theta = torch.zeros(2, 6, dtype=F64)
    theta[1, 2] = 1.5 * math.pi
    q = matrix_to_quaternion(robot.pose(theta)[..., :3, :3])
    signed = consistent_quaternion_signs(theta, q)
    assert float(signed[0, 0]) >= 0
    assert float((signed[0] * signed[1]).sum()) == pytest.approx(math.cos(0.75 * math.pi), abs=1e-12)


def test_fit_info_keeps_item_access_of_the_old_dict():
    model = HalfAngleKBM(1, position=False, dtype=torch.float64)
    t = torch.linspace(-3, 3, 9, dtype=torch.float64)[:, None]
    half = t[:, 0] / 2
    q = torch.stack((torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)), -1)
    model.fit(t, quaternions=q)
    info = model.fit_info_
    assert info["sign_flips"] == info.sign_flips and info["n_samples"] == 9
    assert "rank_quaternion" in info and "rank_position" not in info  # no position part
    with pytest.raises(KeyError):
        info["no_such_key"]
