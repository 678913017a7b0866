"""One contract suite for every kinematics model (gpytorch's BaseKernelTestCase pattern).

Each implementer (Robot, a 12-output KBM, a 3-output KBM, a ComposedKBM) subclasses
:class:`KinematicsContract` with a ``make(dtype)`` and inherits every check: shapes over batch
shapes, dtype/device, the consistency of the methods, and ``pose_jacobian`` against
``torch.func.jacrev`` of the pose through the SO(3) log map and against central differences.
"""

import math

import pytest
import torch

from conftest import BATCH_SHAPES, DTYPES
from kbm_torch import KBM
from kbm_torch.decomposition import ComposedKBM
from kbm_torch.kinematics import KinematicsModel, check_joint_limits
from kbm_torch.robots import from_urdf, thesis_arm
from kbm_torch.transforms import so3_log

F64 = torch.float64
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _angles(shape, dof, dtype, seed=0, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    return ((torch.rand(*shape, dof, generator=gen, dtype=F64) - 0.5) * 2.0).to(dtype=dtype, device=device)


class KinematicsContract:
    """Checks every KinematicsModel must pass. Subclasses set ``dof`` and implement ``make``."""

    dof: int
    orientation = True
    tol64 = 1e-9  # analytic vs automatic derivatives, float64

    def make(self, dtype):  # pragma: no cover - abstract
        raise NotImplementedError

    # ----------------------------------------------------------------- structure
    def test_is_a_kinematics_model(self):
        model = self.make(F64)
        assert isinstance(model, KinematicsModel)
        assert model.dof == self.dof
        assert model.has_orientation is self.orientation
        lim = model.joint_limits
        assert lim.shape == (self.dof, 2) and bool((lim[:, 0] <= lim[:, 1]).all())

    # ----------------------------------------------------------------- shapes, dtype
    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", BATCH_SHAPES)
    def test_position_shapes_and_dtype(self, dtype, shape):
        model = self.make(dtype)
        theta = _angles(shape, self.dof, dtype)
        p = model.position(theta)
        jac = model.position_jacobian(theta)
        p2, jac2 = model.position_and_jacobian(theta)
        assert p.shape == (*shape, 3) and jac.shape == (*shape, 3, self.dof)
        assert p.dtype == dtype and jac.dtype == dtype
        tol = 1e-12 if dtype == F64 else 1e-5
        torch.testing.assert_close(p2, p, atol=tol, rtol=0)
        torch.testing.assert_close(jac2, jac, atol=tol, rtol=0)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("shape", BATCH_SHAPES)
    def test_pose_shapes_and_consistency(self, dtype, shape):
        if not self.orientation:
            pytest.skip("position-only model: see test_pose_methods_raise")
        model = self.make(dtype)
        theta = _angles(shape, self.dof, dtype)
        pose, jac = model.pose(theta), model.pose_jacobian(theta)
        pose2, jac2 = model.pose_and_jacobian(theta)
        assert pose.shape == (*shape, 4, 4) and jac.shape == (*shape, 6, self.dof)
        assert pose.dtype == dtype and jac.dtype == dtype
        tol = 1e-12 if dtype == F64 else 1e-5
        torch.testing.assert_close(pose2, pose, atol=tol, rtol=0)
        torch.testing.assert_close(jac2, jac, atol=tol, rtol=0)
        torch.testing.assert_close(model.position(theta), pose[..., :3, 3], atol=tol, rtol=0)
        torch.testing.assert_close(model.position_jacobian(theta), jac[..., :3, :], atol=tol, rtol=0)
        rot = pose[..., :3, :3]
        eye = torch.eye(3, dtype=dtype).expand_as(rot)
        torch.testing.assert_close(rot.transpose(-1, -2) @ rot, eye, atol=10 * tol, rtol=0)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).expand(*shape, 4)
        torch.testing.assert_close(pose[..., 3, :], bottom, atol=0, rtol=0)

    def test_batched_equals_loop(self):
        model = self.make(F64)
        theta = _angles((5,), self.dof, F64, seed=3)
        p, jac = model.position_and_jacobian(theta)
        for i in range(5):
            pi, ji = model.position_and_jacobian(theta[i])
            torch.testing.assert_close(pi, p[i], atol=1e-14, rtol=0)
            torch.testing.assert_close(ji, jac[i], atol=1e-14, rtol=0)

    @pytest.mark.parametrize("device", DEVICES)
    def test_device(self, device):
        model = self.make(F64)
        model = model.to(device=device) if hasattr(model, "to") else model
        theta = _angles((3,), self.dof, F64, device=device)
        p, jac = model.position_and_jacobian(theta)
        assert p.device.type == device and jac.device.type == device

    # ----------------------------------------------------------------- derivatives
    def test_position_jacobian_against_jacrev(self):
        model = self.make(F64)
        for seed in range(3):
            theta = _angles((), self.dof, F64, seed=seed)
            auto = torch.func.jacrev(model.position)(theta)
            torch.testing.assert_close(model.position_jacobian(theta), auto, atol=self.tol64, rtol=0)

    def test_pose_jacobian_against_jacrev_through_log(self):
        if not self.orientation:
            pytest.skip("position-only model")
        model = self.make(F64)
        for seed in range(3):
            theta = _angles((), self.dof, F64, seed=seed)
            rot0 = model.pose(theta)[:3, :3].detach()

            def twist(t):
                pose = model.pose(t)
                return torch.cat((pose[:3, 3], so3_log(pose[:3, :3] @ rot0.T)))

            auto = torch.func.jacrev(twist)(theta)  # (6, dof): (v; w) in the base frame
            torch.testing.assert_close(model.pose_jacobian(theta), auto, atol=self.tol64, rtol=0)

    def test_pose_jacobian_against_finite_differences(self):
        if not self.orientation:
            pytest.skip("position-only model")
        model = self.make(F64)
        theta = _angles((), self.dof, F64, seed=7)
        h = 1e-6
        pose0 = model.pose(theta).detach()
        cols = []
        for j in range(self.dof):
            e = torch.zeros(self.dof, dtype=F64)
            e[j] = h
            plus, minus = model.pose(theta + e).detach(), model.pose(theta - e).detach()
            v = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
            w = (so3_log(plus[:3, :3] @ pose0[:3, :3].T) - so3_log(minus[:3, :3] @ pose0[:3, :3].T)) / (2 * h)
            cols.append(torch.cat((v, w)))
        torch.testing.assert_close(model.pose_jacobian(theta), torch.stack(cols, 1), atol=1e-7, rtol=0)

    def test_pose_methods_raise(self):
        if self.orientation:
            pytest.skip("model has orientation")
        model = self.make(F64)
        theta = _angles((2,), self.dof, F64)
        for name in ("pose", "pose_jacobian", "pose_and_jacobian"):
            with pytest.raises(ValueError, match="positions only"):
                getattr(model, name)(theta)

    def test_bad_theta(self):
        model = self.make(F64)
        with pytest.raises(ValueError, match=rf"\(\.\.\., {self.dof}\)"):
            model.position(torch.zeros(2, self.dof + 1, dtype=F64))
        with pytest.raises(ValueError, match="NaN|finite"):
            model.position_jacobian(torch.full((self.dof,), float("nan"), dtype=F64))


