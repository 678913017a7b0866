"""Solvers on tensors: they never import models and never mutate them.

Accumulators and direct solves (``normal_equations``, ``streaming_qr``, ``kernel``, ``pls``), the
tensor-product design streamed in chunks (``design``), its preconditioners (``whitening``), the
KBM's least-squares routes (``tensor_lstsq``) and the table of its fit options (``fit_options``),
iterative solvers (``symmetry`` + ``symmetry_samples``, ``robust``, ``bayes``, matrix-free CG
on normal equations ``iterative_lstsq``) and incremental
updates (``nlms``, ``rls``). Every info record has a ``status`` (:class:`~kbm_torch.exceptions.FitStatus`).
"""

from .._deprecation import moved_names
from .bayes import BayesHyper, BayesInfo, fit_posterior, log_evidence, optimise_evidence, posterior
from .design import TensorDesign
from .grid_interpolation import interpolate_on_grid
from .iterative_lstsq import IterativeSolveInfo, pcg_normal_equations
from .kernel import KernelSolveInfo, solve_kernel
from .nlms import IncrementalInfo, nlms_sequence, nlms_step
from .normal_equations import NormalEquations, RankDeficientWarning, SolveInfo, UnderdeterminedWarning
from .pls import PLSInfo, pls1
from .rls import rls_sequence
from .robust import ConvergenceWarning, RobustInfo, RunningScale, irls, robust_nlms_sequence
from .streaming_qr import StreamingQR
from .symmetry import SymmetryInfo, symmetry_fit, symmetry_objective
from .tensor_lstsq import min_norm_lstsq, refined_lstsq, robust_lstsq, solve_qr, solve_statistics

__all__ = [
    "TensorDesign",
    "IterativeSolveInfo",
    "pcg_normal_equations",
    "interpolate_on_grid",
    "KernelSolveInfo",
    "solve_kernel",
    "solve_statistics",
    "solve_qr",
    "refined_lstsq",
    "min_norm_lstsq",
    "robust_lstsq",
    "IncrementalInfo",
    "fit_posterior",
    "NormalEquations",
    "StreamingQR",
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
    "rls_sequence",
    "ConvergenceWarning",
    "RobustInfo",
    "RunningScale",
    "irls",
    "robust_nlms_sequence",
    "SymmetryInfo",
    "symmetry_fit",
    "symmetry_objective",
]

# names that left the public API in the architecture step (issue 14): still importable, with a warning
__getattr__ = moved_names(
    __name__,
    {
        "EvidenceReference": "kbm_torch.solvers.bayes",
        "box_nodes": "kbm_torch.solvers.whitening",
        "circle_maps": "kbm_torch.solvers.whitening",
        "coordinates_to_control_points": "kbm_torch.solvers.tensor_lstsq",
        "default_rtol": "kbm_torch.solvers.normal_equations",
        "evidence_reference": "kbm_torch.solvers.bayes",
        "isosceles_triangles": "kbm_torch.solvers.symmetry",
        "kron_transformed": "kbm_torch.solvers.normal_equations",
        "linear_init": "kbm_torch.solvers.tensor_lstsq",
        "net_triangles": "kbm_torch.solvers.symmetry",
        "pinv_eigh_apply": "kbm_torch.solvers.normal_equations",
        "prior_shape": "kbm_torch.solvers.bayes",
        "prior_variances": "kbm_torch.solvers.bayes",
        "residual_statistics": "kbm_torch.solvers.bayes",
        "scaled_statistics": "kbm_torch.solvers.bayes",
        "shift_control_points": "kbm_torch.solvers.symmetry",
        "symmetry_fit_samples": "kbm_torch.solvers.symmetry_samples",
        "triangle_residual_jacobian": "kbm_torch.solvers.symmetry",
        "triangle_residuals": "kbm_torch.solvers.symmetry",
        "warn_underdetermined": "kbm_torch.solvers.normal_equations",
        "whitening_maps": "kbm_torch.solvers.whitening",
    },
)
