"""Solvers on tensors: they never import models and never mutate them.

Accumulators and direct solves (``normal_equations``, ``streaming_qr``, ``kernel``, ``pls``), the
tensor-product design streamed in chunks (``design``), its preconditioners (``whitening``), the
KBM's least-squares routes (``tensor_lstsq``) and the table of its fit options (``fit_options``),
iterative solvers (``symmetry`` + ``symmetry_samples``, ``robust``, ``bayes``) and incremental
updates (``nlms``, ``rls``). Every info record has a ``status`` (:class:`~kbm_torch.exceptions.FitStatus`).
"""
from .bayes import (
    BayesHyper,
    BayesInfo,
    EvidenceReference,
    evidence_reference,
    fit_posterior,
    log_evidence,
    optimise_evidence,
    posterior,
    prior_shape,
    prior_variances,
    residual_statistics,
    scaled_statistics,
)
from .design import TensorDesign
from .kernel import KernelSolveInfo, solve_kernel
from .nlms import IncrementalInfo, nlms_sequence, nlms_step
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
from .tensor_lstsq import (
    coordinates_to_control_points,
    linear_init,
    min_norm_lstsq,
    refined_lstsq,
    robust_lstsq,
    solve_qr,
    solve_statistics,
)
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
from .symmetry_samples import symmetry_fit_samples
from .whitening import box_nodes, circle_maps, whitening_maps

__all__ = [
    "TensorDesign",
    "KernelSolveInfo",
    "solve_kernel",
    "solve_statistics",
    "solve_qr",
    "refined_lstsq",
    "min_norm_lstsq",
    "robust_lstsq",
    "coordinates_to_control_points",
    "linear_init",
    "whitening_maps",
    "circle_maps",
    "box_nodes",
    "symmetry_fit_samples",
    "IncrementalInfo",
    "EvidenceReference",
    "evidence_reference",
    "fit_posterior",
    "prior_variances",
    "scaled_statistics",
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
