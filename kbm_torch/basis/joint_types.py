"""Joint kinds of the KBM basis: the one place that branches on ``"revolute"`` / ``"prismatic"``.

As pytorch_kinematics' ``frame.py`` decides a joint's transform by its type (anything else a
``ValueError``), the joint type here decides the joint's three feature functions and nothing else:

- **revolute** (angle ``theta``, radians): ``(1, cos theta, sin theta)``, mapped to the rational
  quadratic Bernstein basis by :func:`~kbm_torch.basis.joint.bezier_matrix` (or the spline variant).
- **prismatic** (coordinate ``d``, metres, stroke ``[low, high]``): ``(1, s, s**2)`` of the
  normalised coordinate ``s = (d - centre) / half_width`` (``s = -1 .. 1`` on the stroke), mapped by
  the constant :func:`bernstein_matrix` to the quadratic Bernstein basis ``((1-u)**2, 2u(1-u), u**2)``,
  ``u = (s + 1) / 2``, on the stroke.

Why a quadratic basis for a prismatic joint. Forward kinematics of a serial chain is affine in a
prismatic coordinate (rotations do not depend on it, the translation moves along a fixed axis of the
preceding frame), so the 2-function basis ``(1, d)`` would already be exact. The quadratic Bernstein
basis is the same line degree-elevated: a control net of three collinear, equidistant points per
prismatic direction, and the fit learns the quadratic coefficient as exactly 0. It costs 3/2 of the
linear basis's parameters per prismatic joint (and, for an exact fit, the ``3**dof`` samples instead
of ``2**n_p 3**(dof - n_p)``), and in return every joint keeps three functions, so the uniform
``(n, dof, 3)`` machinery (meet-in-the-middle contraction, streamed QR, Kronecker changes of basis,
control-net subdivision, export, checkpoints) stays valid unchanged, and the Bernstein basis keeps the
convex-hull and de Casteljau subdivision properties that interval IK relies on.

Why normalised. Raw metres make the features badly scaled and off-centre (a 0.3 m stroke at
0.5 .. 0.8 m has ``s**2`` between 0.25 and 0.64, nearly collinear with 1 and ``s``); on ``[-1, 1]`` the
features are centred and of unit size like ``(1, cos, sin)``, so the circle coordinates of the exact
fit (``diag(1, sqrt2, sqrt2)``), the trigonometric ridge and the Bayesian prior apply to them as they
are. The stroke is held in a buffer of the model (``KBM.stroke``); extrapolation beyond it is exact
(the model is a polynomial in ``s``), only the convex-hull property is confined to the stroke.

All functions are pure tensor maths: no state, no nn.Module; selection uses ``torch.where`` on a
boolean mask, so evaluation is vectorised over joints and free of data-dependent control flow.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .._typing import ArrayLike, Device, DType
from .joint import trig_features, trig_features_derivative

JOINT_TYPES = ("revolute", "prismatic")
# Stroke of a prismatic joint when none is given (metres): the normalised coordinate is then d itself.
DEFAULT_STROKE = (-1.0, 1.0)
# Stroke rows stored for revolute joints (unused by their features; kept finite for checkpoints).
REVOLUTE_ROW = (-math.pi, math.pi)


def check_joint_types(joint_types: str | Sequence[str] | None, dof: int) -> tuple[str, ...]:
    """Validate per-joint kinds: None means all revolute.

    Args:
        joint_types: None or a sequence of ``dof`` strings from :data:`JOINT_TYPES`.
        dof: number of joints.

    Returns:
        a tuple of ``dof`` kinds.

    Raises:
        ValueError: a string instead of a sequence, another length, or an unknown kind.
    """
    if joint_types is None:
        return ("revolute",) * dof
    if isinstance(joint_types, str) or not isinstance(joint_types, Sequence):
        raise ValueError(
            f"joint_types must be a sequence of {dof} kinds from {JOINT_TYPES} (one per joint), got {joint_types!r}"
        )
    types = tuple(joint_types)
    if len(types) != dof:
        raise ValueError(f"joint_types must have {dof} entries (one per joint), got {len(types)}: {types!r}")
    for j, kind in enumerate(types):
        if kind not in JOINT_TYPES:
            hint = " (a fixed joint has no coordinate: leave it out of the chain)" if kind == "fixed" else ""
            raise ValueError(f"joint {j} has joint type {kind!r}: expected one of {JOINT_TYPES}{hint}")
    return types


def prismatic_mask(joint_types: Sequence[str], *, device: Device = None) -> torch.Tensor:
    """``(dof,)`` bool: True where the joint is prismatic."""
    return torch.tensor([k == "prismatic" for k in joint_types], dtype=torch.bool, device=device)


def check_stroke(stroke: ArrayLike | None, joint_types: Sequence[str]) -> torch.Tensor:
    """Per-joint strokes ``(dof, 2)`` float64: ``[low, high]`` of prismatic joints, :data:`REVOLUTE_ROW`
    for revolute ones.

    Args:
        stroke: None (:data:`DEFAULT_STROKE` for every prismatic joint), one pair ``(low, high)`` for
            all of them, ``(n_prismatic, 2)`` (in joint order) or ``(dof, 2)`` (rows of revolute joints
            are ignored, e.g. ``joint_limits``).
        joint_types: validated kinds (:func:`check_joint_types`).

    Raises:
        ValueError: another shape, non-finite bounds or ``low >= high`` for a prismatic joint.
    """
    dof = len(joint_types)
    mask = prismatic_mask(joint_types)
    n_p = int(mask.sum())
    out = torch.tensor(REVOLUTE_ROW, dtype=torch.float64).repeat(dof, 1)
    if n_p == 0:
        return out
    if stroke is None:
        s = torch.tensor(DEFAULT_STROKE, dtype=torch.float64).expand(n_p, 2)
    else:
        # float64 from the start: Python floats must not pass through the default (float32) dtype
        s = torch.as_tensor(stroke, dtype=torch.float64).detach().cpu()
        if s.shape == (2,):
            s = s.expand(n_p, 2)
        elif s.shape == (dof, 2):
            s = s[mask]
        elif s.shape != (n_p, 2):
            raise ValueError(
                f"stroke must be a pair (low, high), ({n_p}, 2) (one row per prismatic joint) or ({dof}, 2) "
                f"(one row per joint), got shape {tuple(s.shape)}"
            )
    if not bool(torch.isfinite(s).all()) or not bool((s[:, 1] > s[:, 0]).all()):
        raise ValueError(f"stroke of a prismatic joint must be finite with low < high (metres), got {s.tolist()}")
    out[mask] = s
    return out


def _centre_half(stroke: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre and half-width ``(dof,)`` of the strokes ``(dof, 2)``."""
    return (stroke[..., 0] + stroke[..., 1]) / 2, (stroke[..., 1] - stroke[..., 0]) / 2


