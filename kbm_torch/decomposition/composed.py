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
from collections.abc import Callable

import torch
from torch import nn

from .. import basis
from .._validation import as_tensor, check_finite, check_last_dim, check_model_dtype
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
from .concurrent import _prefix_suffix, concurrent_fit, resolve_parts, resolve_shares
from .exploration import ExplorationSets, exploration_sets
from .independent import fit_parts
from .info import ConcurrentFitInfo, IndependentFitInfo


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
        fit_info_: :class:`IndependentFitInfo` or :class:`ConcurrentFitInfo` of the last fit.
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
        self.fit_info_: IndependentFitInfo | ConcurrentFitInfo | None = None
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
            raise ValueError(f"expected poses of shape (..., 4, 4) (rigid transforms), got {tuple(poses.shape)}")
        if poses.shape[:-2] != theta.shape[:-1]:
            raise ValueError(
                f"theta and poses must have the same leading (sample) dimensions, got {tuple(theta.shape[:-1])} "
                f"and {tuple(poses.shape[:-2])}"
            )
        return check_poses(poses)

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

    def partial_fit(self, theta, poses, *, lr: float = 1.0, ratio="auto", parts=None, chunk: int = 1) -> ComposedKBM:
        """Concurrent learning (thesis Alg. 16, corrected) from arbitrary samples, e.g. online.

        Unfitted learning parts start as the identity pose (:meth:`init_identity`). See
        :mod:`kbm_torch.decomposition.concurrent` for the targets and the error split.

        Args:
            theta: ``(..., dof)`` joint angles; samples in row-major order of the leading dims.
            poses: ``(..., 4, 4)`` measured end-effector poses (SE(3): checked).
            lr: step size of each part's ``partial_fit`` (KBM: NLMS nu in (0, 2)).
            ratio: how the error is split between the learning parts: ``"auto"`` (default: per sample in
                proportion to each part's squared basis norm, the minimum-norm joint step, which stays
                stable where fixed shares diverge; see :func:`~kbm_torch.decomposition.concurrent.sample_shares`),
                the thesis's learn ratio nu in (0, 1) when two parts learn (the first absorbs nu of the
                error, the second 1 - nu), None (equal shares) or one share per learning part (sum 1).
            parts: indices of the parts that learn (None: all; ``parts=[-1]``: only the last one,
                the tool-use case of ch. 5.4.2).
            chunk: samples per target computation (1: each sample sees the previous updates).

        Returns:
            ``self``; :attr:`fit_info_` is a :class:`ConcurrentFitInfo` (errors before each update).
        """
        theta = self._theta(theta)
        poses = self._poses(theta, poses)
        if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and lr > 0 and math.isfinite(lr)):
            raise ValueError(f"expected lr as a finite number > 0 (the sub-models' step size), got {lr!r}")
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"expected chunk as an int >= 1, got {chunk!r}")
        learning = resolve_parts(parts, self.n_parts)
        shares = resolve_shares(ratio, len(learning))
        self.fit_info_ = concurrent_fit(
            self,
            theta.reshape(-1, self.dof),
            poses.reshape(-1, 4, 4),
            lr=lr,
            shares=shares,
            parts=learning,
            chunk=chunk,
        )
        return self
