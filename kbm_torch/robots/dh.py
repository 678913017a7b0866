"""Standard (distal) Denavit-Hartenberg arms as URDF, and the thesis' simulated arm (eq. 6.1)."""

from __future__ import annotations

import math

import torch

from .._typing import ArrayLike, Device, DType
from .robot import Robot

_DH_NAMES = ("a", "alpha", "d", "offset")


def _dh_floats(a, alpha, d, offset) -> dict[str, list[float]]:
    values = {}
    for key, v in zip(_DH_NAMES, (a, alpha, d, offset)):
        t = torch.as_tensor(v, dtype=torch.float64).detach().cpu()
        if t.ndim != 1:
            raise ValueError(f"expected DH parameter {key} as a 1-D list of length dof, got shape {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"DH parameter {key} contains NaN or inf: {t.tolist()}")
        values[key] = t.tolist()
    lengths = {k: len(v) for k, v in values.items()}
    if len(set(lengths.values())) != 1 or lengths["a"] == 0:
        raise ValueError(
            f"expected DH parameters a, alpha, d, offset of one common non-zero length dof, got lengths {lengths}"
        )
    return values


def _origin(a: float, alpha: float, d: float, offset: float) -> str:
    # F = Rz(offset) Tz(d) Tx(a) Rx(alpha) is already in URDF form: xyz = Rz(offset) (a, 0, d) and
    # rpy = (alpha, 0, offset), since Rz(offset) Rx(alpha) = Rz(yaw) Ry(0) Rx(roll). No matrix->rpy
    # conversion is needed, so there is no gimbal-lock case and the numbers are exact.
    xyz = (a * math.cos(offset), a * math.sin(offset), d)
    rpy = (alpha, 0.0, offset)
    return f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>'


def _fmt(values) -> str:
    # repr is the shortest string that round-trips a float64 exactly; + 0.0 turns -0.0 into 0.0.
    return " ".join(repr(float(v) + 0.0) for v in values)


def dh_to_urdf(
    a: ArrayLike, alpha: ArrayLike, d: ArrayLike, offset: ArrayLike | None = None, *, name: str = "dh_arm"
) -> str:
    """URDF text of a standard-DH arm, ``T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.

    Links ``base_link, link_1 .. link_n, ee_link``. Revolute joint ``joint_i`` (axis z, limits
    ``[-pi, pi]``) sits at ``F_{i-1} = Rz(offset_{i-1}) Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1})``
    (identity for i = 1); the fixed ``ee_joint`` to ``ee_link`` carries ``F_n``. Numbers are
    written with ``repr`` so the file is float64-exact.

    Args:
        a: ``(dof,)`` link lengths in metres.
        alpha: ``(dof,)`` link twists in radians.
        d: ``(dof,)`` link offsets in metres.
        offset: ``(dof,)`` joint angle offsets in radians; None means zeros.
        name: the robot name in the URDF.

    Returns:
        The URDF as a str.
    """
    if offset is None:
        offset = [0.0] * len(torch.as_tensor(a).reshape(-1))
    p = _dh_floats(a, alpha, d, offset)
    n = len(p["a"])
    step = [tuple(p[k][i] for k in _DH_NAMES) for i in range(n)]
    lines = [f'<robot name="{name}">', '  <link name="base_link"/>']
    lines += [f'  <link name="link_{i}"/>' for i in range(1, n + 1)]
    lines.append('  <link name="ee_link"/>')
    pi = repr(math.pi)
    for i in range(1, n + 1):
        parent = "base_link" if i == 1 else f"link_{i - 1}"
        origin = _origin(0.0, 0.0, 0.0, 0.0) if i == 1 else _origin(*step[i - 2])
        lines += [
            f'  <joint name="joint_{i}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link_{i}"/>',
            f"    {origin}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="-{pi}" upper="{pi}" effort="0" velocity="0"/>',
            "  </joint>",
        ]
    lines += [
        '  <joint name="ee_joint" type="fixed">',
        f'    <parent link="link_{n}"/>',
        '    <child link="ee_link"/>',
        f"    {_origin(*step[n - 1])}",
        "  </joint>",
        "</robot>",
    ]
    return "\n".join(lines) + "\n"


def from_dh(
    a: ArrayLike,
    alpha: ArrayLike,
    d: ArrayLike,
    offset: ArrayLike | None = None,
    *,
    dtype: DType = None,
    device: Device = None,
    name: str = "dh_arm",
) -> Robot:
    """A :class:`Robot` from standard DH parameters (see :func:`dh_to_urdf`).

    The parameters are kept on the robot as ``robot.dh``, a dict of ``(dof,)`` tensors with keys
    ``a, alpha, d, offset``.

    Args:
        a, alpha, d, offset: ``(dof,)`` each (metres / radians); offset None means zeros.
        dtype, device: of the robot; default ``torch.get_default_dtype()``, CPU.

    Returns:
        A Robot from ``base_link`` to ``ee_link``.

    Example:
        >>> robot = from_dh([0.2, 0.2], [0.0, 0.0], [0.0, 0.0])
        >>> robot.position(torch.zeros(2))
        tensor([0.4000, 0.0000, 0.0000])
    """
    if offset is None:
        offset = [0.0] * len(torch.as_tensor(a).reshape(-1))
    p = _dh_floats(a, alpha, d, offset)
    robot = Robot(dh_to_urdf(a, alpha, d, offset, name=name), "ee_link", "base_link", dtype=dtype, device=device)
    robot._dh64 = {k: torch.tensor(v, dtype=torch.float64) for k, v in p.items()}
    return robot.to()


def thesis_arm(
    dof: int = 6, link: float = 0.2, tool: float = 0.0, *, dtype: DType = None, device: Device = None
) -> Robot:
    """The simulated arm of thesis ch. 6.1, eq. 6.1: ``a_i = link, d_i = 0, alpha_i = 90 deg``.

    ``tool`` lengthens the last link (eq. 6.6: ``a_n = link + tool``; ``tool=0.2`` is the 400 mm
    tool case). At ``theta = 0`` the end effector is at ``(dof * link + tool, 0, 0)``.

    Args:
        dof: number of revolute joints (>= 1).
        link: link length in metres.
        tool: extra length of the last link in metres.
        dtype, device: of the robot.

    Returns:
        A Robot from ``base_link`` to ``ee_link``.
    """
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
        raise ValueError(f"expected dof as an int >= 1, got {dof!r}")
    a = [float(link)] * dof
    a[-1] += float(tool)
    zeros = [0.0] * dof
    return from_dh(a, [math.pi / 2] * dof, zeros, zeros, dtype=dtype, device=device, name=f"thesis_arm_{dof}")