# ---------------------------------------------------------------------------- implementers
SCARA_URDF = """<robot name="scara">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.35 0 0" rpy="0.1 0 0"/><axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.3 0 0" rpy="0 0.05 0"/><axis xyz="0 0 -1"/><limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="j4" type="revolute"><parent link="l3"/><child link="tool"/>
    <origin xyz="0 0.02 -0.1" rpy="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
</robot>"""

_ARM3 = thesis_arm(3, dtype=F64)


def _exact_kbm(robot, out):
    n = 3**robot.dof * 2
    theta = _angles((n,), robot.dof, F64, seed=11)
    target = robot.position(theta) if out == 3 else robot.pose(theta)[..., :3, :].reshape(n, 12)
    return KBM(robot.dof, out, joint_limits=robot.joint_limits, dtype=F64).fit(theta, target)


_KBM12 = _exact_kbm(_ARM3, 12)
_KBM3 = _exact_kbm(_ARM3, 3)
_ARM6 = thesis_arm(6, dtype=F64)
_COMPOSED = ComposedKBM(6, (3, 3), dtype=F64)
_COMPOSED.fit_independent(_ARM6, 60, delta=0.785, generator=torch.Generator().manual_seed(0))


class TestRobot(KinematicsContract):
    dof = 3

    def make(self, dtype):
        return thesis_arm(3, dtype=dtype)


