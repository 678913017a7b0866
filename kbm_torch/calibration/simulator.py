"""A "real" robot simulated from a nominal one: the test bed of calibration methods.

A user calibrating a robot has a nominal model (a URDF or a DH table) and marker positions measured
by a tracker in its own frame. :class:`RealRobot` produces such data from a nominal
:class:`~kbm_torch.robots.Robot` and its DH description, with every error source a calibration
meets on a real arm, each drawn once from a seeded ``torch.Generator``:

- **geometric errors**: the DH lengths ``a, d`` off by ``N(0, length_std^2)``, the twists ``alpha``
  by ``N(0, angle_std^2)``, and joint offsets (encoder zeros) by ``N(0, offset_std^2)``;
- **gravity joint compliance**: the joints deflect under the gravity torque,
  ``dq = C * tau_g(q)`` per joint, with ``tau_g = -g(q)`` the torque gravity exerts on the joints
  (``g`` is Pinocchio's holding torque of the *nominal* URDF's inertias at the undeflected angles
  ``q + offset errors``); ``C`` is given, or scaled by :func:`compliance_for_deflection` to a target RMS
  tool deflection (5-20 mm on real arms);
- **an unknown measurement frame** (uniformly random rotation, translation ``N(0, frame_std^2)`` per
  axis) and **an unknown marker offset** in the end-effector frame (``N(0, marker_std^2)`` per axis);
- **measurement noise** ``N(0, noise_std^2)`` per axis, and **mislabelled samples**: a fraction
  ``outlier_fraction`` of each :meth:`RealRobot.measure` call gets the measurement of another pose of
  the same call.

The true marker position at commanded angles ``q`` is

    x(q) = frame @ base @ T_1(q_1 + dq_1; p_1) ... T_n(q_n + dq_n; p_n) @ tool @ [marker, 1],

``p_i`` the true DH parameters of link ``i``, ``base`` and ``tool`` the nominal DH description's (their
errors are indistinguishable from the frame's and the marker's). Poses are drawn inside joint
sub-ranges (where the measurements are taken) or outside them (held-out extrapolation poses).
Kinematics are pure torch and batched (float64 inside, results in the input's dtype and device);
the gravity torques come from Pinocchio (an optional extra, needed only when ``C != 0``).
"""

from __future__ import annotations

import importlib.util
import math

import torch

from .._validation import check_finite, check_last_dim, check_real
from ..robots import Robot, from_dh
from ..transforms import quaternion_to_matrix

__all__ = ["RealRobot", "compliance_for_deflection", "dh_description"]

_DH_KEYS = ("a", "alpha", "d", "offset")
F64 = torch.float64


def dh_description(dh) -> dict:
    """A DH description as float64 CPU tensors: ``a, alpha, d, offset (dof,)``, ``convention``,
    ``base (4, 4)`` and ``tool (4, 4)``.

    Args:
        dh: a dict with ``(dof,)`` sequences ``a, alpha, d`` (``offset`` optional, zeros), and optionally
            ``convention`` (``"standard"`` default or ``"modified"``), ``base`` ``(4, 4)`` and ``tool``
            ``(4, 4)`` or a ``(3,)`` tool point (as :data:`~kbm_torch.baselines.dh_kinematics.PANDA_MODIFIED_DH`);
            or a :class:`~kbm_torch.robots.Robot` built by :func:`~kbm_torch.robots.from_dh`.

    Returns:
        A new dict.

    Raises:
        ValueError / TypeError: missing keys, unequal lengths, non-finite values, an unknown convention,
            transforms of the wrong shape.
    """
    if isinstance(dh, Robot):
        if dh.dh is None:
            raise ValueError("this Robot has no DH description (robot.dh is None): pass a dict with a, alpha, d")
        if getattr(dh, "dh_fixed", None) or getattr(dh, "is_coupled", False):
            raise ValueError(
                "the simulator's DH chain has no fixed intermediate frames and no coupled joints, and this robot "
                "has them: simulate an uncoupled robot without fixed frames (or one built by dh_from_robot)"
            )
        dh = {**dh.dh, "convention": dh.dh_convention, "base": dh.dh_base, "tool": dh.dh_tool}
    if not isinstance(dh, dict):
        raise TypeError(f"expected the DH description as a dict (a, alpha, d, ...) or a from_dh Robot, got {type(dh)}")
    missing = [k for k in ("a", "alpha", "d") if k not in dh]
    if missing:
        raise ValueError(
            f"the DH description lacks {missing}: expected keys a, alpha, d (, offset, convention, base, tool)"
        )
    out: dict = {}
    for k in _DH_KEYS:
        v = dh.get(k)
        t = torch.zeros_like(out["a"]) if v is None else torch.as_tensor(v, dtype=F64).detach().cpu().flatten().clone()
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"DH parameter {k} contains NaN or inf: {t.tolist()}")
        out[k] = t
    lengths = {k: out[k].numel() for k in _DH_KEYS}
    if len(set(lengths.values())) != 1 or lengths["a"] == 0:
        raise ValueError(f"expected DH parameters a, alpha, d, offset of one common length dof >= 1, got {lengths}")
    convention = dh.get("convention") or "standard"
    if convention not in ("standard", "modified"):
        raise ValueError(f"expected convention 'standard' or 'modified', got {convention!r}")
    out["convention"] = convention
    out["base"] = _transform(dh.get("base"), "base")
    out["tool"] = _transform(dh.get("tool"), "tool")
    return out


