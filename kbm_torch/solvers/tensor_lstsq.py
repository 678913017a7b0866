"""Least squares of a tensor-product model ``x ~ kron_j(U_j) phi(theta) . v``: the LLMS, ridge and
PLS-1 routes of :meth:`KBM.fit` / :meth:`KBM.fit_from_statistics` as pure functions.

Every route returns coefficients ``v (P, out)`` of the features in some per-joint coordinates
``U_j`` (``coords``, ``(dof, 3, 3)``) and its info record; the control points are
``C = kron_j(A_j^-T U_j^T) v`` (:func:`coordinates_to_control_points`), ``A_j`` the per-joint maps
from the features to the Bézier basis. The coordinates (KBM_NOTES §1-2):

- ``feature_map`` ``W_j``: whitened per-joint features (:mod:`~kbm_torch.solvers.whitening`), in
  which the normal equations are well conditioned; the statistics of :meth:`KBM.fit_statistics`.
- circle ``diag(1, sqrt2, sqrt2)``: bounded on the whole circle, so rounding-level errors of the
  coefficients stay rounding-level in extrapolation (exact LLMS, :func:`refined_lstsq`, the QR route).
- identity (the trigonometric coefficients, what ``ridge_space="trig"`` penalises) and the Bézier
  basis ``A_j`` (``ridge_space="bezier"``, PLS-1).
"""

from __future__ import annotations

import math

import torch

from .._typing import Device
from ..basis.tensor import kron_apply, tensor_product_rows
from .design import TensorDesign
from .kernel import solve_kernel
from .normal_equations import (
    NormalEquations,
    SolveInfo,
    default_rtol,
    kron_transformed,
    warn_rank_deficient_design,
    warn_underdetermined,
)
from .pls import PLSInfo, pls1
from .product_kernel import product_gram, weights_from_duals
from .robust import RobustInfo, irls
from .streaming_qr import StreamingQR, pinv_svd_apply
from .whitening import circle_maps

# Iterative refinement of the exact LLMS fit: at most this many passes over the samples.
REFINE_PASSES = 2