class TestRobotPrismatic(KinematicsContract):
    """A SCARA-like URDF with a prismatic joint (R, R, P, R) and tilted fixed frames."""

    dof = 4

    def make(self, dtype):
        return from_urdf(SCARA_URDF, "tool", dtype=dtype)


class TestKBMPose(KinematicsContract):
    dof = 3

    def make(self, dtype):
        return _copy(_KBM12, dtype)


class TestKBMPosition(KinematicsContract):
    dof = 3
    orientation = False

    def make(self, dtype):
        return _copy(_KBM3, dtype)


class TestComposedKBM(KinematicsContract):
    dof = 6
    tol64 = 1e-8

    def make(self, dtype):
        model = ComposedKBM(6, (3, 3), dtype=F64)
        model.load_state_dict(_COMPOSED.state_dict())
        return model.to(dtype)


def _copy(model, dtype):
    clone = KBM(model.dof, model.out_features, dtype=F64)
    clone.load_state_dict(model.state_dict())
    return clone.to(dtype)


# ---------------------------------------------------------------------------- the rest of the contract
def test_exact_models_agree_with_the_robot():
    theta = _angles((20,), 3, F64, seed=5) * 3  # far outside the training box
    torch.testing.assert_close(_KBM12.pose(theta), _ARM3.pose(theta), atol=1e-9, rtol=0)
    torch.testing.assert_close(_KBM12.pose_jacobian(theta), _ARM3.pose_jacobian(theta), atol=1e-8, rtol=0)
    torch.testing.assert_close(_KBM3.position_jacobian(theta), _ARM3.position_jacobian(theta), atol=1e-8, rtol=0)
    theta6 = _angles((20,), 6, F64, seed=6)
    torch.testing.assert_close(_COMPOSED.pose_jacobian(theta6), _ARM6.pose_jacobian(theta6), atol=1e-8, rtol=0)


def test_robot_jacobian_is_deprecated_and_fk_is_pose():
    theta = _angles((4,), 3, F64)
    with pytest.warns(DeprecationWarning, match="pose_jacobian"):
        jac = _ARM3.jacobian(theta)
    torch.testing.assert_close(jac, _ARM3.pose_jacobian(theta), atol=0, rtol=0)
    torch.testing.assert_close(_ARM3.fk(theta), _ARM3.pose(theta), atol=0, rtol=0)


def test_kbm_jacobian_stays_the_raw_output_jacobian():
    theta = _angles((4,), 3, F64)
    assert _KBM12.jacobian(theta).shape == (4, 12, 3)
    auto = torch.stack([torch.func.jacrev(_KBM12.forward)(t) for t in theta])
    torch.testing.assert_close(_KBM12.jacobian(theta), auto, atol=1e-10, rtol=0)


def test_other_widths_have_no_position():
    model = KBM(2, 9, dtype=F64).init_from(lambda t: torch.zeros(t.shape[0], 9, dtype=F64))
    with pytest.raises(ValueError, match="out_features=3 .* or 12"):
        model.position(torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match="out_features=12"):
        model.pose(torch.zeros(2, dtype=F64))


def test_joint_limits_are_kept_saved_and_checked():
    lim = torch.tensor([[-1.0, 1.0], [-2.0, 0.5], [0.0, 3.0]], dtype=F64)
    model = KBM(3, 3, joint_limits=lim, dtype=F64)
    torch.testing.assert_close(model.joint_limits, lim)
    other = KBM(3, 3, dtype=F64)
    other.load_state_dict(model.state_dict())
    torch.testing.assert_close(other.joint_limits, lim)
    # a checkpoint from before joint_limits existed loads and keeps the defaults
    old = {k: v for k, v in KBM(3, 3, dtype=F64).state_dict().items() if k != "joint_limits"}
    fresh = KBM(3, 3, dtype=F64)
    fresh.load_state_dict(old)
    assert float(fresh.joint_limits[0, 1]) == pytest.approx(math.pi)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        KBM(3, 3, joint_limits=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="lower <= upper"):
        check_joint_limits([[1.0, 0.0]], 1)
    with pytest.raises(ValueError, match="finite"):
        ComposedKBM(2, (1, 1), joint_limits=[[0.0, float("inf")], [0.0, 1.0]])
