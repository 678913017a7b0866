"""Registration: the measurement frame and the marker offset of a robot seen by a tracker.

Motion capture and laser trackers measure a marker on the robot's end effector in their own frame.
Before any model can be compared with (or learn from) such data, two unknowns must be estimated from
nominal forward kinematics and the measured positions: the transform ``base`` from the robot's base
frame to the tracker's, and the marker's position ``marker`` in the end-effector frame,

    measured_i = base @ pose(theta_i) @ [marker, 1]    (+ noise),

9 unknowns (rotation vector, translation, marker). :func:`register` starts from the closed-form
Kabsch / Umeyama alignment of the nominal end-effector positions (the marker at the flange) and
refines all nine by Gauss-Newton with Levenberg damping on the SO(3) manifold (left perturbations
``R <- exp([dr]) R``), each step an exact linear least-squares solve of the 9 x 9 normal equations.
With ``loss="huber"`` or ``"tukey"`` the steps are iteratively reweighted (scale by the MAD of the
residual distances), so a few mislabelled samples do not bias the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._validation import check_finite
from ..exceptions import FitStatus
from ..solvers.robust import check_robust_options, mad_scale, robust_weights, tuning_constant
from ..transforms import skew, so3_exp

__all__ = ["Registration", "register", "kabsch"]


@dataclass
class Registration:
    """The result of :func:`register`.

    Attributes:
        base: ``(4, 4)`` transform from the robot's base frame to the measurement frame.
        marker: ``(3,)`` marker position in the end-effector frame (zeros when not estimated).
        residuals: ``(n,)`` distances between the registered nominal and the measured positions.
        weights: ``(n,)`` final IRLS weights (ones for ``loss="squared"``): near 0 marks an outlier.
        rms: RMS of the residual distances over the samples with weight > 0.5.
        n_iter: Gauss-Newton iterations.
        status: :attr:`FitStatus.CONVERGED` or :attr:`FitStatus.MAX_ITERATIONS`.
    """

    base: torch.Tensor
    marker: torch.Tensor
    residuals: torch.Tensor
    weights: torch.Tensor
    rms: float
    n_iter: int
    status: FitStatus

    def apply(self, pose: torch.Tensor) -> torch.Tensor:
        """Measured-frame marker positions ``(..., 3)`` of end-effector poses ``(..., 4, 4)``."""
        return _predict(self.base[:3, :3].to(pose), self.base[:3, 3].to(pose), self.marker.to(pose), pose)


def kabsch(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None):
    """The rigid transform ``(R, t)`` minimising ``sum_i w_i |R source_i + t - target_i|^2``.

    Args:
        source, target: ``(n, 3)`` corresponding points.
        weights: ``(n,)`` non-negative weights (None: ones).

    Returns:
        ``R (3, 3)`` (a proper rotation, det +1) and ``t (3,)``.
    """
    w = torch.ones(source.shape[0], dtype=source.dtype, device=source.device) if weights is None else weights
    w = w / w.sum()
    mu_s, mu_t = (w[:, None] * source).sum(0), (w[:, None] * target).sum(0)
    h = ((source - mu_s) * w[:, None]).T @ (target - mu_t)  # (3, 3)
    u, _, vh = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vh.T @ u.T))
    fix = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    r = vh.T @ fix @ u.T
    return r, mu_t - r @ mu_s


def _predict(rot, trans, marker, pose):
    return (rot @ (pose[..., :3, :3] @ marker + pose[..., :3, 3])[..., None])[..., 0] + trans


def register(
    model,
    theta: torch.Tensor,
    measured: torch.Tensor,
    *,
    marker: bool = True,
    loss: str = "squared",
    loss_scale: float | None = None,
    max_iter: int = 100,
    tol: float = 1e-12,
) -> Registration:
    """Estimate the measurement frame (and the marker offset) from nominal FK and measured positions.

    Args:
        model: the nominal kinematics: any :class:`~kbm_torch.kinematics.KinematicsModel` with ``pose``
            (a :class:`~kbm_torch.robots.Robot`, a pose ``KBM``, a ``ComposedKBM``), or one with
            ``position`` only when ``marker=False``.
        theta: ``(n, dof)`` joint angles of the measurements.
        measured: ``(n, 3)`` measured marker positions in the tracker's frame (metres).
        marker: estimate the marker offset (needs end-effector orientations that vary); False: the
            marker is the end-effector origin.
        loss: ``"squared"``, or ``"huber"`` / ``"tukey"`` for data with mislabelled samples.
        loss_scale: the robust loss's scale in metres (None: 1.4826 x the median residual distance).
        max_iter: most Gauss-Newton iterations.
        tol: stop when a step changes the predicted positions by less than this (metres).

    Returns:
        A :class:`Registration`; ``registration.apply(model.pose(theta))`` gives measured-frame positions.

    Raises:
        ValueError: on shapes, NaN / inf, fewer than 3 samples (6 with the marker), or data that do not
            determine the unknowns (collinear positions; one end-effector orientation for the marker).

    Example:
        >>> import torch
        >>> from kbm_torch.calibration import register
        >>> from kbm_torch.robots import from_dh
        >>> arm = from_dh([0.3, 0.2, 0.1], [1.5708, -1.5708, 0.0], [0.1, 0.0, 0.05], dtype=torch.float64)
        >>> theta = torch.rand(40, 3, dtype=torch.float64) * 3
        >>> base = torch.eye(4, dtype=torch.float64); base[:3, 3] = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
        >>> marker = torch.tensor([0.0, 0.02, 0.05], dtype=torch.float64)
        >>> seen = (base @ arm.pose(theta) @ torch.cat([marker, torch.ones(1, dtype=torch.float64)]))[:, :3]
        >>> reg = register(arm, theta, seen)
        >>> bool((reg.base - base).abs().max() < 1e-9), bool((reg.marker - marker).abs().max() < 1e-9)
        (True, True)
    """
    check_robust_options(loss, loss_scale, max_iter, tol)
    theta, measured = torch.as_tensor(theta), torch.as_tensor(measured)
    if measured.ndim != 2 or measured.shape[-1] != 3:
        raise ValueError(f"expected measured positions of shape (n, 3), got {tuple(measured.shape)}")
    if theta.ndim != 2 or theta.shape[0] != measured.shape[0]:
        raise ValueError(
            f"expected theta of shape (n, dof) with one row per measurement (n = {measured.shape[0]}), "
            f"got {tuple(theta.shape)}"
        )
    check_finite(theta, "theta")
    check_finite(measured, "measured")
    need = 6 if marker else 3
    if measured.shape[0] < need:
        raise ValueError(
            f"registration needs at least {need} samples ({'with' if marker else 'without'} the marker), got {measured.shape[0]}"
        )
    f64 = dict(dtype=torch.float64, device=measured.device)
    with torch.no_grad():
        if marker:
            pose = model.pose(theta).to(**f64)
        else:
            pose = torch.eye(4, **f64).repeat(theta.shape[0], 1, 1)
            where = model.position(theta) if hasattr(model, "position") else model.pose(theta)[..., :3, 3]
            pose[:, :3, 3] = where.to(**f64)
    m = measured.to(**f64)
    p = pose[:, :3, 3]
    spread = torch.linalg.svdvals(p - p.mean(0))
    if float(spread[1]) <= 1e-9 * max(float(spread[0]), 1e-300):
        raise ValueError(
            "the nominal end-effector positions are collinear: they do not determine the rotation "
            "of the measurement frame; measure poses spread in space"
        )
    rot, trans = kabsch(p, m)
    u = torch.zeros(3, **f64)
    weights = torch.ones(m.shape[0], **f64)
    lam, status, it = 1e-9, FitStatus.MAX_ITERATIONS, 0

    def residuals(rot, trans, u):
        return _predict(rot, trans, u, pose) - m  # (n, 3)

    for it in range(1, max_iter + 1):
        e = residuals(rot, trans, u)
        dist = e.norm(dim=-1)
        if loss != "squared":
            scale = float(loss_scale) if loss_scale is not None else max(mad_scale(dist), 1e-12)
            weights = robust_weights(dist, loss, tuning_constant(loss) * scale)
        q = (rot @ (pose[:, :3, :3] @ u + p)[..., None])[..., 0]  # R (P_i + Q_i u), (n, 3)
        jac = [-skew(q), torch.eye(3, **f64).expand(m.shape[0], 3, 3)]  # d/d(dr), d/dt
        if marker:
            jac.append(rot @ pose[:, :3, :3])  # d/du
        j = torch.cat(jac, dim=-1)  # (n, 3, k)
        jw = j * weights[:, None, None]
        a = torch.einsum("nik,nil->kl", jw, j)
        g = torch.einsum("nik,ni->k", jw, e)
        if it == 1:
            ev = torch.linalg.eigvalsh(a)
            if float(ev[0]) <= 1e-10 * float(ev[-1]):
                raise ValueError(
                    "the measurements do not determine the registration (its normal equations are singular: "
                    f"eigenvalues {ev.tolist()}); for the marker offset, measure with end-effector orientations "
                    "that vary (or pass marker=False)"
                )
        cost = float((weights * dist**2).sum())
        while True:
            step = torch.linalg.solve(a + lam * torch.diag(a.diagonal()), -g)
            r_new = so3_exp(step[:3]) @ rot
            t_new, u_new = trans + step[3:6], (u + step[6:9]) if marker else u
            d_new = residuals(r_new, t_new, u_new).norm(dim=-1)
            if float((weights * d_new**2).sum()) <= cost or lam > 1e12:
                break
            lam *= 10.0
        moved = float((_predict(r_new, t_new, u_new, pose) - _predict(rot, trans, u, pose)).norm(dim=-1).max())
        rot, trans, u = r_new, t_new, u_new
        lam = max(lam / 10.0, 1e-12)
        if moved < tol:
            status = FitStatus.CONVERGED
            break
    dist = residuals(rot, trans, u).norm(dim=-1)
    if loss != "squared":
        scale = float(loss_scale) if loss_scale is not None else max(mad_scale(dist), 1e-12)
        weights = robust_weights(dist, loss, tuning_constant(loss) * scale)
    inlier = weights > 0.5
    base = torch.eye(4, **f64)
    base[:3, :3], base[:3, 3] = rot, trans
    rms = float(dist[inlier].pow(2).mean().sqrt()) if bool(inlier.any()) else math.nan
    return Registration(base, u, dist, weights, rms, it, status)
