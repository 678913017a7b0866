"""Symmetry-constrained learning of a position KBM (thesis ch. 4.4, eq. 4.13-4.22; KBM_NOTES §2).

The control net of an exact KBM of a revolute chain is built joint by joint (eq. 4.11): along joint j
every point ``p`` of the net of the more lateral joints is copied to ``R(alpha_j) p``, ``S p`` and
``R(-alpha_j) p`` (``S``: scaling by ``1 / cos(alpha_j)`` orthogonal to the axis). The triangle
``(a, b, c) = (c_{..0_j..}, c_{..1_j..}, c_{..2_j..})`` is therefore isosceles with apex ``b``, and with
half base ``x = (a - c) / 2`` and height ``y = b - (a + c) / 2``, ``||y|| / ||x|| = tan(alpha_j)``.
The copies made for a more proximal joint ``k < j`` (joint 0 = base = least significant digit) keep
this only for digit ``i_k`` in {0, 2} (rotations); digit 1 is the scaling, no similarity. That leaves
``3**d - 2**d`` isosceles triangles (eq. 4.12).

Residuals per isosceles triangle (scale invariant, thesis ch. 4.4.2), with a guard ``delta`` in
both denominators so that a degenerate triangle (a control point on the joint axis: a = b = c)
gives zero residuals instead of 0/0:

    r_leg   = (||a - b||^2 - ||c - b||^2) / (||c - b||^2 + delta)   (= ||a-b||^2/||c-b||^2 - 1 for delta = 0)
    r_angle = (||y||^2 - tan^2(alpha_j) ||x||^2) / (||x||^2 + delta)  (= ||y||^2/||x||^2 - tan^2 alpha_j)

Objective (eq. 4.13 with the weights of eq. 4.22 and the thesis's balance factor nu):

    e(C) = nu * (||r_leg||^2 + ||r_angle||^2) / (3**d - 2**d) + ||B C - X||_F^2 / (3 n)

The data term is quadratic in C, so its gradient and (exact) Hessian come from the normal equations
``B^T B``, ``B^T X``; the ``(3n, 3 * 3**d)`` Jacobian is never formed. The symmetry Jacobian is sparse
(every residual touches the 9 coordinates of its triangle). Levenberg-Marquardt with Nielsen's
damping update; a step is accepted only if the objective decreases (the thesis's Gauss-Newton update
has the wrong sign and its line search keeps steps that raise the error, KBM_NOTES §2).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from .._typing import Device
from ..basis.tensor import kron_apply
from ..exceptions import ConvergenceWarning, FitStatus
from .normal_equations import NormalEquations

# 3 * 3**7 = 6561 unknowns: the dense LM system is ~350 MB in float64. Beyond that it is too big.
MAX_DOF = 7
# Denominator guard of the residuals relative to the squared scale of the data (normalised: 1).
DEFAULT_GUARD = 1e-6
# Nielsen's initial damping: tau * max diag of the Gauss-Newton matrix.
_TAU = 1e-3
# Damping beyond this times max diag: the steps are at rounding level, no decrease is possible.
_MU_MAX = 1e20


@dataclass
class SymmetryInfo:
    """What :func:`symmetry_fit` did.

    Attributes:
        iterations: Levenberg-Marquardt trial steps (linear solves), accepted or not.
        history: objective ``e(C)`` of the start and of every accepted iterate (non-increasing).
        converged: True when a tolerance stopped it (not ``max_iter``).
        reason: why it stopped.
        data_term: ``||B C - X||^2 / (3 n)`` at the result (in the coordinates of the statistics;
            for :meth:`KBM.fit` the normalised ones, i.e. divided by ``s**2``).
        symmetry_term: ``(||r_leg||^2 + ||r_angle||^2) / n_triangles`` at the result (not weighted).
        n_triangles: number of isosceles triangles, ``3**dof - 2**dof``.
        status: :attr:`FitStatus.CONVERGED`, or :attr:`FitStatus.MAX_ITERATIONS` (``max_iter``
            trial steps, with a :class:`~kbm_torch.exceptions.ConvergenceWarning`).
        method: ``"symmetry"``.
    """

    iterations: int
    history: list[float]
    converged: bool
    reason: str
    data_term: float
    symmetry_term: float
    n_triangles: int
    status: FitStatus | None = None
    method: str = "symmetry"

    def __post_init__(self) -> None:
        if self.status is None:
            self.status = FitStatus.CONVERGED if self.converged else FitStatus.MAX_ITERATIONS


# ---------------------------------------------------------------------- triangles
def net_triangles(dof: int, *, device: Device = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All ``dof * 3**(dof-1)`` triangles of the control net and which of them are isosceles.

    Args:
        dof: number of joints (>= 1).

    Returns:
        ``points (T, 3)`` control point indices ``(a, b, c)`` (digit ``i_j`` = 0, 1, 2), ``joint (T,)``
        the joint j each triangle runs along, ``isosceles (T,)`` bool: no digit 1 at a joint k < j.
    """
    if not isinstance(dof, int) or dof < 1:
        raise ValueError(f"dof must be a positive int, got {dof!r}")
    idx = torch.arange(3**dof, device=device)
    digits = torch.stack([(idx // 3**j) % 3 for j in range(dof)], dim=1)  # (3**dof, dof)
    points, joints, iso = [], [], []
    for j in range(dof):
        base = idx[digits[:, j] == 0]  # (3**(dof-1),) digit j = 0, the others free
        points.append(torch.stack((base, base + 3**j, base + 2 * 3**j), dim=1))
        joints.append(torch.full_like(base, j))
        iso.append(~(digits[base, :j] == 1).any(dim=1))
    return torch.cat(points), torch.cat(joints), torch.cat(iso)


def isosceles_triangles(dof: int, *, device: Device = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``3**dof - 2**dof`` isosceles triangles: ``points (m, 3)`` and ``joint (m,)`` (see :func:`net_triangles`)."""
    points, joints, iso = net_triangles(dof, device=device)
    return points[iso], joints[iso]


# ---------------------------------------------------------------------- residuals
def triangle_residuals(
    control_points: torch.Tensor, triangles: torch.Tensor, tan2_alpha: torch.Tensor, *, guard: float = 0.0
) -> torch.Tensor:
    """Leg and angle residuals of triangles of the net.

    Args:
        control_points: ``(3**dof, 3)``.
        triangles: ``(m, 3)`` indices ``(a, b, c)``.
        tan2_alpha: ``(m,)`` ``tan(alpha_j)**2`` of each triangle's joint.
        guard: ``delta >= 0`` added to both denominators, in squared units of the control points.

    Returns:
        ``(m, 2)``: ``r_leg``, ``r_angle``.
    """
    a, b, c = control_points[triangles].unbind(1)  # (m, 3) each
    q, p = a - b, c - b
    qq, pp = (q * q).sum(-1), (p * p).sum(-1)
    x, y = (a - c) / 2, b - (a + c) / 2
    xx, yy = (x * x).sum(-1), (y * y).sum(-1)
    r_leg = (qq - pp) / (pp + guard)
    r_angle = (yy - tan2_alpha * xx) / (xx + guard)
    return torch.stack((r_leg, r_angle), dim=-1)


def triangle_residual_jacobian(
    control_points: torch.Tensor, triangles: torch.Tensor, tan2_alpha: torch.Tensor, *, guard: float = 0.0
) -> torch.Tensor:
    """Analytic derivatives of :func:`triangle_residuals` w.r.t. the triangles' vertices.

    Args: as :func:`triangle_residuals`.

    Returns:
        ``(m, 2, 3, 3)``: ``[t, k, v, l] = d r_k(t) / d (vertex v of t)_l`` (k: leg, angle; v: a, b, c).
    """
    a, b, c = control_points[triangles].unbind(1)  # (m, 3)
    q, p = a - b, c - b
    qq, pp = (q * q).sum(-1, keepdim=True), (p * p).sum(-1, keepdim=True)
    d_q = 2 * q / (pp + guard)
    d_p = -2 * p * (qq + guard) / (pp + guard) ** 2
    leg = torch.stack((d_q, -(d_q + d_p), d_p), dim=1)  # (m, 3, 3): a = b + q, c = b + p
    x, y = (a - c) / 2, b - (a + c) / 2
    xx, yy = (x * x).sum(-1, keepdim=True), (y * y).sum(-1, keepdim=True)
    d_y = 2 * y / (xx + guard)
    d_x = -2 * x * (yy + tan2_alpha[:, None] * guard) / (xx + guard) ** 2
    angle = torch.stack(((d_x - d_y) / 2, d_y, -(d_x + d_y) / 2), dim=1)  # (m, 3, 3)
    return torch.stack((leg, angle), dim=1)


def symmetry_objective(
    control_points: torch.Tensor,
    stats: NormalEquations,
    tan2_alpha: torch.Tensor,
    *,
    symmetry_weight: float = 1.0,
    guard: float = DEFAULT_GUARD,
) -> tuple[float, float, float]:
    """``e(C)`` (eq. 4.13/4.22) and its two terms, evaluated directly (a reference for tests).

    Args:
        control_points: ``(3**dof, 3)``; stats: normal equations of the Bézier basis rows.
        tan2_alpha: ``(dof,)``.

    Returns:
        ``(objective, data_term, symmetry_term)`` as floats.
    """
    dof = tan2_alpha.shape[0]
    tri, joint = isosceles_triangles(dof, device=control_points.device)
    cp = control_points.to(stats.gram)
    r = triangle_residuals(cp, tri, tan2_alpha.to(cp)[joint], guard=guard)
    sym = float((r * r).sum()) / tri.shape[0]
    data = float(stats.residual_sq(cp).sum()) / (3 * stats.count)
    return symmetry_weight * sym + data, data, sym


# ---------------------------------------------------------------------- normalisation helpers
def shift_control_points(control_points: torch.Tensor, matrices: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Control points of ``theta -> b(theta + shift)``, exactly.

    A shift of a joint angle rotates ``(cos, sin)``, so ``beta_hat(theta + s) = A R(s) A^-1 beta_hat(theta)``
    and the shifted map stays in the KBM space: ``C' = kron_j (A_j R(s_j) A_j^-1)^T C``.

    Args:
        control_points: ``(3**dof, out)``.
        matrices: ``(dof, 3, 3)`` per-joint maps ``A_j`` from ``(1, cos, sin)`` to the basis.
        shift: ``(dof,)`` radians.

    Returns:
        ``(3**dof, out)``.
    """
    mats = matrices.to(control_points)
    s = torch.as_tensor(shift).to(control_points)
    rot = torch.zeros_like(mats)  # (dof, 3, 3): (1, cos, sin)(theta + s) = R(s) (1, cos, sin)(theta)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2] = s.cos(), -s.sin()
    rot[:, 2, 1], rot[:, 2, 2] = s.sin(), s.cos()
    k = mats @ rot @ torch.linalg.inv(mats)
    return kron_apply(k.transpose(-1, -2), control_points)


# ---------------------------------------------------------------------- the solver
def symmetry_fit(
    stats: NormalEquations,
    tan2_alpha: torch.Tensor,
    init: torch.Tensor,
    *,
    symmetry_weight: float = 1.0,
    max_iter: int = 150,
    tol: float = 1e-10,
    guard: float = DEFAULT_GUARD,
    stacklevel: int = 2,
) -> tuple[torch.Tensor, SymmetryInfo]:
    """Minimise ``e(C)`` (module docstring) by Levenberg-Marquardt.

    Work in normalised coordinates (eq. 4.20/4.21, :meth:`KBM.fit` does this): the tolerances, the
    guard and the balance between the terms assume targets of unit spread.

    Stopping: an accepted step that lowers ``e`` by at most ``tol * e`` (relative decrease), a
    gradient with ``max |g| <= tol``, a step ``||dC|| <= tol * (||C|| + tol)`` (no progress possible),
    damping grown so large that no decrease is possible (rounding level), or ``max_iter`` trial steps
    (not converged: a :class:`~kbm_torch.exceptions.ConvergenceWarning`). Damping after Nielsen (1999):
    ``mu *= max(1/3, 1 - (2 rho - 1)**3)`` on acceptance (gain ratio ``rho > 0``), else ``mu *= v, v *= 2``.

    Args:
        stats: normal equations of the Bézier basis rows (``P = 3**dof`` features, 3 outputs).
        tan2_alpha: ``(dof,)`` ``tan(alpha_j)**2`` per joint.
        init: ``(P, 3)`` start control points.
        symmetry_weight: nu >= 0; 0 gives the least-squares solution.
        max_iter: >= 1 trial steps (thesis: 150 iterations).
        tol: >= 0.
        guard: denominator guard of the residuals (squared units of the control points).
        stacklevel: of the warning, counted from the caller of this function.

    Returns:
        control points ``(P, 3)`` (float64 on the device of ``stats``) and a :class:`SymmetryInfo`.
    """
    tan2 = torch.as_tensor(tan2_alpha).to(stats.gram).flatten()
    dof = tan2.shape[0]
    p = stats.n_features
    if not 1 <= dof <= MAX_DOF:
        raise ValueError(
            f"symmetry_fit supports 1 <= dof <= {MAX_DOF} (a dense system of 3 * 3**dof unknowns), got dof = {dof}"
        )
    if p != 3**dof or stats.n_outputs != 3:
        raise ValueError(
            f"expected statistics with {3**dof} features and 3 outputs (a position KBM with {dof} joints), "
            f"got ({p}, {stats.n_outputs})"
        )
    if stats.count == 0:
        raise ValueError("no samples accumulated: the statistics are empty")
    if not bool(torch.isfinite(tan2).all()) or bool((tan2 <= 0).any()):
        raise ValueError(f"tan2_alpha must be finite and positive, got {tan2.tolist()}")
    check_symmetry_options(symmetry_weight, max_iter, tol)
    if not (guard >= 0 and math.isfinite(guard)):
        raise ValueError(f"guard must be a finite number >= 0, got {guard}")
    c = torch.as_tensor(init).to(stats.gram).clone()
    if c.shape != (p, 3):
        raise ValueError(f"expected init control points of shape ({p}, 3), got {tuple(c.shape)}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError("init control points contain NaN or inf")

    gram, moment = stats.gram, stats.moment  # (P, P), (P, 3)
    tri, joint = isosceles_triangles(dof, device=gram.device)
    m = tri.shape[0]
    t2 = tan2[joint]  # (m,)
    cols = (3 * tri[:, :, None] + torch.arange(3, device=gram.device)).reshape(m, 9)  # coordinates of each triangle
    pairs = (cols[:, :, None] * (3 * p) + cols[:, None, :]).reshape(-1)  # (m * 81,) entries of J^T J
    w_d = 1.0 / (3 * stats.count)
    w_s = float(symmetry_weight) / m

    def sym_sq(cp):
        r = triangle_residuals(cp, tri, t2, guard=guard)  # (m, 2)
        return r, float((r * r).sum())

    res, rr = sym_sq(c)
    g_data = gram @ c - moment  # (P, 3): half the gradient of ||B C - X||^2
    data = float(stats.residual_sq(c).sum()) * w_d
    f = data + w_s * rr
    history = [f]
    mu, v = None, 2.0
    rebuild = True
    iterations, converged, reason = 0, False, f"max_iter = {max_iter} trial steps reached"
    while iterations < max_iter:
        if rebuild:
            jac = triangle_residual_jacobian(c, tri, t2, guard=guard).reshape(m, 2, 9)
            grad = (2 * w_d) * g_data.reshape(-1)
            grad.index_add_(0, cols.reshape(-1), (2 * w_s) * torch.einsum("tki,tk->ti", jac, res).reshape(-1))
            if float(grad.abs().max()) <= tol:
                converged, reason = True, f"gradient max |g| <= tol = {tol}"
                break
            hess = _gauss_newton_matrix(gram, 2 * w_d, pairs, (2 * w_s) * torch.einsum("tki,tkj->tij", jac, jac))
            diag = hess.diagonal().clone()
            if mu is None:
                mu = _TAU * float(diag.max())
            rebuild = False
        assert mu is not None  # set at the first rebuild
        iterations += 1
        hess.diagonal().copy_(diag + mu)
        chol, bad = torch.linalg.cholesky_ex(hess)
        hess.diagonal().copy_(diag)
        if int(bad) != 0:  # not positive definite at this damping (rounding): damp more
            mu, v = mu * v, v * 2
            if mu > _MU_MAX * float(diag.max()):
                raise RuntimeError("symmetry_fit: the damped Gauss-Newton matrix is not positive definite")
            continue
        step = -torch.cholesky_solve(grad[:, None], chol)[:, 0]  # (3P,)
        del chol
        if float(step.norm()) <= tol * (float(c.norm()) + tol):
            converged, reason = True, f"step ||dC|| <= tol * (||C|| + tol), tol = {tol}"
            break
        dc = step.reshape(p, 3)
        predicted = 0.5 * float(step @ (mu * step - grad))
        d_data = w_d * float(2 * (dc * g_data).sum() + (dc * (gram @ dc)).sum())  # exact: data is quadratic
        c_new = c + dc
        res_new, rr_new = sym_sq(c_new)
        gain = -(d_data + w_s * (rr_new - rr))  # actual decrease, without cancellation against sum X^2
        rho = gain / predicted if predicted > 0 else -1.0
        if gain > 0 and rho > 0:
            c, res, rr = c_new, res_new, rr_new
            g_data = gram @ c - moment
            data += d_data
            # Track e by its accurately computed decrease (not data + w_s * rr, which differs by rounding).
            f_old, f = f, f - gain
            history.append(f)
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            v = 2.0
            rebuild = True
            if gain <= tol * f_old:
                converged, reason = True, f"relative decrease <= tol = {tol}"
                break
        else:
            mu, v = mu * v, v * 2
            if mu > _MU_MAX * float(diag.max()):
                converged, reason = True, "no decrease possible at rounding level (damping exhausted)"
                break
    info = SymmetryInfo(
        iterations=iterations,
        history=history,
        converged=converged,
        reason=reason,
        data_term=max(data, 0.0),
        symmetry_term=rr / m,
        n_triangles=m,
    )
    if not converged:
        warnings.warn(
            f"symmetry fit stopped at max_iter={max_iter} Levenberg-Marquardt trial steps before a "
            f"tolerance (tol={tol:g}) was met; the last accepted iterate is returned (raise max_iter or tol)",
            ConvergenceWarning,
            stacklevel=stacklevel + 1,
        )
    return c, info


def check_symmetry_options(symmetry_weight: float, max_iter: int, tol: float) -> None:
    """Raise unless nu, max_iter and tol are valid (shared with :meth:`KBM.fit`)."""
    if isinstance(symmetry_weight, bool) or not isinstance(symmetry_weight, (int, float)):
        raise TypeError(f"symmetry_weight must be a number >= 0, got {symmetry_weight!r}")
    if not (symmetry_weight >= 0 and math.isfinite(symmetry_weight)):
        raise ValueError(f"symmetry_weight (nu, eq. 4.13) must be a finite number >= 0, got {symmetry_weight}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be an int >= 1, got {max_iter!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (tol >= 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")


def _gauss_newton_matrix(
    gram: torch.Tensor, data_scale: float, pairs: torch.Tensor, blocks: torch.Tensor
) -> torch.Tensor:
    """``data_scale * kron(G, I_3) + sum_t J_t^T J_t`` as a dense ``(3P, 3P)`` matrix.

    Unknowns are ordered point-major (``3 i + l``: coordinate l of control point i), as ``C.reshape(-1)``.
    """
    p = gram.shape[0]
    hess = gram.new_zeros(3 * p, 3 * p)
    blocks4 = hess.view(p, 3, p, 3)
    for l in range(3):
        blocks4[:, l, :, l] = data_scale * gram
    hess.view(-1).index_add_(0, pairs, blocks.reshape(-1))
    return hess
