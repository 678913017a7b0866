"""Coupled (mimic) joints and what a KBM can learn exactly.

A :class:`~kbm_torch.robots.Robot` whose path holds URDF mimic joints moves its ``n_path`` path joints
as ``p = coupling @ q + coupling_offset`` from its ``dof`` independent joints ``q``. A KBM of order 1
per joint, in ``(1, cos q_k, sin q_k)``, learns the pose exactly iff every independent joint enters
the pose as a trigonometric polynomial of order <= 1, i.e. it drives exactly one path joint with
multiplier ±1 (the offset only shifts the phase). A source that also sits on the path next to its
mimic, or two path joints that mimic one source, give order 2; a non-integer multiplier is no
trigonometric polynomial at all.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch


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


def check_kbm_representable(robot) -> None:
    """Raise unless an order-1-per-joint KBM can represent ``robot``'s kinematics exactly.

    Every independent joint must drive exactly one path joint, a revolute one, with multiplier +1 or
    -1 (any offset). The models are revolute-only: a prismatic joint enters the pose linearly in
    metres, not through ``cos``/``sin``, so it is refused until prismatic support exists. Robots
    with revolute joints and no mimic joints always pass; objects without a ``coupling`` attribute
    (other kinematics models) are not checked.

    Args:
        robot: a :class:`~kbm_torch.robots.Robot` (anything with ``coupling``, ``joint_names``,
            ``path_joint_names``, ``path_joint_types``).

    Raises:
        ValueError: names the first independent joint that breaks the rule (a prismatic path joint,
            or the path joints it drives with their multipliers and its trigonometric order), and
            what to do.
    """
    coupling = getattr(robot, "coupling", None)
    if coupling is None:
        return
    orders = trig_orders(robot.path_joint_types, coupling)
    for k, name in enumerate(robot.joint_names):
        driven = [(robot.path_joint_names[i], float(coupling[i, k]))
                  for i in range(coupling.shape[0]) if float(coupling[i, k]) != 0.0]
        prismatic = [robot.path_joint_names[i] for i in range(coupling.shape[0])
                     if float(coupling[i, k]) != 0.0 and robot.path_joint_types[i] == "prismatic"]
        if prismatic:
            what = "is prismatic" if prismatic == [name] else \
                f"drives the prismatic path joint(s) {', '.join(map(repr, prismatic))}"
            raise ValueError(
                f"joint {name!r} {what}: the KBM / DBM models are revolute-only (a joint enters "
                "through cos/sin of an angle, a prismatic joint moves linearly in metres), so a fit would "
                "extrapolate wrongly; choose an end link / root link whose path has only revolute joints, "
                "or fix the prismatic joint (make it 'fixed' in the URDF)"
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
