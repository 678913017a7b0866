"""Rigid-body dynamics ground truth of a :class:`Robot` with Pinocchio: RNEA, CRBA, gravity, Coriolis, regressor.

The Robot's methods of the same names make it a :class:`~kbm_torch.dynamics.DynamicsModel`
(``Robot.predict`` is :func:`inverse_dynamics`; :func:`friction_torque` is zero).

``tau = M(q) qdd + C(q, qd) qd + g(q)`` (thesis ch. 3.2.2, friction neglected). The Pinocchio model is
built once per Robot from ``robot.urdf`` (bodies from the URDF's ``<inertial>`` tags), every joint off
the Robot's path is locked at 0 (``pin.buildReducedModel``), and the model is cached on the Robot. A Robot
with mimic joints on its path (``robot.is_coupled``) raises NotImplementedError.
Everything is computed in float64 on the CPU with a Python loop over the samples (Pinocchio has no
batched API); results come back in the input's dtype and device, without gradients.

Gravity is Pinocchio's default ``(0, 0, -9.81)`` m/s^2 in the URDF root frame, unless the Robot has a
``gravity_vector`` attribute (a 3-sequence, e.g. set by :func:`~kbm_torch.robots.puma560`) or a
``gravity=`` argument is passed.

Pinocchio is an optional extra: ``pip install "kbm_torch[dynamics]"``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from .._typing import ArrayLike, Device, DType
from .._validation import as_tensor, check_finite, check_last_dim, check_real, check_same_batch
from .robot import Robot

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


def _pinocchio() -> Any:
    try:
        import pinocchio
    except ImportError as err:
        raise ImportError(
            f"robot dynamics need Pinocchio, which is not importable ({err}); "
            'install it with `pip install "kbm_torch[dynamics]"` (the `pin` package)'
        ) from None
    return pinocchio


class _PinModel:
    """The reduced float64 Pinocchio model of one Robot, its Data, and the q -> Pinocchio-config map."""

    def __init__(self, robot: Robot) -> None:
        pin = _pinocchio()
        try:
            full = pin.buildModelFromXML(robot.urdf)
        except Exception as err:  # RuntimeError / ValueError from the C++ URDF parser
            raise ValueError(f"Pinocchio could not build a model from robot.urdf: {err}") from None
        names = list(full.names)[1:]  # names[0] is "universe"
        missing = [n for n in robot.joint_names if n not in names]
        if missing:
            raise ValueError(f"joints {missing} of the Robot are not in Pinocchio's model (it has {names})")
        lock = [full.getJointId(n) for n in names if n not in robot.joint_names]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        got = list(model.names)[1:]
        if got != list(robot.joint_names):
            raise ValueError(
                f"Pinocchio's reduced model orders the joints {got}, the Robot {robot.joint_names}; "
                "expected the same serial path"
            )
        self.model = model
        self.data = model.createData()
        self.dof = robot.dof
        self.n_bodies = model.njoints - 1
        # Continuous joints have nq = 2 in Pinocchio (cos q, sin q); revolute / prismatic nq = 1.
        self.idx_q = [model.joints[j].idx_q for j in range(1, model.njoints)]
        self.nq_joint = [model.joints[j].nq for j in range(1, model.njoints)]
        if model.nv != robot.dof or any(n not in (1, 2) for n in self.nq_joint):
            raise ValueError(
                f"expected one velocity and 1 or 2 configuration entries per joint, got nv={model.nv}, "
                f"nq per joint {self.nq_joint}; only revolute, continuous and prismatic joints are supported"
            )
        self._check_inertias(robot)

    def _check_inertias(self, robot: Robot) -> None:
        # Body j carries the links rigidly attached after joint j; joint j moves bodies j..dof (a chain).
        size = [
            float(self.model.inertias[j].mass) + float(np.trace(self.model.inertias[j].inertia))
            for j in range(1, self.model.njoints)
        ]
        for j in range(self.dof):
            if sum(size[j:]) == 0.0:
                raise ValueError(
                    f"joint {robot.joint_names[j]!r} moves no mass: the URDF has no <inertial> (or only zero ones) on "
                    f"its links and all links after it; dynamics need a URDF with masses and inertias "
                    "(e.g. kbm_torch.robots.panda() or puma560())"
                )

    def config(self, q: np.ndarray) -> np.ndarray:
        """``(dof,)`` joint values -> Pinocchio's ``(nq,)`` configuration."""
        if self.model.nq == self.dof:
            return q
        out = np.empty(self.model.nq)
        for j, (i, n) in enumerate(zip(self.idx_q, self.nq_joint)):
            if n == 1:
                out[i] = q[j]
            else:
                out[i], out[i + 1] = math.cos(q[j]), math.sin(q[j])
        return out

    def set_gravity(self, g: ArrayLike) -> None:
        pin = _pinocchio()
        self.model.gravity = pin.Motion(np.asarray(g, dtype=np.float64), np.zeros(3))


