"""iCub torso + arm from example-robot-data: parses, 10 revolute joints, FK == pytorch-kinematics."""

import math
import sys

import pytest
import torch

from conftest import DTYPES, tol
from kbm_torch.robots import example_robot_data_path, icub_arm, icub_urdf_bytes
from kbm_torch.robots._urdf_parse import parse_urdf

pytest.importorskip("lxml")
try:
    example_robot_data_path("icub_description/robots/icub.urdf")
except FileNotFoundError:  # pragma: no cover
    pytest.skip("example-robot-data is not installed", allow_module_level=True)

LEFT = [
    "torso_pitch",
    "torso_roll",
    "torso_yaw",
    "l_shoulder_pitch",
    "l_shoulder_roll",
    "l_shoulder_yaw",
    "l_elbow",
    "l_wrist_prosup",
    "l_wrist_pitch",
    "l_wrist_yaw",
]
# the docstring of icub_arm, degrees
LIMITS_DEG = [
    [-22, 84],
    [-39, 39],
    [-59, 59],
    [-95, 5],
    [0, 160.8],
    [-37, 100],
    [5.5, 106],
    [-50, 50],
    [-65, 10],
    [-25, 25],
]


def test_raw_urdf_parses_without_the_texture_fix():
    raw = example_robot_data_path("icub_description/robots/icub.urdf").read_bytes()
    model = parse_urdf(raw)  # the <texture/> elements without filename are ignored
    cleaned = parse_urdf(icub_urdf_bytes())
    assert len(model.joints) == raw.count(b"<joint ") and model.joints == cleaned.joints  # nothing but textures removed


@pytest.mark.parametrize("side", ["left", "right"])
def test_loads_ten_revolute_joints(side):
    robot = icub_arm(side, dtype=torch.float64)
    assert robot.dof == 10
    assert robot.root_link == "base_link" and robot.end_link == f"{side[0]}_hand"
    assert robot.joint_types == ["revolute"] * 10
    assert robot.joint_names == [n.replace("l_", f"{side[0]}_", 1) for n in LEFT]
    torch.testing.assert_close(
        robot.joint_limits, torch.tensor(LIMITS_DEG, dtype=torch.float64).deg2rad(), atol=1e-4, rtol=0
    )  # the URDF's radians, to 0.006 deg
    arm = icub_arm(side, torso=False, dtype=torch.float64)
    assert arm.dof == 7 and arm.root_link == "chest" and arm.joint_names == robot.joint_names[3:]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("side", ["left", "right"])
def test_fk_matches_pytorch_kinematics(side, dtype):
    robot = icub_arm(side, dtype=dtype)
    lim = robot.joint_limits
    gen = torch.Generator().manual_seed(5)
    theta = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(64, 10, generator=gen, dtype=dtype)
    ours = robot.pose(theta)  # (64, 4, 4)
    ref = robot.chain.forward_kinematics(theta).get_matrix()
    assert ours.dtype == dtype and ours.shape == (64, 4, 4)
    # pytorch-kinematics rounds the URDF origins to float32 (~1e-7 m), so float32 tolerance
    torch.testing.assert_close(ours, ref.to(dtype), atol=tol(dtype, 1e-6, 1e-5), rtol=0)
    # the hand moves: a sane reach (iCub's arm + torso: ~0.2-0.6 m from the pelvis)
    reach = ours[:, :3, 3].norm(dim=-1)
    assert bool((reach > 0.05).all()) and bool((reach < 0.8).all())


def test_without_pinocchio(monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio now fails
    robot = icub_arm(dtype=torch.float64)
    pose = robot.pose(torch.zeros(10, dtype=torch.float64))
    assert pose.shape == (4, 4) and math.isclose(float(torch.linalg.det(pose[:3, :3])), 1.0, rel_tol=1e-9)


def test_bad_input():
    with pytest.raises(ValueError, match="left' or 'right"):
        icub_arm("middle")
    with pytest.raises(TypeError, match="bool"):
        icub_arm(torso="yes")
    with pytest.raises(ValueError, match="not a link"):
        icub_arm(end_link="no_such_link")
