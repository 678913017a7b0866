"""Solvers on tensors: they never import models and never mutate them."""
from .bayes import BayesHyper, BayesInfo, log_evidence, optimise_evidence, posterior, prior_shape, residual_statistics
from .nlms import nlms_sequence, nlms_step
from .normal_equations import (
    NormalEquations,
    RankDeficientWarning,
    SolveInfo,
    UnderdeterminedWarning,
    default_rtol,
    kron_transformed,
    pinv_eigh_apply,
    warn_underdetermined,
)
from .pls import PLSInfo, pls1
from .rls import rls_sequence
from .robust import ConvergenceWarning, RobustInfo, RunningScale, irls, robust_nlms_sequence
from .streaming_qr import StreamingQR
from .symmetry import (
    SymmetryInfo,
    isosceles_triangles,
    net_triangles,
    shift_control_points,
    symmetry_fit,
    symmetry_objective,
    triangle_residual_jacobian,
    triangle_residuals,
)

__all__ = [
    "NormalEquations",
    "StreamingQR",
    "kron_transformed",
    "SolveInfo",
    "default_rtol",
    "pinv_eigh_apply",
    "warn_underdetermined",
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
    "ConvergenceWarning",
    "RobustInfo",
    "RunningScale",
    "irls",
    "robust_nlms_sequence",
    "SymmetryInfo",
    "symmetry_fit",
    "symmetry_objective",
    "net_triangles",
    "isosceles_triangles",
    "triangle_residuals",
    "triangle_residual_jacobian",
    "shift_control_points",
]
