"""Coupled (mimic) joints and what a KBM can learn exactly.

A :class:`~kbm_torch.robots.Robot` whose path holds URDF mimic joints moves its ``n_path`` path joints
as ``p = coupling @ q + coupling_offset`` from its ``dof`` independent joints ``q``. A KBM of order 1
per joint, in ``(1, cos q_k, sin q_k)``, learns the pose exactly iff every independent joint enters
the pose as a trigonometric polynomial of order <= 1, i.e. it drives exactly one path joint with
multiplier ±1 (the offset only shifts the phase). A source that also sits on the path next to its
mimic, or two path joints that mimic one source, give order 2; a non-integer multiplier is no
trigonometric polynomial at all.

Prismatic joints: the rotation of a serial chain does not depend on a prismatic coordinate and the
translation is affine in it, so the pose is affine in the vector of prismatic path coordinates. An
independent joint that drives prismatic path joints only (any multipliers and offsets) therefore
enters the pose affinely, and the KBM's prismatic basis (:mod:`kbm_torch.basis.joint_types`) learns
it exactly; one that drives revolute and prismatic path joints enters as ``q cos q``: not representable.

A general coupling (a joint driven by a linear combination of others, as in parallel-linkage torsos:
``p_3 = q_2 + q_3``) cannot be written as URDF mimic joints, which take one source each; pass it to
:class:`~kbm_torch.robots.Robot` as ``coupling=`` (:func:`explicit_coupling`). The rules above are
per column, and the orders add over the revolute path joints a column drives: through ``p_3 = q_2 + q_3``
each of ``q_2, q_3`` contributes order 1 (``cos(q_2 + q_3)`` is bilinear in their cos/sin). Neither can
drive ``p_3`` alone, though: two columns that both drive only ``p_3`` move the chain alike (a
rank-deficient coupling, refused), so one of them, say ``q_2``, also drives ``p_2`` and is order 2. The order is an upper
bound: rotations can cancel (``+1`` and ``-1`` on two parallel axes with only a translation between
them, a parallelogram), which the check does not detect, so it refuses such a robot conservatively.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from .._typing import ArrayLike
from ._urdf_parse import SerialPath

if TYPE_CHECKING:
    from .robot import Robot


def explicit_coupling(
    path: SerialPath,
    coupling: ArrayLike,
    coupling_offset: ArrayLike | None = None,
    *,
    joint_names: Sequence[str] | None = None,
    joint_limits: ArrayLike | None = None,
) -> SerialPath:
    """The same path with its joints driven by an explicit coupling ``p = coupling @ q + coupling_offset``.

    Replaces the URDF's mimic coupling: ``coupling`` covers every movable path joint, mimic ones
    included, and any matrix of full column rank is allowed (a path joint may combine several
    independent joints, which URDF mimic cannot say).

    Args:
        path: the path as parsed (:func:`~kbm_torch.robots._urdf_parse.serial_path`).
        coupling: ``(n_path, dof)`` multipliers, ``coupling[i, k]`` of independent joint k in path joint i.
        coupling_offset: ``(n_path,)`` offsets (radians / metres); None means zeros.
        joint_names: ``dof`` unique names of the independent joints; None: the name of the first path
            joint each drives, or ``q_1 .. q_dof`` where two would share one.
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the independent joints; None: those the URDF
            limits of the path joints each drives imply (through multipliers and offsets, intersected).

    Returns:
        a new :class:`~kbm_torch.robots._urdf_parse.SerialPath`. An independent joint is
        ``"prismatic"`` when it drives prismatic path joints only, else ``"revolute"``.

    Raises:
        ValueError: wrong shapes, non-finite values, a zero column or dependent columns (two
            independent joints that move the chain alike), or bad names / limits.
    """
    n_path = len(path.path_joint_names)
    c = torch.as_tensor(coupling, dtype=torch.float64).detach().cpu()
    if c.ndim != 2 or c.shape[0] != n_path or c.shape[1] < 1:
        raise ValueError(
            f"expected coupling of shape (n_path, dof) = ({n_path}, dof) with one row per movable path joint "
            f"{path.path_joint_names}, got shape {tuple(c.shape)}"
        )
    if not bool(torch.isfinite(c).all()):
        raise ValueError("coupling contains NaN or inf")
    dof = c.shape[1]
    zero = [k for k in range(dof) if not bool(c[:, k].any())]
    if zero:
        raise ValueError(f"coupling column(s) {zero} are zero: such an independent joint moves nothing; drop them")
    rank = int(torch.linalg.matrix_rank(c))
    if rank < dof:
        raise ValueError(
            f"coupling of shape {tuple(c.shape)} has rank {rank} < dof {dof}: some independent joints move the "
            "chain alike (their Jacobian columns are dependent); merge them into one column"
        )
    offset = torch.zeros(n_path, dtype=torch.float64)
    if coupling_offset is not None:
        offset = torch.as_tensor(coupling_offset, dtype=torch.float64).detach().cpu().clone()
        if offset.shape != (n_path,) or not bool(torch.isfinite(offset).all()):
            raise ValueError(
                f"expected coupling_offset as a finite ({n_path},) vector, got shape {tuple(offset.shape)}"
            )
    first = [int(torch.nonzero(c[:, k])[0]) for k in range(dof)]
    if joint_names is None:
        names = [path.path_joint_names[i] for i in first]
        if len(set(names)) < dof:
            names = [f"q_{k + 1}" for k in range(dof)]
    else:
        names = [str(v) for v in joint_names]
        if len(names) != dof or len(set(names)) != dof:
            raise ValueError(f"expected {dof} unique joint_names (one per coupling column), got {list(joint_names)}")
    if joint_limits is None:
        limits = _implied_limits(path.path_limits.to(torch.float64), c, offset)
    else:
        limits = torch.as_tensor(joint_limits, dtype=torch.float64).detach().cpu().clone()
        if (
            limits.shape != (dof, 2)
            or not bool(torch.isfinite(limits).all())
            or bool((limits[:, 0] > limits[:, 1]).any())
        ):
            raise ValueError(
                f"expected joint_limits as finite ({dof}, 2) [lower, upper] rows with lower <= upper, "
                f"got {limits.tolist() if limits.numel() <= 40 else tuple(limits.shape)}"
            )
    types = []
    for k in range(dof):
        kinds = {path.path_joint_types[i] for i in range(n_path) if float(c[i, k]) != 0.0}
        types.append("prismatic" if kinds == {"prismatic"} else "revolute")
    return dataclasses.replace(
        path, joint_names=names, joint_types=types, limits=limits, coupling=c.clone(), coupling_offset=offset
    )


def _implied_limits(path_limits: torch.Tensor, c: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """``(dof, 2)`` limits of the independent joints implied by the path joints' ``(n_path, 2)`` limits.

    Joint k must keep every path joint it drives within its limits: ``p_i = c_ik q_k + o_i`` in
    ``[lo_i, hi_i]`` is ``q_k`` in ``sort((lo_i - o_i) / c_ik, (hi_i - o_i) / c_ik)``; the limits are the
    intersection over the path joints k drives alone (over all it drives, the other sources at zero,
    where it drives none alone).

    Raises:
        ValueError: an empty intersection (the path limits admit no common value: pass joint_limits).
    """
    out = []
    for k in range(c.shape[1]):
        driven = [i for i in range(c.shape[0]) if float(c[i, k]) != 0.0]
        alone = [i for i in driven if int(torch.count_nonzero(c[i])) == 1] or driven
        ends = (path_limits[alone] - offset[alone, None]) / c[alone, k, None]  # (len(alone), 2)
        lo, hi = float(ends.min(-1).values.max()), float(ends.max(-1).values.min())
        if lo > hi:
            raise ValueError(
                f"the limits of the path joints independent joint {k} drives (rows {alone}) admit no common value "
                f"of it: pass joint_limits ({c.shape[1]}, 2) for the independent joints"
            )
        out.append((lo, hi))
    return torch.tensor(out, dtype=torch.float64)


def trig_orders(path_joint_types: Sequence[str], coupling: torch.Tensor) -> list[int | None]:
    """Trigonometric order of the pose in each independent joint.

    Args:
        path_joint_types: ``"revolute"`` or ``"prismatic"`` per path joint.
        coupling: ``(n_path, dof)`` multipliers (``Robot.coupling``).

    Returns:
        per independent joint: the sum of ``|multiplier|`` over the revolute path joints it drives
        when all those multipliers are integers, None when one is not (no trigonometric polynomial);
        0 for a joint that drives prismatic path joints only (they enter linearly, not through
        ``cos``/``sin``).
    """
    out: list[int | None] = []
    for k in range(coupling.shape[1]):
        order: int | None = 0
        for i, kind in enumerate(path_joint_types):
            m = float(coupling[i, k])
            if m == 0.0 or kind != "revolute":
                continue
            if order is None or m != round(m):
                order = None
            else:
                order += abs(round(m))
        out.append(order)
    return out


def kbm_joint_types(robot: Robot) -> list[str]:
    """The KBM joint kind of each independent joint: ``"prismatic"`` where it drives prismatic path
    joints only (it enters the pose affinely), else ``"revolute"``.

    Args:
        robot: anything with ``coupling (n_path, dof)`` and ``path_joint_types``; without ``coupling``,
            its ``joint_types`` (or all revolute).
    """
    coupling = getattr(robot, "coupling", None)
    if coupling is None:
        return list(getattr(robot, "joint_types", None) or ["revolute"] * robot.dof)
    out = []
    for k in range(coupling.shape[1]):
        kinds = {robot.path_joint_types[i] for i in range(coupling.shape[0]) if float(coupling[i, k]) != 0.0}
        out.append("prismatic" if kinds == {"prismatic"} else "revolute")
    return out


def check_kbm_representable(robot: Robot, *, joint_types: Sequence[str] | None = None) -> None:
    """Raise unless a KBM with ``joint_types`` (order 1 per revolute joint, affine per prismatic joint)
    can represent ``robot``'s kinematics exactly.

    Every independent joint must drive either exactly one path joint, a revolute one, with multiplier
    +1 or -1 (any offset), or prismatic path joints only (any multipliers and offsets: the pose is
    affine in them), and the model's kind of each joint must be the robot's
    (:func:`kbm_joint_types`). ``joint_types=None`` means an all-revolute model (the classic KBM, the
    DBM, and every caller that builds ``KBM(dof, ...)``), so a prismatic joint is refused there: build
    the model with ``KBM.for_robot(robot, out_features)``. Objects without a ``coupling`` attribute
    (other kinematics models) are not checked.

    Args:
        robot: a :class:`~kbm_torch.robots.Robot` (anything with ``coupling``, ``joint_names``,
            ``path_joint_names``, ``path_joint_types``).
        joint_types: the per-joint kinds of the model that is to learn it (None: all revolute).

    Raises:
        ValueError: names the first independent joint that breaks the rule (revolute and prismatic
            path joints mixed, the path joints it drives with their multipliers and its trigonometric
            order, or a kind that differs from the model's), and what to do.
    """
    coupling = getattr(robot, "coupling", None)
    if coupling is None:
        return
    orders = trig_orders(robot.path_joint_types, coupling)
    kinds = kbm_joint_types(robot)
    model = ["revolute"] * len(kinds) if joint_types is None else list(joint_types)
    if len(model) != len(kinds):
        raise ValueError(f"the model has {len(model)} joints, the robot {len(kinds)} independent joints")
    for k, name in enumerate(robot.joint_names):
        driven = [
            (robot.path_joint_names[i], float(coupling[i, k]))
            for i in range(coupling.shape[0])
            if float(coupling[i, k]) != 0.0
        ]
        prismatic = [
            robot.path_joint_names[i]
            for i in range(coupling.shape[0])
            if float(coupling[i, k]) != 0.0 and robot.path_joint_types[i] == "prismatic"
        ]
        if prismatic and len(prismatic) < len(driven):
            revolute = [p for p, _ in driven if p not in prismatic]
            raise ValueError(
                f"joint {name!r} drives the prismatic path joint(s) {', '.join(map(repr, prismatic))} and the "
                f"revolute path joint(s) {', '.join(map(repr, revolute))}: the pose is then a product of the "
                "coordinate and its cos/sin, which no KBM basis represents; choose an end link whose path avoids "
                "the coupled joints, or remove the mimic"
            )
        if prismatic:
            if model[k] != "prismatic":
                what = (
                    "is prismatic"
                    if prismatic == [name]
                    else f"drives the prismatic path joint(s) {', '.join(map(repr, prismatic))}"
                )
                raise ValueError(
                    f"joint {name!r} {what}, but the model's joint {k} is revolute (the classic KBM / DBM are "
                    "revolute-only: a joint enters through cos/sin of an angle, a prismatic joint moves linearly "
                    "in metres), so a fit would extrapolate wrongly; build the model with "
                    "KBM.for_robot(robot, out_features) (or joint_types=...), or fix the prismatic joint"
                )
            continue  # affine in the joint: the prismatic basis is exact
        if model[k] != "revolute":
            raise ValueError(
                f"joint {name!r} is revolute for the robot but the model's joint {k} is {model[k]}; build the model "
                "with KBM.for_robot(robot, out_features)"
            )
        if len(driven) == 1 and abs(driven[0][1]) == 1.0:
            continue
        how = ", ".join(f"{p!r} x {m:g}" for p, m in driven)
        order = "not a trigonometric polynomial (non-integer multiplier)" if orders[k] is None else f"order {orders[k]}"
        raise ValueError(
            f"joint {name!r} drives the path joints {how}: the pose is {order} in it, but a KBM of order 1 "
            "per joint needs each independent joint to drive exactly one path joint with multiplier +1 or -1; "
            "choose an end link whose path avoids the coupled joints, or use a model of higher order"
        )
