"""Denavit-Hartenberg parameters of a serial :class:`~kbm_torch.robots.Robot`, read from its joint axes.

:func:`dh_from_robot` turns any serial revolute/prismatic chain (a URDF robot) into the arguments of
:func:`~kbm_torch.robots.from_dh`, so a DH calibration (:class:`~kbm_torch.baselines.DHCalibration`)
can start from a URDF. The construction is the textbook one on the axis lines at the zero
configuration: the DH x axis of each pair of consecutive axes is their common normal. Two virtual
lines close the chain: the root frame's z axis before the first joint (the base transform then
takes what DH cannot), and the end effector's z axis after the last one (the tool transform takes
the rest).

Choices where the geometry leaves freedom (documented, deterministic):

- **Sign of x.** Each x axis is fixed up to its sign by the two lines; the sign is the one closest to
  the previous x axis (the root's x for the first), so the joint offsets are as small as possible
  (``|offset| <= 90 deg``; the Franka Panda's table comes out with all offsets zero). On a tie
  (offset exactly +-90 deg) x is ``z_i x z_{i+1}`` (a twist in ``(0, pi)``) or points from line i to
  line i + 1 (``a >= 0``) for parallel lines.
- **Intersecting axes** (``a = 0``): the origin is the intersection point.
- **Parallel axes**: every perpendicular is a common normal; the one through the point where the
  previous normal meets line i is taken, so that ``d = 0`` along line i.
- **Coincident axes** (parallel at distance 0): x is the previous x axis (offset 0) and the origin
  stays (``a = d = 0``, ``alpha`` 0 or pi).
- **Prismatic joints**: only the direction of their axis matters; their line is taken through the
  joint frame's origin.

Axes closer to parallel than ``parallel_tol`` radians (default 1e-8, about ``sqrt(eps)``: see
:func:`dh_from_robot`) count as parallel. Nearly parallel axes beyond
that give the exact but distant common normal (large ``d``): the known ill-conditioning of DH near
parallel axes (a warning says so).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import torch

from .dh import CONVENTIONS
from .robot import Robot

_TIE = 1e-9  # |x_i . x_{i-1}| below this is a tie (offset +-90 deg)


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm()


def _common_normal(
    p0: torch.Tensor,
    z0: torch.Tensor,
    p1: torch.Tensor,
    z1: torch.Tensor,
    h: torch.Tensor,
    x_prev: torch.Tensor,
    parallel_tol: float,
    length_tol: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The DH common normal from line ``(p0, z0)`` to line ``(p1, z1)``.

    Args:
        p0, z0, p1, z1: ``(3,)`` a point and the unit direction of each line.
        h: ``(3,)`` the point of line 0 where the previous normal meets it.
        x_prev: ``(3,)`` the previous x axis (perpendicular to ``z0``), for the sign and degenerate cases.
        parallel_tol: lines closer to parallel than this (radians) count as parallel.
        length_tol: parallel lines closer than this (metres) count as coincident.

    Returns:
        ``x (3,)`` unit direction of the normal, its feet ``f (3,)`` on line 0 and ``g (3,)`` on line 1.
    """
    c = torch.linalg.cross(z0, z1)
    s = float(c.norm())
    if s > parallel_tol:
        x = c / s
        w = p1 - p0
        b, d0, d1 = float(z0 @ z1), float(z0 @ w), float(z1 @ w)
        f = p0 + (d0 - b * d1) / (s * s) * z0  # closest points of the two lines
        g = p1 + (b * d0 - d1) / (s * s) * z1
    else:
        f = h
        g = p1 + float((h - p1) @ z1) * z1  # the foot of h on line 1
        perp = g - h
        perp = perp - float(perp @ z0) * z0
        if float(perp.norm()) > length_tol:
            x = _unit(perp)
        else:  # coincident: keep the previous x axis
            x = _unit(x_prev - float(x_prev @ z0) * z0)
            g = f
    if float(x @ x_prev) < -_TIE:
        x = -x
    return x, f, g