def stroke_coordinate(d: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """Normalised prismatic coordinate ``s = (d - centre) / half_width``; ``(..., dof) -> (..., dof)``."""
    centre, half = _centre_half(stroke.to(d))
    return (d - centre) / half


def polynomial_features(d: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """``(1, s, s**2)`` of the normalised coordinate, ``(..., dof) -> (..., dof, 3)``."""
    s = stroke_coordinate(d, stroke)
    return torch.stack((torch.ones_like(s), s, s * s), dim=-1)


def polynomial_features_derivative(d: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """``d/dd (1, s, s**2) = (0, 1, 2 s) / half_width``, ``(..., dof) -> (..., dof, 3)``."""
    centre, half = _centre_half(stroke.to(d))
    s = (d - centre) / half
    return torch.stack((torch.zeros_like(s), torch.ones_like(s) / half, 2 * s / half), dim=-1)


def joint_features(
    theta: torch.Tensor, prismatic: torch.Tensor | None = None, stroke: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-joint features by joint type: ``(1, cos, sin)`` (revolute) or ``(1, s, s**2)`` (prismatic).

    Args:
        theta: ``(..., dof)`` joint values (radians; metres for prismatic joints).
        prismatic: ``(dof,)`` bool mask, None for all revolute.
        stroke: ``(dof, 2)`` strokes (:func:`check_stroke`); needed with ``prismatic``.

    Returns:
        ``(..., dof, 3)``.
    """
    trig = trig_features(theta)
    if prismatic is None:
        return trig
    if stroke is None:
        raise ValueError("joint_features needs the strokes of the prismatic joints (stroke=)")
    return torch.where(prismatic[:, None], polynomial_features(theta, stroke), trig)


def joint_features_derivative(
    theta: torch.Tensor, prismatic: torch.Tensor | None = None, stroke: torch.Tensor | None = None
) -> torch.Tensor:
    """``d/dtheta_j`` of :func:`joint_features`, ``(..., dof) -> (..., dof, 3)``."""
    trig = trig_features_derivative(theta)
    if prismatic is None:
        return trig
    if stroke is None:
        raise ValueError("joint_features_derivative needs the strokes of the prismatic joints (stroke=)")
    return torch.where(prismatic[:, None], polynomial_features_derivative(theta, stroke), trig)


def bernstein_matrix(*, dtype: DType = None, device: Device = None) -> torch.Tensor:
    """``(3, 3)`` map ``P`` from ``(1, s, s**2)`` to the quadratic Bernstein basis on ``s in [-1, 1]``.

    ``(1-u)**2 = (1 - 2s + s**2)/4``, ``2u(1-u) = (1 - s**2)/2``, ``u**2 = (1 + 2s + s**2)/4`` with
    ``u = (s + 1)/2``: the rows sum to ``(1, 0, 0)`` (a partition of unity). In the normalised
    coordinate it does not depend on the stroke.
    """
    p = torch.tensor([[0.25, -0.5, 0.25], [0.5, 0.0, -0.5], [0.25, 0.5, 0.25]], dtype=torch.float64)
    return p.to(dtype=dtype or torch.get_default_dtype(), device=device)


def bernstein_inverse(*, dtype: DType = None, device: Device = None) -> torch.Tensor:
    """``P^-1``: columns are the Bernstein control values of ``(1, s, s**2)``: ``1 = (1, 1, 1)``,
    ``s = (-1, 0, 1)`` (the line's equidistant points), ``s**2 = (1, -1, 1)`` (its blossom)."""
    p = torch.tensor([[1.0, 1.0, 1.0], [-1.0, 0.0, 1.0], [1.0, -1.0, 1.0]], dtype=torch.float64)
    return p.to(dtype=dtype or torch.get_default_dtype(), device=device)


def joint_type_matrices(revolute_matrices: torch.Tensor, prismatic: torch.Tensor) -> torch.Tensor:
    """Per-joint maps ``(dof, 3, 3)``: ``revolute_matrices`` where revolute, :func:`bernstein_matrix` where prismatic."""
    p = bernstein_matrix(dtype=revolute_matrices.dtype, device=revolute_matrices.device)
    return torch.where(prismatic.to(revolute_matrices.device)[:, None, None], p, revolute_matrices)


def linear_coordinate_coefficients(
    joint_types: Sequence[str], stroke: torch.Tensor, *, dtype: DType = None, device: Device = None
) -> torch.Tensor:
    """Feature coefficients ``(dof, 3)`` of each joint's linear coordinate: ``sin theta`` (revolute,
    ``(0, 0, 1)``, first order in theta) and ``d = centre + half_width s`` (prismatic, ``(centre, half, 0)``)."""
    dof = len(joint_types)
    e = torch.zeros(dof, 3, dtype=torch.float64)
    e[:, 2] = 1
    mask = prismatic_mask(joint_types)
    if bool(mask.any()):
        centre, half = _centre_half(stroke.detach().to("cpu", torch.float64))
        e[mask] = torch.stack((centre, half, torch.zeros_like(half)), dim=-1)[mask]
    return e.to(dtype=dtype or torch.get_default_dtype(), device=device)


# ----------------------------------------------------------------------- subdivision (prismatic)
def _unit_box(low, high, stroke):
    """Box bounds ``(B, dof)`` in the normalised coordinate: centre ``m`` and half-width ``w``."""
    lo, hi = stroke_coordinate(low, stroke), stroke_coordinate(high, stroke)
    return (hi + lo) / 2, (hi - lo) / 2


def polynomial_interval_matrices(low: torch.Tensor, high: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """``G`` with ``beta'(d) = G @ (1, s, s**2)`` the quadratic Bernstein basis of the box ``[low, high]``.

    With ``s' = (s - m) / w`` the box's own normalised coordinate, ``G = P T`` where
    ``(1, s', s'**2) = T (1, s, s**2)``. ``(B, dof)`` bounds in metres -> ``(B, dof, 3, 3)``.
    """
    m, w = _unit_box(low, high, stroke)
    one, zero = torch.ones_like(m), torch.zeros_like(m)
    rows = (
        torch.stack((one, zero, zero), dim=-1),
        torch.stack((-m / w, 1 / w, zero), dim=-1),
        torch.stack((m * m / (w * w), -2 * m / (w * w), 1 / (w * w)), dim=-1),
    )
    t = torch.stack(rows, dim=-2)
    return bernstein_matrix(dtype=t.dtype, device=t.device) @ t


def polynomial_interval_inverse(low: torch.Tensor, high: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """``G^-1 = T^-1 P^-1`` in closed form (the blossom of ``(1, s, s**2)`` on the box: de Casteljau):
    ``T^-1 = [[1, 0, 0], [m, w, 0], [m**2, 2 m w, w**2]]``. ``(B, dof)`` -> ``(B, dof, 3, 3)``."""
    t_inv = polynomial_box_to_stroke(low, high, stroke)
    return t_inv @ bernstein_inverse(dtype=t_inv.dtype, device=t_inv.device)


def polynomial_box_to_stroke(low: torch.Tensor, high: torch.Tensor, stroke: torch.Tensor) -> torch.Tensor:
    """``T^-1``: ``(1, s, s**2) = T^-1 (1, s', s'**2)`` with ``s'`` the box's normalised coordinate,
    ``(B, dof) -> (B, dof, 3, 3)``."""
    m, w = _unit_box(low, high, stroke)
    one, zero = torch.ones_like(m), torch.zeros_like(m)
    rows = (
        torch.stack((one, zero, zero), dim=-1),
        torch.stack((m, w, zero), dim=-1),
        torch.stack((m * m, 2 * m * w, w * w), dim=-1),
    )
    return torch.stack(rows, dim=-2)


def polynomial_bisection_matrices(*, dtype: DType = None, device: Device = None) -> torch.Tensor:
    """``(2, 3, 3)`` de Casteljau split of a quadratic Bézier segment at its midpoint:
    ``S_left = [[1, 1/2, 1/4], [0, 1/2, 1/2], [0, 0, 1/4]]`` and ``S_right`` with both indices reversed
    (the weight-1 case of :func:`~kbm_torch.basis.subdivision.bisection_matrices`; independent of the width)."""
    left = torch.tensor([[1.0, 0.5, 0.25], [0.0, 0.5, 0.5], [0.0, 0.0, 0.25]], dtype=torch.float64)
    return torch.stack((left, left.flip(0, 1))).to(dtype=dtype or torch.get_default_dtype(), device=device)
