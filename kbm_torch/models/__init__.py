"""nn.Modules holding control points as buffers; they call the solvers."""

from ._dynamics_base import DynamicsFitInfo, FitPart
from .dbm import DBM
from .dbm_lagrangian import LagrangianDBM
from .dbm_residual import ResidualDynamics, ResidualMLP
from .half_angle import HalfAngleKBM
from .kbm import KBM, NotFittedError
from .kernel_kbm import KernelKBM
from .quaternion_signs import consistent_quaternion_signs

__all__ = [
    "DBM",
    "LagrangianDBM",
    "ResidualDynamics",
    "ResidualMLP",
    "DynamicsFitInfo",
    "FitPart",
    "KBM",
    "KernelKBM",
    "NotFittedError",
    "HalfAngleKBM",
    "consistent_quaternion_signs",
]