def _frame(x: torch.Tensor, z: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    x = _unit(x - float(x @ z) * z)  # exactly perpendicular to z
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, torch.linalg.cross(z, x), z, origin
    return m


def _row(m: torch.Tensor, convention: str) -> tuple[tuple[float, float, float, float], float]:
    """``(a, alpha, d, theta)`` of a relative transform of DH form, and how far ``m`` is from that form."""
    r, t = m[:3, :3], m[:3, 3]
    if convention == "standard":  # Rz(theta) Tz(d) Tx(a) Rx(alpha)
        theta = math.atan2(float(r[1, 0]), float(r[0, 0]))
        alpha = math.atan2(float(r[2, 1]), float(r[2, 2]))
        d = float(t[2])
        a = float(t[0]) * math.cos(theta) + float(t[1]) * math.sin(theta)
    else:  # Rx(alpha) Tx(a) Rz(theta) Tz(d)
        theta = math.atan2(-float(r[0, 1]), float(r[0, 0]))
        alpha = math.atan2(-float(r[1, 2]), float(r[2, 2]))
        a = float(t[0])
        d = -math.sin(alpha) * float(t[1]) + math.cos(alpha) * float(t[2])
    rebuilt = _dh_matrix(a, alpha, d, theta, convention)
    return (a, alpha, d, theta), float((rebuilt - m).abs().max())


def _dh_matrix(a: float, alpha: float, d: float, theta: float, convention: str) -> torch.Tensor:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    if convention == "standard":
        rows = [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d]]
    else:
        rows = [[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d]]
    return torch.tensor(rows + [[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)


def _zero_lines(robot: Robot) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """Points and unit directions of the path joints' axes at zero path values, and the end pose."""
    fixed, axes = robot._fixed64, robot._axes64  # float64 masters: (n_path + 1, 4, 4), (n_path, 3)
    t = fixed[0]
    points, dirs = [], []
    for j in range(robot.n_path):
        points.append(t[:3, 3].clone())
        dirs.append(_unit(t[:3, :3] @ axes[j]))
        t = t @ fixed[j + 1]
    return points, dirs, t


def dh_from_robot(
    robot: Robot, convention: str = "modified", *, parallel_tol: float = 1e-8, length_tol: float = 1e-12
) -> dict[str, Any]:
    """DH parameters, base and tool transforms of a serial chain, from its joint axes at zero.

    ``from_dh(**dh_from_robot(robot))`` is the same kinematic chain: equal end-effector poses at every
    configuration (to float64 rounding). The choices where the geometry leaves freedom (sign of the x
    axes, parallel, intersecting and coincident axes) are in the module docstring. Joint values keep
    their meaning: the DH angle of joint i is ``q_i + offset_i`` (its URDF zero is ``offset_i``), so
    ``robot.pose(q) == from_dh(**params).pose(q)``.

    Args:
        robot: a :class:`~kbm_torch.robots.Robot` (revolute and prismatic path joints; mimic or
            explicitly coupled joints are kept as the returned ``coupling``).
        convention: ``"modified"`` (proximal, Craig) or ``"standard"`` (distal).
        parallel_tol: axes closer to parallel than this (radians) count as parallel. The default 1e-8 is
            about ``sqrt(eps)`` of float64: snapping two axes tilted by ``s`` changes the chain by about
            ``s`` (rotation, and ``s`` times the lengths), while the exact common normal of such axes sits
            at about ``L / s`` (``L`` their distance) and its table reproduces the chain only to about
            ``eps * L / s`` (large lengths that cancel); the two are of one order near ``sqrt(eps)``
            (measured, axes 0.3 m apart: tilt 1e-8, 1e-8 snapped vs 1e-9 .. 5e-9 exact; tilt 3e-10,
            3e-10 snapped vs 1.4e-8 exact with 1e9 m lengths). Lower it for an exact but
            ill-conditioned table.
        length_tol: parallel axes closer than this (metres) count as coincident.

    Returns:
        the keyword arguments of :func:`~kbm_torch.robots.from_dh`: ``a, alpha, d, offset`` ``(n_path,)``
        float64 tensors (angles in ``[-pi, pi]``; for a prismatic joint ``d`` is its value at zero),
        ``convention``, ``base (4, 4)`` (root link to the DH base frame), ``tool (4, 4)`` (last DH
        frame to the end link), ``joint_types`` and ``joint_limits (n_path, 2)`` of the path joints,
        and, for a coupled robot, ``coupling (n_path, dof)`` and ``coupling_offset (n_path,)``.

    Raises:
        ValueError: an unknown convention or non-positive tolerances.

    Example:
        >>> params = dh_from_robot(panda())  # doctest: +SKIP
        >>> copy = from_dh(**params, dtype=torch.float64)  # doctest: +SKIP
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"expected convention as one of {CONVENTIONS}, got {convention!r}")
    for name, tol in (("parallel_tol", parallel_tol), ("length_tol", length_tol)):
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"expected {name} as a finite number > 0, got {tol!r}")
    points, dirs, end = _zero_lines(robot)
    n = robot.n_path
    eye = torch.eye(4, dtype=torch.float64)
    # lines -1 (the root's z axis), 0 .. n-1 (the joints), n (the end link's z axis)
    pts = [eye[:3, 3], *points, end[:3, 3]]
    zs = [eye[:3, 2], *dirs, end[:3, 2]]
    x_prev, h = eye[:3, 0], eye[:3, 3]
    normals = []  # (x, f, g) of the normals from line k-1 to line k, k = 0 .. n+1 (index shifted by one)
    for k in range(n + 1):
        x, f, g = _common_normal(pts[k], zs[k], pts[k + 1], zs[k + 1], h, x_prev, parallel_tol, length_tol)
        normals.append((x, f, g))
        x_prev, h = x, g
    if convention == "modified":  # frame i: on line i at the foot of normal i, z along line i
        frames = [_frame(x, zs[k], f) for k, (x, f, _) in enumerate(normals)]
    else:  # frame i: on line i + 1 at the far foot of normal i, z along line i + 1
        frames = [_frame(x, zs[k + 1], g) for k, (x, _, g) in enumerate(normals)]
    rows, worst = [], 0.0
    for i in range(n):
        row, err = _row(torch.linalg.inv(frames[i]) @ frames[i + 1], convention)
        rows.append(row)
        worst = max(worst, err)
    if worst > 1e-9:
        warnings.warn(
            f"dh_from_robot: a joint transform differs from its DH form by {worst:.2g}, so from_dh(**params) "
            "reproduces the robot only to about that: axes within parallel_tol of parallel (or length_tol of "
            "coincident) were snapped; lower the tolerances for an exact but ill-conditioned table",
            RuntimeWarning,
            stacklevel=2,
        )
    a, alpha, d, offset = (torch.tensor(v, dtype=torch.float64) + 0.0 for v in zip(*rows))  # + 0.0: no -0.0
    reach = 1.0 + max(float(p.norm()) for p in pts)
    if float(torch.cat((a, d)).abs().max()) > 1e3 * reach:
        warnings.warn(
            f"dh_from_robot: DH lengths up to {float(torch.cat((a, d)).abs().max()):.3g} m for a chain of reach "
            f"~{reach:.3g} m: two consecutive axes are almost parallel, where DH is ill-conditioned; raise "
            "parallel_tol to treat them as parallel",
            RuntimeWarning,
            stacklevel=2,
        )
    out: dict[str, Any] = dict(
        a=a,
        alpha=alpha,
        d=d,
        offset=offset,
        convention=convention,
        base=frames[0],
        tool=torch.linalg.inv(frames[-1]) @ end,
        joint_types=list(robot.path_joint_types),
        joint_limits=robot.path_joint_limits.clone(),
    )
    if robot.is_coupled:
        out["coupling"] = robot.coupling.clone()
        out["coupling_offset"] = robot.coupling_offset.clone()
    return out
