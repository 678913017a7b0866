"""Solvers on tensors: they never import models and never mutate them.

Accumulators and direct solves (``normal_equations``, ``streaming_qr``, ``kernel``, ``pls``), the
tensor-product design streamed in chunks (``design``), its preconditioners (``whitening``), the
KBM's least-squares routes (``tensor_lstsq``) and the table of its fit options (``fit_options``),
iterative solvers (``symmetry`` + ``symmetry_samples``, ``robust``, ``bayes``) and incremental
updates (``nlms``, ``rls``). Every info record has a ``status`` (:class:`~kbm_torch.exceptions.FitStatus`).
"""

from .bayes import BayesHyper, BayesInfo, fit_posterior, log_evidence, optimise_evidence, posterior
from .design import TensorDesign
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
