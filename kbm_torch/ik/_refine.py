"""Refinement of subdivision IK's surviving boxes (damped Gauss-Newton on the net) and merging of
duplicate solutions."""

from __future__ import annotations

import math

import torch

from .. import basis

# Refined solutions closer than this (radians, max-norm of wrapped differences) are one solution:
# starts converging to the same isolated solution agree to ~1e-10 rad.
MERGE_DISTANCE = 1e-5


def _net_eval(cp, mats, theta, kinds=(None, None)):
    """Net values and Jacobian at ``theta (n, dof)``; ``kinds``: the ``(prismatic, stroke)`` of
    :func:`~kbm_torch.ik.nets.joint_kinds` (features by joint type, :mod:`kbm_torch.basis.joint_types`)."""
    prismatic, stroke = kinds
    stroke = None if stroke is None else stroke.to(theta)
    phi = torch.einsum("jkl,njl->njk", mats, basis.joint_features(theta, prismatic, stroke))
    dphi = torch.einsum("jkl,njl->njk", mats, basis.joint_features_derivative(theta, prismatic, stroke))
    return basis.contract_with_jacobian(cp, phi, dphi)  # (n, 3), (n, 3, dof)


def _refine(cp, mats, x, start, lower, upper, max_iter, kinds=(None, None)):
    """Damped Gauss-Newton (Levenberg-Marquardt) on the net from ``start (n, dof)``, clamped to
    ``[lower, upper]``; returns the configurations and their errors ``(n,)``."""
    theta = start.clone()
    f, jac = _net_eval(cp, mats, theta, kinds)
    err = (f - x).norm(dim=-1)
    lam = torch.full_like(err, 1e-3)
    stop = 1e-13 * (1 + float(x.norm()))
    eye = torch.eye(theta.shape[1], dtype=theta.dtype, device=theta.device)
    for _ in range(max_iter):
        active = (err > stop).nonzero().squeeze(1)
        if active.numel() == 0:
            break
        t, j, r, la = theta[active], jac[active], (f - x)[active], lam[active]
        jtj = j.transpose(1, 2) @ j  # (a, dof, dof)
        scale = jtj.diagonal(dim1=1, dim2=2).mean(-1) + 1e-12
        delta = torch.linalg.solve(jtj + (la * scale)[:, None, None] * eye, -(j.transpose(1, 2) @ r[..., None]))[..., 0]
        cand = torch.maximum(torch.minimum(t + delta, upper[active]), lower[active])
        fc, jc = _net_eval(cp, mats, cand, kinds)
        ec = (fc - x).norm(dim=-1)
        better = ec < err[active]
        idx = active[better]
        theta[idx], f[idx], jac[idx], err[idx] = cand[better], fc[better], jc[better], ec[better]
        lam[active] = torch.where(better, (la / 3).clamp_min(1e-12), la * 4)
    return theta, err


def _wrapped_difference(a: torch.Tensor, b: torch.Tensor, prismatic: torch.Tensor | None = None) -> torch.Tensor:
    """Max-norm of joint differences wrapped to (-pi, pi] (prismatic joints: not wrapped);
    ``(n, dof), (n, dof) -> (n,)`` (broadcasting)."""
    d = a - b
    w = torch.atan2(torch.sin(d), torch.cos(d))
    if prismatic is not None:
        w = torch.where(prismatic.to(d.device), d, w)
    return w.abs().amax(-1)


def _merge(
    theta: torch.Tensor, err: torch.Tensor, distance: float, prismatic: torch.Tensor | None = None
) -> torch.Tensor:
    """Indices of representatives, most accurate first, no two closer than ``distance``.

    Closeness is the max-norm of wrapped joint differences. Greedy: the most accurate solution is
    kept and every solution within ``distance`` of it dropped, then the next. Two stages:
    duplicates (within ``min(distance, MERGE_DISTANCE)``, i.e. the same solution reached from several
    boxes) are grouped by a sweep along the joint of largest spread, which compares only pairs that
    are close along that joint; a larger ``distance`` (thinning the samples of a solution manifold)
    then runs the greedy loop on the survivors, each step one vectorised comparison.
    """
    reps = _merge_duplicates(theta, err, min(distance, MERGE_DISTANCE), prismatic)
    if distance <= MERGE_DISTANCE or reps.numel() <= 1:
        return reps
    keep, rest = [], reps  # reps is in error order
    while rest.numel() > 0:
        keep.append(rest[0])
        rest = rest[1:][_wrapped_difference(theta[rest[0]], theta[rest[1:]], prismatic) > distance]
    return torch.stack(keep)


def _merge_duplicates(theta: torch.Tensor, err: torch.Tensor, distance: float, prismatic=None) -> torch.Tensor:
    """The most accurate solution of each group of near-identical ones (groups: connected components
    of "closer than ``distance``"), in error order."""
    n = theta.shape[0]
    dev = theta.device
    if n <= 1:
        return torch.arange(n, device=dev)
    w = torch.atan2(torch.sin(theta), torch.cos(theta))  # (n, dof) in [-pi, pi]
    if prismatic is not None:
        w = torch.where(prismatic.to(dev), theta, w)  # prismatic joints do not wrap
    sweep = int(w.std(0).argmax())
    key = w[:, sweep]
    ids = torch.arange(n, device=dev)
    near = key < -math.pi + distance  # also compare across the wrap at +-pi
    if prismatic is not None and bool(prismatic[sweep]):
        near = torch.zeros_like(near)
    key, ids = torch.cat((key, key[near] + 2 * math.pi)), torch.cat((ids, ids[near]))
    order = torch.argsort(key)
    key, ids = key[order], ids[order]
    m = key.shape[0]
    counts = (torch.searchsorted(key, key + distance, right=True) - torch.arange(1, m + 1, device=dev)).clamp_min(0)
    src = torch.repeat_interleave(torch.arange(m, device=dev), counts)
    offset = torch.arange(src.shape[0], device=dev) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    a, b = ids[src], ids[src + 1 + offset]  # candidate pairs: close along the sweep joint
    close = (a != b) & (_wrapped_difference(theta[a], theta[b], prismatic) <= distance)
    a, b = a[close], b[close]
    labels = torch.arange(n, device=dev)
    while a.numel() > 0:  # connected components by propagating the smallest label
        new = labels.clone()
        new.scatter_reduce_(0, a, labels[b], reduce="amin")
        new.scatter_reduce_(0, b, labels[a], reduce="amin")
        new = new[new]  # pointer jumping
        if bool((new == labels).all()):
            break
        labels = new
    best = torch.argsort(err)
    lab = labels[best]
    by_label = torch.argsort(lab, stable=True)  # by label, error order kept within a label
    lab = lab[by_label]
    first = torch.ones_like(lab, dtype=torch.bool)
    first[1:] = lab[1:] != lab[:-1]
    reps = best[by_label[first]]  # the smallest error of each component
    return reps[torch.argsort(err[reps])]
