"""Kinematics decomposition without intermediate markers (thesis ch. 5): learn a long chain as a
product of short sub-models, from the square root of the samples a single model needs."""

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
]
