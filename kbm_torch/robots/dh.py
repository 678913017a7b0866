"""Denavit-Hartenberg arms (standard or modified, with base, tool and fixed intermediate transforms,
revolute or prismatic, coupled joints) as URDF, and the thesis' simulated arm (eq. 6.1)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence

import torch

from .._typing import ArrayLike, Device, DType
from ..transforms import project_to_so3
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


CONVENTIONS = ("standard", "modified")
JOINT_TYPES = ("revolute", "prismatic")


def _transform(value: ArrayLike | None, name: str) -> list[list[float]] | None:
    """A base / tool transform as float64 rows: a ``(4, 4)`` rigid transform, or (a tool) a ``(3,)`` point."""
    if value is None:
        return None
    m = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if m.shape == (3,):
        m = torch.cat((torch.eye(4, dtype=torch.float64)[:, :3], torch.cat((m, m.new_ones(1)))[:, None]), dim=1)
    if m.shape != (4, 4):
        raise ValueError(
            f"expected {name} as a (4, 4) homogeneous transform or a (3,) point in metres, got shape {tuple(m.shape)}"
        )
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{name} contains NaN or inf")
    r = m[:3, :3]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    if (
        float((r.T @ r - torch.eye(3, dtype=torch.float64)).abs().max()) > 1e-9
        or float(torch.linalg.det(r)) < 0
        or not bool((m[3] == bottom).all())
    ):
        raise ValueError(
            f"{name} is not a rigid transform: expected [[R, t], [0, 0, 0, 1]] with R orthonormal and det(R) = +1 "
            "(to 1e-9); re-orthonormalise R, e.g. with kbm_torch.transforms.project_to_so3"
        )
    m = m.clone()
    m[:3, :3] = project_to_so3(r)  # the rotation the URDF will hold: exactly orthonormal (rpy needs it)
    return m.tolist()


def _rpy(r: list[list[float]]) -> tuple[float, float, float]:
    """URDF ``rpy`` of a rotation, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, with no gimbal-lock threshold.

    Yaw and pitch come from the first column; roll from what is left, ``M = (Rz(yaw) Ry(pitch))^T R``,
    a rotation about x: stable for every pitch (at +-90 deg yaw takes what the first column gives and
    roll the rest).
    """
    yaw = math.atan2(r[1][0], r[0][0])
    pitch = math.atan2(-r[2][0], math.hypot(r[0][0], r[1][0]))
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    # rows 1, 2 of (Rz(yaw) Ry(pitch))^T: (-sy, cy, 0) and (sp cy, sp sy, cp)
    row1 = (-sy, cy, 0.0)
    row2 = (sp * cy, sp * sy, cp)
    col = lambda j: (r[0][j], r[1][j], r[2][j])
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    m11, m12 = dot(row1, col(1)), dot(row1, col(2))
    m21, m22 = dot(row2, col(1)), dot(row2, col(2))
    return math.atan2(m21 - m12, m11 + m22), pitch, yaw


def _fixed_joint(name: str, parent: str, child: str, origin: str) -> list[str]:
    return [
        f'  <joint name="{name}" type="fixed">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
        f"    {origin}",
        "  </joint>",
    ]


def _matrix_origin(m: list[list[float]]) -> str:
    return f'<origin xyz="{_fmt([m[0][3], m[1][3], m[2][3]])}" rpy="{_fmt(_rpy(m))}"/>'


def _fixed_frames(fixed: Mapping[int, ArrayLike] | None, n: int) -> dict[int, list[list[float]]]:
    """The fixed intermediate frames as float64 rows, keyed by their 0-based DH row, sorted."""
    if fixed is None:
        return {}
    if not isinstance(fixed, Mapping):
        raise TypeError(
            f"expected fixed as a dict {{row: (4, 4) transform}} (0-based DH rows), got {type(fixed).__name__}"
        )
    out: dict[int, list[list[float]]] = {}
    for key, value in fixed.items():
        if isinstance(key, bool) or not isinstance(key, numbers.Integral) or not 0 <= int(key) < n:
            raise ValueError(
                f"fixed frame keys are 0-based DH rows i, 0 <= i < {n} (the frame sits after row i's "
                f"transform, before row i + 1's), got {key!r}"
            )
        m = _transform(value, f"fixed[{key}]")
        assert m is not None
        out[int(key)] = m
    return dict(sorted(out.items()))


def _joint_kinds(joint_types: Sequence[str] | None, n: int) -> list[str]:
    if joint_types is None:
        return ["revolute"] * n
    kinds = [str(t) for t in joint_types]
    if len(kinds) != n or any(t not in JOINT_TYPES for t in kinds):
        raise ValueError(f"expected joint_types as {n} of {JOINT_TYPES}, got {list(joint_types)}")
    return kinds


def _joint_limits(joint_limits: ArrayLike | None, kinds: list[str]) -> list[tuple[float, float]]:
    n = len(kinds)
    if joint_limits is None:
        return [(-math.pi, math.pi) if k == "revolute" else (-1.0, 1.0) for k in kinds]
    lim = torch.as_tensor(joint_limits, dtype=torch.float64).detach().cpu()
    if lim.shape != (n, 2) or not bool(torch.isfinite(lim).all()) or bool((lim[:, 0] > lim[:, 1]).any()):
        raise ValueError(
            f"expected joint_limits as finite ({n}, 2) [lower, upper] rows with lower <= upper "
            f"(radians / metres), got shape {tuple(lim.shape)}"
        )
    return [(float(lo), float(hi)) for lo, hi in lim.tolist()]


def dh_to_urdf(
    a: ArrayLike,
    alpha: ArrayLike,
    d: ArrayLike,
    offset: ArrayLike | None = None,
    *,
    convention: str = "standard",
    base: ArrayLike | None = None,
    tool: ArrayLike | None = None,
    fixed: Mapping[int, ArrayLike] | None = None,
    joint_types: Sequence[str] | None = None,
    joint_limits: ArrayLike | None = None,
    name: str = "dh_arm",
) -> str:
    """URDF text of a Denavit-Hartenberg arm, ``base @ T_1 C_1 ... T_n C_n @ tool``.

    - ``"standard"`` (distal): ``T_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
    - ``"modified"`` (proximal, Craig): ``T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i + offset_i) Tz(d_i)``, where
      row ``i`` holds Craig's ``(alpha_{i-1}, a_{i-1}, d_i, theta_i)``: the twist and length *before*
      joint ``i`` (the convention of :mod:`kbm_torch.baselines.dh_kinematics`).

    A prismatic joint (``joint_types``) slides along z: ``theta_i`` is then the constant ``offset_i``
    and ``d_i + q_i`` replaces ``d_i``. ``C_i`` is a constant frame (``fixed[i - 1]``, identity where not
    given) between joint i's DH frame and the next joint's: a sensor flange or an offset between DH frames.

    Links ``base_link, link_1 .. link_n, ee_link``. Joint ``joint_i`` (axis z, limits ``[-pi, pi]``, or
    ``joint_limits``). Standard: ``joint_i`` sits at ``F_{i-1} = Rz(offset_{i-1}) Tz(d_{i-1}) Tx(a_{i-1})
    Rx(alpha_{i-1})`` (identity for i = 1) and the fixed ``ee_joint`` carries ``F_n``. Modified: a fixed
    ``twist_i`` joint to a link ``frame_i`` carries ``Rx(alpha_i) Tx(a_i)``, then ``joint_i`` sits at
    ``Tz(d_i) Rz(offset_i)`` (both exact as URDF origins, no conversion), and ``ee_joint`` is the
    identity. A fixed frame after joint i (key ``i - 1``) adds the fixed ``fixed_joint_i`` to a link
    ``fixed_frame_i`` (standard: after a fixed ``dh_joint_i`` to ``dh_frame_i`` that carries ``F_i``), and
    the next joint (or ``ee_joint``) starts there at the identity. A ``base`` adds the fixed
    ``base_joint`` from ``base_link`` to ``dh_base`` first, a ``tool`` the fixed ``tool_joint`` from
    ``flange_link`` to ``ee_link`` last (their rotations as URDF ``rpy``, exact to float64 rounding).
    Numbers are written with ``repr`` so the file is float64-exact.

    Args:
        a: ``(dof,)`` link lengths in metres.
        alpha: ``(dof,)`` link twists in radians.
        d: ``(dof,)`` link offsets in metres.
        offset: ``(dof,)`` joint angle offsets in radians; None means zeros.
        convention: ``"standard"`` or ``"modified"``.
        base: ``(4, 4)`` rigid transform from ``base_link`` (the world, or the measurement frame) to the
            DH base frame; None: identity.
        tool: ``(4, 4)`` rigid transform from the last DH frame (the flange) to the end effector, or a
            ``(3,)`` tool point in the flange frame; None: the flange itself.
        fixed: ``{i: (4, 4)}`` constant transforms (or ``(3,)`` translations), keyed by the 0-based DH
            row ``i`` they follow: it sits after row i's transform and before row i + 1's.
        joint_types: ``"revolute"`` or ``"prismatic"`` per row; None: all revolute.
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` per joint (radians / metres); None: ``[-pi, pi]``
            for a revolute, ``[-1, 1]`` m for a prismatic joint.
        name: the robot name in the URDF.

    Returns:
        The URDF as a str.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"expected convention as one of {CONVENTIONS}, got {convention!r}")
    if offset is None:
        offset = [0.0] * len(torch.as_tensor(a).reshape(-1))
    p = _dh_floats(a, alpha, d, offset)
    base_m, tool_m = _transform(base, "base"), _transform(tool, "tool")
    n = len(p["a"])
    frames = _fixed_frames(fixed, n)
    kinds = _joint_kinds(joint_types, n)
    limits = _joint_limits(joint_limits, kinds)
    step = [tuple(p[k][i] for k in _DH_NAMES) for i in range(n)]
    root = "dh_base" if base_m is not None else "base_link"
    last = "flange_link" if tool_m is not None else "ee_link"
    lines = [f'<robot name="{name}">', '  <link name="base_link"/>']
    if base_m is not None:
        lines.append('  <link name="dh_base"/>')
    lines += [f'  <link name="link_{i}"/>' for i in range(1, n + 1)]
    if convention == "modified":
        lines += [f'  <link name="frame_{i}"/>' for i in range(1, n + 1)]
    if convention == "standard":
        lines += [f'  <link name="dh_frame_{r + 1}"/>' for r in frames]
    lines += [f'  <link name="fixed_frame_{r + 1}"/>' for r in frames]
    if tool_m is not None:
        lines.append('  <link name="flange_link"/>')
    lines.append('  <link name="ee_link"/>')
    if base_m is not None:
        lines += _fixed_joint("base_joint", "base_link", "dh_base", _matrix_origin(base_m))
    identity = _origin(0.0, 0.0, 0.0, 0.0)
    parent, pending = root, identity  # the frame the next joint hangs from, and the origin it still needs
    for i in range(1, n + 1):
        a_i, alpha_i, d_i, offset_i = step[i - 1]
        if convention == "standard":
            origin = pending
        else:
            twist = f'<origin xyz="{_fmt((a_i, 0.0, 0.0))}" rpy="{_fmt((alpha_i, 0.0, 0.0))}"/>'  # Tx(a) Rx(alpha)
            lines += _fixed_joint(f"twist_{i}", parent, f"frame_{i}", twist)
            parent = f"frame_{i}"
            origin = f'<origin xyz="{_fmt((0.0, 0.0, d_i))}" rpy="{_fmt((0.0, 0.0, offset_i))}"/>'  # Tz(d) Rz(offset)
        lower, upper = limits[i - 1]
        lines += [
            f'  <joint name="joint_{i}" type="{kinds[i - 1]}">',
            f'    <parent link="{parent}"/>',
            f'    <child link="link_{i}"/>',
            f"    {origin}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{float(lower)!r}" upper="{float(upper)!r}" effort="0" velocity="0"/>',
            "  </joint>",
        ]
        parent = f"link_{i}"
        # Rz(q) (or Tz(q)) commutes with Rz(offset) Tz(d): the rest of row i is a constant origin
        pending = _origin(*step[i - 1]) if convention == "standard" else identity
        if i - 1 in frames:
            if convention == "standard":
                lines += _fixed_joint(f"dh_joint_{i}", parent, f"dh_frame_{i}", pending)
                parent = f"dh_frame_{i}"
            lines += _fixed_joint(f"fixed_joint_{i}", parent, f"fixed_frame_{i}", _matrix_origin(frames[i - 1]))
            parent, pending = f"fixed_frame_{i}", identity
    lines += _fixed_joint("ee_joint", parent, last, pending)
    if tool_m is not None:
        lines += _fixed_joint("tool_joint", "flange_link", "ee_link", _matrix_origin(tool_m))
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def from_dh(
    a: ArrayLike,
    alpha: ArrayLike,
    d: ArrayLike,
    offset: ArrayLike | None = None,
    *,
    convention: str = "standard",
    base: ArrayLike | None = None,
    tool: ArrayLike | None = None,
    fixed: Mapping[int, ArrayLike] | None = None,
    coupling: ArrayLike | None = None,
    coupling_offset: ArrayLike | None = None,
    joint_types: Sequence[str] | None = None,
    joint_limits: ArrayLike | None = None,
    dtype: DType = None,
    device: Device = None,
    name: str = "dh_arm",
) -> Robot:
    """A :class:`Robot` from DH parameters, standard or modified, with base, tool and fixed intermediate
    transforms and coupled joints (see :func:`dh_to_urdf`).

    The parameters are kept on the robot as ``robot.dh``, a dict of ``(dof,)`` tensors with keys
    ``a, alpha, d, offset``; ``robot.dh_convention``, ``robot.dh_base`` ``(4, 4)``, ``robot.dh_tool``
    ``(4, 4)``, ``robot.dh_fixed`` (``{row: (4, 4)}``) (float64) and ``robot.dh_joint_types`` complete
    them, so :class:`~kbm_torch.baselines.DHCalibration` can start from the robot.

    Coupled joints (parallel-linkage torsos, a joint driven by a linear combination of others): with
    ``coupling`` the DH joint values are ``coupling @ q + coupling_offset`` and the robot's ``dof`` is
    the number of independent joints ``q`` (``robot.coupling``; URDF mimic joints take one source each,
    so the coupling is given to :class:`Robot` explicitly; its independent joints are named after the
    first DH joint each drives and take that joint's limits).

    Args:
        a, alpha, d, offset: ``(n,)`` each (metres / radians); offset None means zeros.
        convention: ``"standard"`` (distal) or ``"modified"`` (proximal, Craig).
        base: ``(4, 4)`` transform from ``base_link`` to the DH base frame; None: identity.
        tool: ``(4, 4)`` transform from the last DH frame to the end effector, or a ``(3,)`` tool point.
        fixed: ``{i: (4, 4)}`` constant transforms after the 0-based DH row ``i`` (before row i + 1).
        coupling: ``(n, dof)`` multipliers of the independent joints in the DH joints; None: identity.
        coupling_offset: ``(n,)`` offsets added to ``coupling @ q`` (radians / metres); None: zeros.
        joint_types: ``"revolute"`` or ``"prismatic"`` per DH row; None: all revolute.
        joint_limits: ``(n, 2)`` limits of the DH joints; None: ``[-pi, pi]`` (revolute), ``[-1, 1]`` m.
        dtype, device: of the robot; default ``torch.get_default_dtype()``, CPU.

    Returns:
        A Robot from ``base_link`` to ``ee_link``.

    Example:
        >>> robot = from_dh([0.2, 0.2], [0.0, 0.0], [0.0, 0.0])
        >>> robot.position(torch.zeros(2))
        tensor([0.4000, 0.0000, 0.0000])
        >>> craig = from_dh([0.0, 0.2], [0.0, 0.0], [0.0, 0.0], convention="modified", tool=[0.2, 0.0, 0.0])
        >>> craig.position(torch.zeros(2))
        tensor([0.4000, 0.0000, 0.0000])
        >>> linkage = from_dh([0.2, 0.2], [0.0, 0.0], [0.0, 0.0], coupling=[[1.0], [-1.0]])  # p_2 = -q_1
        >>> linkage.dof, linkage.position(torch.tensor([0.5]))
        (1, tensor([0.3755, 0.0959, 0.0000]))
    """
    if offset is None:
        offset = [0.0] * len(torch.as_tensor(a).reshape(-1))
    p = _dh_floats(a, alpha, d, offset)
    urdf = dh_to_urdf(
        a,
        alpha,
        d,
        offset,
        convention=convention,
        base=base,
        tool=tool,
        fixed=fixed,
        joint_types=joint_types,
        joint_limits=joint_limits,
        name=name,
    )
    robot = Robot(
        urdf, "ee_link", "base_link", dtype=dtype, device=device, coupling=coupling, coupling_offset=coupling_offset
    )
    robot._dh64 = {k: torch.tensor(v, dtype=torch.float64) for k, v in p.items()}
    robot.dh_convention = convention
    eye = torch.eye(4, dtype=torch.float64)
    base_m, tool_m = _transform(base, "base"), _transform(tool, "tool")
    robot.dh_base = eye if base_m is None else torch.tensor(base_m, dtype=torch.float64)
    robot.dh_tool = eye if tool_m is None else torch.tensor(tool_m, dtype=torch.float64)
    robot.dh_fixed = {i: torch.tensor(m, dtype=torch.float64) for i, m in _fixed_frames(fixed, len(p["a"])).items()}
    robot.dh_joint_types = _joint_kinds(joint_types, len(p["a"]))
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
