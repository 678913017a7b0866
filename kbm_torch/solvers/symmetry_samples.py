"""The symmetry-constrained fit of samples (thesis ch. 4.4): normalise, start, solve, transform back.

:func:`~kbm_torch.solvers.symmetry.symmetry_fit` minimises the objective for statistics of unit
spread; this is the workflow around it that :meth:`KBM.fit` (``method="symmetry"``) runs on raw
samples. The optimisation runs in normalised coordinates: ``theta~ = theta - mean(theta)``
(eq. 4.21) and ``x~ = (x - mean(x)) / s`` with ONE scalar ``s = max - min`` of all coordinates of
the centred targets (eq. 4.20). A scale per coordinate would distort the triangles of the net
(isosceles and opening angle are invariant only under similarities). A shift of the angles keeps
the model in the KBM space, so the result is transformed back exactly
(:func:`~kbm_torch.solvers.symmetry.shift_control_points`): the control points take raw angles and
give the targets' units. The residual guard is ``1e-6 s**2`` (``DEFAULT_GUARD``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch

from .._chunks import CHUNK_ELEMENTS
from ..exceptions import RankDeficientWarning, UnderdeterminedWarning
from .design import JointBasis, TensorDesign
from .normal_equations import NormalEquations, kron_transformed
from .symmetry import SymmetryInfo, shift_control_points, symmetry_fit
from .tensor_lstsq import coordinates_to_control_points, linear_init, solve_statistics
from .whitening import whitening_maps

# Ridge (per sample, trigonometric coordinates, normalised data) that defines the LLMS start of a
# symmetry fit when the normal equations are singular (fewer samples than 3**dof).
START_RIDGE = 1e-9


@torch.no_grad()
def symmetry_fit_samples(
    theta: torch.Tensor,
    x: torch.Tensor,
    *,
    alpha: torch.Tensor,
    matrices: torch.Tensor,
    joint_basis: JointBasis,
    joint_features: Callable[[torch.Tensor], torch.Tensor],
    rho: torch.Tensor,
    init: str = "lstsq",
    current: torch.Tensor | None = None,
    symmetry_weight: float = 1.0,
    max_iter: int = 150,
    tol: float = 1e-10,
    elements: int = CHUNK_ELEMENTS,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, SymmetryInfo]:
    """Symmetry-constrained control points of a position KBM from samples (module docstring).

    Args:
        theta: ``(n, dof)`` joint angles; x: ``(n, 3)`` positions.
        alpha: ``(dof,)`` opening angles (float64); matrices: ``(dof, 3, 3)`` float64 Bézier maps ``A_j``.
        joint_basis, joint_features: the model's per-joint basis (see :class:`~kbm_torch.solvers.design.TensorDesign`).
        rho: ``(dof, 3)`` linear-initialisation points (``init="linear"``).
        init: ``"lstsq"`` (LLMS; a tiny ridge when the normal equations are singular), ``"linear"``
            or ``"current"`` (``current`` control points ``(3**dof, 3)``).
        symmetry_weight, max_iter, tol: of :func:`symmetry_fit`.
        stacklevel: of its :class:`~kbm_torch.exceptions.ConvergenceWarning`, counted from the caller.

    Returns:
        control points ``(3**dof, 3)`` float64 in raw units and the :class:`SymmetryInfo`
        (data term in normalised units).
    """
    t = theta.double()
    y = x.double()
    if t.shape[0] == 0:
        raise ValueError("no samples: fit() needs at least one (theta, x) pair")
    p = 3 ** t.shape[1]
    shift = t.mean(0)  # (dof,) eq. 4.21
    centre = y.mean(0)  # (3,)
    scale = float((y - centre).max() - (y - centre).min())  # eq. 4.20: one scalar for all coordinates
    if not scale > 0:
        raise ValueError("method='symmetry' needs targets that vary: all x are equal")
    t_n, y_n = t - shift, (y - centre) / scale
    wmap = whitening_maps(joint_features, t_n, elements=elements)
    design = TensorDesign(t_n, y_n, joint_basis, p, elements)
    stats = design.accumulate(wmap, NormalEquations(p, 3, dtype=torch.float64, device=t.device))
    if init == "lstsq":
        options: dict[str, Any] = dict(
            method="lstsq", ridge_space="trig", e_max=None, matrices=matrices, feature_map=wmap
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", (UnderdeterminedWarning, RankDeficientWarning))
            v, coords, start_info = solve_statistics(stats, ridge=0.0, **options)
        if start_info.method != "cholesky":  # singular: a tiny ridge defines the start
            v, coords, start_info = solve_statistics(stats, ridge=START_RIDGE, **options)
        start = coordinates_to_control_points(v, coords, matrices)
    elif init == "linear":
        start = linear_init(t_n, y_n, rho)
    else:
        assert current is not None  # init="current" comes with the current control points
        start = (shift_control_points(current.double(), matrices, shift) - centre) / scale
    bezier = kron_transformed(stats, matrices @ torch.linalg.inv(wmap))  # Bézier basis rows
    cp, info = symmetry_fit(
        bezier,
        torch.tan(alpha) ** 2,
        start,
        symmetry_weight=symmetry_weight,
        max_iter=max_iter,
        tol=tol,
        stacklevel=stacklevel + 2,
    )  # + this function, no_grad
    return scale * shift_control_points(cp, matrices, -shift) + centre, info  # b(theta) = s b~(theta - mean) + mean