def to_control_points(matrices: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Per-joint ``A_j^-T U_j^T`` ``(dof, 3, 3)`` mapping coefficients in ``coords`` (``U_j``) to control points."""
    bez = matrices.to(coords)
    return torch.linalg.solve(bez.transpose(-1, -2), coords.transpose(-1, -2))


def coordinates_to_control_points(v: torch.Tensor, coords: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """``C = kron_j(A_j^-T U_j^T) v``, ``(P, out)``, for coefficients ``v (P, out)`` in ``coords``."""
    return kron_apply(to_control_points(matrices, coords.to(v)), v)


def lstsq_coordinates(
    method: str, ridge: float, ridge_space: str, matrices: torch.Tensor, feature_map: torch.Tensor
) -> torch.Tensor:
    """The coordinates a solve of the statistics works in: the preconditioned ``feature_map`` for
    plain LLMS, those the penalty acts on for ridge (trig: ``U = I``; control points: ``U = A``),
    the Bézier basis for PLS-1 (defined there)."""
    if method == "pls" or (ridge > 0 and ridge_space == "bezier"):
        return matrices
    if ridge > 0:
        return torch.eye(3, dtype=matrices.dtype, device=matrices.device).expand_as(matrices)
    return feature_map


def solve_statistics(
    stats: NormalEquations,
    *,
    method: str,
    ridge: float,
    ridge_space: str,
    e_max: float | None,
    matrices: torch.Tensor,
    feature_map: torch.Tensor,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, SolveInfo | PLSInfo]:
    """LLMS / ridge / PLS-1 from normal equations of the ``feature_map`` features.

    Args:
        stats: statistics of ``kron_j(W_j) (1, cos, sin)`` (``feature_map`` = ``W``).
        method: ``"lstsq"`` or ``"pls"``.
        ridge: penalty per sample (mean squared error + ``ridge * ||v||^2``), ``method="lstsq"``.
        ridge_space: ``"trig"`` or ``"bezier"``.
        e_max: RMS residual at which PLS-1 stops (None: 0).
        matrices: ``(dof, 3, 3)`` ``A_j``; feature_map: ``(dof, 3, 3)`` ``W_j``.
        stacklevel: of the warnings, counted from the caller of this function.

    Returns:
        ``v (P, out)``, its coordinates ``(dof, 3, 3)`` and a :class:`SolveInfo` / :class:`PLSInfo`.
    """
    bez = matrices.to(stats.gram)  # A_j: Bézier basis = A_j (1, cos, sin)
    wmap = feature_map.to(stats.gram)  # W_j: accumulated features = W_j (1, cos, sin)
    coords = lstsq_coordinates(method, ridge, ridge_space, bez, wmap)
    if coords is not wmap:
        stats = kron_transformed(stats, coords @ torch.linalg.inv(wmap))
    info: SolveInfo | PLSInfo
    if method == "lstsq":
        v, info = stats.solve(ridge * stats.count if ridge > 0 else None, stacklevel=stacklevel + 1)
    else:
        v, info = pls1(stats, e_max=0.0 if e_max is None else float(e_max))
    return v, coords, info


def solve_qr(
    stats: StreamingQR,
    *,
    ridge: float,
    ridge_space: str,
    matrices: torch.Tensor,
    feature_map: torch.Tensor,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, SolveInfo]:
    """LLMS / ridge from a QR factor of the circle-coordinate features (``KBM.fit_statistics(solver="qr")``).

    Ridge adds the rows ``sqrt(ridge n) L`` to the factor, with ``L v`` the trigonometric
    coefficients (diagonal) or the control points. Without ridge, a factor that is singular in the
    circle coordinates (e.g. a narrow training box) is judged as the normal equations judge it, in
    the ``feature_map`` coordinates: full rank there gives the plain solution, otherwise the
    minimum-norm solution in those coordinates, with the usual warning.

    Returns:
        ``v (P, out)`` in the circle coordinates, those coordinates and a :class:`SolveInfo`.
    """
    dof = matrices.shape[0]
    circle = circle_maps(dof, device=stats.device).to(stats.dtype)
    p = stats.n_features
    if ridge > 0:
        if ridge_space == "trig":  # w_trig = kron(diag(1, sqrt2, sqrt2)) v: weights kron(1, 2, 2)
            rows = ridge * stats.count * tensor_product_rows(circle.diagonal(dim1=-2, dim2=-1)[None] ** 2)[0]
        else:  # control points C = T v with T = kron(A_j^-T U_j^T)
            eye = torch.eye(p, dtype=stats.dtype, device=stats.device)
            rows = (ridge * stats.count) ** 0.5 * kron_apply(to_control_points(matrices, circle), eye)
        v, info = stats.solve(rows)
        return v, circle, info
    r, qty = stats.r, stats.qty
    rtol = default_rtol(p, stats.dtype)
    if r.shape[0] == p:
        diag = r.diagonal().abs()
        if float(diag.min()) > rtol * float(diag.max()):
            v = torch.linalg.solve_triangular(r, qty, upper=True)
            return v, circle, stats._info("qr", p, v)
    # Singular in circle coordinates: decide and solve in the feature_map coordinates
    # f_w = kron(M_j) f_u, M_j = W_j U_j^-1, whose R factor is R M^T; cut-off sqrt(rtol) on its
    # singular values = rtol on the eigenvalues of the normal equations (NormalEquations.solve).
    mk = feature_map.to(stats.dtype) @ torch.linalg.inv(circle)
    r_w = kron_apply(mk, r.T).T
    v_w, rank = pinv_svd_apply(r_w, qty, rtol**0.5)
    if rank < p:
        if stats.count < p:
            warn_underdetermined(stats.count, p, stacklevel=stacklevel + 1)
        else:
            warn_rank_deficient_design(stats.count, p, stacklevel=stacklevel + 1)
    v = kron_apply(mk.transpose(-1, -2), v_w)
    return v, circle, stats._info("svd", rank, v)


def is_singular(stats: NormalEquations) -> torch.Tensor | None:
    """Cholesky factor of ``stats.gram``, or None where :meth:`NormalEquations.solve` would take the
    minimum-norm route (a pivot below ``default_rtol(P)`` of the largest diagonal entry)."""
    gram = stats.gram
    chol, bad = torch.linalg.cholesky_ex(gram)
    if int(bad) != 0 or float((chol.diagonal() ** 2).min()) <= default_rtol(stats.n_features, gram.dtype) * float(
        gram.diagonal().max()
    ):
        return None
    return chol


@torch.no_grad()
def refined_lstsq(
    design: TensorDesign, stats: NormalEquations, feature_map: torch.Tensor, *, passes: int = REFINE_PASSES
) -> tuple[torch.Tensor, torch.Tensor, SolveInfo] | None:
    """Exact LLMS for ``n >= P`` samples: the preconditioned normal equations, then iterative
    refinement of the solution in the circle coordinates with residuals from the samples.

    Where precision goes (6R thesis arm, 3 * 3**6 samples in +-45 deg, every joint at +-160 deg):
    not in the Cholesky factor (it agrees with an SVD solve to 1e-14 in those coordinates), but
    in the coordinates themselves. The whitened per-joint features that make the normal
    equations well conditioned (condition ~50 for the design) grow ~20x per joint outside the
    training box, so their rounding-level errors extrapolate to ~1e-7 whatever the solver. In the
    circle coordinates ``kron_j diag(1, sqrt2, sqrt2) (1, cos, sin)`` (bounded everywhere, design
    condition ~1e7) the same errors stay ~1e-9, but the normal equations there are singular in
    float64. So the whitened Cholesky factor serves as the preconditioner of a refinement
    ``v <- v + M^T G_w^-1 M F_u^T (x - F_u v)`` whose residuals are computed in circle
    coordinates: each pass streams the samples in chunks again (memory O(P^2)), about 10 % of
    the accumulation, and the passes stop when a correction no longer shrinks (at most ``passes``).

    Args:
        design: the samples (``theta`` and ``x`` in the dtype of ``stats``).
        stats: their normal equations in the ``feature_map`` coordinates.
        feature_map: ``(dof, 3, 3)`` ``W_j``.

    Returns:
        ``(v (P, out), circle coordinates, SolveInfo)``, or None when the normal equations are
        singular (take the minimum-norm route of :func:`solve_statistics` then).
    """
    chol = is_singular(stats)
    if chol is None:
        return None
    gram = stats.gram
    p = stats.n_features
    circle = circle_maps(feature_map.shape[0], device=gram.device).to(gram)
    mk = feature_map.to(gram) @ torch.linalg.inv(circle)  # f_w = kron(M_j) f_u
    v = kron_apply(mk.transpose(-1, -2), torch.cholesky_solve(stats.moment, chol))  # circle coordinates
    chunks = design.passes(circle)
    previous = math.inf
    for _ in range(passes):
        g = torch.zeros_like(v)
        sse = v.new_zeros(v.shape[1])
        for rows, x in chunks():
            res = x - rows @ v
            g.addmm_(rows.T, res)
            sse += res.pow(2).sum(0)
        delta = kron_apply(mk.transpose(-1, -2), torch.cholesky_solve(kron_apply(mk, g), chol))
        size = float(delta.abs().max())
        if size >= previous:  # stagnated at the rounding level
            break
        v += delta
        previous = size / 2  # continue only while corrections at least halve
    info = SolveInfo("cholesky", p, stats.count, p, (sse / stats.count).sqrt())
    return v, circle, info


@torch.no_grad()
def min_norm_lstsq(
    design: TensorDesign, feature_map: torch.Tensor, *, stacklevel: int = 2
) -> tuple[torch.Tensor, torch.Tensor, SolveInfo]:
    """Minimum-norm LLMS for ``n < P`` samples through the ``(n, n)`` kernel ``U U^T``
    (:func:`~kbm_torch.solvers.kernel.solve_kernel` without ridge, with its underdetermined warning).

    The same solution as the ``eigh`` pseudo-inverse of the ``(P, P)`` normal equations that
    :func:`solve_statistics` computes (``v = U^T (U U^T)^+ X`` = ``(U^T U)^+ U^T X``, the same nonzero
    eigenvalues and cut-off ``default_rtol(P)``), in the same preconditioned coordinates, at
    ``O(n^2 dof + n^3 + n P)`` instead of ``O(P^3)``: :func:`kernel_lstsq` without ridge.

    Args:
        design: the samples (float64); feature_map: ``(dof, 3, 3)`` ``W_j``.

    Returns:
        ``(v (P, out), feature_map coordinates, SolveInfo)``.
    """
    return kernel_lstsq(design, feature_map.double(), ridge=0.0, stacklevel=stacklevel + 2)


@torch.no_grad()
def kernel_lstsq(
    design: TensorDesign, coords: torch.Tensor, *, ridge: float = 0.0, stacklevel: int = 2
) -> tuple[torch.Tensor, torch.Tensor, SolveInfo]:
    """LLMS (minimum norm) or ridge through the ``(n, n)`` product kernel of the features in ``coords``.

    ``min (1/n) ||U v - X||^2 + ridge ||v||^2`` over the coefficients ``v`` of the features
    ``U = kron_j U_j phi_j``: ``v = U^T (U U^T + n ridge I)^-1 X`` (pseudo-inverse without ridge). The
    Gram matrix ``U U^T = prod_j (U_j phi_j)^T (U_j phi_j')`` (:func:`~kbm_torch.solvers.product_kernel.product_gram`)
    and ``v`` (:func:`~kbm_torch.solvers.product_kernel.weights_from_duals`) are built without any
    ``(n, P)`` design: ``O(n^2 dof + n^3 + n P)`` time, ``O(n^2 + chunk P)`` memory, any dof.

    Args:
        design: the samples (float64); coords: ``(dof, 3, 3)`` maps ``U_j`` (the feature map for the
            minimum-norm LLMS, identity for a trigonometric ridge, the Bézier matrices for a
            control-point ridge: :func:`lstsq_coordinates`).
        ridge: penalty per sample (>= 0).

    Returns:
        ``(v (P, out), coords, SolveInfo)``; ``SolveInfo.rms`` is the training RMS per output.
    """
    p = design.n_features
    coords = coords.to(device=design.theta.device, dtype=torch.float64)
    feats = design.joint_basis(design.theta, coords)  # (n, dof, 3)
    kernel = product_gram(feats)  # (n, n)
    coef, kinfo = solve_kernel(
        kernel,
        design.x,
        ridge=ridge * design.n,
        n_parameters=p,
        rtol=default_rtol(p, kernel.dtype),
        stacklevel=stacklevel + 2,
    )  # + this function and its no_grad wrapper
    v = weights_from_duals(feats, coef, elements=design.elements)  # (P, out)
    rms = (kernel @ coef - design.x).pow(2).mean(0).sqrt()
    return v, coords, SolveInfo(kinfo.method, kinfo.rank, design.n, p, rms, status=kinfo.status)


@torch.no_grad()
def robust_lstsq(
    design: TensorDesign,
    feature_map: torch.Tensor,
    *,
    loss: str,
    loss_scale: float | None,
    max_iter: int,
    tol: float,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, RobustInfo]:
    """Huber / Tukey IRLS (:func:`kbm_torch.solvers.robust.irls`) on the ``feature_map`` features,
    their rows streamed in chunks every pass (built once when the samples fit in one chunk).

    Returns:
        ``(v (P, out), feature_map coordinates, RobustInfo)``.
    """
    wmap = feature_map.to(device=design.theta.device, dtype=torch.float64)
    v, info = irls(
        design.passes(wmap),
        n_features=design.n_features,
        n_outputs=design.x.shape[1],
        loss=loss,
        loss_scale=loss_scale,
        max_iter=max_iter,
        tol=tol,
        device=design.theta.device,
        stacklevel=stacklevel + 2,
    )  # + this function and its no_grad wrapper
    return v, wmap, info


def control_point_digits(dof: int, device: Device = None) -> torch.Tensor:
    """Base-3 digits of every control point index, ``(3**dof, dof)``; column j is joint j."""
    idx = torch.arange(3**dof, device=device)
    return torch.stack([(idx // 3**j) % 3 for j in range(dof)], dim=1)


@torch.no_grad()
def linear_init(theta: torch.Tensor, x: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Control points of the linear initialisation (thesis Alg. 8, corrected): fit ``x ~ L (theta, 1)``
    and place control point ``i`` at ``L (rho_i, 1)``.

    Args:
        theta: ``(n, dof)`` small joint values, ``n >= dof + 1`` (float64).
        x: ``(n, out)``.
        rho: ``(dof, 3)`` per-joint points ``rho[j, i_j]`` that make the net reproduce the linear
            coordinate (:func:`~kbm_torch.basis.linear_init_points`).

    Returns:
        ``(3**dof, out)`` float64 control points.
    """
    n, dof = theta.shape
    if n < dof + 1:
        raise ValueError(f"init_linear needs at least dof + 1 = {dof + 1} samples, got {n}")
    design = torch.cat((theta, torch.ones_like(theta[:, :1])), dim=1)
    if int(torch.linalg.matrix_rank(design)) < dof + 1:
        raise ValueError("init_linear: the joint angles do not span all joints (rank-deficient design)")
    lin = torch.linalg.lstsq(design, x.double()).solution  # (dof+1, out)
    digits = control_point_digits(dof, theta.device)  # (3**dof, dof)
    points = torch.gather(rho.T, 0, digits)  # (3**dof, dof): rho[j, i_j]
    return points @ lin[:dof] + lin[dof]
