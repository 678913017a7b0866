"""Learning a decomposition from end-effector positions only (motion capture markers, laser trackers).

With every part but part i fixed, the composite's end point is linear in part i's raw pose features:

    p(theta) = A_i(theta_<i) E_i(theta_i) b_i(theta_>i),   E_i = L_i F_i R_i,

with ``A_i = E_1 .. E_{i-1} L_i`` and ``b_i = R_i E_{i+1} .. E_m e_4`` (4-vectors, ``e_4 = (0, 0, 0, 1)``),
``F_i`` the affine ``4 x 4`` of part i's 12 raw features (rows of ``[R | p]``, *not* projected onto
SO(3)) and ``L_i, R_i`` the rigid gauges. Rows of ``[R | p]`` enter as ``p = K_i f_i + a_i`` with
``K_i = A_i[:3, :3] (x) b_i^T`` (``3 x 12``), and ``f_i = C_i^T phi_i(theta_i)`` is linear in the control
points ``C_i (3**d_i, 12)``. This *affine chain* is the model's end point wherever the raw rotations
are rotations (where the projection is the identity); it is what the block steps below minimise.

Two consequences shape the algorithms:

- The last part's rotation never reaches a position (``b_m = R_m e_4``): positions do not observe the
  end effector's orientation. Its rotation features get no data and keep their start (ridge towards
  the current coefficients, or the minimum-norm step; :func:`rigidify` moves only its translation):
  the fit does not calibrate orientation.
- ``E_i M, M^-1 E_{i+1}`` give the same end points for any constant *affine* ``M`` (eq. 5.15 with a
  general, not only rigid, ``M``): a flat valley of the loss. Within one block step the other parts are
  fixed, so the step itself is not singular along it, but alternating steps may drift along it into a
  stretched ``M`` whose parts are no rotations. :func:`rigidify` removes the stretch (the polar factor
  of ``F_i(theta~_i)``'s linear part) after each sweep, without changing any end point; the rigid rest
  of the gauge is harmless (:meth:`ComposedKBM.normalise` removes it).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch

from .. import basis
from .._validation import check_allocation
from ..exceptions import ConvergenceWarning, FitStatus
from ..solvers.tensor_lstsq import to_control_points
from ..transforms import FEATURES, features_to_pose
from .info import PositionFitInfo

#: below this ridge (relative to the Gram's largest diagonal entry) the step is the minimum-norm one, by
#: eigen-decomposition with this relative cut-off of the eigenvalues
_PINV_RTOL = 1e-13
#: elements of one chunk of the primal Gram's per-sample products
_CHUNK_ELEMENTS = 1 << 22


def affine_poses(features: torch.Tensor) -> torch.Tensor:
    """``(..., 12)`` raw rows of ``[R | p]`` -> ``(..., 4, 4)`` affine transforms, *without* projecting the
    rotation onto SO(3) (compare :func:`~kbm_torch.transforms.features_to_pose`)."""
    top = features.reshape(*features.shape[:-1], 3, 4)
    bottom = torch.zeros(*features.shape[:-1], 1, 4, dtype=features.dtype, device=features.device)
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)


def chain_factors(eff: Sequence[torch.Tensor], i: int, left: torch.Tensor, right: torch.Tensor):
    """``A_i = E_1 .. E_{i-1} L_i`` ``(n, 4, 4)`` and ``b_i = R_i E_{i+1} .. E_m e_4`` ``(n, 4)``.

    Args:
        eff: the parts' effective transforms ``E_j``, each ``(n, 4, 4)``.
        i: the part; left, right: its gauges ``L_i``, ``R_i`` ``(4, 4)``.
    """
    a = left.expand_as(eff[0])
    for e in reversed(eff[:i]):
        a = e @ a
    b = eff[0].new_zeros(eff[0].shape[0], 4)
    b[:, 3] = 1
    for e in reversed(eff[i + 1 :]):
        b = (e @ b[..., None])[..., 0]
    return a, (right @ b[..., None])[..., 0]


def position_operator(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``K = A[:3, :3] (x) b^T`` ``(n, 3, 12)``: the end point's change per change of part i's raw
    features, ``dp = K df`` (``K[s, r, 4c + k] = A[s, r, c] b[s, k]``, features row-major ``[R | p]``)."""
    return torch.einsum("src,sk->srck", a[:, :3, :3], b).reshape(a.shape[0], 3, FEATURES)


