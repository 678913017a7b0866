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
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from .robot import Robot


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
