"""Concurrent learning of the parts from arbitrary samples (thesis Alg. 16, corrected).

For a sample ``(theta, X)`` and the current parts ``n_1 .. n_m`` (SE(3), evaluated before any
update), part i's target is ``T_i = (n_1 .. n_{i-1})^-1 X (n_{i+1} .. n_m)^-1``; for two parts
``X n_2(mu)^-1`` and ``n_1(xi)^-1 X`` (eq. 5.13/5.14; the thesis's Alg. 16 writes ``T_i`` for ``X_i``
and feeds an "error signal" ``n - X`` of the wrong sign). Each learning part receives the share
``s_i`` of its error: its sub-model is trained towards ``f_i + s_i (T_i - f_i)`` (``f_i`` its raw
12 features), the shares summing to one (thesis: ``nu`` and ``1 - nu``), so that to first order the
updates together remove the residual once instead of overshooting. Besides the thesis's fixed
shares, ``"auto"`` chooses them per sample (:func:`sample_shares`). Converges to ``n_1 = k_1 C^-1,
n_2 = C k_2`` (eq. 5.15); :meth:`ComposedKBM.normalise` removes ``C``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..transforms import identity_features, inverse_se3, pose_error, pose_to_features
from ._parts import evaluate, fit_constant, is_fitted
from .info import ConcurrentFitInfo


def resolve_parts(parts, m: int) -> tuple[int, ...]:
    """Indices of the learning parts (None: all), validated."""
    if parts is None:
        return tuple(range(m))
    if isinstance(parts, int) and not isinstance(parts, bool):
        parts = (parts,)
    try:
        out = tuple(parts)
    except TypeError:
        raise TypeError(
            f"expected parts as None, an int or a sequence of part indices, got {type(parts).__name__}"
        ) from None
    if not out:
        raise ValueError("parts is empty: name at least one part to learn (or None for all)")
    for p in out:
        if isinstance(p, bool) or not isinstance(p, int) or not -m <= p < m:
            raise ValueError(f"expected part indices in [0, {m}) (or negative from the end), got {out!r}")
    out = tuple(p % m for p in out)
    if len(set(out)) != len(out):
        raise ValueError(f"parts lists a part twice: {out!r}")
    return out


def resolve_shares(ratio, n_learning: int):
    """Shares of the error per learning part.

    ``"auto"``: per sample, proportional to each part's squared basis norm (see
    :func:`sample_shares`); None: equal; nu: two parts (nu, 1 - nu); a sequence: one per learning part.
    Returns ``"auto"`` or a tuple of floats summing to one.
    """
    if isinstance(ratio, str):
        if ratio != "auto":
            raise ValueError(
                f"expected ratio as 'auto', None, a number in (0, 1) or a sequence of shares, got {ratio!r}"
            )
        return "auto" if n_learning > 1 else (1.0,)
    if ratio is None:
        return (1.0 / n_learning,) * n_learning
    if isinstance(ratio, (int, float)) and not isinstance(ratio, bool):
        if n_learning == 1:
            if float(ratio) != 1.0:
                raise ValueError(f"one learning part takes the whole error: ratio must be None or 1, got {ratio!r}")
            return (1.0,)
        if n_learning != 2:
            raise ValueError(
                f"a scalar learn ratio nu splits the error between two parts (nu, 1 - nu); {n_learning} parts "
                "learn here: give one share per learning part (summing to 1), None or 'auto'"
            )
        nu = float(ratio)
        if not 0.0 < nu < 1.0:
            raise ValueError(f"expected the learn ratio nu in (0, 1) (thesis ch. 5.4.2), got {ratio!r}")
        return (nu, 1.0 - nu)
    try:
        shares = tuple(float(r) for r in ratio)
    except (TypeError, ValueError):
        raise TypeError(
            f"expected ratio as 'auto', None, a number in (0, 1) or a sequence of shares, got {ratio!r}"
        ) from None
    if len(shares) != n_learning:
        raise ValueError(f"expected one share per learning part ({n_learning}), got {len(shares)}")
    if any(not (s > 0 and math.isfinite(s)) for s in shares) or abs(sum(shares) - 1.0) > 1e-9:
        raise ValueError(f"expected positive shares summing to 1, got {shares!r} (sum {sum(shares)})")
    return shares


def sample_shares(learners, angles: list[torch.Tensor]) -> torch.Tensor:
    """Per-sample shares ``s_i = |phi_i|^2 / sum_j |phi_j|^2`` of the learning parts, ``(c, k)``.

    ``phi_i`` is part i's normalised basis vector at the sample (``basis_rows``; a learner without
    one counts as ``|phi|^2 = 1``). With these shares the NLMS updates of all parts together are the
    minimum-norm step of the stacked control points that removes the (linearised) residual, the
    Kaczmarz projection in one fixed metric (to first order, and up to the lever arm of the later
    parts' translation in the earlier parts' targets). Fixed shares instead project obliquely
    whenever the parts' ``|phi_i|^2`` differ, and ``|phi|^2`` of a 4-joint Bezier KBM (alpha = 45 deg)
    ranges from 0.015 to 124 over +-90 deg (t leaves [0, 1]): there fixed shares (nu = 0.5) make
    concurrent NLMS of the 8-dof thesis arm diverge where these converge
    (``tests/decomposition/test_concurrent_learning.py``, the ``slow`` test).
    """
    norms = []
    for learner, t in zip(learners, angles):
        rows = getattr(learner, "basis_rows", None)
        norms.append(rows(t).pow(2).sum(-1) if callable(rows) else torch.ones_like(t[:, 0]))
    w = torch.stack(norms, dim=-1)  # (c, k)
    return w / w.sum(-1, keepdim=True)


def prepare_learners(model, parts, like: torch.Tensor) -> list:
    """The learning parts, checked for ``partial_fit``; unfitted learning parts start as the identity pose
    (zeros would be a singular pose), an unfitted part that does not learn is an error."""
    learners = [model.parts[i] for i in parts]
    for i, learner in zip(parts, learners):
        if not callable(getattr(learner, "partial_fit", None)):
            raise TypeError(
                f"part {i} ({type(learner).__name__}) has no partial_fit(theta, x, lr=): it cannot learn online"
            )
    eye = identity_features(dtype=like.dtype, device=like.device)
    for i, part in enumerate(model.parts):
        fitted = is_fitted(part)
        if not (model.trained[i] if fitted is None else fitted):
            if i not in parts:
                raise RuntimeError(
                    f"part {i} is not fitted and does not learn here; fit the decomposition first or let it learn"
                )
            fit_constant(part, model.splits[i], eye)  # identity start: zeros would be a singular pose
            model.trained[i] = True
    return learners


def concurrent_fit(model, theta: torch.Tensor, poses: torch.Tensor, *, lr: float, shares, parts, chunk: int):
    """Run Alg. 16 over validated samples; updates the parts of ``model`` in place.

    Args:
        model: the ComposedKBM.
        theta: ``(n, dof)``; poses: ``(n, 4, 4)`` rigid transforms.
        lr: step size handed to each learning part's ``partial_fit``.
        shares: per learning part; parts: their indices.
        chunk: samples whose targets are computed together (1: Alg. 16 exactly, every sample
            sees the updates of the previous ones).

    Returns:
        :class:`ConcurrentFitInfo`.
    """
    learners = prepare_learners(model, parts, theta)
    pos_err, rot_err = [], []
    left, right = model.gauge_left, model.gauge_right
    inv_left, inv_right = inverse_se3(left), inverse_se3(right)
    for a in range(0, theta.shape[0], chunk):
        t, x = theta[a : a + chunk], poses[a : a + chunk]
        with torch.no_grad():
            raw = [evaluate(p, t[:, sl]) for p, sl in zip(model.parts, model.slices)]  # each (c, 12)
            eff = model._effective(raw)  # each (c, 4, 4)
            prefix, suffix = _prefix_suffix(eff)
            dp, dr = pose_error(prefix[-1] @ eff[-1], x)
            pos_err.append(dp)
            rot_err.append(dr)
            if shares == "auto":
                share_cols = sample_shares(learners, [t[:, model.slices[i]] for i in parts]).unbind(-1)
                share_cols = [c[:, None] for c in share_cols]  # each (c, 1)
            else:
                share_cols = shares
            targets = []
            for i, share in zip(parts, share_cols):
                tgt = x if i == 0 else inverse_se3(prefix[i]) @ x  # effective n_i target
                tgt = tgt if i == len(eff) - 1 else tgt @ inverse_se3(suffix[i])
                tgt = inv_left[i] @ tgt @ inv_right[i]  # in the sub-model's own (raw) gauge
                targets.append(raw[i] + share * (pose_to_features(tgt) - raw[i]))
        for i, learner, target in zip(parts, learners, targets):
            learner.partial_fit(t[:, model.slices[i]], target, lr=lr)
    empty = theta.new_zeros(0)
    return ConcurrentFitInfo(
        tuple(parts),
        shares if shares == "auto" else tuple(shares),
        float(lr),
        torch.cat(pos_err) if pos_err else empty,
        torch.cat(rot_err) if rot_err else empty,
    )


def position_shares(learners, angles: list[torch.Tensor], levers: list[torch.Tensor]) -> torch.Tensor:
    """Per-sample shares ``s_i = w_i / sum_j w_j``, ``w_i = |phi_i|^2 |b_i|^2``, of the learning parts for
    position targets, ``(c, k)``: the minimum-norm step of the stacked control points that removes the
    linearised position error (part i's design rows ``phi_i (x) K_i`` have ``X_i X_i^T = w_i I``).

    Args:
        learners: the learning parts; angles: their ``(c, d_i)`` joint angles.
        levers: their ``(c, 4)`` vectors ``b_i = R_i n_{i+1} .. n_m e_4`` (the rest of the chain).
    """
    norms = []
    for learner, t, b in zip(learners, angles, levers):
        rows = getattr(learner, "basis_rows", None)
        phi2 = rows(t).pow(2).sum(-1) if callable(rows) else torch.ones_like(t[:, 0])
        norms.append(phi2 * b.pow(2).sum(-1))
    w = torch.stack(norms, dim=-1)  # (c, k)
    return w / w.sum(-1, keepdim=True)


def concurrent_fit_positions(
    model, theta: torch.Tensor, positions: torch.Tensor, *, lr: float, shares, parts, chunk: int
) -> ConcurrentFitInfo:
    """Concurrent NLMS from end-effector positions; updates the parts of ``model`` in place.

    For a sample with position error ``e = x - p`` and part i's chain factors ``A_i = n_1 .. n_{i-1} L_i``
    and ``b_i = R_i n_{i+1} .. n_m e_4`` (:mod:`kbm_torch.decomposition.positions`), the end point is
    ``A_i F_i b_i``, linear in part i's raw features ``f_i`` with ``dp = K_i df``, ``K_i = A_i[:3, :3] (x) b_i^T``.
    The smallest feature change that removes ``e`` is ``K_i^+ e = (A_i[:3, :3]^T e) b_i^T / |b_i|^2`` (a rank-one
    change of ``[R | p]``; ``A_i`` is rigid). Part i is trained towards ``f_i + s_i K_i^+ e`` with its
    ``partial_fit`` (for a KBM the NLMS step of eq. 4.9, then exactly the minimum-norm change of its
    control points, scaled by ``lr s_i``). The shares ``s_i`` sum to one; ``"auto"``:
    :func:`position_shares`. Through the projection of the rotations onto SO(3) the rotational part of
    the step is realised only in part, but it is a descent direction.

    Args:
        model: the ComposedKBM.
        theta: ``(n, dof)``; positions: ``(n, 3)``.
        lr, shares, parts, chunk: as for :func:`concurrent_fit`.

    Returns:
        :class:`ConcurrentFitInfo` with ``targets="positions"`` (its ``rotation_error`` is NaN).
    """
    learners = prepare_learners(model, parts, theta)
    pos_err = []
    left, right = model.gauge_left, model.gauge_right
    for a in range(0, theta.shape[0], chunk):
        t, x = theta[a : a + chunk], positions[a : a + chunk]
        with torch.no_grad():
            raw = [evaluate(p, t[:, sl]) for p, sl in zip(model.parts, model.slices)]  # each (c, 12)
            eff = model._effective(raw)  # each (c, 4, 4)
            prefix, suffix = _prefix_suffix(eff)
            err = x - (prefix[-1] @ eff[-1])[:, :3, 3]  # (c, 3)
            pos_err.append(err.norm(dim=-1))
            steps, levers = [], []
            for i in parts:
                lin = (prefix[i] @ left[i])[:, :3, :3]  # (c, 3, 3), a rotation
                lever = (right[i] @ suffix[i])[:, :, 3]  # (c, 4)
                u = (lin.transpose(-1, -2) @ err[..., None])[..., 0]  # (c, 3)
                step = torch.einsum("sr,sk->srk", u, lever).reshape(-1, 12) / lever.pow(2).sum(-1, keepdim=True)
                steps.append(step)  # K_i^+ e, (c, 12)
                levers.append(lever)
            if shares == "auto":
                cols = position_shares(learners, [t[:, model.slices[i]] for i in parts], levers).unbind(-1)
                share_cols = [c[:, None] for c in cols]  # each (c, 1)
            else:
                share_cols = shares
            targets = [raw[i] + share * step for i, share, step in zip(parts, share_cols, steps)]
        for i, learner, target in zip(parts, learners, targets):
            learner.partial_fit(t[:, model.slices[i]], target, lr=lr)
    errors = torch.cat(pos_err) if pos_err else theta.new_zeros(0)
    return ConcurrentFitInfo(
        tuple(parts),
        shares if shares == "auto" else tuple(shares),
        float(lr),
        errors,
        torch.full_like(errors, float("nan")),
        targets="positions",
    )


def _prefix_suffix(eff: Sequence[torch.Tensor]):
    """``prefix[i] = n_1 .. n_{i-1}`` and ``suffix[i] = n_{i+1} .. n_m`` (identity at the ends)."""
    eye = torch.eye(4, dtype=eff[0].dtype, device=eff[0].device).expand_as(eff[0])
    prefix, acc = [], eye
    for e in eff:
        prefix.append(acc)
        acc = acc @ e
    suffix, acc = [None] * len(eff), eye
    for i in range(len(eff) - 1, -1, -1):
        suffix[i] = acc
        acc = eff[i] @ acc
    return prefix, suffix
