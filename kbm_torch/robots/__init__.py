"""Robot kinematics: URDF and Denavit-Hartenberg serial chains with float64-exact FK and Jacobians."""

from .coupling import check_kbm_representable, kbm_joint_types
from .dh import dh_to_urdf, from_dh, thesis_arm
from .dh_extract import dh_from_robot
from .packaged import example_robot_data_path, icub_arm, icub_urdf_bytes, panda
from .puma import puma560, puma560_urdf
from .robot import Robot
from .urdf import from_urdf

__all__ = [
    "Robot",
    "from_urdf",
    "from_dh",
    "dh_to_urdf",
    "thesis_arm",
    "dh_from_robot",
    "example_robot_data_path",
    "panda",
    "icub_arm",
    "icub_urdf_bytes",
    "puma560",
    "puma560_urdf",
    "check_kbm_representable",
    "kbm_joint_types",
]
