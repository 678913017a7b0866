"""Errors, warnings and the fit status shared by every estimator and solver.

The bottom layer of the package: it imports nothing from ``kbm_torch``. Every ``fit_info_`` record
carries a :class:`FitStatus` in its ``status`` attribute (theseus' pattern: a status enum on an info
record), so a caller can test ``model.fit_info_.status is FitStatus.CONVERGED`` on any model.
"""

from __future__ import annotations

import enum

__all__ = [
    "ConvergenceWarning",
    "DataIntegrityWarning",
    "PriorOutsideSpaceWarning",
    "FitStatus",
    "IncompleteSubdivisionWarning",
    "NotFittedError",
    "RankDeficientWarning",
    "UnderdeterminedWarning",
]


class NotFittedError(RuntimeError):
    """The model has no learned coefficients yet: call ``fit`` / ``partial_fit`` / ``init_from`` first."""


class UnderdeterminedWarning(UserWarning):
    """Fewer samples than parameters: the minimum-norm (or prior-regularised) solution is returned."""


class RankDeficientWarning(UserWarning):
    """The normal equations are (numerically) singular: the minimum-norm solution is returned."""


class ConvergenceWarning(RuntimeWarning):
    """An iterative solver stopped at its iteration limit before its convergence test passed."""


class IncompleteSubdivisionWarning(RuntimeWarning):
    """``max_boxes`` stopped the subdivision before the resolution: the boxes still cover every
    solution, but they are coarser and one refinement per box may miss solutions."""


class PriorOutsideSpaceWarning(UserWarning):
    """A prior mean outside a KBM's function space was replaced by its projection (interpolation)."""


class DataIntegrityWarning(UserWarning):
    """A data file's size or sha256 differs from the one recorded in its PROVENANCE.txt."""


class FitStatus(str, enum.Enum):
    """How a fit ended; stored as ``fit_info_.status`` on every model.

    - ``SOLVED``: a closed-form (direct) solve of a well-posed problem.
    - ``RANK_DEFICIENT``: a direct solve of a singular or underdetermined problem; the minimum-norm
      (or prior-regularised) solution was returned and a warning was issued.
    - ``CONVERGED``: an iterative solve (symmetry LM, evidence optimisation, IRLS) met its tolerance.
    - ``MAX_ITERATIONS``: an iterative solve stopped at its iteration limit (a
      :class:`ConvergenceWarning` was issued); the last iterate is kept.
    - ``INCREMENTAL``: the coefficients come from ``partial_fit`` updates (NLMS / RLS).

    A ``str`` enum: ``FitStatus.SOLVED == "solved"``, and ``json.dumps`` writes the value, so records
    holding a status serialise as they are.
    """

    SOLVED = "solved"
    RANK_DEFICIENT = "rank_deficient"
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    INCREMENTAL = "incremental"

    @property
    def ok(self) -> bool:
        """Whether the fit ended as intended (not at an iteration limit, not rank deficient)."""
        return self in (FitStatus.SOLVED, FitStatus.CONVERGED, FitStatus.INCREMENTAL)
