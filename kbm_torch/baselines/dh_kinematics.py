"""Batched, differentiable Denavit-Hartenberg forward kinematics (positions) for calibration.

Two conventions, parameters as ``(dof,)`` tensors that may require grad:

- ``"standard"`` (distal, :func:`kbm_torch.robots.from_dh`): ``T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
- ``"modified"`` (proximal, Craig): ``T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i + offset_i) Tz(d_i)``, where row ``i``
  holds Craig's ``(alpha_{i-1}, a_{i-1}, d_i, theta_i)``: the twist and length *before* joint ``i``.

The end effector is ``base @ T_1 C_1 ... T_n C_n @ (tool, 1)``: the point ``tool`` (default the origin) of
the last frame, where ``C_i`` are constant intermediate frames (``fixed={i - 1: C_i}``, keyed by 0-based
row; identity where absent; :func:`kbm_torch.robots.from_dh`'s ``fixed``). :data:`PANDA_MODIFIED_DH` is
the Franka Emika Panda's table from the Franka documentation (flange ``panda_link8`` = tool point
``(0, 0, 0.107)``); it matches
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


def dh_link_transforms(
    theta: torch.Tensor, a, alpha, d, offset, convention: str = "standard", *, fixed: dict | None = None
) -> torch.Tensor:
    """Per-joint transforms ``T_i`` (``T_i @ C_i`` where a fixed frame follows), ``(n, dof) -> (n, dof, 4, 4)``.

    Args:
        theta: ``(n, dof)`` joint angles in radians.
        a, alpha, d, offset: ``(dof,)`` tensors (metres, radians) in theta's dtype / device.
        convention: ``"standard"`` or ``"modified"`` (module docstring).
        fixed: ``{i: (4, 4)}`` constant frames after the 0-based rows ``i``; None: none.
    """
    links = _dh_links(theta, a, alpha, d, offset, convention)
    if not fixed:
        return links
    cols = list(links.unbind(1))
    for i, f in _checked_fixed(fixed, theta.shape[1]).items():
        cols[i] = cols[i] @ f.to(links)
    return torch.stack(cols, dim=1)


def _checked_fixed(fixed: dict | None, dof: int) -> dict:
    if not fixed:
        return {}
    bad = [k for k in fixed if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < dof]
    if bad:
        raise ValueError(f"fixed frame keys are 0-based DH rows 0 <= i < {dof}, got {bad}")
    shapes = {k: tuple(torch.as_tensor(v).shape) for k, v in fixed.items() if tuple(torch.as_tensor(v).shape) != (4, 4)}
    if shapes:
        raise ValueError(f"expected each fixed frame as a (4, 4) transform, got shapes {shapes}")
    return {int(k): torch.as_tensor(v) for k, v in fixed.items()}


def _dh_links(theta: torch.Tensor, a, alpha, d, offset, convention: str) -> torch.Tensor:
    """``T_i`` alone, ``(n, dof) -> (n, dof, 4, 4)``."""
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


def dh_positions(
    theta: torch.Tensor,
    a,
    alpha,
    d,
    offset,
    *,
    convention: str = "standard",
    base: torch.Tensor | None = None,
    tool: torch.Tensor | None = None,
    fixed: dict | None = None,
) -> torch.Tensor:
    """End-effector positions of a DH chain, ``(n, dof) -> (n, 3)``; differentiable in every argument.

    Args:
        theta: ``(n, dof)`` joint angles in radians.
        a, alpha, d, offset: ``(dof,)`` DH parameters.
        convention: ``"standard"`` or ``"modified"``.
        base: optional ``(4, 4)`` transform from the world to the DH base frame.
        tool: optional ``(3,)`` point in the last frame (default its origin).
        fixed: optional ``{i: (4, 4)}`` constant frames after the 0-based rows ``i``.

    Returns:
        ``(n, 3)`` positions in the world (base) frame.
    """
    links = dh_link_transforms(theta, a, alpha, d, offset, convention, fixed=fixed)  # (n, dof, 4, 4)
    pose = links[:, 0]
    for j in range(1, links.shape[1]):
        pose = pose @ links[:, j]
    if base is not None:
        pose = base @ pose
    if tool is None:
        return pose[:, :3, 3]
    return pose[:, :3, 3] + pose[:, :3, :3] @ tool


def dh_positions_and_jacobian(
    theta: torch.Tensor,
    a,
    alpha,
    d,
    offset,
    *,
    convention: str = "standard",
    base: torch.Tensor | None = None,
    tool: torch.Tensor | None = None,
    fixed: dict | None = None,
):
    """Positions and their analytic derivatives with respect to the DH parameters and the tool point.

    The classical identification Jacobian: each parameter moves the end effector ``p`` by a
    translation along, or a rotation about, an axis of the chain's frames ``F_i = base T_1 ... T_i``
    (columns in world coordinates). Standard DH, link i: ``offset_i`` rotates about ``z_{i-1}`` through
    ``o_{i-1}`` (``z_{i-1} x (p - o_{i-1})``), ``d_i`` translates along ``z_{i-1}``, ``a_i`` along ``x_i``,
    ``alpha_i`` rotates about ``x_i`` through ``o_i``. Modified DH: ``alpha_i`` rotates about ``x_{i-1}``
    through ``o_{i-1}``, ``a_i`` translates along ``x_{i-1}``, ``offset_i`` rotates about ``z_i`` through
    ``o_i``, ``d_i`` translates along ``z_i``. The tool point moves ``p`` by ``R_n``. With fixed frames
    ``C_i`` (``fixed``), ``F_i`` means row i's DH frame ``base T_1 C_1 ... T_i`` where row i's own
    parameters act on it, and ``F_i C_i`` where row i + 1's do (``x_i`` and ``z_i`` as above).

    Args:
        theta, a, alpha, d, offset, convention, base, tool, fixed: as :func:`dh_positions`.

    Returns:
        positions ``(n, 3)`` and the Jacobian ``(n, 3, 4 * dof + 3)``, columns ordered
        ``a (dof), alpha (dof), d (dof), offset (dof), tool (3)``.
    """
    links = _dh_links(theta, a, alpha, d, offset, convention)  # (n, dof, 4, 4)
    consts = _checked_fixed(fixed, theta.shape[1])
    n, dof = theta.shape
    before, after = [], []  # row j's DH frame F_{j+1}, and the frame after its fixed frame; each (n, 4, 4)
    pose = torch.eye(4, dtype=theta.dtype, device=theta.device).expand(n, 4, 4)
    if base is not None:
        pose = base.expand(n, 4, 4)
    after.append(pose)
    for j in range(dof):
        pose = pose @ links[:, j]
        before.append(pose)
        if j in consts:
            pose = pose @ consts[j].to(pose)
        after.append(pose)
    fb = torch.stack(before, dim=1)  # (n, dof, 4, 4) frames F_1 .. F_n
    fa = torch.stack(after[:-1], dim=1)  # (n, dof, 4, 4) frames F_0 .. F_{n-1}, after their fixed frames
    rot_n = pose[:, :3, :3]  # (n, 3, 3)
    p = pose[:, :3, 3] if tool is None else pose[:, :3, 3] + rot_n @ tool  # (n, 3)

    def about(f, col):  # the axis `col` of the frames f (n, dof, 4, 4) and the rotation about it through o
        axis = f[..., :3, col]
        return axis, torch.linalg.cross(axis, p[:, None, :] - f[..., :3, 3])

    if convention == "standard":
        da, dalpha = about(fb, 0)
        dd, doffset = about(fa, 2)
    elif convention == "modified":
        da, dalpha = about(fa, 0)
        dd, doffset = about(fb, 2)
    else:
        raise ValueError(f"expected convention as one of {CONVENTIONS}, got {convention!r}")
    cols = torch.cat((da, dalpha, dd, doffset), dim=1).transpose(1, 2)  # (n, 3, 4 dof)
    return p, torch.cat((cols, rot_n), dim=2)


def rotvec_left_jacobian(r: torch.Tensor) -> torch.Tensor:
    """``J_l(r)``, ``(3,) -> (3, 3)``: ``exp([r + e]_x) ~ exp([J_l(r) e]_x) exp([r]_x)`` for small ``e``.

    Hence ``d (exp([r]_x) v) / d r = -[exp([r]_x) v]_x J_l(r)``.
    """
    t2 = (r * r).sum()
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = t2s.sqrt()
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(ts)) / t2s)  # (1 - cos t) / t^2
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (ts - torch.sin(ts)) / (t2s * ts))  # (t - sin t) / t^3
    k = skew(r)
    return torch.eye(3, dtype=r.dtype, device=r.device) + b * k + c * (k @ k)


def skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]_x``, ``(..., 3) -> (..., 3, 3)``: ``[v]_x w = v x w``."""
    zero = torch.zeros_like(v[..., 0])
    return torch.stack(
        (
            torch.stack((zero, -v[..., 2], v[..., 1]), dim=-1),
            torch.stack((v[..., 2], zero, -v[..., 0]), dim=-1),
            torch.stack((-v[..., 1], v[..., 0], zero), dim=-1),
        ),
        dim=-2,
    )


def rotvec_to_rotmat(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula ``exp([r]_x)``, ``(3,) -> (3, 3)``, smooth (and differentiable) at ``r = 0``."""
    t2 = (r * r).sum()
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(ts) / ts)  # sin(t) / t
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(ts)) / t2s)  # (1 - cos t) / t^2
    k = skew(r)
    return torch.eye(3, dtype=r.dtype, device=r.device) + a * k + b * (k @ k)
