"""A serial robot arm from a URDF: float64-exact forward kinematics and geometric Jacobian
(implements :class:`kbm_torch.kinematics.KinematicsModel`)."""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Sequence
from typing import Any

import torch

from .._typing import ArrayLike, Device, DType, UrdfSource
from .._validation import as_tensor, check_finite, check_last_dim, check_real
from ..kinematics import PoseKinematics
from ._geometry import rodrigues, skew
from ._urdf_parse import _parse_xml, parse_urdf, read_urdf_source, serial_path
from ._urdf_xml import stripped_document
from .coupling import explicit_coupling, trig_orders


class Robot(PoseKinematics):
    """Serial chain of revolute/prismatic joints between two links of a URDF.

    Mimic joints on the path (``<mimic joint=J multiplier=m offset=o>``) are coupled to their source:
    the ``n_path`` path joints move as ``p = coupling @ q + coupling_offset`` from the ``dof``
    independent joints ``q`` (a mimic of a mimic resolves to the root source, which may lie off the
    path, e.g. the other finger of a gripper). ``theta`` everywhere means ``q``; Jacobians are
    ``(6, n_path) @ coupling``. Without mimic joints ``coupling`` is the identity.

    The kinematics are computed here, not by pytorch-kinematics, because pytorch-kinematics 0.10
    rounds URDF origins to float32 while parsing (~2e-8 m off in float64). The float64 transforms
    are kept on the CPU as masters, so ``.to(float32).to(float64)`` loses nothing.

    Args:
        urdf: a path (str or pathlib.Path), the file's bytes, or the XML as a str.
        end_link: name of the end-effector link.
        root_link: name of the base link; None means the URDF root. Poses are in this frame.
        dtype: floating dtype of the kinematics; default ``torch.get_default_dtype()``.
        device: device of the kinematics; default CPU.
        coupling: ``(n_path, dof)`` explicit coupling of the path joints, replacing the URDF's mimic
            coupling: ``p = coupling @ q + coupling_offset``, any matrix of full column rank (a path joint
            may be a combination of several independent joints, e.g. a parallel-linkage torso; see
            :func:`kbm_torch.robots.coupling.explicit_coupling`). None: from the URDF.
        coupling_offset: ``(n_path,)`` offsets of an explicit coupling; None: zeros.
        joint_names: ``dof`` names of the independent joints of an explicit coupling; None: the first
            path joint each drives (or ``q_1 .. q_dof``).
        joint_limits: ``(dof, 2)`` limits of the independent joints of an explicit coupling; None: the
            URDF limits of the first path joint each drives.

    Attributes:
        dof: number of independent joints (movable path joints, mimic joints replaced by their sources).
        joint_names: their names, in order of first use on the path, root to tip.
        joint_types: ``"revolute"`` or ``"prismatic"`` per independent joint.
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the independent joints, each its own URDF
            limit (continuous joints, missing limits: ``[-pi, pi]``); metres for a prismatic joint: its
            stroke, which ``KBM.for_robot`` uses (kinds: :func:`kbm_torch.robots.kbm_joint_types`).
        path_joint_names: the ``n_path`` movable joints on the path, root to tip (mimic joints included).
        path_joint_types: ``"revolute"`` or ``"prismatic"`` per path joint.
        path_joint_limits: ``(n_path, 2)`` float64 CPU tensor, the URDF limits of the path joints.
        coupling: ``(n_path, dof)`` float64 CPU tensor, ``coupling[i, k]`` = multiplier of independent
            joint k in path joint i.
        coupling_offset: ``(n_path,)`` float64 CPU tensor of offsets.
        is_coupled: True when the path holds a mimic joint or an explicit coupling is not the identity.
        trig_orders: per independent joint, the trigonometric order of the pose in it (1 for an
            ordinary revolute joint, None for a non-integer multiplier, 0 for prismatic only; see
            :func:`kbm_torch.robots.coupling.trig_orders` and ``check_kbm_representable``).
        urdf: the URDF document as text (for Pinocchio).
        root_link, end_link: link names.
        dtype, device: where the kinematics live.
        chain: the pytorch-kinematics ``SerialChain`` of the same path (built on first use, from the
            URDF's links and joints only; it takes the ``n_path`` path joint values).

    Example:
        >>> robot = from_urdf("panda.urdf", "panda_link8")  # doctest: +SKIP
        >>> robot.position(torch.zeros(robot.dof)).shape  # doctest: +SKIP
        torch.Size([3])
    """

    # optional, set from outside (read with getattr defaults): the gravity of robots that carry one
    # (puma560) and the Pinocchio model cached by kbm_torch.robots.dynamics
    gravity_vector: ArrayLike
    _pin_model: Any

    def __init__(
        self,
        urdf: UrdfSource,
        end_link: str,
        root_link: str | None = None,
        *,
        dtype: DType = None,
        device: Device = None,
        coupling: ArrayLike | None = None,
        coupling_offset: ArrayLike | None = None,
        joint_names: Sequence[str] | None = None,
        joint_limits: ArrayLike | None = None,
    ) -> None:
        self.urdf, self._xml_bytes = read_urdf_source(urdf)
        path = serial_path(parse_urdf(self._xml_bytes), end_link, root_link)
        if coupling is not None:
            path = explicit_coupling(
                path, coupling, coupling_offset, joint_names=joint_names, joint_limits=joint_limits
            )
        elif coupling_offset is not None or joint_names is not None or joint_limits is not None:
            raise ValueError(
                "coupling_offset, joint_names and joint_limits describe an explicit coupling: pass coupling= "
                "(n_path, dof) too (without it the joints and their limits come from the URDF)"
            )
        self.root_link, self.end_link = path.root_link, path.end_link
        self.joint_names = list(path.joint_names)
        self.joint_types = list(path.joint_types)
        self.dof = len(self.joint_names)
        self.path_joint_names = list(path.path_joint_names)
        self.path_joint_types = list(path.path_joint_types)
        self.n_path = len(self.path_joint_names)
        # float64 CPU masters; working copies follow dtype/device.
        self.coupling = path.coupling  # (n_path, dof)
        self.coupling_offset = path.coupling_offset  # (n_path,)
        eye = torch.eye(self.n_path, dtype=torch.float64)
        self.is_coupled = (
            self.path_joint_names != self.joint_names
            or bool(path.coupling_offset.any())
            or path.coupling.shape != eye.shape
            or not bool((path.coupling == eye).all())
        )
        self.path_joint_limits = path.path_limits  # (n_path, 2)
        self.trig_orders = trig_orders(self.path_joint_types, self.coupling)
        self._fixed64 = path.fixed  # (n_path + 1, 4, 4)
        self._axes64 = path.axes  # (n_path, 3)
        self._limits64 = path.limits  # (dof, 2)
        self._is_revolute = torch.tensor([t == "revolute" for t in self.path_joint_types])
        self._chain: Any = None  # pytorch-kinematics SerialChain, built on first use
        self.dh: dict[str, torch.Tensor] | None = None
        self._dh64: dict[str, torch.Tensor] | None = None
        # set by from_dh: the convention and the base / tool transforms (float64) of robot.dh
        self.dh_convention: str | None = None
        self.dh_base: torch.Tensor | None = None
        self.dh_tool: torch.Tensor | None = None
        self.dh_fixed: dict[int, torch.Tensor] = {}  # constant frames after 0-based DH rows
        self.dh_joint_types: list[str] | None = None
        self.dtype = torch.get_default_dtype()
        self.device = torch.device("cpu")
        self.to(dtype=dtype or self.dtype, device=device or self.device)

    # ------------------------------------------------------------------ state
    def to(self, dtype: DType = None, device: Device = None) -> Robot:
        """Move the kinematics (and ``chain``, if built) to ``dtype``/``device``; returns self."""
        if dtype is not None:
            if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
                raise TypeError(f"expected a floating torch dtype such as torch.float64, got {dtype!r}")
            self.dtype = dtype
        if device is not None:
            self.device = torch.device(device)
        kw: dict[str, Any] = dict(dtype=self.dtype, device=self.device)
        self._fixed = self._fixed64.to(**kw)  # (n_path + 1, 4, 4)
        self._axes = self._axes64.to(**kw)  # (n_path, 3)
        self._k = skew(self._axes64).to(**kw)  # (n_path, 3, 3)
        self._coupling_t = self.coupling.T.to(**kw)  # (dof, n_path)
        self._offset = self.coupling_offset.to(**kw)
        self._k2 = (skew(self._axes64) @ skew(self._axes64)).to(**kw)
        self._rev = self._is_revolute.to(self.device)
        self.joint_limits = self._limits64.to(**kw)
        if self._dh64 is not None:
            self.dh = {k: v.to(**kw) for k, v in self._dh64.items()}
        if self._chain is not None:
            self._chain = self._chain.to(dtype=self.dtype, device=self.device)
        return self

    @property
    def chain(self) -> Any:
        """The pytorch-kinematics ``SerialChain`` of the same path, in this robot's dtype/device.

        Its origins were rounded to float32 by pytorch-kinematics: use it as a structural
        reference, not as float64 ground truth.
        """
        if self._chain is None:
            import pytorch_kinematics as pk

            sink = io.StringIO()
            with contextlib.redirect_stderr(sink), contextlib.redirect_stdout(sink):
                doc = stripped_document(_parse_xml(self._xml_bytes))
                chain = pk.build_serial_chain_from_urdf(doc, self.end_link, self.root_link)
            self._chain = chain.to(dtype=self.dtype, device=self.device)
        return self._chain

    def __repr__(self) -> str:
        coupled = f", n_path={self.n_path}" if self.is_coupled else ""
        return (
            f"Robot(dof={self.dof}{coupled}, {self.root_link!r} -> {self.end_link!r}, "
            f"dtype={self.dtype}, device={self.device})"
        )

    # ------------------------------------------------------------- kinematics
    def _check_theta(self, theta: ArrayLike) -> torch.Tensor:
        check_real(theta, "theta")  # before the cast below, which would drop an imaginary part
        if isinstance(theta, torch.Tensor) and not theta.is_floating_point():
            theta = theta.to(self.dtype)
        theta = as_tensor(theta, name="theta", like=self._axes, owner="the robot")
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World transforms of each joint frame and of the end effector.

        Args:
            q: ``(B, dof)`` validated independent joint values.

        Returns:
            ``(B, n_path, 4, 4)`` path joint frames (where each axis is expressed) and ``(B, 4, 4)`` pose.
        """
        if self.is_coupled:
            q = q @ self._coupling_t + self._offset  # (B, n_path) path joint values
        b = q.shape[0]
        rot = rodrigues(self._k, self._k2, q)  # (B, n_path, 3, 3)
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand_as(rot)
        rev = self._rev[:, None, None]
        rot = torch.where(rev, rot, eye)
        trans = (
            torch.where(self._rev[:, None], torch.zeros_like(self._axes), self._axes) * q[..., None]
        )  # (B, n_path, 3)
        top = torch.cat([rot, trans[..., None]], dim=-1)  # (B, n_path, 3, 4)
        bottom = self._fixed[0, 3:].expand(b, self.n_path, 1, 4)
        motion = torch.cat([top, bottom], dim=-2)  # (B, n_path, 4, 4)

        t = self._fixed[0].expand(b, 4, 4)
        frames = []
        for j in range(self.n_path):
            frames.append(t)
            t = t @ motion[:, j] @ self._fixed[j + 1]
        return torch.stack(frames, dim=1), t

    def _flat(self, theta: ArrayLike) -> tuple[torch.Tensor, torch.Size]:
        theta = self._check_theta(theta)
        batch = theta.shape[:-1]
        return theta.reshape(-1, self.dof), batch

    def pose(self, theta: ArrayLike) -> torch.Tensor:
        """End-effector pose in the root frame.

        Args:
            theta: ``(..., dof)`` joint values (radians; metres for prismatic joints).

        Returns:
            ``(..., 4, 4)`` homogeneous transforms.
        """
        q, batch = self._flat(theta)
        return self._frames(q)[1].reshape(*batch, 4, 4)

    def fk(self, theta: ArrayLike) -> torch.Tensor:
        """Alias of :meth:`pose` (pytorch-kinematics' name), ``(..., dof) -> (..., 4, 4)``."""
        return self.pose(theta)

    def pose_and_jacobian(self, theta: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose ``(..., 4, 4)`` and geometric Jacobian ``(..., 6, dof)`` in the root frame, from one pass.

        Jacobian rows are ``(v; w)`` (pytorch-kinematics' convention): revolute joint j with world
        axis ``z_j`` at ``p_j`` gives ``v = z_j x (p_ee - p_j), w = z_j``; prismatic ``v = z_j, w = 0``;
        with mimic joints the path Jacobian is multiplied by ``coupling``.
        ``pose_jacobian``, ``position``, ``position_jacobian`` and ``position_and_jacobian`` come from
        :class:`~kbm_torch.kinematics.PoseKinematics`.

        Args:
            theta: ``(..., dof)`` joint values.
        """
        q, batch = self._flat(theta)
        frames, pose = self._frames(q)  # (B, n_path, 4, 4), (B, 4, 4)
        z = (frames[..., :3, :3] @ self._axes[:, :, None])[..., 0]  # (B, n_path, 3)
        dp = pose[:, None, :3, 3] - frames[..., :3, 3]  # (B, n_path, 3)
        rev = self._rev[:, None]
        v = torch.where(rev, torch.linalg.cross(z, dp), z)
        w = torch.where(rev, z, torch.zeros_like(z))
        jac = torch.cat([v, w], dim=-1).transpose(-1, -2)  # (B, 6, n_path)
        if self.is_coupled:
            jac = jac @ self._coupling_t.T  # (B, 6, dof): chain rule through p = C q + c
        return pose.reshape(*batch, 4, 4), jac.reshape(*batch, 6, self.dof)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:  # as PoseKinematics.pose_jacobian
        """Deprecated: the geometric Jacobian, now :meth:`pose_jacobian` (``jacobian`` means the raw
        output Jacobian on learned models)."""
        warnings.warn(
            "Robot.jacobian is deprecated: use Robot.pose_jacobian (geometric, (..., 6, dof)) or "
            "Robot.position_jacobian ((..., 3, dof))",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.pose_jacobian(theta)

    # --------------------------------------------------------------- dynamics
    # Thin wrappers over kbm_torch.robots.dynamics (Pinocchio, imported only when called).
    def inverse_dynamics(
        self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, *, gravity: ArrayLike | None = None
    ) -> torch.Tensor:
        """Rigid-body joint torques ``M(q) qdd + C(q, qd) qd + g(q)`` (Pinocchio RNEA).

        See :func:`kbm_torch.robots.dynamics.inverse_dynamics`.

        Args:
            q, qd, qdd: ``(..., dof)``.
            gravity: ``(3,)`` m/s^2 in the URDF root frame; default ``self.gravity_vector`` if set, else ``(0, 0, -9.81)``.

        Returns:
            ``(..., dof)`` torques.
        """
        from .dynamics import inverse_dynamics

        return inverse_dynamics(self, q, qd, qdd, gravity=gravity)

    def predict(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> torch.Tensor:
        """The :class:`~kbm_torch.dynamics.DynamicsModel` name of :meth:`inverse_dynamics` (default gravity).

        Args:
            q, qd, qdd: ``(..., dof)``.

        Returns:
            ``(..., dof)`` torques, ``mass_matrix(q) qdd + coriolis(q, qd) + gravity(q) + friction_torque(qd)``.
        """
        return self.inverse_dynamics(q, qd, qdd)

    def friction_torque(self, qd: ArrayLike) -> torch.Tensor:
        """Friction torques of the rigid-body model: zeros ``(..., dof)``; see :func:`.dynamics.friction_torque`."""
        from .dynamics import friction_torque

        return friction_torque(self, qd)

    def mass_matrix(self, q: ArrayLike) -> torch.Tensor:
        """Joint-space inertia ``M(q)``, ``(..., dof)`` -> ``(..., dof, dof)``: see :func:`.dynamics.mass_matrix`."""
        from .dynamics import mass_matrix

        return mass_matrix(self, q)

    def gravity(self, q: ArrayLike, *, gravity: ArrayLike | None = None) -> torch.Tensor:
        """Gravity torques ``g(q)``, ``(..., dof)`` -> ``(..., dof)``: see :func:`.dynamics.gravity`."""
        from .dynamics import gravity as gravity_torques

        return gravity_torques(self, q, gravity=gravity)

    def coriolis(self, q: ArrayLike, qd: ArrayLike) -> torch.Tensor:
        """Coriolis/centripetal torques ``C(q, qd) qd``, ``(..., dof)``: see :func:`.dynamics.coriolis`."""
        from .dynamics import coriolis

        return coriolis(self, q, qd)

    def torque_regressor(
        self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, *, gravity: ArrayLike | None = None
    ) -> torch.Tensor:
        """Joint torque regressor ``(..., dof, 10 * dof)``: see :func:`.dynamics.torque_regressor`.

        ``torque_regressor(q, qd, qdd) @ inertial_parameters(robot) == inverse_dynamics(q, qd, qdd)``.
        """
        from .dynamics import torque_regressor

        return torque_regressor(self, q, qd, qdd, gravity=gravity)
