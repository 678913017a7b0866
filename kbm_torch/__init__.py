"""kbm_torch: learn a robot's kinematics and dynamics with Kinematic and Dynamic Bézier Maps in PyTorch."""

from . import basis, solvers
from . import poses as poses  # deprecated aliases, kept importable as kbm_torch.poses
from .models import DBM, KBM, HalfAngleKBM, LagrangianDBM, NotFittedError
from .solvers import RankDeficientWarning, UnderdeterminedWarning
from .transforms import features_to_pose, pose_to_features, project_to_so3

__version__ = "0.1.0"

__all__ = [
    "KBM",
    "HalfAngleKBM",
    "DBM",
    "LagrangianDBM",
    "NotFittedError",
    "UnderdeterminedWarning",
    "RankDeficientWarning",
    "features_to_pose",
    "pose_to_features",
    "project_to_so3",
    "basis",
    "solvers",
]