def pinocchio_model(robot: Robot) -> Any:
    """The cached reduced Pinocchio model of ``robot`` (built on first use; joints off the path locked at 0).

    Args:
        robot: a :class:`Robot` whose URDF has ``<inertial>`` data.

    Returns:
        a ``pinocchio.Model`` with ``robot.dof`` joints in ``robot.joint_names`` order.
    """
    return _cached(robot).model


def _check_robot(robot: object) -> None:
    if not isinstance(robot, Robot):
        raise TypeError(f"expected a kbm_torch.robots.Robot, got {type(robot).__name__}")


def _check_uncoupled(robot: Robot) -> None:
    _check_robot(robot)
    if robot.is_coupled:
        raise NotImplementedError(
            f"dynamics of a Robot with mimic joints on its path are not implemented: the path joints "
            f"{robot.path_joint_names} are coupled to the independent joints {robot.joint_names}; "
            "pick an end link whose path has no mimic joints"
        )


def _cached(robot: Robot) -> _PinModel:
    _check_uncoupled(robot)
    cache = getattr(robot, "_pin_model", None)
    if cache is None:
        cache = _PinModel(robot)
        robot._pin_model = cache
    return cache


def _gravity(robot: Robot, gravity: ArrayLike | None) -> tuple[float, float, float]:
    g = getattr(robot, "gravity_vector", None) if gravity is None else gravity
    if g is None:
        return DEFAULT_GRAVITY
    t = torch.as_tensor(g, dtype=torch.float64).detach().cpu()
    if t.shape != (3,) or not bool(torch.isfinite(t).all()):
        raise ValueError(f"expected gravity as 3 finite numbers (m/s^2, URDF root frame), got {t.tolist()}")
    x, y, z = (float(v) for v in t)
    return x, y, z


def _inputs(robot: Robot, **arrays: ArrayLike) -> tuple[list[np.ndarray], torch.Size, torch.Tensor]:
    """Validate ``(..., dof)`` inputs of one dtype/device and one batch shape; return them flattened."""
    _check_robot(robot)
    out: list[torch.Tensor] = []
    first: torch.Tensor | None = None
    first_name = ""
    for name, x in arrays.items():
        check_real(x, name)  # before the cast below, which would drop an imaginary part
        if isinstance(x, torch.Tensor) and not x.is_floating_point():
            x = x.to(robot.dtype if first is None else first.dtype)
        if first is None:
            x = as_tensor(x, name=name, dtype=robot.dtype, device=robot.device)
            first, first_name = x, name
        else:
            x = as_tensor(x, name=name, like=first, owner=first_name)
            check_same_batch(first, x, first_name, name)
        check_last_dim(x, robot.dof, name, _WHAT[name])
        check_finite(x, name)
        out.append(x)
    assert first is not None, "no arrays given"
    batch = first.shape[:-1]
    return [x.detach().reshape(-1, robot.dof).cpu().to(torch.float64).numpy() for x in out], batch, first


_WHAT = {
    "q": "joint positions (rad / m)",
    "qd": "joint velocities (rad/s / m/s)",
    "qdd": "joint accelerations (rad/s^2 / m/s^2)",
}


def _result(values: np.ndarray, batch: torch.Size, like: torch.Tensor, tail: tuple[int, ...]) -> torch.Tensor:
    return torch.from_numpy(values).reshape(*batch, *tail).to(dtype=like.dtype, device=like.device)


def inverse_dynamics(
    robot: Robot, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, *, gravity: ArrayLike | None = None
) -> torch.Tensor:
    """Joint torques of the rigid-body model, ``tau = M(q) qdd + C(q, qd) qd + g(q)`` (Pinocchio RNEA).

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        q, qd, qdd: ``(..., dof)`` joint positions, velocities, accelerations (one dtype and device).
        gravity: ``(3,)`` gravitational acceleration in the URDF root frame; default
            ``robot.gravity_vector`` if set, else ``(0, 0, -9.81)``.

    Returns:
        ``(..., dof)`` torques (N m; N for prismatic joints) in the dtype/device of ``q``.

    Example:
        >>> from kbm_torch.robots import panda
        >>> panda().inverse_dynamics(torch.zeros(7), torch.zeros(7), torch.zeros(7)).shape  # doctest: +SKIP
        torch.Size([7])
    """
    pin = _pinocchio()
    (q64, qd64, qdd64), batch, like = _inputs(robot, q=q, qd=qd, qdd=qdd)
    m = _cached(robot)
    m.set_gravity(_gravity(robot, gravity))
    out = np.empty_like(q64)
    for i in range(q64.shape[0]):
        out[i] = pin.rnea(m.model, m.data, m.config(q64[i]), qd64[i], qdd64[i])
    return _result(out, batch, like, (robot.dof,))


