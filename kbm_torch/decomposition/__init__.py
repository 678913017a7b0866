"""Kinematics decomposition without intermediate markers (thesis ch. 5): learn a long chain as a
product of short sub-models, from the square root of the samples a single model needs."""

from .._deprecation import moved_names
from .composed import ComposedKBM
from .exploration import ExplorationSets, exploration_sets
from .independent import part_targets
from .info import ConcurrentFitInfo, IndependentFitInfo, PositionFitInfo

__all__ = [
    "ComposedKBM",
    "ExplorationSets",
    "exploration_sets",
    "part_targets",
    "IndependentFitInfo",
    "ConcurrentFitInfo",
    "PositionFitInfo",
]

# names that left the public API in the architecture step (issue 14): still importable, with a warning
__getattr__ = moved_names(
    __name__,
    {
        "check_poses": "kbm_torch.transforms",
        "features_to_se3": ("kbm_torch.transforms", "features_to_pose"),
        "inverse_se3": "kbm_torch.transforms",
        "pose_error": "kbm_torch.transforms",
        "project_to_so3": "kbm_torch.transforms",
        "project_to_so3_jvp": "kbm_torch.transforms",
    },
)
