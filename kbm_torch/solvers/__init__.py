"""Solvers on tensors: they never import models and never mutate them."""
from .bayes import BayesHyper, BayesInfo, log_evidence, optimise_evidence, posterior, prior_shape, residual_statistics
from .nlms import nlms_sequence, nlms_step
from .normal_equations import NormalEquations, kron_transformed, RankDeficientWarning, SolveInfo, UnderdeterminedWarning
from .pls import PLSInfo, pls1
from .rls import rls_sequence

__all__ = [
    "NormalEquations",
    "kron_transformed",
    "SolveInfo",
    "UnderdeterminedWarning",
    "RankDeficientWarning",
    "PLSInfo",
    "pls1",
    "nlms_step",
    "nlms_sequence",
    "BayesHyper",
    "BayesInfo",
    "log_evidence",
    "optimise_evidence",
    "posterior",
    "prior_shape",
    "residual_statistics",
    "rls_sequence",
]
