"""Small rigid-body helpers in float64: URDF ``rpy``/``xyz`` to matrices, Rodrigues' formula.

Pure tensor math, no robot state. URDF ``rpy`` are fixed-axis (extrinsic) roll-pitch-yaw,
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def rpy_to_rotmat(rpy: Sequence[float]) -> torch.Tensor:
    """URDF roll-pitch-yaw to a rotation matrix, ``Rz(y) Ry(p) Rx(r)``, in float64.

    Args:
        rpy: three Python floats ``(roll, pitch, yaw)`` in radians.

    Returns:
        ``(3, 3)`` float64 tensor.
    """
    r, p, y = (float(v) for v in rpy)
    cr, sr = math.cos(r), math.sin(r)
    cp, sp = math.cos(p), math.sin(p)
    cy, sy = math.cos(y), math.sin(y)
    return torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=torch.float64,
    )


def homogeneous(rot: torch.Tensor, pos: Sequence[float] | torch.Tensor) -> torch.Tensor:
    """Stack a ``(3, 3)`` rotation and a translation of 3 into a ``(4, 4)`` float64 transform."""
    out = torch.eye(4, dtype=torch.float64)
    out[:3, :3] = rot.to(torch.float64)
    out[:3, 3] = torch.as_tensor(pos, dtype=torch.float64)
    return out


def origin_to_matrix(xyz: Sequence[float] | None, rpy: Sequence[float] | None) -> torch.Tensor:
    """URDF ``<origin xyz=... rpy=...>`` to a ``(4, 4)`` float64 transform (missing parts = 0)."""
    xyz = (0.0, 0.0, 0.0) if xyz is None else xyz
    rpy = (0.0, 0.0, 0.0) if rpy is None else rpy
    return homogeneous(rpy_to_rotmat(rpy), xyz)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices: ``skew(v) @ w == v x w``.

    Args:
        v: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)``.
    """
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def rodrigues(k: torch.Tensor, k2: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rotations about unit axes by angles q: ``R = I + sin(q) K + (1 - cos(q)) K^2``.

    Args:
        k: ``(dof, 3, 3)`` skew matrices of the unit axes.
        k2: ``(dof, 3, 3)`` their squares ``K @ K`` (precomputed).
        q: ``(B, dof)`` angles in radians.

    Returns:
        ``(B, dof, 3, 3)``.
    """
    s = torch.sin(q)[..., None, None]  # (B, dof, 1, 1)
    c = (1.0 - torch.cos(q))[..., None, None]
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    return eye + s * k + c * k2