def mass_matrix(robot: Robot, q: ArrayLike) -> torch.Tensor:
    """Joint-space inertia matrix ``M(q)`` (Pinocchio CRBA), full and symmetric.

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        q: ``(..., dof)`` joint positions.

    Returns:
        ``(..., dof, dof)`` symmetric positive definite matrices in the dtype/device of ``q``.
    """
    pin = _pinocchio()
    (q64,), batch, like = _inputs(robot, q=q)
    m = _cached(robot)
    n = robot.dof
    upper = np.triu_indices(n, 1)
    out = np.empty((q64.shape[0], n, n))
    for i in range(q64.shape[0]):
        mi = np.array(pin.crba(m.model, m.data, m.config(q64[i])))
        mi[upper[1], upper[0]] = mi[upper]  # CRBA fills the upper triangle only
        out[i] = mi
    return _result(out, batch, like, (n, n))


def gravity(robot: Robot, q: ArrayLike, *, gravity: ArrayLike | None = None) -> torch.Tensor:
    """Gravity torques ``g(q)`` (the torques that hold the arm still at ``q``).

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        q: ``(..., dof)`` joint positions.
        gravity: ``(3,)`` gravitational acceleration; see :func:`inverse_dynamics`.

    Returns:
        ``(..., dof)`` torques in the dtype/device of ``q``.
    """
    pin = _pinocchio()
    (q64,), batch, like = _inputs(robot, q=q)
    m = _cached(robot)
    m.set_gravity(_gravity(robot, gravity))
    out = np.empty_like(q64)
    for i in range(q64.shape[0]):
        out[i] = pin.computeGeneralizedGravity(m.model, m.data, m.config(q64[i]))
    return _result(out, batch, like, (robot.dof,))


def coriolis(robot: Robot, q: ArrayLike, qd: ArrayLike) -> torch.Tensor:
    """Coriolis and centripetal torques, the vector ``C(q, qd) qd`` (RNEA with ``qdd = 0`` and no gravity).

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        q, qd: ``(..., dof)`` joint positions and velocities.

    Returns:
        ``(..., dof)`` torques in the dtype/device of ``q``.
    """
    pin = _pinocchio()
    (q64, qd64), batch, like = _inputs(robot, q=q, qd=qd)
    m = _cached(robot)
    m.set_gravity((0.0, 0.0, 0.0))
    zero = np.zeros(robot.dof)
    out = np.empty_like(q64)
    for i in range(q64.shape[0]):
        out[i] = pin.rnea(m.model, m.data, m.config(q64[i]), qd64[i], zero)
    return _result(out, batch, like, (robot.dof,))


def friction_torque(robot: Robot, qd: ArrayLike) -> torch.Tensor:
    """Friction torques of the rigid-body model: none (URDF ``<dynamics>`` friction is not modelled).

    The :class:`~kbm_torch.dynamics.DynamicsModel` contract's fourth term, so that
    ``inverse_dynamics == M qdd + coriolis + gravity + friction_torque`` holds for every model.

    Args:
        robot: a :class:`Robot`.
        qd: ``(..., dof)`` joint velocities.

    Returns:
        ``(..., dof)`` zeros in the dtype/device of ``qd``.
    """
    (qd64,), batch, like = _inputs(robot, qd=qd)
    _check_uncoupled(robot)
    return _result(np.zeros_like(qd64), batch, like, (robot.dof,))


def torque_regressor(
    robot: Robot, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, *, gravity: ArrayLike | None = None
) -> torch.Tensor:
    """Joint torque regressor ``Y(q, qd, qdd)``, linear in the inertial parameters: ``Y @ params == tau``.

    Columns are 10 per body (one body per joint of the reduced model, root to tip), in Pinocchio's
    order ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]`` about the joint frame origin
    (``pin.computeJointTorqueRegressor``); see :func:`inertial_parameters`.

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        q, qd, qdd: ``(..., dof)`` joint positions, velocities, accelerations.
        gravity: ``(3,)`` gravitational acceleration; see :func:`inverse_dynamics`.

    Returns:
        ``(..., dof, 10 * dof)`` in the dtype/device of ``q``.
    """
    pin = _pinocchio()
    (q64, qd64, qdd64), batch, like = _inputs(robot, q=q, qd=qd, qdd=qdd)
    m = _cached(robot)
    m.set_gravity(_gravity(robot, gravity))
    p = 10 * m.n_bodies
    out = np.empty((q64.shape[0], robot.dof, p))
    for i in range(q64.shape[0]):
        out[i] = pin.computeJointTorqueRegressor(m.model, m.data, m.config(q64[i]), qd64[i], qdd64[i])
    return _result(out, batch, like, (robot.dof, p))


def inertial_parameters(robot: Robot, *, dtype: DType = None, device: Device = None) -> torch.Tensor:
    """The robot's inertial parameters, the vector that :func:`torque_regressor` multiplies.

    Args:
        robot: a :class:`Robot` from a URDF with inertias.
        dtype, device: of the result; default the robot's.

    Returns:
        ``(10 * dof,)``: per body ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``
        (kg, kg m, kg m^2) in the body's joint frame, inertia about the joint frame origin.
    """
    m = _cached(robot)
    params = np.concatenate([m.model.inertias[j].toDynamicParameters() for j in range(1, m.model.njoints)])
    return torch.from_numpy(params).to(dtype=dtype or robot.dtype, device=device or robot.device)
