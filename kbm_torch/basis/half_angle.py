"""Per-joint half-angle features: the basis in which a revolute chain's quaternion is exact.

A revolute joint about a fixed unit axis ``u`` is the quaternion ``r(theta) = (cos(theta/2),
sin(theta/2) u)``; a serial chain's end-effector quaternion ``q = C_0 r_1(theta_1) C_1 ... r_d(theta_d) C_d``
(fixed ``C_j``) is therefore *multilinear* in the pairs ``(cos(theta_j/2), sin(theta_j/2))``: it is
a linear map of their tensor product, ``2**dof`` functions (:func:`half_angle_features`). It is not in
the KBM's span ``{1, cos theta_j, sin theta_j}^(x dof)``, whose functions are 2 pi periodic in every
joint while ``q(theta + 2 pi e_j) = -q(theta)``.

The degree-2 monomials ``(c^2, c s, s^2)`` of ``(c, s) = (cos(theta/2), sin(theta/2))``
(:func:`half_angle_square_features`) span exactly ``{1, cos theta, sin theta}`` (``c^2 = (1 + cos)/2``,
``c s = sin / 2``, ``s^2 = (1 - cos)/2``), so their tensor product (``3**dof``) is the KBM's function
space: rotation-matrix entries and positions are exact in it.

Index convention as in :mod:`kbm_torch.basis.tensor`: joint 0 is the least significant digit, the
``(i_0, ..., i_{d-1})`` function has index ``sum_j i_j k**j`` (``k = 2`` or 3).

Pure tensor maths: no state, no nn.Module.
"""

from __future__ import annotations

import math

import torch

from .._typing import ArrayLike, Device, DType

__all__ = [
    "half_angle_features",
    "half_angle_features_derivative",
    "half_angle_square_features",
    "half_angle_square_features_derivative",
    "half_angle_grid",
]


def half_angle_features(theta: torch.Tensor) -> torch.Tensor:
    """``(cos(theta/2), sin(theta/2))`` per joint.

    Args:
        theta: ``(..., dof)`` joint angles in radians.

    Returns:
        ``(..., dof, 2)``.
    """
    h = theta / 2
    return torch.stack((torch.cos(h), torch.sin(h)), dim=-1)


def half_angle_features_derivative(theta: torch.Tensor) -> torch.Tensor:
    """``d/dtheta`` of :func:`half_angle_features`: ``(-sin(theta/2), cos(theta/2)) / 2``, ``(..., dof, 2)``."""
    h = theta / 2
    return torch.stack((-torch.sin(h), torch.cos(h)), dim=-1) / 2


def half_angle_square_features(theta: torch.Tensor) -> torch.Tensor:
    """Degree-2 half-angle monomials ``(c^2, c s, s^2)`` per joint, ``c, s = cos, sin(theta/2)``.

    They equal ``((1 + cos theta)/2, sin(theta)/2, (1 - cos theta)/2)``: the KBM's per-joint space.

    Args:
        theta: ``(..., dof)`` joint angles in radians.

    Returns:
        ``(..., dof, 3)``.
    """
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack(((1 + c) / 2, s / 2, (1 - c) / 2), dim=-1)


def half_angle_square_features_derivative(theta: torch.Tensor) -> torch.Tensor:
    """``d/dtheta`` of :func:`half_angle_square_features`: ``(-sin, cos, sin) / 2``, ``(..., dof, 3)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((-s / 2, c / 2, s / 2), dim=-1)


def half_angle_grid(
    dof: int,
    points: int = 2,
    *,
    half_width: ArrayLike | None = None,
    centre: ArrayLike = 0.0,
    dtype: DType = None,
    device: Device = None,
) -> torch.Tensor:
    """A tensor grid of joint configurations on which a half-angle fit is well posed and signs are exact.

    Per joint the values ``centre + {-w, +w}`` (``points=2``, ``2**dof`` samples: enough for the
    quaternion part) or ``centre + {-w, 0, +w}`` (``points=3``, ``3**dof``: enough for positions too).
    Neighbours on the grid differ in one joint by ``2 w`` (``points=2``) or ``w`` (``points=3``), and
    their true quaternions have the dot product ``cos(difference / 2)``, which fixes their relative sign
    (:func:`kbm_torch.models.quaternion_signs.consistent_quaternion_signs`) unless the difference is near
    ``pi`` (dot near 0). The defaults, ``w = pi/3`` for 2 points and ``w = 2 pi / 3`` for 3 points
    (neighbour dot 0.5 either way), keep the per-joint design well conditioned.

    Args:
        dof: number of joints.
        points: 2 or 3 values per joint.
        half_width: ``w``, scalar or ``(dof,)`` radians, ``0 < w``; None for the default above.
        centre: scalar or ``(dof,)`` radians (e.g. the middle of the joint limits).
        dtype, device: of the result.

    Returns:
        ``(points**dof, dof)``; row ``sum_j i_j points**j`` has joint j at value ``i_j`` (joint 0 varies fastest).

    Raises:
        ValueError: ``points`` not 2 or 3, ``dof < 1``, ``w <= 0``, or a neighbour difference within
            0.05 rad of an odd multiple of pi (sign undetermined).
    """
    if points not in (2, 3):
        raise ValueError(
            f"points must be 2 (quaternion part, 2**dof samples) or 3 (positions too, 3**dof), got {points!r}"
        )
    if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
        raise ValueError(f"dof must be a positive int, got {dof!r}")
    dtype = dtype or torch.get_default_dtype()
    if half_width is None:
        half_width = math.pi / 3 if points == 2 else 2 * math.pi / 3
    w = torch.as_tensor(half_width, dtype=torch.float64).flatten()
    w = w.expand(dof) if w.numel() == 1 else w
    c = torch.as_tensor(centre, dtype=torch.float64).flatten()
    c = c.expand(dof) if c.numel() == 1 else c
    if w.numel() != dof or c.numel() != dof:
        raise ValueError(
            f"half_width and centre must be scalars or have {dof} entries, got {w.numel()} and {c.numel()}"
        )
    if not bool((w > 0).all()) or not bool(torch.isfinite(w).all() & torch.isfinite(c).all()):
        raise ValueError(f"half_width must be finite and > 0 and centre finite, got {w.tolist()} and {c.tolist()}")
    step = 2 * w if points == 2 else w
    odd = torch.remainder(step / 2 - math.pi / 2, math.pi)  # 0 or pi when step is an odd multiple of pi
    if bool((torch.minimum(odd, math.pi - odd) < 0.025).any()):
        raise ValueError(
            f"grid neighbours differ by {step.tolist()} rad, near an odd multiple of pi: their quaternions are "
            "orthogonal and the sign rule cannot relate them; choose another half_width (e.g. the default)"
        )
    offsets = torch.tensor([-1.0, 1.0] if points == 2 else [-1.0, 0.0, 1.0], dtype=torch.float64)
    axes = [c[j] + w[j] * offsets for j in range(dof)]
    # meshgrid 'ij' over joints d-1 .. 0 makes joint 0 the fastest-varying (last) axis
    mesh = torch.meshgrid(*reversed(axes), indexing="ij")
    grid = torch.stack([m.reshape(-1) for m in reversed(mesh)], dim=-1)
    return grid.to(dtype=dtype, device=device)
