"""Sample period and accelerations from a velocity sequence, never across trajectory boundaries."""

from __future__ import annotations

import torch

ENDS = ("drop", "one_sided")


def _successor(trajectory: torch.Tensor) -> torch.Tensor:
    """``(n,)`` bool: row t+1 exists and belongs to the same trajectory as row t."""
    same = torch.zeros_like(trajectory, dtype=torch.bool)
    same[:-1] = trajectory[1:] == trajectory[:-1]
    return same


def _check_sequence(x: torch.Tensor, trajectory: torch.Tensor, name: str) -> None:
    if x.ndim != 2:
        raise ValueError(f"expected {name} of shape (n, dof), got {tuple(x.shape)}")
    if trajectory.shape != (x.shape[0],):
        raise ValueError(
            f"expected trajectory of shape ({x.shape[0]},) (one id per row), got {tuple(trajectory.shape)}"
        )
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or inf; repair or drop those rows first")


def estimate_dt(q: torch.Tensor, qd: torch.Tensor, trajectory: torch.Tensor, q_next=None, qd_next=None):
    """Least-squares sample period from the trapezoidal identity ``q(t+1) - q(t) = dt (qd(t) + qd(t+1)) / 2``.

    Pairs of rows are taken within each trajectory only; where the file also stores the next state
    (``q_next``, ``qd_next``, one row ahead), those pairs are used instead, so no row is lost.

    Args:
        q, qd: ``(n, dof)`` positions and velocities in time order.
        trajectory: ``(n,)`` trajectory id per row.
        q_next, qd_next: optional ``(n, dof)`` state one sample after each row.

    Returns:
        ``(dt, relative_residual, n_pairs)``: the estimate in seconds, the RMS of
        ``dq - dt * mean(qd)`` over the RMS of ``dq`` (0 for an exact identity), and the number of pairs used.
    """
    _check_sequence(q, trajectory, "q")
    _check_sequence(qd, trajectory, "qd")
    if (q_next is None) != (qd_next is None):
        raise ValueError("give both q_next and qd_next, or neither")
    if q_next is not None:
        dq, vm = q_next - q, 0.5 * (qd + qd_next)  # (n, dof)
    else:
        same = _successor(trajectory)
        dq = (q[1:] - q[:-1])[same[:-1]]
        vm = 0.5 * (qd[1:] + qd[:-1])[same[:-1]]
    if dq.shape[0] == 0:
        raise ValueError("no two consecutive rows in the same trajectory: cannot estimate a sample period")
    denom = float((vm * vm).sum())
    if denom == 0.0:
        raise ValueError("all velocities are zero: the sample period is not identifiable from q and qd")
    dt = float((dq * vm).sum()) / denom
    res = float(((dq - dt * vm) ** 2).mean().sqrt() / (dq**2).mean().sqrt().clamp_min(1e-300))
    return dt, res, int(dq.shape[0])


def central_difference(qd: torch.Tensor, dt: float, trajectory: torch.Tensor, *, qd_next=None, ends: str = "drop"):
    """Accelerations ``qdd(t) = (qd(t+1) - qd(t-1)) / (2 dt)`` within each trajectory.

    At a row with no predecessor (or no successor) in its trajectory, ``ends="drop"`` marks the row
    as unusable and ``ends="one_sided"`` uses the one-sided difference ``(qd(t+1) - qd(t)) / dt``
    (or ``(qd(t) - qd(t-1)) / dt``). A single-row trajectory has no difference at all and is always dropped.

    Args:
        qd: ``(n, dof)`` velocities in time order.
        dt: sample period in seconds (> 0).
        trajectory: ``(n,)`` trajectory id per row.
        qd_next: optional ``(n, dof)`` velocity one sample after each row (the KUKA/Baxter files store it),
            which gives every row a successor.
        ends: ``"drop"`` or ``"one_sided"``.

    Returns:
        ``(qdd, keep)``: ``(n, dof)`` accelerations (NaN on rows that have none) and the ``(n,)``
        bool mask of rows that have one.
    """
    _check_sequence(qd, trajectory, "qd")
    if ends not in ENDS:
        raise ValueError(f"expected ends in {ENDS}, got {ends!r}")
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ValueError(f"expected a sample period dt > 0 seconds, got {dt!r}")
    same = _successor(trajectory)
    has_prev = torch.zeros_like(same)
    has_prev[1:] = same[:-1]
    nan = torch.full_like(qd, float("nan"))
    prev = torch.where(has_prev[:, None], torch.roll(qd, 1, 0), nan)  # (n, dof)
    if qd_next is not None:
        if qd_next.shape != qd.shape:
            raise ValueError(f"expected qd_next of shape {tuple(qd.shape)}, got {tuple(qd_next.shape)}")
        nxt, has_next = qd_next, torch.ones_like(same)
    else:
        nxt, has_next = torch.where(same[:, None], torch.roll(qd, -1, 0), nan), same
    central = (nxt - prev) / (2 * dt)
    keep = has_prev & has_next
    if ends == "one_sided":
        fwd = (nxt - qd) / dt
        bwd = (qd - prev) / dt
        central = torch.where((has_next & ~has_prev)[:, None], fwd, central)
        central = torch.where((has_prev & ~has_next)[:, None], bwd, central)
        keep = has_prev | has_next
    return torch.where(keep[:, None], central, nan), keep
