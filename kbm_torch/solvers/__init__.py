"""Solvers on tensors: they never import models and never mutate them."""
from .nlms import nlms_sequence, nlms_step
from .normal_equations import NormalEquations, RankDeficientWarning, SolveInfo, UnderdeterminedWarning
from .pls import PLSInfo, pls1

__all__ = [
    "NormalEquations",
    "SolveInfo",
    "UnderdeterminedWarning",
    "RankDeficientWarning",
    "PLSInfo",
    "pls1",
    "nlms_step",
    "nlms_sequence",
]
