"""Registration: the measurement frame and the marker offset of a robot seen by a tracker.

Motion capture and laser trackers measure a marker on the robot's end effector in their own frame.
Before any model can be compared with (or learn from) such data, two unknowns must be estimated from
nominal forward kinematics and the measured positions: the transform ``base`` from the robot's base
frame to the tracker's, and the marker's position ``marker`` in the end-effector frame,

    measured_i = base @ pose(theta_i) @ [marker, 1]    (+ noise),

9 unknowns (rotation vector, translation, marker). :func:`register` starts from the closed-form
Kabsch alignment of the nominal end-effector positions, alternated with the linear least-squares
solve for the translation and the marker at fixed rotation, and refines all nine by Gauss-Newton with
Levenberg damping on the SO(3) manifold (left perturbations ``R <- exp([dr]) R``), each step an exact
solve of the 9 x 9 normal equations. With ``loss="huber"`` or ``"tukey"`` the least-squares result is
then refined by iteratively reweighted steps (the noise scale from the median residual distance), so
a few mislabelled samples do not bias the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._validation import check_finite
from ..exceptions import FitStatus
from ..solvers.robust import check_robust_options, robust_weights, tuning_constant
from ..transforms import skew, so3_exp

__all__ = ["Registration", "register", "kabsch"]

CHI3_MEDIAN = 1.5382  # median of a chi-3 variable: |3-D Gaussian noise| / sigma
OUTLIER_SIGMAS = 5.0  # robust fits: residual distances beyond 5 sigma (chi-3 tail < 1e-4) are outliers


@dataclass
class Registration:
    """The result of :func:`register`.

    Attributes:
        base: ``(4, 4)`` transform from the robot's base frame to the measurement frame.
        marker: ``(3,)`` marker position in the end-effector frame (zeros when not estimated).
        residuals: ``(n,)`` distances between the registered nominal and the measured positions.
        weights: ``(n,)`` final IRLS weights (ones for ``loss="squared"``): near 0 marks an outlier.
        rms: RMS of the residual distances; for a robust loss over the samples within 5 sigma (the others
            count as outliers).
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
        loss_scale: the noise standard deviation per axis in metres, ``sigma``, whose multiple is the
            robust loss's threshold (1.345 sigma Huber, 4.685 sigma Tukey); None: estimated from the
            median residual distance of the least-squares registration (median / 1.5382, the median
            of a chi-3 variable).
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
            f"registration needs at least {need} samples ({'with' if marker else 'without'} the marker), "
            f"got {measured.shape[0]}"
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
    if not marker:
        spread = torch.linalg.svdvals(p - p.mean(0))
        if float(spread[1]) <= 1e-9 * max(float(spread[0]), 1e-300):
            raise ValueError(
                "the nominal end-effector positions are collinear: they do not determine the rotation "
                "of the measurement frame; measure poses spread in space"
            )
    rot, trans, u = _start(pose, m, marker)
    ones = torch.ones(m.shape[0], **f64)
    ev = torch.linalg.eigvalsh(_normal_matrix(pose, rot, u, marker, ones)[0])  # geometry only: unweighted
    if float(ev[0]) <= 1e-10 * float(ev[-1]):
        raise ValueError(
            "the measurements do not determine the registration (its normal equations are singular: "
            f"eigenvalues {ev.tolist()}); measure poses spread in space and, for the marker offset, with "
            "end-effector orientations that vary (or pass marker=False)"
        )
    # least squares first: the robust weights are computed from a good fit, not from the start
    rot, trans, u, it, status = _gauss_newton(pose, m, rot, trans, u, marker, None, max_iter, tol)
    sigma = None
    if loss != "squared":
        threshold = tuning_constant(loss)

        def weights_of(dist):
            nonlocal sigma
            sigma = float(loss_scale) if loss_scale is not None else max(_sigma(dist), 1e-15)
            w = robust_weights(dist, loss, threshold * sigma)
            if float(w.sum()) <= 1e-12 * w.numel():
                raise ValueError(
                    f"every sample has (almost) zero weight with loss={loss!r} at scale {sigma:.3g} m: the "
                    "registration's residuals are far larger; raise loss_scale (the noise std per axis, "
                    "metres) or pass None to estimate it"
                )
            return w

        rot, trans, u, it2, status = _gauss_newton(pose, m, rot, trans, u, marker, weights_of, max_iter, tol)
        it += it2
    dist = (_predict(rot, trans, u, pose) - m).norm(dim=-1)
    if sigma is None:
        weights, keep = ones, torch.ones_like(ones, dtype=torch.bool)
    else:
        weights = robust_weights(dist, loss, tuning_constant(loss) * sigma)
        keep = dist <= OUTLIER_SIGMAS * sigma
    base = torch.eye(4, **f64)
    base[:3, :3], base[:3, 3] = rot, trans
    rms = float(dist[keep].pow(2).mean().sqrt()) if bool(keep.any()) else math.nan
    return Registration(base, u, dist, weights, rms, it, status)