def ridge_update(phi: torch.Tensor, k: torch.Tensor, residual: torch.Tensor, ridge: float) -> torch.Tensor:
    """The exact block step: ``argmin_D (1/n) sum_s |r_s - K_s D^T phi_s|^2 + ridge |D|_F^2``, ``(P, 12)``.

    The design row of sample s and output r is ``phi_s (x) K_s[r]`` (``3n x 12P``). Solved from the smaller
    of the two forms: the primal normal equations ``(X^T X + n ridge I) d = X^T r`` when ``3n > 12P``, the
    dual ``d = X^T (X X^T + n ridge I)^-1 r`` otherwise (underdetermined), whose Gram is
    ``(phi_s . phi_t) K_s K_t^T``. ``ridge = 0``: the minimum-norm step (eigen-decomposition,
    relative cut-off 1e-13): it changes nothing the data do not see.

    Memory: the Gram of side ``min(3n, 12P)`` exists about three times at once (it, its permuted copy or
    the kernel product, and ``G + lam I``); a step that would need more than the device's memory is
    refused up front (:class:`MemoryError`). A part of 6 joints (``P = 729``) needs ``3 * 8748^2 * 8`` bytes,
    about 1.7 GiB in float64; of 8 joints (``P = 6561``) about 140 GiB.

    Args:
        phi: ``(n, P)`` basis rows; k: ``(n, 3, 12)`` :func:`position_operator`; residual: ``(n, 3)``.
        ridge: penalty on the change per sample, >= 0.
    """
    n, p = phi.shape
    lam = n * ridge
    size = min(3 * n, FEATURES * p)  # the Gram's side: the smaller form
    check_allocation(
        3 * size * size * phi.element_size(),  # the Gram, its permuted copy / product and G + lam I (or eigh's)
        what=f"fit_positions' block step ({size} x {size} Gram, about 3 copies)",
        device=phi.device,
        advice="fit fewer joints per part (splits), or fewer samples where the step is the dual one",
    )
    if 3 * n > FEATURES * p:  # primal: unknowns (P * 12); Gram sum_s (phi_s phi_s^T) (x) (K_s^T K_s)
        gram = phi.new_zeros(p, p, FEATURES, FEATURES)
        step = max(1, _CHUNK_ELEMENTS // (p * p))
        for a in range(0, n, step):
            ph, kc = phi[a : a + step], k[a : a + step]
            pp = (ph[:, :, None] * ph[:, None, :]).reshape(ph.shape[0], p * p)  # (c, P * P)
            gram += (pp.T @ torch.einsum("sri,srj->sij", kc, kc).reshape(-1, FEATURES**2)).reshape(
                p, p, FEATURES, FEATURES
            )
        gram = gram.permute(0, 2, 1, 3).reshape(p * FEATURES, p * FEATURES)
        rhs = (phi.T @ torch.einsum("sri,sr->si", k, residual)).reshape(-1)  # X^T r
        return _spd_solve(gram, rhs, lam).reshape(p, FEATURES)
    kk = torch.einsum("sri,tui->srtu", k, k)  # (n, 3, n, 3)
    gram = (kk * (phi @ phi.T)[:, None, :, None]).reshape(3 * n, 3 * n)
    alpha = _spd_solve(gram, residual.reshape(-1), lam).reshape(n, 3)
    return phi.T @ torch.einsum("sri,sr->si", k, alpha)  # X^T alpha, (P, 12)


def _spd_solve(gram: torch.Tensor, rhs: torch.Tensor, lam: float) -> torch.Tensor:
    """``(G + lam I)^-1 rhs`` for a symmetric positive semi-definite G: Cholesky, or (lam = 0, or a
    failed factor) the pseudo-inverse by eigen-decomposition (the minimum-norm solution)."""
    eye = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    scale = float(gram.diagonal().abs().max()) if gram.numel() else 0.0
    if lam > _PINV_RTOL * scale:
        chol, info = torch.linalg.cholesky_ex(gram + lam * eye)
        if int(info) == 0:
            return torch.cholesky_solve(rhs[:, None], chol)[:, 0]
    vals, vecs = torch.linalg.eigh(gram + lam * eye)
    keep = vals > _PINV_RTOL * max(float(vals.abs().max()), 1e-300)
    inv = torch.where(keep, 1 / vals.where(keep, torch.ones_like(vals)), torch.zeros_like(vals))
    return vecs @ (inv * (vecs.T @ rhs))


def _stretch(features: torch.Tensor) -> torch.Tensor | None:
    """The symmetric stretch ``P`` of the linear part ``U P`` (polar) of ``(12,)`` raw features; None where
    the linear part is (nearly) singular or a reflection (nothing a rigid fix could mean)."""
    lin = features.reshape(3, 4)[:, :3]
    u, s, vh = torch.linalg.svd(lin)
    if float(s.min()) <= 1e-6 * float(s.max()) or float(torch.linalg.det(lin)) <= 0:
        return None
    return vh.T @ torch.diag(s) @ vh


def rigidify(
    cps: list[torch.Tensor],
    phi_ref: list[torch.Tensor],
    i: int,
    left_next: torch.Tensor,
    right: torch.Tensor,
    last: torch.Tensor | None = None,
):
    """Move the stretch of part i at the reference into part i + 1 (``E_i G``, ``G^-1 E_{i+1}``); in place.

    ``G = R_i^-1 diag(P^-1, 1) R_i`` makes ``F_i(theta~_i)``'s linear part a rotation (``P`` its stretch).
    If the parts are ``E_i = T_i M`` with rigid ``T_i`` and a constant affine ``M`` (the valley of the
    module docstring), ``F_i`` is then rigid at every angle; end points do not change. Part i's control
    points ``[R_k | p_k]`` become ``[R_k P^-1 | p_k]``, part i+1's ``H [R_k | p_k]`` with the affine
    ``H = L_{i+1}^-1 G^-1 L_{i+1}`` (exact because a KBM's basis sums to one). If part i + 1 is the last
    part (``last`` given), only its observed end point moves: ``p_k <- H (R_k t + p_k) - R_k t`` with
    ``(t, 1) = R_m e_4``, and its rotation features keep their values (positions do not observe them, so
    the fit leaves the end effector's orientation where it started).

    Args:
        cps: control points per part ``(P_j, 12)`` (float64; parts i and i + 1 are changed).
        phi_ref: per part its basis row at the reference ``(P_j,)``.
        i: the part; left_next: ``L_{i+1}``; right: ``R_i`` (``(4, 4)`` rigid gauges).
        last: ``R_m`` ``(4, 4)`` where part i + 1 is the last part, else None.
    """
    stretch = _stretch(phi_ref[i] @ cps[i])
    if stretch is None:
        return
    g_inv = torch.eye(4, dtype=stretch.dtype, device=stretch.device)
    g_inv[:3, :3] = stretch
    g = g_inv.clone()
    g[:3, :3] = torch.linalg.inv(stretch)
    blocks = cps[i].reshape(-1, 3, 4)
    blocks[..., :3] = blocks[..., :3] @ g[:3, :3]  # F_i diag(P^-1, 1)
    h = torch.linalg.inv(left_next) @ torch.linalg.inv(right) @ g_inv @ right @ left_next  # (4, 4) affine
    nxt = cps[i + 1].reshape(-1, 3, 4)
    if last is None:
        nxt.copy_(h[:3, :3] @ nxt + torch.cat((torch.zeros_like(h[:3, :3]), h[:3, 3:]), dim=-1))
        return
    # the last part: only its end point F (t, 1) is observed (R_m e_4 = (t, 1)); move that through H and keep
    # the rotation features (the orientation, which positions do not see), p_k <- H (R_k t + p_k) - R_k t
    t = last[:3, 3]
    seen = nxt[..., :3] @ t + nxt[..., 3]  # (P, 3)
    nxt[..., 3] = seen @ h[:3, :3].T + h[:3, 3] - nxt[..., :3] @ t


def projected_translation_step(
    phi: list[torch.Tensor],
    rows: torch.Tensor,
    cps: list[torch.Tensor],
    to_cp: torch.Tensor | None,
    left: torch.Tensor,
    right: torch.Tensor,
    x: torch.Tensor,
    ridge: float,
) -> None:
    """The last part's translation features refitted against the *projected* chain (the model's
    :meth:`~ComposedKBM.position`), in place: a final step that lowers the projected loss.

    The block steps minimise the loss of the affine chain; the model projects each part's rotation onto
    SO(3), so its end points differ where the raw rotations are no rotations (noisy data). With the
    rotations projected and fixed, the end point is exactly linear in the last part's translation column
    ``p`` (the projection does not touch it): one exact ridge step in those features (towards their
    current values) can only lower the projected loss.

    Args:
        phi: per part its basis rows ``(n, P_j)``; rows: the last part's step rows (``phi`` or the trig
            features); cps: control points per part (the last one is changed); to_cp: the trig-to-control
            point map (None: the step is in control points); left, right: the gauges ``(m, 4, 4)``;
            x: ``(n, 3)`` measured positions; ridge: as in the block steps.
    """
    m = len(cps) - 1
    eff = [left[j] @ features_to_pose(phi[j] @ cps[j]) @ right[j] for j in range(m + 1)]  # (n, 4, 4) each
    a, b = chain_factors(eff, m, left[m], right[m])
    out = eff[0]
    for e in eff[1:]:
        out = out @ e
    k = position_operator(a, b).reshape(-1, 3, 3, 4).clone()
    k[..., :3] = 0  # the rotation features: kept (unobserved, and projected they are no longer linear)
    step = ridge_update(rows, k.reshape(-1, 3, FEATURES), x - out[:, :3, 3], ridge)
    cps[m] += step if to_cp is None else basis.kron_apply(to_cp, step)


def chain_loss(eff: Sequence[torch.Tensor], x: torch.Tensor) -> float:
    """Mean squared end-point error of the affine chain ``E_1 .. E_m`` (each ``(n, 4, 4)``) at ``x (n, 3)``."""
    out = eff[0]
    for e in eff[1:]:
        out = out @ e
    return float((out[:, :3, 3] - x).pow(2).sum(-1).mean())


def alternating_fit(
    model,
    theta: torch.Tensor,
    x: torch.Tensor,
    *,
    parts: tuple[int, ...],
    max_iter: int,
    tol: float,
    ridge: float,
    ridge_space: str = "trig",
    final_step: bool = True,
) -> PositionFitInfo:
    """Block coordinate descent over the learning parts (see :meth:`ComposedKBM.fit_positions`).

    Args:
        model: the ComposedKBM, KBM parts with 12 outputs; its learning parts are updated in place.
        theta: ``(n, dof)``; x: ``(n, 3)`` measured end-effector positions.
        parts: indices of the learning parts; max_iter, tol, ridge, ridge_space: as in ``fit_positions``
            (``"trig"``: the steps are solved for the coefficients ``V = kron_j(A_j)^T C`` of the features
            ``kron_j (1, cos, sin)``, so the ridge penalises their change).
        final_step: end with :func:`projected_translation_step` (if the last part learns).

    Returns:
        :class:`PositionFitInfo`.
    """
    like = torch.float64
    x64 = x.to(like)
    left, right = model.gauge_left.to(like), model.gauge_right.to(like)
    ref = model.reference.to(like)[None]
    phi, rows, to_cp, cps, phi_ref = [], [], [], [], []
    for part, sl in zip(model.parts, model.slices):
        mats = part.matrices.to(like)
        t = theta[:, sl].to(like)
        phi.append(basis.tensor_product_rows(part._joint_basis(t, mats)))  # (n, P_j), float64
        phi_ref.append(basis.tensor_product_rows(part._joint_basis(ref[:, sl], mats))[0])
        cps.append(part.control_points.detach().to(like).clone())  # (P_j, 12)
        if ridge_space == "trig":  # steps in the coefficients of kron_j (1, cos, sin), C = kron_j A_j^-T V
            rows.append(basis.tensor_product_rows(part._joint_features(t)))
            to_cp.append(to_control_points(mats, torch.eye(3, dtype=like, device=mats.device).expand_as(mats)))
        else:
            rows.append(phi[-1])
            to_cp.append(None)

    def effective(j: int) -> torch.Tensor:
        return left[j] @ affine_poses(phi[j] @ cps[j]) @ right[j]  # (n, 4, 4)

    eff = [effective(j) for j in range(model.n_parts)]
    history = [chain_loss(eff, x64)]
    floor = (16 * torch.finfo(like).eps) ** 2 * max(float(x64.pow(2).sum(-1).mean()), 1e-300)
    status = FitStatus.MAX_ITERATIONS
    for _ in range(max_iter):
        for i in parts:
            a, b = chain_factors(eff, i, left[i], right[i])
            end = a[:, :3, :3] @ (affine_poses(phi[i] @ cps[i]) @ b[..., None])[:, :3] + a[:, :3, 3:]  # (n, 3, 1)
            residual = x64 - end[..., 0]
            k = position_operator(a, b)
            step = ridge_update(rows[i], k, residual, ridge)
            cps[i] += step if to_cp[i] is None else basis.kron_apply(to_cp[i], step)
            eff[i] = effective(i)
        learning = set(parts)
        for i in range(model.n_parts - 1):
            if i in learning and i + 1 in learning:
                last = right[i + 1] if i + 1 == model.n_parts - 1 else None
                rigidify(cps, phi_ref, i, left[i + 1], right[i], last)
                eff[i], eff[i + 1] = effective(i), effective(i + 1)
        new = chain_loss(eff, x64)
        history.append(new)
        if new <= floor or history[-2] - new <= tol * history[-2]:
            status = FitStatus.CONVERGED
            break
    last = model.n_parts - 1
    if final_step and last in parts:
        projected_translation_step(phi, rows[last], cps, to_cp[last], left, right, x64, ridge)
    with torch.no_grad():
        for i in parts:
            part = model.parts[i]
            part.control_points.copy_(cps[i].to(part.control_points))
            part.fitted.fill_(True)
            clear = getattr(part, "_clear_posterior", None)  # a Bayesian fit's posterior no longer applies
            if callable(clear):
                clear()
    if status is FitStatus.MAX_ITERATIONS:
        warnings.warn(
            f"fit_positions stopped at max_iter = {max_iter} sweeps before the relative decrease of the loss fell "
            f"below tol = {tol:g} (last decrease {(history[-2] - history[-1]) / max(history[-2], 1e-300):.3g}); "
            "raise max_iter or tol, or start from a better nominal model",
            ConvergenceWarning,
            stacklevel=3,
        )
    return PositionFitInfo(
        parts=tuple(parts),
        ridge=float(ridge),
        n_samples=int(theta.shape[0]),
        n_iter=len(history) - 1,
        loss_history=torch.tensor(history, dtype=like, device=x.device),
        status=status,
        position_error=torch.zeros(0),
    )
