"""The thesis's PUMA-560 (ch. 6.2): roboticstoolbox-python's DH model with dynamics, as a URDF with inertias."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import torch

from .._typing import ArrayLike, Device, DType
from .dh import _fmt, _origin
from .robot import Robot

TOOL_GYRATION_RADIUS = 1e-3  # m: the tool point mass gets inertia tool_mass * r^2 about each axis


@functools.lru_cache(maxsize=1)
def _rtb_puma() -> tuple[tuple[dict[str, Any], ...], tuple[float, float, float]]:
    """Per-link DH and rigid-body parameters of ``rtb.models.DH.Puma560()`` and its gravity (read once)."""
    try:
        import roboticstoolbox as rtb
    except ImportError as err:
        raise ImportError(
            f"puma560() reads its parameters from roboticstoolbox-python, which is not importable ({err}); "
            'install it with `pip install "kbm_torch[puma]"`'
        ) from None
    import numpy as np

    puma = rtb.models.DH.Puma560()
    if puma.mdh or not (np.allclose(puma.base.A, np.eye(4)) and np.allclose(puma.tool.A, np.eye(4))):
        raise RuntimeError(
            "expected roboticstoolbox's Puma560 as a standard-DH model with identity base and tool transforms; "
            "this roboticstoolbox version differs, so puma560() would be wrong"
        )
    links = []
    for link in puma.links:
        if link.sigma != 0:
            raise RuntimeError("expected 6 revolute joints in roboticstoolbox's Puma560")
        assert link.qlim is not None  # rtb's Puma560 gives every joint its limits
        links.append(
            dict(
                a=float(link.a),
                alpha=float(link.alpha),
                d=float(link.d),
                offset=float(link.offset),
                qlim=tuple(float(v) for v in link.qlim),
                m=float(link.m),
                r=tuple(float(v) for v in link.r),
                I=tuple(tuple(float(v) for v in row) for row in link.I),
            )
        )
    gx, gy, gz = (float(v) for v in puma.gravity)
    return tuple(links), (gx, gy, gz)


def _inertial(mass: float, xyz: Sequence[float], rpy: Sequence[float], inertia: Sequence[Sequence[float]]) -> str:
    (ixx, ixy, ixz), (_, iyy, iyz), (_, _, izz) = inertia
    return (
        f'    <inertial>\n      <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n      <mass value="{_fmt([mass])}"/>\n'
        f'      <inertia ixx="{_fmt([ixx])}" ixy="{_fmt([ixy])}" ixz="{_fmt([ixz])}" '
        f'iyy="{_fmt([iyy])}" iyz="{_fmt([iyz])}" izz="{_fmt([izz])}"/>\n    </inertial>'
    )


def _dh(p: dict[str, Any]) -> tuple[float, float, float, float]:
    return p["a"], p["alpha"], p["d"], p["offset"]


def _link_inertial(p: dict[str, Any]) -> str:
    # rtb gives COM r and inertia I (about the COM) in DH frame i = (URDF frame of link_i) @ F_i with
    # F_i = Rz(offset) Tz(d) Tx(a) Rx(alpha): so the inertial origin is F_i r with rpy (alpha, 0, offset).
    co, so = math.cos(p["offset"]), math.sin(p["offset"])
    ca, sa = math.cos(p["alpha"]), math.sin(p["alpha"])
    rx, ry, rz = p["r"]
    # rotation Rz(offset) Rx(alpha) applied to r, plus the translation (a cos(offset), a sin(offset), d)
    x1, y1, z1 = rx, ca * ry - sa * rz, sa * ry + ca * rz
    xyz = (co * x1 - so * y1 + p["a"] * co, so * x1 + co * y1 + p["a"] * so, z1 + p["d"])
    return _inertial(p["m"], xyz, (p["alpha"], 0.0, p["offset"]), p["I"])


def _check_args(dof: int, tool_mass: float, tool_offset: ArrayLike) -> tuple[int, float, tuple[float, float, float]]:
    if isinstance(dof, bool) or not isinstance(dof, int) or not 1 <= dof <= 6:
        raise ValueError(f"expected dof as an int in 1..6 (the PUMA-560 has 6 joints), got {dof!r}")
    mass = float(tool_mass)
    if not (math.isfinite(mass) and mass >= 0.0):
        raise ValueError(f"expected tool_mass as a finite number >= 0 (kg), got {tool_mass!r}")
    offset = tuple(float(v) for v in torch.as_tensor(tool_offset, dtype=torch.float64).reshape(-1).tolist())
    if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
        raise ValueError(f"expected tool_offset as 3 finite numbers (m, flange frame), got {tool_offset!r}")
    return dof, mass, offset


def puma560_urdf(dof: int = 4, tool_mass: float = 0.0, tool_offset: ArrayLike = (0.0, 0.0, 0.0)) -> str:
    """URDF text of the PUMA-560 with joints ``1..dof`` revolute and the others fixed at 0 (cached per process).

    Links ``base_link, link_1 .. link_6, flange`` (and ``tool`` when ``tool_mass > 0``). Link ``i``
    carries rtb link ``i``'s mass, centre of mass and inertia; the fixed joints keep their links'
    inertia attached. The DH frames follow :func:`~kbm_torch.robots.dh_to_urdf`.

    Args:
        dof: number of moving joints, 1..6.
        tool_mass: kg of a point mass at ``tool_offset`` in the flange frame (0: no tool link).
        tool_offset: ``(3,)`` metres, flange (DH frame 6) coordinates.

    Returns:
        The URDF as a str.
    """
    return _puma560_urdf(*_check_args(dof, tool_mass, tool_offset))


@functools.lru_cache(maxsize=32)
def _puma560_urdf(dof: int, tool_mass: float, tool_offset: tuple[float, float, float]) -> str:
    links, _ = _rtb_puma()
    lines = ['<robot name="puma560">', '  <link name="base_link"/>']
    for i, p in enumerate(links, start=1):
        lines += [f'  <link name="link_{i}">', _link_inertial(p), "  </link>"]
    lines.append('  <link name="flange"/>')
    for i, p in enumerate(links, start=1):
        parent = "base_link" if i == 1 else f"link_{i - 1}"
        origin = _origin(0.0, 0.0, 0.0, 0.0) if i == 1 else _origin(*_dh(links[i - 2]))
        kind = "revolute" if i <= dof else "fixed"
        lines += [
            f'  <joint name="joint_{i}" type="{kind}">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link_{i}"/>',
            f"    {origin}",
        ]
        if kind == "revolute":
            lo, hi = p["qlim"]
            lines += [
                '    <axis xyz="0 0 1"/>',
                f'    <limit lower="{_fmt([lo])}" upper="{_fmt([hi])}" effort="0" velocity="0"/>',
            ]
        lines.append("  </joint>")
    lines += [
        '  <joint name="flange_joint" type="fixed">',
        '    <parent link="link_6"/>',
        '    <child link="flange"/>',
        f"    {_origin(*_dh(links[-1]))}",
        "  </joint>",
    ]
    if tool_mass > 0.0:
        i_tool = tool_mass * TOOL_GYRATION_RADIUS**2
        eye = ((i_tool, 0.0, 0.0), (0.0, i_tool, 0.0), (0.0, 0.0, i_tool))
        lines += [
            '  <link name="tool">',
            _inertial(tool_mass, tool_offset, (0.0, 0.0, 0.0), eye),
            "  </link>",
            '  <joint name="tool_joint" type="fixed">',
            '    <parent link="flange"/>',
            '    <child link="tool"/>',
            '    <origin xyz="0 0 0" rpy="0 0 0"/>',
            "  </joint>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def puma560(
    dof: int = 4,
    *,
    tool_mass: float = 0.0,
    tool_offset: ArrayLike = (0.0, 0.0, 0.0),
    dtype: DType = None,
    device: Device = None,
) -> Robot:
    """The PUMA-560 of thesis ch. 6.2 with rigid-body dynamics (roboticstoolbox-python's ``Puma560()``).

    Standard DH parameters, masses, centres of mass and link inertias are rtb's; friction, motor
    inertia ``Jm`` and gear ratios ``G`` are left out (rigid body only). Joints ``dof+1 .. 6`` are fixed
    at 0 with their links' inertia still attached. The end link is the flange (DH frame 6), so
    ``robot.pose(q)`` equals rtb's ``fkine`` at ``(q, 0, ..., 0)``. Gravity is rtb's ``(0, 0, -9.81)``
    m/s^2 in the base frame (``robot.gravity_vector``). Dynamics via :mod:`kbm_torch.robots.dynamics`
    (Pinocchio).

    Args:
        dof: number of moving joints, 1..6 (the thesis uses 4).
        tool_mass: kg of a tool rigidly attached at the flange, a point mass (inertia
            ``tool_mass * (1 mm)^2`` about each axis) as the extra fixed link ``tool``; 0 means none.
        tool_offset: ``(3,)`` position of the tool mass in the flange frame, metres.
        dtype, device: of the kinematics.

    Returns:
        A :class:`Robot` from ``base_link`` to ``flange`` with ``joint_1 .. joint_<dof>``.

    Raises:
        ImportError: roboticstoolbox-python missing (``pip install "kbm_torch[puma]"``).
        ValueError: dof not in 1..6, a negative or non-finite tool mass, a tool offset not 3 finite numbers.

    Example:
        >>> robot = puma560(4, dtype=torch.float64)  # doctest: +SKIP
        >>> robot.inverse_dynamics(torch.zeros(4), torch.zeros(4), torch.zeros(4))  # doctest: +SKIP
    """
    dof, tool_mass, tool_offset = _check_args(dof, tool_mass, tool_offset)
    robot = Robot(_puma560_urdf(dof, tool_mass, tool_offset), "flange", "base_link", dtype=dtype, device=device)
    robot.gravity_vector = _rtb_puma()[1]
    return robot