def _sigma(dist: torch.Tensor) -> float:
    """Noise std per axis from 3-D residual distances: for Gaussian noise the distance is ``sigma`` times
    a chi-3 variable, whose median is 1.5382 (robust to a minority of outliers)."""
    return float(dist.median()) / CHI3_MEDIAN


def _normal_matrix(pose, rot, u, marker, weights):
    q = (rot @ (pose[:, :3, :3] @ u + pose[:, :3, 3])[..., None])[..., 0]  # R (P_i + Q_i u), (n, 3)
    jac = [-skew(q), torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 3, 3)]  # d/d(dr), d/dt
    if marker:
        jac.append(rot @ pose[:, :3, :3])  # d/du
    j = torch.cat(jac, dim=-1)  # (n, 3, k)
    return torch.einsum("nik,nil->kl", j * weights[:, None, None], j), j


def _start(pose, m, marker, rounds: int = 20):
    """A starting point: Kabsch of the flange positions, then (with the marker) alternating linear
    least squares for ``(t, u)`` at fixed ``R`` and Kabsch for ``(R, t)`` at fixed ``u``."""
    p, q = pose[:, :3, 3], pose[:, :3, :3]
    rot, trans = kabsch(p, m)
    u = torch.zeros(3, dtype=m.dtype, device=m.device)
    if not marker:
        return rot, trans, u
    eye = torch.eye(3, dtype=m.dtype, device=m.device).expand(m.shape[0], 3, 3)
    for _ in range(rounds):
        a = torch.cat((eye, rot @ q), dim=-1).reshape(-1, 6)  # m_i - R p_i = t + R Q_i u
        b = (m - p @ rot.T).reshape(-1)
        sol = torch.linalg.lstsq(a, b[:, None]).solution[:, 0]
        u = sol[3:]
        rot, trans = kabsch((q @ u) + p, m)
    return rot, trans, u


def _gauss_newton(pose, m, rot, trans, u, marker, weights_of, max_iter, tol):
    """Levenberg-damped Gauss-Newton on ``(R, t, u)`` (left perturbations of ``R``); ``weights_of(dist)``
    gives IRLS weights per iteration (None: least squares). Returns the point, iterations and status."""
    lam, status, it = 1e-9, FitStatus.MAX_ITERATIONS, 0
    ones = torch.ones(m.shape[0], dtype=m.dtype, device=m.device)
    for it in range(1, max_iter + 1):
        e = _predict(rot, trans, u, pose) - m
        dist = e.norm(dim=-1)
        weights = ones if weights_of is None else weights_of(dist)
        a, j = _normal_matrix(pose, rot, u, marker, weights)
        g = torch.einsum("nik,ni->k", j * weights[:, None, None], e)
        cost = float((weights * dist**2).sum())
        while True:
            step = torch.linalg.solve(a + lam * torch.diag(a.diagonal()), -g)
            r_new = so3_exp(step[:3]) @ rot
            t_new, u_new = trans + step[3:6], (u + step[6:9]) if marker else u
            d_new = (_predict(r_new, t_new, u_new, pose) - m).norm(dim=-1)
            if float((weights * d_new**2).sum()) <= cost:
                break
            lam *= 10.0
            if lam > 1e12:  # no descent direction left: at a minimum of this weighting
                return rot, trans, u, it, FitStatus.CONVERGED
        moved = float((_predict(r_new, t_new, u_new, pose) - _predict(rot, trans, u, pose)).norm(dim=-1).max())
        rot, trans, u = r_new, t_new, u_new
        lam = max(lam / 10.0, 1e-12)
        if moved < tol:
            status = FitStatus.CONVERGED
            break
    return rot, trans, u, it, status
