"""Kinematics decomposition without intermediate markers (thesis ch. 5): learn a long chain as a
product of short sub-models, from the square root of the samples a single model needs."""
from ..transforms import check_poses, features_to_se3, inverse_se3, pose_error, project_to_so3, project_to_so3_jvp
from .composed import ComposedKBM
from .exploration import ExplorationSets, exploration_sets
from .independent import part_targets
from .info import ConcurrentFitInfo, IndependentFitInfo

__all__ = [
    "ComposedKBM",
    "ExplorationSets",
    "exploration_sets",
    "part_targets",
    "IndependentFitInfo",
    "ConcurrentFitInfo",
    "check_poses",
    "features_to_se3",
    "inverse_se3",
    "pose_error",
    "project_to_so3",
    "project_to_so3_jvp",
]
