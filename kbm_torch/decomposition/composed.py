"""The composite model of the kinematics decomposition (thesis ch. 5): ``n(theta) = n_1(theta_1)
n_2(theta_2) ... n_m(theta_m)`` over contiguous joint ranges from the base (eq. 5.6; Alg. 13 for
m > 2, which unrolls into this chain).

Each part is a sub-model predicting 12 pose features (rows of ``[R | p]``); for composition its
rotation is projected onto SO(3) and it is sandwiched by two constant rigid transforms, the
*gauge* ``n_i = L_i proj(f_i) R_i`` (buffers ``gauge_left``, ``gauge_right``, identity after a fit).
The gauge carries the constant-offset ambiguity of eq. 5.15 (``n_1 C^-1, C n_2`` compose to the
same kinematics) exactly, for any learner: :meth:`ComposedKBM.normalise` moves it so that
``n_i(theta~_i) = I`` for every part but the first, the normal form independent learning yields.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import torch
from torch import nn

from .. import basis
from .._validation import as_tensor, check_finite, check_last_dim, check_model_dtype
from ..exceptions import NotFittedError, UnderdeterminedWarning
from ..kinematics import PoseKinematics, check_joint_limits
from ..models import KBM
from ..robots.coupling import check_kbm_representable
from ..transforms import (
    check_poses,
    features_to_pose,
    features_to_pose_derivatives,
    identity_features,
    inverse_se3,
    twist_jacobian,
)
from ._parts import build_part, evaluate, fit_constant, jacobian, part_slices, resolve_splits
from .concurrent import _prefix_suffix, concurrent_fit, concurrent_fit_positions, resolve_parts, resolve_shares
from .exploration import ExplorationSets, exploration_sets
from .independent import fit_nominal, fit_parts
from .info import ConcurrentFitInfo, IndependentFitInfo, PositionFitInfo
from .positions import alternating_fit

#: fit_positions warns where the projected training MSE exceeds the affine chain's loss by this factor
_PROJECTION_GAP = 2.0


class ComposedKBM(PoseKinematics, nn.Module):
    """A kinematics decomposition ``(..., dof) -> (..., 3)`` positions (and poses, Jacobians).

    Args:
        dof: number of joints, base first.
        splits: joints per part, base first: a sequence summing to ``dof`` (e.g. ``(4, 4)``,
            ``(4, 4, 4)``), an int m (m near-equal parts) or None (two halves).
        submodel: factory ``submodel(d) -> learner`` of a part with d joints; default
            ``KBM(d, 12, alpha=alpha)``. A learner needs ``fit(theta, x)`` and ``predict(theta)``,
            ``partial_fit(theta, x, lr=)`` for :meth:`partial_fit`; see :mod:`._parts`.
        alpha: opening angle of the default KBM parts.
        joint_types: ``"revolute"`` / ``"prismatic"`` per joint of the default KBM parts (None: all
            revolute); stroke: their prismatic strokes, as for :class:`~kbm_torch.KBM` (``(dof, 2)``
            rows, e.g. the robot's joint limits, or one pair). :meth:`for_robot` takes both from a robot.
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the robot (IK and subdivision respect
            them); default ``[-pi, pi]`` per joint.
        dtype, device: of the buffers and the default parts.

    Attributes:
        splits: joints per part. slices: their joint ranges.
        parts: the learners, an ``nn.ModuleList`` when all are modules (else a tuple: such learners
            are not moved by ``.to()`` nor saved in the ``state_dict``).
        reference: buffer ``(dof,)``, the reference configuration theta~ (zeros until a fit).
        joint_limits: buffer ``(dof, 2)``.
        gauge_left, gauge_right: buffers ``(m, 4, 4)``.
        fit_info_: :class:`IndependentFitInfo`, :class:`ConcurrentFitInfo` or :class:`PositionFitInfo`
            of the last fit.
        trained: per part, whether this composite has fitted it (for learners without a fitted flag).

    Example:
        >>> import torch
        >>> from kbm_torch.robots import thesis_arm
        >>> arm = thesis_arm(8, dtype=torch.float64)
        >>> model = ComposedKBM(8, (4, 4), dtype=torch.float64)
        >>> _ = model.fit_independent(arm, 90, delta=0.785, generator=torch.Generator().manual_seed(0))
        >>> model.fit_info_.n_samples
        181
        >>> theta = torch.full((8,), 0.5, dtype=torch.float64)
        >>> bool((model.position(theta) - arm.position(theta)).abs().max() < 1e-8)
        True
    """

    def __init__(
        self,
        dof: int,
        splits=None,
        *,
        submodel: Callable | None = None,
        alpha: float = math.pi / 4,
        joint_limits=None,
        joint_types=None,
        stroke=None,
        dtype: torch.dtype | None = None,
        device=None,
    ):
        super().__init__()
        self.splits = resolve_splits(dof, splits)
        self.dof = dof
        self.slices = part_slices(self.splits)
        dtype = check_model_dtype(dtype)
        kinds = basis.check_joint_types(joint_types, dof)
        strokes = basis.check_stroke(stroke, kinds)  # (dof, 2)
        if submodel is not None and joint_types is not None:
            raise ValueError("joint_types / stroke configure the default KBM parts: give them to your submodel instead")
        learners = [
            build_part(submodel, d, alpha=alpha, dtype=dtype, device=device, joint_types=kinds[sl], stroke=strokes[sl])
            for d, sl in zip(self.splits, self.slices)
        ]
        if all(isinstance(p, nn.Module) for p in learners):
            self.parts = nn.ModuleList(learners)
        else:
            self.parts = tuple(learners)
        m = len(self.splits)
        eye = torch.eye(4, dtype=dtype, device=device).expand(m, 4, 4).clone()
        self.register_buffer("reference", torch.zeros(dof, dtype=dtype, device=device))
        self.register_buffer("joint_limits", check_joint_limits(joint_limits, dof, dtype=dtype, device=device))
        self.register_buffer("gauge_left", eye.clone())
        self.register_buffer("gauge_right", eye)
        self.fit_info_: IndependentFitInfo | ConcurrentFitInfo | PositionFitInfo | None = None
        # which parts this composite has fitted, for learners that do not report it themselves
        self.trained = [False] * m

    @classmethod
    def for_robot(cls, robot, splits=None, **kwargs) -> ComposedKBM:
        """An unfitted decomposition of a robot's joints with KBM parts of the robot's joint kinds
        (:func:`~kbm_torch.robots.coupling.kbm_joint_types`), prismatic strokes and joint limits from
        its limits; ``kwargs``: ``alpha``, ``dtype`` / ``device`` (default the robot's)."""
        from ..robots.coupling import kbm_joint_types

        kinds = kbm_joint_types(robot)
        check_kbm_representable(robot, joint_types=kinds)
        limits = torch.as_tensor(robot.joint_limits).detach().to("cpu", torch.float64)
        kwargs.setdefault("dtype", getattr(robot, "dtype", None))
        kwargs.setdefault("device", getattr(robot, "device", None))
        return cls(robot.dof, splits, joint_types=kinds, stroke=limits, joint_limits=limits, **kwargs)

    @property
    def joint_types(self) -> tuple[str, ...] | None:
        """Per-joint kinds of the KBM parts, base first (None when a part is no KBM)."""
        kinds = [getattr(p, "joint_types", None) for p in self.parts]
        return None if any(k is None for k in kinds) else tuple(k for part in kinds for k in part)

    def extra_repr(self) -> str:
        return f"dof={self.dof}, splits={self.splits}"

    @property
    def n_parts(self) -> int:
        return len(self.splits)

    # ----------------------------------------------------------------- validation
    def _theta(self, theta) -> torch.Tensor:
        theta = as_tensor(theta, name="theta", like=self.reference)
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _poses(self, theta: torch.Tensor, poses) -> torch.Tensor:
        poses = as_tensor(poses, name="poses", like=self.reference)
        if poses.ndim < 2 or poses.shape[-2:] not in ((4, 4), (3, 4)):
            hint = (
                "; for measured end-effector positions (..., 3) pass measured='positions'"
                if poses.shape[-1:] == (3,)
                else ""
            )
            raise ValueError(f"expected poses of shape (..., 4, 4) (rigid transforms), got {tuple(poses.shape)}{hint}")
        if poses.shape[:-2] != theta.shape[:-1]:
            raise ValueError(
                f"theta and poses must have the same leading (sample) dimensions, got {tuple(theta.shape[:-1])} "
                f"and {tuple(poses.shape[:-2])}"
            )
        return check_poses(poses)

    def _positions(self, theta: torch.Tensor, positions) -> torch.Tensor:
        positions = as_tensor(positions, name="positions", like=self.reference)
        if positions.ndim < 1 or positions.shape[-1] != 3:
            raise ValueError(
                f"expected positions of shape (..., 3) (measured end-effector points), got {tuple(positions.shape)}"
            )
        if positions.shape[:-1] != theta.shape[:-1]:
            raise ValueError(
                f"theta and positions must have the same leading (sample) dimensions, got {tuple(theta.shape[:-1])} "
                f"and {tuple(positions.shape[:-1])}"
            )
        check_finite(positions, "positions")
        return positions

    # ----------------------------------------------------------------- composition
    def _effective(self, raw: list[torch.Tensor]) -> list[torch.Tensor]:
        """Raw features per part ``(B, 12)`` -> the parts' poses ``L_i proj(f_i) R_i``, ``(B, 4, 4)``."""
        return [self.gauge_left[i] @ features_to_pose(f) @ self.gauge_right[i] for i, f in enumerate(raw)]

    def part_poses(self, theta) -> list[torch.Tensor]:
        """Each part's pose ``n_i(theta_i)``, a list of ``(..., 4, 4)`` (differentiable for module parts).

        Args:
            theta: ``(..., dof)`` joint angles in radians.
        """
        theta = self._theta(theta)
        return self._effective([evaluate(p, theta[..., sl]) for p, sl in zip(self.parts, self.slices)])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before joint_limits was a buffer: keep this model's limits
        state_dict.setdefault(prefix + "joint_limits", self.joint_limits.clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def pose(self, theta) -> torch.Tensor:
        """End-effector pose ``n_1 n_2 ... n_m``, ``(..., dof) -> (..., 4, 4)`` (proper SE(3))."""
        poses = self.part_poses(theta)
        out = poses[0]
        for p in poses[1:]:
            out = out @ p
        return out

    def position(self, theta) -> torch.Tensor:
        """End-effector position ``(..., dof) -> (..., 3)``; differentiable in theta (module parts)."""
        return self.pose(theta)[..., :3, 3]

    def forward(self, theta) -> torch.Tensor:
        """:meth:`position`."""
        return self.position(theta)

    @torch.no_grad()
    def predict(self, theta) -> torch.Tensor:
        """:meth:`position` without autograd, ``(..., 3)``."""
        return self.position(theta)

    # ----------------------------------------------------------------- Jacobians
    def _pose_derivatives(self, theta) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose ``(B, 4, 4)`` and ``dT/dtheta_j`` ``(B, dof, 4, 4)`` by the product rule (eq. 5.10),
        through the projection onto SO(3) (its exact derivative, :func:`project_to_so3_jvp`)."""
        theta = self._theta(theta)
        flat = theta.reshape(-1, self.dof)
        eff, deff = [], []
        for i, (part, sl) in enumerate(zip(self.parts, self.slices)):
            pose, dpose = features_to_pose_derivatives(*jacobian(part, flat[:, sl]))  # (B, 4, 4), (B, d, 4, 4)
            left, right = self.gauge_left[i], self.gauge_right[i]
            eff.append(left @ pose @ right)
            deff.append(left @ dpose @ right)  # (B, d, 4, 4)
        prefix, suffix = _prefix_suffix(eff)
        dT = [prefix[i][:, None] @ deff[i] @ suffix[i][:, None] for i in range(self.n_parts)]
        return prefix[-1] @ eff[-1], torch.cat(dT, dim=1)

    def pose_and_jacobian(self, theta) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pose` ``(..., 4, 4)`` and the geometric Jacobian ``(..., 6, dof)`` (rows ``(v; w)``,
        :mod:`kbm_torch.kinematics`), from one pass.

        By the product rule (eq. 5.10) from the parts' Jacobians (analytic for KBM parts, central
        differences otherwise), differentiating through the projection of each part onto SO(3):
        it is the derivative of :meth:`pose`, also for parts that are not exact rotations.
        ``pose_jacobian``, ``position_jacobian`` and ``position_and_jacobian`` come from
        :class:`~kbm_torch.kinematics.PoseKinematics`.
        """
        theta = self._theta(theta)
        batch = theta.shape[:-1]
        pose, dT = self._pose_derivatives(theta)
        return pose.reshape(*batch, 4, 4), twist_jacobian(pose, dT).reshape(*batch, 6, self.dof)

    def jacobian(self, theta) -> torch.Tensor:
        """Raw output Jacobian ``d forward / d theta`` (``forward`` is the position), ``(..., 3, dof)``:
        :meth:`position_jacobian`."""
        return self.position_jacobian(theta)

    # ----------------------------------------------------------------- gauge (eq. 5.15)
    @torch.no_grad()
    def reset_gauge(self) -> ComposedKBM:
        """Set every ``L_i = R_i = I`` (the parts are then their sub-models' poses)."""
        eye = torch.eye(4, dtype=self.reference.dtype, device=self.reference.device)
        self.gauge_left.copy_(eye.expand_as(self.gauge_left))
        self.gauge_right.copy_(eye.expand_as(self.gauge_right))
        return self

    @torch.no_grad()
    def normalise(self, reference=None) -> ComposedKBM:
        """Remove the constant-offset ambiguity (eq. 5.15): make ``n_i(theta~_i) = I`` for parts
        ``i >= 2``, moving each constant ``C = n_i(theta~_i)`` into the part before
        (``n_{i-1} <- n_{i-1} C``, ``n_i <- C^-1 n_i``), last part first. The composite does not change.
        After it, the parts equal those of independent learning at the same reference
        (``k_1 = k(., theta~_rest)``, ``k_i = k(theta~)^-1 k(.., theta_i, ..)``), whatever the learning.

        Args:
            reference: ``(dof,)`` new reference theta~ (stored); default :attr:`reference`.

        Returns:
            ``self``.
        """
        ref = self.reference if reference is None else self._theta(reference)
        if ref.shape != (self.dof,):
            raise ValueError(f"expected reference of shape ({self.dof},), got {tuple(ref.shape)}")
        for i in range(self.n_parts - 1, 0, -1):
            sl = self.slices[i]
            c = self._effective_one(i, ref[sl])  # (4, 4)
            self.gauge_left[i] = inverse_se3(c) @ self.gauge_left[i]
            self.gauge_right[i - 1] = self.gauge_right[i - 1] @ c
        self.reference.copy_(ref)
        return self

    def _effective_one(self, i: int, angles: torch.Tensor) -> torch.Tensor:
        raw = evaluate(self.parts[i], angles[None])[0]
        return self.gauge_left[i] @ features_to_pose(raw) @ self.gauge_right[i]

    @torch.no_grad()
    def init_identity(self) -> ComposedKBM:
        """Make every part predict the identity pose (a start for concurrent learning from scratch:
        all-zero control points would be a singular, non-invertible pose); resets the gauge."""
        eye = identity_features(dtype=self.reference.dtype, device=self.reference.device)
        for part, d in zip(self.parts, self.splits):
            fit_constant(part, d, eye)
        self.trained = [True] * self.n_parts
        return self.reset_gauge()

    # ----------------------------------------------------------------- learning
    def fit_independent(
        self,
        source,
        poses=None,
        *,
        n_per_part=None,
        grid: int | None = None,
        reference=None,
        delta: float | None = None,
        low=None,
        high=None,
        generator: torch.Generator | None = None,
        **fit_kwargs,
    ) -> ComposedKBM:
        """Independent learning (thesis Alg. 14/15) from end-effector poses only.

        Two forms:
        ``fit_independent(sets, poses)``: ``sets`` an :class:`ExplorationSets` and ``poses``
        ``(sets.n_samples, 4, 4)`` measured at ``sets.theta`` (a real robot: visit, record, fit);
        ``fit_independent(fk, n_per_part=... | grid=..., delta= | low=, high=, reference=, generator=)``:
        ``fk`` a :class:`~kbm_torch.robots.Robot` (its ``pose``; joint limits as the default box) or
        a callable ``(n, dof) -> (n, 4, 4)``; the exploration is drawn by :func:`exploration_sets`
        and measured with ``fk``. The second positional argument may be ``n_per_part``.

        Args:
            fit_kwargs: passed to every part's ``fit`` (e.g. ``method="pls", e_max=1e-3``).

        Returns:
            ``self``; :attr:`fit_info_` is an :class:`IndependentFitInfo`. The gauge is reset and
            :attr:`reference` set to the exploration's reference.
        """
        if isinstance(source, ExplorationSets):
            given = dict(
                n_per_part=n_per_part,
                grid=grid,
                reference=reference,
                delta=delta,
                low=low,
                high=high,
                generator=generator,
            )
            extra = [k for k, v in given.items() if v is not None]
            if extra:
                raise ValueError(
                    f"{', '.join(extra)} draw an exploration: pass them with an fk, not with ExplorationSets"
                )
            if poses is None:
                raise ValueError("fit_independent(sets, poses) needs the poses measured at sets.theta")
            sets = source
        else:
            fk = getattr(source, "pose", source)
            if not callable(fk):
                raise TypeError(
                    f"expected ExplorationSets (with poses) or a forward kinematics (a Robot or a callable "
                    f"(n, dof) -> (n, 4, 4)), got {type(source).__name__}"
                )
            robot_dof = getattr(source, "dof", None)
            if robot_dof is not None and robot_dof != self.dof:
                raise ValueError(
                    f"this ComposedKBM has {self.dof} joints (splits {self.splits}) but the robot has {robot_dof}; "
                    f"build the model as ComposedKBM({robot_dof}, ...), or pick a chain of {self.dof} joints "
                    "(from_urdf's end_link / root_link)"
                )
            if all(isinstance(p, KBM) for p in self.parts):  # refuse coupled chains and mismatched joint kinds
                check_kbm_representable(source, joint_types=self.joint_types)
            if poses is not None and n_per_part is not None:
                raise ValueError("with an fk give n_per_part (the poses are measured), not poses")
            n_per_part = poses if n_per_part is None else n_per_part
            if n_per_part is None and grid is None:
                raise ValueError("fit_independent(fk, n_per_part) needs n_per_part, the samples per part (or grid)")
            sets = exploration_sets(
                source,
                self.splits,
                n_per_part,
                grid=grid,
                reference=reference,
                delta=delta,
                low=low,
                high=high,
                generator=generator,
                dtype=self.reference.dtype,
                device=self.reference.device,
            )
            poses = fk(sets.theta)
            if not isinstance(poses, torch.Tensor):
                raise TypeError(f"fk must return a tensor of poses (n, 4, 4), got {type(poses).__name__}")
        self.fit_info_ = fit_parts(self, sets, poses, fit_kwargs)
        self.trained = [True] * self.n_parts
        return self

    def partial_fit(
        self,
        theta,
        targets=None,
        *,
        lr: float = 1.0,
        ratio="auto",
        parts=None,
        chunk: int = 1,
        measured: str = "poses",
        poses=None,
    ) -> ComposedKBM:
        """Concurrent learning (thesis Alg. 16, corrected) from arbitrary samples, e.g. online.

        Unfitted learning parts start as the identity pose (:meth:`init_identity`). See
        :mod:`kbm_torch.decomposition.concurrent` for the targets and the error split.

        With ``measured="positions"`` the samples are end-effector positions (motion capture, laser
        trackers): the error is the position error of the composite's end point, and each learning
        part takes the NLMS step on its share of it (the end point is linear in one part's raw
        features when the others are fixed; :func:`~kbm_torch.decomposition.concurrent.concurrent_fit_positions`).
        Positions do not observe the end effector's orientation: the last part's rotation keeps its start.

        Args:
            theta: ``(..., dof)`` joint angles; samples in row-major order of the leading dims.
            targets: ``(..., 4, 4)`` measured end-effector poses (SE(3): checked), or with
                ``measured="positions"`` ``(..., 3)`` measured end-effector positions.
            lr: step size of each part's ``partial_fit`` (KBM: NLMS nu in (0, 2)).
            ratio: how the error is split between the learning parts: ``"auto"`` (default: per sample in
                proportion to each part's squared basis norm, the minimum-norm joint step, which stays
                stable where fixed shares diverge; see :func:`~kbm_torch.decomposition.concurrent.sample_shares`,
                for positions :func:`~kbm_torch.decomposition.concurrent.position_shares`),
                the thesis's learn ratio nu in (0, 1) when two parts learn (the first absorbs nu of the
                error, the second 1 - nu), None (equal shares) or one share per learning part (sum 1).
            parts: indices of the parts that learn (None: all; ``parts=[-1]``: only the last one,
                the tool-use case of ch. 5.4.2).
            chunk: samples per target computation (1: each sample sees the previous updates).
            measured: ``"poses"`` (default) or ``"positions"``: what ``targets`` holds.
            poses: deprecated keyword name of ``targets`` (a :class:`DeprecationWarning`).

        Returns:
            ``self``; :attr:`fit_info_` is a :class:`ConcurrentFitInfo` (errors before each update).
        """
        if poses is not None:
            if targets is not None:
                raise TypeError("partial_fit got both targets and poses (its deprecated name): pass targets only")
            warnings.warn(
                "partial_fit(theta, poses=...) is deprecated: the argument is now targets "
                "(partial_fit(theta, targets) or targets=...)",
                DeprecationWarning,
                stacklevel=2,
            )
            targets = poses
        if targets is None:
            raise TypeError("partial_fit needs targets: the measured poses (..., 4, 4) or positions (..., 3)")
        if measured not in ("poses", "positions"):
            raise ValueError(f"expected measured as 'poses' or 'positions' (what targets holds), got {measured!r}")
        theta = self._theta(theta)
        targets = self._poses(theta, targets) if measured == "poses" else self._positions(theta, targets)
        if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and lr > 0 and math.isfinite(lr)):
            raise ValueError(f"expected lr as a finite number > 0 (the sub-models' step size), got {lr!r}")
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"expected chunk as an int >= 1, got {chunk!r}")
        learning = resolve_parts(parts, self.n_parts)
        shares = resolve_shares(ratio, len(learning))
        if measured == "positions":
            self.fit_info_ = concurrent_fit_positions(
                self,
                theta.reshape(-1, self.dof),
                targets.reshape(-1, 3),
                lr=lr,
                shares=shares,
                parts=learning,
                chunk=chunk,
            )
            return self
        self.fit_info_ = concurrent_fit(
            self,
            theta.reshape(-1, self.dof),
            targets.reshape(-1, 4, 4),
            lr=lr,
            shares=shares,
            parts=learning,
            chunk=chunk,
        )
        return self

    @torch.no_grad()
    def init_from_robot(self, robot, reference=None) -> ComposedKBM:
        """Start from a nominal model: every part reproduces its sub-chain of a robot's (nominal) kinematics.

        The parts are those independent learning yields at ``reference`` (part 1
        ``k(theta_1, theta~_rest)``, part ``i >= 2`` ``k(theta~)^-1 k(.., theta_i, ..)``), each fitted exactly
        on its tensor grid (a KBM part; other learners: ``fit`` on the grid ``{-2pi/3, 0, 2pi/3}^d``), so
        the composite equals the robot. The start :meth:`fit_positions` and position
        :meth:`partial_fit` need (calibration: the nominal model, refined from measured positions).

        Args:
            robot: a :class:`~kbm_torch.robots.Robot` (its ``pose``) or a callable ``(n, dof) -> (n, 4, 4)``.
            reference: ``(dof,)`` reference configuration theta~; default :attr:`reference` (zeros until a fit).

        Returns:
            ``self``, gauge reset, :attr:`reference` set, :attr:`fit_info_` None.
        """
        fk = getattr(robot, "pose", robot)
        if not callable(fk):
            raise TypeError(f"expected a Robot or a callable (n, dof) -> (n, 4, 4) poses, got {type(robot).__name__}")
        robot_dof = getattr(robot, "dof", None)
        if robot_dof is not None and robot_dof != self.dof:
            raise ValueError(
                f"this ComposedKBM has {self.dof} joints (splits {self.splits}) but the robot has {robot_dof}; "
                f"build the model as ComposedKBM.for_robot(robot, ...)"
            )
        if hasattr(robot, "coupling") and all(isinstance(p, KBM) for p in self.parts):
            check_kbm_representable(robot, joint_types=self.joint_types)
        ref = self.reference.clone() if reference is None else self._theta(reference)
        if ref.shape != (self.dof,):
            raise ValueError(f"expected reference of shape ({self.dof},), got {tuple(ref.shape)}")
        # a Robot runs in its own dtype and device (a float32 model from a float64 robot); the targets are cast
        fit_nominal(self, fk, ref, dtype=getattr(robot, "dtype", None), device=getattr(robot, "device", None))
        self.trained = [True] * self.n_parts
        self.fit_info_ = None
        return self

    def fit_positions(
        self,
        theta,
        positions,
        *,
        max_iter: int = 200,
        tol: float = 1e-10,
        ridge: float = 1e-10,
        ridge_space: str = "trig",
        parts=None,
    ) -> ComposedKBM:
        """Batch fit from measured end-effector positions by alternating least squares.

        The algorithm (block coordinate descent, :mod:`kbm_torch.decomposition.positions`): with all
        parts but part i fixed, the end point ``p = A(theta_<i) F_i(theta_i) b(theta_>i)`` is linear in
        part i's control points, so each block step solves part i's linear least squares exactly,

            ``C_i <- argmin_C (1/n) sum_s |x_s - p_s(C)|^2 + ridge |W (C - C_i)|_F^2``,

        ridge-regularised towards the part's *current* coefficients (a proximal step; ``W`` maps the
        control points to the coefficients the ridge acts on: the trigonometric ones for
        ``ridge_space="trig"``, the control points themselves for ``"bezier"``). Sweeps cycle over
        the learning parts, base first, until the relative decrease of the loss over a sweep is below ``tol``.
        The loss is the mean squared end-point error of the *affine chain* (raw rotations, not projected
        onto SO(3); equal to :meth:`position` wherever they are rotations).

        Convergence: every block step is an exact minimisation whose objective at the current
        coefficients equals the loss, and the stretch fix after each sweep leaves every end point (so
        the loss) unchanged: the loss is monotonically non-increasing. That the *iterates* converge
        (to a stationary point) is not proven here: the stretch fix is a jump along the loss's flat
        valley, not a proximal step, so results on proximal alternating minimisation (Attouch, Bolte,
        Redont & Soubeyran 2010) do not apply as such. Nothing guarantees the global minimum either:
        start from a nominal model (:meth:`init_from_robot` with the nominal robot, or :meth:`fit_independent`).

        Projection: the sweeps minimise the affine chain's loss, the model predicts with every part's
        rotation projected onto SO(3). With noisy positions the raw rotations drift off SO(3) and the
        projected error exceeds the loss (measured on a 6-joint arm, 1 mm noise: 4.7x without the final
        step). A final step therefore refits the last part's translation features against the projected
        chain (exact least squares in them, :func:`~kbm_torch.decomposition.positions.projected_translation_step`;
        there 2.8x, held-out RMS 2.1 instead of 2.65 mm); :attr:`PositionFitInfo.projected_loss` reports
        the result, and a ``UserWarning`` is issued where it still exceeds twice the loss. The final step
        is skipped for an underdetermined fit (below): there it matched the training points 10x better
        but doubled the held-out error (10-joint arm, (5, 5), 300 samples).

        Orientation: positions do not observe the end effector's orientation; the fit does not calibrate
        it (the last part's rotation features keep their start, other parts' rotations move only as far
        as the positions require). Calibrate orientation from poses (:meth:`partial_fit`).

        Singular directions: (1) the gauge ``E_i M, M^-1 E_{i+1}`` (any constant affine ``M``, eq. 5.15)
        leaves every end point unchanged. A block step is not singular along it (the neighbour is
        fixed), the proximal term keeps the sweeps from wandering along it, and after each sweep the
        stretch of ``M`` is moved back (:func:`~kbm_torch.decomposition.positions.rigidify`), so the parts stay
        rotations where the data allow it; the remaining rigid offset :meth:`normalise` removes.
        (2) Directions the data do not see: the last part's rotation (positions do not observe the end
        effector's orientation), or fewer samples than unknowns (``3 n < 12 * 3**d_i``: e.g. 300 samples
        for parts of 5 joints, 243 x 12 unknowns each). The ridge keeps those at their start;
        ``ridge=0`` takes the minimum-norm step, which does the same. Underdetermined fits match the
        training positions but the parts are not determined between them (and not rotations there):
        the held-out error can end *worse* than the start's; on a 10-joint arm split (5, 5), 300 samples
        leave it at 1.3x the nominal model's.

        Args:
            theta: ``(..., dof)`` joint angles.
            positions: ``(..., 3)`` measured end-effector positions (the units of the model).
            max_iter: sweeps at most; reaching it warns (:class:`~kbm_torch.exceptions.ConvergenceWarning`).
            tol: relative decrease of the loss per sweep at which it stops (>= 0).
            ridge: penalty per sample on each step's change of the coefficients, >= 0.
            ridge_space: what the ridge measures: ``"trig"`` (default; the coefficients of the features
                ``kron_j (1, cos, sin)``, as in :meth:`~kbm_torch.KBM.fit` (its default), the better
                extrapolator) or ``"bezier"`` (the control points).
            parts: indices of the parts that learn (None: all); the others are kept.

        Returns:
            ``self``; :attr:`fit_info_` is a :class:`PositionFitInfo` (sweeps, loss history, status).

        Warns:
            UnderdeterminedWarning: fewer position equations (``3 n``) than a learning part's observable
                unknowns.

        Raises:
            TypeError: a part is no 12-output :class:`~kbm_torch.KBM` (the step needs its basis rows).
            NotFittedError: a part has no start (call :meth:`init_from_robot`, :meth:`fit_independent`
                or :meth:`init_identity` first).
        """
        theta = self._theta(theta)
        x = self._positions(theta, positions)
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"expected max_iter as an int >= 1 (sweeps over the parts), got {max_iter!r}")
        for name, value in (("tol", tol), ("ridge", ridge)):
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (value >= 0 and math.isfinite(value))
            ):
                raise ValueError(f"expected {name} as a finite number >= 0, got {value!r}")
        if ridge_space not in ("trig", "bezier"):
            raise ValueError(f"expected ridge_space as 'trig' or 'bezier', got {ridge_space!r}")
        learning = resolve_parts(parts, self.n_parts)
        for i, part in enumerate(self.parts):
            if not (isinstance(part, KBM) and part.out_features == 12):
                raise TypeError(
                    f"fit_positions needs KBM parts with 12 outputs (its steps are linear in their control points); "
                    f"part {i} is a {type(part).__name__}: use partial_fit(theta, positions, measured='positions')"
                )
            if not bool(part.fitted):
                raise NotFittedError(
                    f"part {i} has no start: fit_positions refines a nominal model; call init_from_robot(robot), "
                    "fit_independent(...) or init_identity() first"
                )
        flat, x = theta.reshape(-1, self.dof), x.reshape(-1, 3)
        if flat.shape[0] == 0:
            raise ValueError(
                f"no samples: fit_positions needs at least one (theta, position) pair, got {tuple(theta.shape)}"
            )
        underdetermined = False
        for i in learning:  # the last part's rotation is never observed: its translation's unknowns only
            unknowns = (3 if i == self.n_parts - 1 else 12) * self.parts[i].n_parameters
            if 3 * flat.shape[0] < unknowns:
                underdetermined = True
                warnings.warn(
                    f"{flat.shape[0]} positions give {3 * flat.shape[0]} equations for part {i}'s {unknowns} "
                    "observable unknowns: the ridge keeps its start where the data are silent, the training "
                    "positions are matched but the part is not determined between them (the held-out error may "
                    "end near or above the start's); measure more configurations",
                    UnderdeterminedWarning,
                    stacklevel=2,
                )
                break
        info = alternating_fit(
            self,
            flat,
            x,
            parts=learning,
            max_iter=max_iter,
            tol=float(tol),
            ridge=float(ridge),
            ridge_space=ridge_space,
            final_step=not underdetermined,  # there it fits the training points better, held-out ones worse
        )
        for i in learning:
            self.trained[i] = True
        with torch.no_grad():
            info.position_error = (self.position(flat) - x).norm(dim=-1)
        floor = (100 * torch.finfo(x.dtype).eps) ** 2 * max(float(x.pow(2).sum(-1).mean()), 1e-300)  # rounding
        if info.projected_loss > _PROJECTION_GAP * info.loss + floor:
            warnings.warn(
                f"the fitted model's training MSE {info.projected_loss:.3g} (rotations projected onto SO(3), what "
                f"position() predicts) is {info.projected_loss / max(info.loss, 1e-300):.3g}x the loss "
                f"{info.loss:.3g} the sweeps minimised (raw rotations): the parts are far from rotations (noisy or "
                "too few positions); raise ridge, measure more configurations, or check fit_info_.projected_loss",
                UserWarning,
                stacklevel=2,
            )
        self.fit_info_ = info
        return self