def _transform(value, name: str) -> torch.Tensor:
    if value is None:
        return torch.eye(4, dtype=F64)
    m = torch.as_tensor(value, dtype=F64).detach().cpu().clone()
    if m.shape == (3,):
        point = m
        m = torch.eye(4, dtype=F64)
        m[:3, 3] = point
    if m.shape != (4, 4) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"expected {name} as a finite (4, 4) transform or a (3,) point, got shape {tuple(m.shape)}")
    return m


def _check_std(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"expected {name} as a finite number >= 0, got {value!r}")
    return float(value)


def _random_rotation(gen: torch.Generator) -> torch.Tensor:
    """A rotation uniformly distributed on SO(3) (a normalised Gaussian quaternion)."""
    q = torch.randn(4, generator=gen, dtype=F64)
    return quaternion_to_matrix(q / q.norm())


class RealRobot:
    """A simulated real robot: the nominal one with geometric errors, gravity compliance, an unknown
    tracker frame and marker, noise and mislabelled samples (module docstring).

    Args:
        nominal: the nominal :class:`~kbm_torch.robots.Robot` (its URDF's inertias give the gravity
            torques; its joint limits bound the poses).
        dh: its DH description (:func:`dh_description`: a dict or a ``from_dh`` Robot); None: ``nominal``
            itself when it was built by ``from_dh``. It must reproduce ``nominal``'s end-effector pose
            (checked to 1e-6 m on random poses).
        generator: the ``torch.Generator`` (CPU) all errors, poses, noise and outliers are drawn from;
            None: a new one seeded with 0.
        length_std: std of the errors of the DH lengths ``a, d`` (metres).
        angle_std: std of the errors of the DH twists ``alpha`` (radians).
        offset_std: std of the joint offsets (radians).
        compliance: ``(dof,)`` joint compliance ``C`` in rad / (N m), or one number for every joint;
            0 for a rigid robot. Exclusive with ``tool_deflection``.
        tool_deflection: a target RMS tool deflection (metres) over poses inside the sub-ranges:
            ``C = c * compliance_shape`` with ``c`` from :func:`compliance_for_deflection`.
        compliance_shape: ``(dof,)`` relative compliance of the joints (None: equal).
        frame: ``(4, 4)`` transform from the robot's base to the tracker's frame; None: random.
        frame_std: std of the random frame's translation per axis (metres).
        marker: ``(3,)`` marker position in the end-effector frame; None: random.
        marker_std: std of the random marker's coordinates (metres).
        noise_std: measurement noise std per axis (metres).
        outlier_fraction: fraction of the samples of each :meth:`measure` call given another pose's
            measurement, in ``[0, 0.5)``.
        inside_fraction: the measured sub-range of each joint is the central ``inside_fraction`` of its
            limits, in ``(0, 1)``; ``ranges`` overrides it.
        ranges: ``(dof, 2)`` explicit sub-ranges (within the joint limits).
        device: where the kinematics run (default CPU).

    Attributes:
        nominal_dh, true_dh: the DH descriptions (float64); ``true_dh["offset"] - nominal_dh["offset"]``
            are the joint offsets.
        true_robot: the true geometry as a ``from_dh`` :class:`~kbm_torch.robots.Robot` (float64).
        compliance: ``(dof,)`` C; frame ``(4, 4)``; marker ``(3,)``; noise_std; outlier_fraction.
        limits, ranges: ``(dof, 2)`` joint limits and measured sub-ranges.

    Example:
        >>> import torch
        >>> from kbm_torch.baselines.dh_kinematics import PANDA_MODIFIED_DH
        >>> from kbm_torch.calibration import RealRobot
        >>> from kbm_torch.robots import panda
        >>> real = RealRobot(panda(dtype=torch.float64), PANDA_MODIFIED_DH, generator=torch.Generator().manual_seed(0))
        >>> q = real.sample(100)  # poses inside the measured sub-ranges
        >>> real.measure(q).shape, real.true_position(q).shape
        (torch.Size([100, 3]), torch.Size([100, 3]))
    """

    def __init__(
        self,
        nominal: Robot,
        dh=None,
        *,
        generator: torch.Generator | None = None,
        length_std: float = 1e-3,
        angle_std: float = math.radians(0.3),
        offset_std: float = math.radians(0.5),
        compliance=None,
        tool_deflection: float | None = None,
        compliance_shape=None,
        frame=None,
        frame_std: float = 1.0,
        marker=None,
        marker_std: float = 0.05,
        noise_std: float = 5e-4,
        outlier_fraction: float = 0.02,
        inside_fraction: float = 0.6,
        ranges=None,
        device=None,
    ) -> None:
        if not isinstance(nominal, Robot):
            raise TypeError(f"expected nominal as a kbm_torch.robots.Robot, got {type(nominal).__name__}")
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
            raise TypeError(f"expected generator as a CPU torch.Generator, got {generator!r}")
        self.generator = generator
        self.nominal = nominal
        self.dof = nominal.dof
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.nominal_dh = dh_description(nominal if dh is None else dh)
        if self.nominal_dh["a"].numel() != self.dof:
            raise ValueError(
                f"the DH description has {self.nominal_dh['a'].numel()} joints, the nominal robot {self.dof}"
            )
        stds = {
            k: _check_std(v, k)
            for k, v in dict(
                length_std=length_std,
                angle_std=angle_std,
                offset_std=offset_std,
                frame_std=frame_std,
                marker_std=marker_std,
                noise_std=noise_std,
            ).items()
        }
        if not (isinstance(outlier_fraction, (int, float)) and 0 <= outlier_fraction < 0.5):
            raise ValueError(f"expected outlier_fraction in [0, 0.5), got {outlier_fraction!r}")
        self.noise_std, self.outlier_fraction = stds["noise_std"], float(outlier_fraction)
        self.limits = nominal.joint_limits.detach().to(device="cpu", dtype=F64).clone()  # (dof, 2)
        self.ranges = self._ranges(inside_fraction, ranges)
        self._check_dh_matches_nominal()

        gen = self.generator
        true = {k: v.clone() for k, v in self.nominal_dh.items() if k in _DH_KEYS}
        shape = true["a"].shape
        true["a"] += stds["length_std"] * torch.randn(shape, generator=gen, dtype=F64)
        true["d"] += stds["length_std"] * torch.randn(shape, generator=gen, dtype=F64)
        true["alpha"] += stds["angle_std"] * torch.randn(shape, generator=gen, dtype=F64)
        true["offset"] += stds["offset_std"] * torch.randn(shape, generator=gen, dtype=F64)
        self.true_dh = {**true, **{k: self.nominal_dh[k] for k in ("convention", "base", "tool")}}
        self.true_robot = from_dh(
            true["a"],
            true["alpha"],
            true["d"],
            true["offset"],
            convention=self.nominal_dh["convention"],
            base=self.nominal_dh["base"],
            tool=self.nominal_dh["tool"],
            dtype=F64,
            device=self.device,
            name="real_robot",
        )
        if frame is None:
            frame = torch.eye(4, dtype=F64)
            frame[:3, :3] = _random_rotation(gen)
            frame[:3, 3] = stds["frame_std"] * torch.randn(3, generator=gen, dtype=F64)
        self.frame = _rigid(frame, "frame")
        if marker is None:
            marker = stds["marker_std"] * torch.randn(3, generator=gen, dtype=F64)
        self.marker = torch.as_tensor(marker, dtype=F64).detach().cpu().flatten().clone()
        if self.marker.numel() != 3 or not bool(torch.isfinite(self.marker).all()):
            raise ValueError(f"expected marker as a finite (3,) point in metres, got {marker!r}")

        self.compliance = torch.zeros(self.dof, dtype=F64)
        if compliance is not None and tool_deflection is not None:
            raise ValueError("pass either compliance (rad / N m) or tool_deflection (a target in metres), not both")
        if compliance_shape is not None and tool_deflection is None:
            raise ValueError("compliance_shape scales a tool_deflection target: pass tool_deflection too")
        if compliance is not None:
            self.compliance = self._compliance_vector(compliance, "compliance")
            if bool((self.compliance != 0).any()):
                self.gravity_torque(
                    self.sample(1, generator=torch.Generator().manual_seed(0))
                )  # a robot without inertias (or no Pinocchio) fails here, not later
        elif tool_deflection is not None:
            target = _check_std(tool_deflection, "tool_deflection")
            if target > 0:
                self.compliance = compliance_for_deflection(self, target, self.sample(500), shape=compliance_shape)

    # ------------------------------------------------------------------ construction helpers
    def _ranges(self, inside_fraction, ranges) -> torch.Tensor:
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        if ranges is None:
            if not (isinstance(inside_fraction, (int, float)) and 0 < inside_fraction < 1):
                raise ValueError(f"expected inside_fraction in (0, 1), got {inside_fraction!r}")
            mid, half = (lo + hi) / 2, (hi - lo) / 2 * float(inside_fraction)
            return torch.stack((mid - half, mid + half), dim=1)
        r = torch.as_tensor(ranges, dtype=F64).detach().cpu().clone()
        if r.shape != (self.dof, 2) or not bool(torch.isfinite(r).all()):
            raise ValueError(f"expected ranges of shape ({self.dof}, 2) (low, high per joint), got {tuple(r.shape)}")
        if bool((r[:, 0] >= r[:, 1]).any()) or bool((r[:, 0] < lo - 1e-12).any()) or bool((r[:, 1] > hi + 1e-12).any()):
            raise ValueError(
                f"expected ranges with low < high inside the joint limits {self.limits.tolist()}, got {r.tolist()}"
            )
        return r

    def _compliance_vector(self, value, name: str) -> torch.Tensor:
        c = torch.as_tensor(value, dtype=F64).detach().cpu().flatten()
        if c.numel() == 1:
            c = c.expand(self.dof)
        if c.numel() != self.dof or not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
            raise ValueError(f"expected {name} as one number or ({self.dof},) values >= 0 (rad / N m), got {value!r}")
        return c.clone()

    def _check_dh_matches_nominal(self) -> None:
        gen = torch.Generator().manual_seed(12345)  # fixed: the check must not consume self.generator
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        q = lo + (hi - lo) * torch.rand(16, self.dof, generator=gen, dtype=F64)
        dh = self.nominal_dh
        from_table = _dh_pose(q, dh)
        urdf = self.nominal.pose(q.to(dtype=self.nominal.dtype, device=self.nominal.device)).to("cpu", F64)
        err = float((from_table - urdf)[:, :3, :].abs().amax(dim=(1, 2)).max())
        if err > 1e-6:
            raise ValueError(
                f"the DH description does not reproduce the nominal robot's end-effector pose (differs by up to "
                f"{err:.3g}); pass the DH table, base and tool of the same robot (e.g. from dh_from_robot(robot))"
            )

    # ------------------------------------------------------------------ the simulated physics
    def _q64(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        check_real(q, "q")
        q = torch.as_tensor(q)
        if not q.is_floating_point():
            q = q.to(torch.get_default_dtype())
        check_last_dim(q, self.dof, "q", "joint angles in radians")
        check_finite(q, "q")
        return q.detach().to(device=self.device, dtype=F64), q

    def gravity_torque(self, q) -> torch.Tensor:
        """``tau_g (..., dof)``: the torque gravity exerts on the joints at commanded angles ``q``, from the
        nominal URDF's inertias (Pinocchio) at ``q`` plus the joint offsets: ``-g(q + offsets)``."""
        if importlib.util.find_spec("pinocchio") is None:
            raise ImportError(
                "gravity joint compliance needs Pinocchio for the gravity torques; install it with "
                '`pip install "kbm_torch[dynamics]"` (the `pin` package), or simulate a rigid robot (compliance=0)'
            )
        q64, like = self._q64(q)
        offsets = (self.true_dh["offset"] - self.nominal_dh["offset"]).to(q64)
        g = self.nominal.gravity((q64 + offsets).cpu())
        return (-g).to(dtype=like.dtype, device=like.device)

    def deflection(self, q) -> torch.Tensor:
        """Joint deflections ``dq = C * tau_g(q)``, ``(..., dof)`` (zeros for a rigid robot, no Pinocchio)."""
        q64, like = self._q64(q)
        if not bool((self.compliance != 0).any()):
            return torch.zeros_like(q64).to(dtype=like.dtype, device=like.device)
        tau = self.gravity_torque(q64).to(q64)
        return (self.compliance.to(q64) * tau).to(dtype=like.dtype, device=like.device)

    def _position64(self, q64: torch.Tensor, compliance: bool = True) -> torch.Tensor:
        angles = q64 + self.deflection(q64).to(q64) if compliance else q64
        pose = self.true_robot.pose(angles)  # (..., 4, 4)
        point = pose[..., :3, :3] @ self.marker.to(q64) + pose[..., :3, 3]
        frame = self.frame.to(q64)
        return point @ frame[:3, :3].T + frame[:3, 3]

    def true_position(self, q) -> torch.Tensor:
        """Noise-free marker positions in the tracker's frame, ``(..., dof) -> (..., 3)``."""
        q64, like = self._q64(q)
        return self._position64(q64).to(dtype=like.dtype, device=like.device)

    def tool_deflection(self, q) -> torch.Tensor:
        """How far the compliance moves the marker, ``(..., dof) -> (...,)`` metres."""
        q64, like = self._q64(q)
        d = (self._position64(q64) - self._position64(q64, compliance=False)).norm(dim=-1)
        return d.to(dtype=like.dtype, device=like.device)

    def measure(self, q, *, generator: torch.Generator | None = None, return_outliers: bool = False):
        """Measured marker positions: true positions plus noise, with mislabelled samples.

        Args:
            q: ``(..., dof)`` commanded joint angles (the labels the user records).
            generator: the noise and outliers' generator (default the robot's).
            return_outliers: also return the ``(...,)`` bool mask of the mislabelled samples.

        Returns:
            ``(..., 3)`` positions in the tracker's frame (metres) in q's dtype and device (and the mask).
            ``round(outlier_fraction * n)`` of the ``n`` samples (all leading dimensions flattened) carry
            the measurement of another sample of the same call.
        """
        gen = self.generator if generator is None else generator
        q64, like = self._q64(q)
        flat = self._position64(q64).reshape(-1, 3)
        n = flat.shape[0]
        noisy = flat + self.noise_std * torch.randn(n, 3, generator=gen, dtype=F64).to(flat.device)
        mask = torch.zeros(n, dtype=torch.bool)
        k = int(round(self.outlier_fraction * n)) if n >= 2 else 0
        if k:
            idx = torch.randperm(n, generator=gen)[:k]
            other = (idx + torch.randint(1, n, (k,), generator=gen)) % n  # any other sample of the call
            noisy[idx.to(flat.device)] = noisy[other.to(flat.device)].clone()
            mask[idx] = True
        out = noisy.reshape(*q64.shape[:-1], 3).to(dtype=like.dtype, device=like.device)
        if return_outliers:
            return out, mask.reshape(q64.shape[:-1]).to(like.device)
        return out

    # ------------------------------------------------------------------ poses
    def sample(
        self, n: int, region: str = "inside", *, generator: torch.Generator | None = None, dtype=F64
    ) -> torch.Tensor:
        """Joint angles ``(n, dof)`` uniform inside the measured sub-ranges, or outside them.

        Args:
            n: number of poses.
            region: ``"inside"`` (uniform in :attr:`ranges`) or ``"outside"``: every joint outside its
                sub-range and inside its limits (uniform on the two bands, chosen by their widths), the
                held-out poses of an extrapolation test.
            generator: default the robot's.
            dtype: of the result (on the robot's device).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"expected n as an int >= 1, got {n!r}")
        gen = self.generator if generator is None else generator
        u = torch.rand(n, self.dof, generator=gen, dtype=F64)
        lo, hi = self.ranges[:, 0], self.ranges[:, 1]
        if region == "inside":
            q = lo + (hi - lo) * u
        elif region == "outside":
            below, above = lo - self.limits[:, 0], self.limits[:, 1] - hi  # (dof,) band widths
            total = below + above
            if bool((total <= 0).any()):
                joints = torch.nonzero(total <= 0).flatten().tolist()
                raise ValueError(f"joints {joints} have no range outside their sub-range: narrow the ranges")
            s = u * total  # a point on the two bands laid end to end
            q = torch.where(s < below, self.limits[:, 0] + s, hi + (s - below))
        else:
            raise ValueError(f"expected region 'inside' or 'outside', got {region!r}")
        return q.to(dtype=dtype, device=self.device)


def _rigid(value, name: str) -> torch.Tensor:
    m = torch.as_tensor(value, dtype=F64).detach().cpu().clone()
    if m.shape != (4, 4) or not bool(torch.isfinite(m).all()):
        raise ValueError(f"expected {name} as a finite (4, 4) homogeneous transform, got shape {tuple(m.shape)}")
    r = m[:3, :3]
    if float((r.T @ r - torch.eye(3, dtype=F64)).abs().max()) > 1e-9 or float(torch.linalg.det(r)) < 0:
        raise ValueError(f"{name}[:3, :3] is not a rotation (orthonormal, det +1)")
    return m


def _dh_pose(q: torch.Tensor, dh: dict) -> torch.Tensor:
    """End-effector pose ``base T_1 ... T_n tool`` of a DH description, ``(n, dof) -> (n, 4, 4)`` (float64)."""
    robot = from_dh(
        dh["a"],
        dh["alpha"],
        dh["d"],
        dh["offset"],
        convention=dh["convention"],
        base=dh["base"],
        tool=dh["tool"],
        dtype=F64,
    )
    return robot.pose(q)


def compliance_for_deflection(
    real: RealRobot, target_rms: float, theta, *, shape=None, tol: float = 1e-6
) -> torch.Tensor:
    """The joint compliance ``C = c * shape`` whose RMS tool deflection over ``theta`` is ``target_rms``.

    The deflection is nearly linear in ``c`` for small deflections: ``c`` is found by the fixed-point
    iteration ``c <- c * target / rms(c)`` (each step one batched FK and Pinocchio gravity pass), to a
    relative ``tol``.

    Args:
        real: the simulated robot (its compliance is left unchanged).
        target_rms: RMS tool deflection in metres (> 0).
        theta: ``(n, dof)`` poses over which the RMS is taken.
        shape: ``(dof,)`` relative joint compliances (>= 0, not all 0); None: equal.
        tol: relative tolerance on the RMS.

    Returns:
        ``(dof,)`` compliance in rad / (N m) (float64).

    Raises:
        ValueError: a target <= 0, a shape that moves no joint under gravity, or no convergence.
    """
    target = _check_std(target_rms, "target_rms")
    if target <= 0:
        raise ValueError(f"expected target_rms > 0 metres, got {target_rms!r}")
    shape_v = torch.ones(real.dof, dtype=F64) if shape is None else real._compliance_vector(shape, "shape")
    if not bool((shape_v > 0).any()):
        raise ValueError("expected a compliance shape with at least one joint > 0")
    q64, _ = real._q64(theta)
    tau = real.gravity_torque(q64).to(q64)  # the torques do not depend on C: once
    rigid = real._position64(q64, compliance=False)

    def rms(c: float) -> float:
        angles = q64 + c * shape_v.to(q64) * tau
        pose = real.true_robot.pose(angles)
        point = pose[..., :3, :3] @ real.marker.to(q64) + pose[..., :3, 3]
        moved = point @ real.frame[:3, :3].to(q64).T + real.frame[:3, 3].to(q64)
        return float((moved - rigid).norm(dim=-1).pow(2).mean().sqrt())

    unit = rms(1e-6)
    if unit <= 0:
        raise ValueError("gravity moves no joint of this shape at these poses: the tool never deflects")
    c = 1e-6 * target / unit
    for _ in range(50):
        got = rms(c)
        if abs(got - target) <= tol * target:
            return c * shape_v
        c *= target / got
    raise ValueError(f"no compliance reached the tool deflection {target:.3g} m (last {got:.3g} m at c={c:.3g})")
