"""Batched, differentiable Denavit-Hartenberg forward kinematics (positions) for calibration.

Two conventions, parameters as ``(dof,)`` tensors that may require grad:

- ``"standard"`` (distal, :func:`kbm_torch.robots.from_dh`): ``T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
- ``"modified"`` (proximal, Craig): ``T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i + offset_i) Tz(d_i)``, where row ``i``
  holds Craig's ``(alpha_{i-1}, a_{i-1}, d_i, theta_i)``: the twist and length *before* joint ``i``.

The end effector is ``base @ T_1 ... T_n @ (tool, 1)``: the point ``tool`` (default the origin) of the
last frame. :data:`PANDA_MODIFIED_DH` is the Franka Emika Panda's table from the Franka documentation
(flange ``panda_link8`` = tool point ``(0, 0, 0.107)``); it matches
:func:`kbm_torch.robots.panda` (example-robot-data URDF) to float64 rounding (tests/baselines).
"""
from __future__ import annotations

import math

import torch

CONVENTIONS = ("standard", "modified")

#: Franka Emika Panda, modified DH (Craig), from the Franka "Robot and interface specifications".
PANDA_MODIFIED_DH = {
    "a": (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088),
    "alpha": (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2),
    "d": (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0),
    "offset": (0.0,) * 7,
    "tool": (0.0, 0.0, 0.107),
    "convention": "modified",
}


def dh_link_transforms(theta: torch.Tensor, a, alpha, d, offset, convention: str = "standard") -> torch.Tensor:
    """Per-joint transforms ``T_i``, ``(n, dof) -> (n, dof, 4, 4)``.

    Args:
        theta: ``(n, dof)`` joint angles in radians.
        a, alpha, d, offset: ``(dof,)`` tensors (metres, radians) in theta's dtype / device.
        convention: ``"standard"`` or ``"modified"`` (module docstring).
    """
    q = theta + offset  # (n, dof)
    cq, sq = torch.cos(q), torch.sin(q)
    ca, sa = torch.cos(alpha).expand_as(q), torch.sin(alpha).expand_as(q)
    zero, one = torch.zeros_like(q), torch.ones_like(q)
    a, d = a.expand_as(q), d.expand_as(q)
    if convention == "standard":
        rows = (
            (cq, -sq * ca, sq * sa, a * cq),
            (sq, cq * ca, -cq * sa, a * sq),
            (zero, sa, ca, d),
        )
    elif convention == "modified":
        rows = (
            (cq, -sq, zero, a),
            (sq * ca, cq * ca, -sa, -sa * d),
            (sq * sa, cq * sa, ca, ca * d),
        )
    else:
        raise ValueError(f"expected convention as one of {CONVENTIONS}, got {convention!r}")
    top = torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)  # (n, dof, 3, 4)
    last = torch.stack((zero, zero, zero, one), dim=-1)[..., None, :]  # (n, dof, 1, 4)
    return torch.cat((top, last), dim=-2)


def dh_positions(theta: torch.Tensor, a, alpha, d, offset, *, convention: str = "standard",
                 base: torch.Tensor | None = None, tool: torch.Tensor | None = None) -> torch.Tensor:
    """End-effector positions of a DH chain, ``(n, dof) -> (n, 3)``; differentiable in every argument.

    Args:
        theta: ``(n, dof)`` joint angles in radians.
        a, alpha, d, offset: ``(dof,)`` DH parameters.
        convention: ``"standard"`` or ``"modified"``.
        base: optional ``(4, 4)`` transform from the world to the DH base frame.
        tool: optional ``(3,)`` point in the last frame (default its origin).

    Returns:
        ``(n, 3)`` positions in the world (base) frame.
    """
    links = dh_link_transforms(theta, a, alpha, d, offset, convention)  # (n, dof, 4, 4)
    pose = links[:, 0]
    for j in range(1, links.shape[1]):
        pose = pose @ links[:, j]
    if base is not None:
        pose = base @ pose
    if tool is None:
        return pose[:, :3, 3]
    return pose[:, :3, 3] + pose[:, :3, :3] @ tool


def rotvec_to_rotmat(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``exp([r]_x)``, ``(3,) -> (3, 3)``, smooth (and differentiable) at ``r = 0``."""
    t2 = (r * r).sum()
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(ts) / ts)  # sin(t) / t
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(ts)) / t2s)  # (1 - cos t) / t^2
    zero = torch.zeros_like(r[0])
    k = torch.stack((
        torch.stack((zero, -r[2], r[1])),
        torch.stack((r[2], zero, -r[0])),
        torch.stack((-r[1], r[0], zero)),
    ))
    return torch.eye(3, dtype=r.dtype, device=r.device) + a * k + b * (k @ k)
