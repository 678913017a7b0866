"""Kinematic Bézier Map: a rational tensor-product Bézier model, linear in its control points.

Thesis ch. 3.2.1; KBM_NOTES §1-2. ``b(theta) = sum_i c_i B_hat_i(theta)`` with the normalised basis
``B_hat_i = prod_j beta_hat_{i_j}(theta_j)`` and control points ``c_i`` in R^out.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any, Literal, overload

import torch
from torch import nn

from .. import basis
from .._chunks import CHUNK_ELEMENTS as _DEFAULT_CHUNK_ELEMENTS
from .._chunks import map_rows, row_slices
from .._locks import atomic
from .._pending import flush_before_state_dict
from .._typing import ArrayLike, Device
from .._validation import (
    as_tensor,
    check_allocation,
    check_finite,
    check_last_dim,
    check_model_dtype,
    check_same_batch,
    check_target_scale,
    host_readable,
)
from ..exceptions import NotFittedError
from ..kinematics import check_joint_limits
from ..solvers import (
    BayesHyper,
    IncrementalInfo,
    NormalEquations,
    StreamingQR,
    TensorDesign,
    min_norm_lstsq,
    nlms_sequence,
    refined_lstsq,
    robust_lstsq,
    solve_qr,
    solve_statistics,
)
from ..solvers.fit_options import (  # noqa: F401  (METHODS ... SOLVERS: importable here as before)
    FIT_METHODS,
    INCREMENTAL_METHODS,
    METHODS,
    RIDGE_SPACES,
    SOLVERS,
    SYMMETRY_INITS,
    check_fit_options,
    check_incremental_options,
    check_statistics_options,
    check_symmetry_init,
    check_symmetry_model,
    fit_route,
)
from ..solvers.robust import RunningScale, robust_nlms_sequence
from ..solvers.symmetry import MAX_DOF as SYMMETRY_MAX_DOF
from ..solvers.symmetry import check_symmetry_options
from ..solvers.symmetry_samples import symmetry_fit_samples
from ..solvers.tensor_lstsq import (
    REFINE_PASSES,  # noqa: F401
    coordinates_to_control_points,
    linear_init,
)
from ..solvers.tensor_lstsq import control_point_digits as _digits
from ..solvers.whitening import box_nodes, circle_maps, whitening_maps
from ..transforms import POSITION_FEATURES, features_to_pose, features_to_pose_derivatives, twist_jacobian
from ._bayes import BayesMixin
from ._kbm_checkpoint import check_kbm_checkpoint
from ._kbm_kernel import KernelRouteMixin

if TYPE_CHECKING:
    from ..robots.robot import Robot

# accumulated fit statistics (KBM.fit_statistics)
Statistics = NormalEquations | StreamingQR

VARIANTS = ("bezier", "spline")

# Bound on the elements of one materialised chunk (:mod:`kbm_torch._chunks`); read at every call,
# so a test can shrink it here.
CHUNK_ELEMENTS = _DEFAULT_CHUNK_ELEMENTS
SMALL_BATCH_ROWS = 64  # forward(): up to this many rows through basis.contract_small
# Prediction chunks: intermediates of at most this many elements (8 MiB of float64) stay in a
# last-level cache, where those of the fits' CHUNK_ELEMENTS (2**23, 64 MiB) spill out of it
# (benchmarks/bench_core.py section 1 measures the predict rate).
PREDICT_CHUNK_ELEMENTS = 2**20


class KBM(KernelRouteMixin, BayesMixin, nn.Module):
    """Kinematic Bézier Map ``(..., dof) -> (..., out_features)``.

    Args:
        dof: number of joints (revolute unless joint_types says otherwise).
        out_features: output width: 3 (position), 9 (rotation entries), 12 (3x4 pose), any.
        alpha: opening angle(s) of the Bézier variant, scalar or ``(dof,)``, radians in (0, pi),
            not pi/2. Least-squares predictions do not depend on it; NLMS, PLS-1 and the
            geometry of the control net do.
        variant: ``"bezier"`` (thesis eq. 3.16) or ``"spline"`` (hyperparameter-free, eq. 3.25 ff.).
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the robot it models (IK and subdivision
            respect them); default ``[-pi, pi]`` per joint.
        joint_types: per joint ``"revolute"`` or ``"prismatic"`` (None: all revolute). A prismatic
            joint (metres) has the features ``(1, s, s**2)`` of ``s = (d - centre) / half_width`` of its
            stroke and the quadratic Bernstein basis on the stroke (:mod:`kbm_torch.basis.joint_types`:
            exact, forward kinematics is affine in d); ``alpha`` / ``variant`` apply to revolute joints.
        stroke: ``[low, high]`` (metres) of the prismatic joints: one pair for all, ``(n_prismatic, 2)``
            or ``(dof, 2)`` (e.g. the joint limits); default ``(-1, 1)``. :meth:`for_robot` takes the
            kinds and strokes from a robot.
        dtype, device: of the buffers.

    Buffers: ``control_points (3**dof, out_features)``, ``matrices (dof, 3, 3)`` (per-joint map from
    the joint's features, ``(1, cos, sin)`` or ``(1, s, s**2)``, to the normalised basis), ``alpha (dof,)``,
    ``fitted ()``, ``joint_limits (dof, 2)``, ``stroke (dof, 2)`` (rows of revolute joints unused) and the
    unsaved ``prismatic (dof,)`` mask.

    Kinematics (:class:`kbm_torch.kinematics.KinematicsModel`): a 12-output model (rows of
    ``[R | p]``) has ``pose``, ``position``, ``pose_jacobian`` (geometric, through the projection
    onto SO(3)) and ``position_jacobian``; a 3-output model the position methods only.
    ``jacobian`` is the raw output Jacobian ``d forward / d theta``.

    Example:
        >>> import torch
        >>> from kbm_torch import KBM
        >>> theta = torch.rand(200, 2, dtype=torch.float64) - 0.5
        >>> x = torch.stack((theta[:, 0].cos() + (theta.sum(1)).cos(),
        ...                  theta[:, 0].sin() + (theta.sum(1)).sin()), dim=1)
        >>> model = KBM(2, 2, dtype=torch.float64).fit(theta, x)
        >>> bool((model.predict(theta) - x).abs().max() < 1e-10)
        True
    """

    # buffers (registered in __init__; control_points an nn.Parameter in gradient mode)
    prismatic: torch.Tensor
    stroke: torch.Tensor
    alpha: torch.Tensor
    matrices: torch.Tensor
    control_points: torch.Tensor
    feature_map: torch.Tensor
    fitted: torch.Tensor
    joint_limits: torch.Tensor
    robust_scale_: RunningScale

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        *,
        alpha: float | torch.Tensor = math.pi / 4,
        variant: str = "bezier",
        joint_limits: ArrayLike | None = None,
        joint_types: str | Sequence[str] | None = None,
        stroke: ArrayLike | None = None,
        dtype: torch.dtype | None = None,
        device: Device = None,
    ) -> None:
        super().__init__()
        if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof must be a positive int (the number of joints), got {dof!r}")
        if isinstance(out_features, bool) or not isinstance(out_features, int) or out_features < 1:
            raise ValueError(f"out_features must be a positive int (e.g. 3 for positions), got {out_features!r}")
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if dof > 12:
            raise ValueError(f"dof = {dof} means 3**{dof} = {3**dof} control points; use a decomposition")
        dtype = check_model_dtype(dtype)
        self.dof = dof
        self.out_features = out_features
        self.variant = variant
        self.joint_types = basis.check_joint_types(joint_types, dof)  # the joint-type branch: basis.joint_types
        self.has_prismatic = "prismatic" in self.joint_types
        if variant == "bezier":
            a = torch.as_tensor(alpha, dtype=torch.float64).flatten()
            if a.numel() == 1:
                a = a.expand(dof).clone()
            if a.numel() != dof:
                raise ValueError(f"alpha must be a scalar or have {dof} entries (one per joint), got {a.numel()}")
            basis.check_alpha(a)
            mats = basis.bezier_matrix(a)
        else:
            a = torch.full((dof,), math.pi / 3, dtype=torch.float64)
            mats = basis.spline_matrix(dtype=torch.float64).expand(dof, 3, 3).clone()
        mats = basis.joint_type_matrices(mats, basis.prismatic_mask(self.joint_types))  # Bernstein where prismatic
        # prismatic: derived from joint_types (checked in the extra state), so not saved; stroke: saved
        self.register_buffer("prismatic", basis.prismatic_mask(self.joint_types, device=device), persistent=False)
        self.register_buffer("stroke", basis.check_stroke(stroke, self.joint_types).to(dtype=dtype, device=device))
        self.register_buffer("alpha", a.to(dtype=dtype, device=device))
        self.register_buffer("matrices", mats.to(dtype=dtype, device=device))
        self.register_buffer("control_points", torch.zeros(3**dof, out_features, dtype=dtype, device=device))
        # Per-joint preconditioner of the fit statistics: features W_j (1, cos, sin). Set from the
        # training angles by set_feature_map(); default: orthonormal for uniform angles on the circle.
        uniform = torch.diag(torch.tensor([1.0, math.sqrt(2.0), math.sqrt(2.0)], dtype=torch.float64))
        self.register_buffer("feature_map", uniform.expand(dof, 3, 3).to(dtype=torch.float64, device=device).clone())
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.register_buffer("joint_limits", check_joint_limits(joint_limits, dof, dtype=dtype, device=device))
        self.register_state_dict_pre_hook(flush_before_state_dict)  # an OnlineRLS's pending downdates
        self._init_posterior()  # posterior_mean, posterior_cov, noise_std: set by Bayesian fits
        self.fit_info_ = None

    @classmethod
    def for_robot(cls, robot: Robot, out_features: int = 3, **kwargs: Any) -> KBM:
        """An unfitted KBM of a robot's independent joints, with its joint kinds and limits.

        Kinds from :func:`~kbm_torch.robots.coupling.kbm_joint_types` (prismatic where a joint moves
        prismatic path joints only), strokes of the prismatic joints and ``joint_limits`` from the
        robot's (URDF) limits. Refuses robots that no KBM represents exactly
        (:func:`~kbm_torch.robots.coupling.check_kbm_representable`).

        Args:
            robot: a :class:`~kbm_torch.robots.Robot` (``dof``, ``joint_limits``, ``joint_types``, ``coupling``).
            out_features: 3 (positions), 12 (rows of ``[R | p]``), ...
            kwargs: ``alpha``, ``variant``, ``dtype`` (default the robot's), ``device`` (default the robot's).

        Example:
            >>> import torch
            >>> from kbm_torch import KBM
            >>> from kbm_torch.robots import dh_to_urdf, from_urdf
            >>> from kbm_torch.transforms import pose_to_features
            >>> robot = from_urdf(dh_to_urdf([0.2, 0.2], [0.0, 0.0], [0.0, 0.0]), "ee_link", dtype=torch.float64)
            >>> theta = 2 * torch.rand(20, robot.dof, dtype=torch.float64) - 1
            >>> model = KBM.for_robot(robot, 12).fit(theta, pose_to_features(robot.pose(theta)))
            >>> far = torch.tensor([[3.0, -3.0]], dtype=torch.float64)  # outside the training box
            >>> bool((model.pose(far) - robot.pose(far)).abs().max() < 1e-9)
            True
        """
        from ..robots.coupling import check_kbm_representable, kbm_joint_types

        taken = [k for k in ("joint_types", "stroke", "joint_limits") if k in kwargs]
        if taken:
            raise ValueError(f"for_robot takes {', '.join(taken)} from the robot; build KBM(...) directly to set them")
        kinds = kbm_joint_types(robot)
        check_kbm_representable(robot, joint_types=kinds)
        limits = torch.as_tensor(robot.joint_limits).detach().to("cpu", torch.float64)
        kwargs.setdefault("dtype", getattr(robot, "dtype", None))
        kwargs.setdefault("device", getattr(robot, "device", None))
        return cls(robot.dof, out_features, joint_types=kinds, stroke=limits, joint_limits=limits, **kwargs)

    # ----------------------------------------------------------------- gradient mode
    @atomic
    def trainable(self, mode: bool = True) -> KBM:
        """Make the control points an ``nn.Parameter`` (``mode=True``) or a buffer again.

        In gradient mode the KBM is an ordinary differentiable layer: train it with any torch
        optimizer inside a bigger network (its current control points are the starting point: zeros
        for a new model, or a fit / ``init_from``). The closed-form and NLMS learners still work
        and write the parameter in place.
        """
        cp = self.control_points.detach().clone()
        if mode and not isinstance(self.control_points, nn.Parameter):
            del self._buffers["control_points"]
            self.control_points = nn.Parameter(cp)
            self.fitted.fill_(True)
        elif not mode and isinstance(self.control_points, nn.Parameter):
            del self._parameters["control_points"]
            self.register_buffer("control_points", cp)
        return self

    # ----------------------------------------------------------------- structure
    @property
    def n_parameters(self) -> int:
        """Control points per output, ``3**dof``."""
        return 3**self.dof

    def extra_repr(self) -> str:
        return f"dof={self.dof}, out_features={self.out_features}, variant={self.variant!r}"

    def get_extra_state(self) -> dict[str, Any]:
        state = {"dof": self.dof, "out_features": self.out_features, "variant": self.variant}
        if self.has_prismatic:  # all-revolute models keep the extra state of older checkpoints
            state["joint_types"] = list(self.joint_types)
        return state

    def set_extra_state(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"corrupt KBM checkpoint: extra state is {type(state).__name__}, expected dict")
        mine = self.get_extra_state()
        if "joint_types" in state and list(state["joint_types"]) != mine.get("joint_types", ["revolute"] * self.dof):
            raise ValueError(
                f"checkpoint is for a KBM with joint_types {list(state['joint_types'])}, this model has "
                f"{list(self.joint_types)}; build a KBM with the checkpoint's joint_types"
            )
        if "joint_types" in state:
            state = {**state, "joint_types": list(state["joint_types"])}
        if state != mine:
            raise ValueError(f"checkpoint is for a KBM with {state}, this model has {mine}; build a matching KBM")

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        check_kbm_checkpoint(self, state_dict, prefix)  # refuses before anything is copied
        self._prepare_posterior_load(state_dict, prefix)
        # checkpoints from before joint_limits was a buffer: keep this model's limits
        state_dict.setdefault(prefix + "joint_limits", self.joint_limits.clone())
        state_dict.setdefault(prefix + "stroke", self.stroke.clone())  # checkpoints from before joint types
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ----------------------------------------------------------------- validation
    def _theta(self, theta: ArrayLike) -> torch.Tensor:
        theta = as_tensor(theta, name="theta", like=self.control_points)
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _targets(self, theta: torch.Tensor, x: ArrayLike) -> torch.Tensor:
        x = as_tensor(x, name="x", like=self.control_points)
        check_last_dim(x, self.out_features, "x", "targets, one column per output")
        check_same_batch(theta, x, "theta", "x")
        check_target_scale(x, "x")  # also refuses NaN / inf
        return x

    def _require_fitted(self) -> None:
        """Raise :class:`NotFittedError` for an unfitted model; skipped while compiling or exporting, where
        the buffer's value cannot be read (:func:`~kbm_torch._validation.host_readable`)."""
        if host_readable(self.fitted) and not bool(self.fitted):
            raise NotFittedError("KBM is not fitted yet: call fit(), partial_fit(), init_linear() or init_from() first")

    def _contraction_width(self) -> int:
        """Elements per sample of the intermediates of :func:`basis.contract`."""
        h = basis.split_point(self.dof)
        return 3**h * self.out_features + 3 ** (self.dof - h) + 3**h

    def _index(self, like: torch.Tensor) -> torch.Tensor:
        """:func:`basis.half_index` of this dof on ``like``'s device (cached)."""
        cache = self.__dict__.setdefault("_half_index", {})
        index = cache.get(like.device)
        if index is None:
            index = cache[like.device] = basis.half_index(self.dof).to(like.device)
        return index

    def _chunk_elements(self) -> int:
        """Elements of one chunk of intermediates (the module's ``CHUNK_ELEMENTS``, read per call)."""
        return CHUNK_ELEMENTS

    def _design(self, theta: torch.Tensor, x: torch.Tensor, dtype: torch.dtype | None = None) -> TensorDesign:
        """The samples ``(..., dof)``, ``(..., out)`` as a flat :class:`~kbm_torch.solvers.TensorDesign`
        of this model's basis (``dtype``: of the rows; default the model's)."""
        flat_t, flat_x = theta.reshape(-1, self.dof), x.reshape(-1, self.out_features)
        if dtype is not None:
            flat_t, flat_x = flat_t.to(dtype), flat_x.to(dtype)
        return TensorDesign(flat_t, flat_x, self._joint_basis, self.n_parameters, self._chunk_elements())

    # ----------------------------------------------------------------- prediction
    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """Predict ``(..., dof) -> (..., out_features)``; differentiable in theta and control points."""
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        if host_readable(flat) and 0 < flat.shape[0] <= SMALL_BATCH_ROWS:  # traced: one path, no shape guard
            out = basis.contract_small(self.control_points, self._joint_basis(flat, self.matrices), self._index(flat))
            return out.reshape(*theta.shape[:-1], self.out_features)
        out = map_rows(
            lambda t: basis.contract(self.control_points, self._joint_basis(t, self.matrices)),
            flat,
            per_row=self._contraction_width(),
            empty=flat.new_zeros(0, self.out_features),
            elements=min(self._chunk_elements(), PREDICT_CHUNK_ELEMENTS),
        )
        return out.reshape(*theta.shape[:-1], self.out_features)

    @overload
    def predict(
        self, theta: torch.Tensor, *, return_std: Literal[False] = False, include_noise: bool = True
    ) -> torch.Tensor: ...

    @overload
    def predict(
        self, theta: torch.Tensor, *, return_std: Literal[True], include_noise: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]: ...

    @overload
    def predict(
        self, theta: torch.Tensor, *, return_std: bool, include_noise: bool = True
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]: ...

    @atomic
    @torch.no_grad()
    def predict(
        self, theta: torch.Tensor, *, return_std: bool = False, include_noise: bool = True
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """:meth:`forward` without autograd.

        With ``return_std`` (after ``fit(method="bayes")``) also the predictive standard deviation
        per output, epistemic plus (``include_noise``) observation noise: returns ``(mean, std)``.
        """
        mean = self.forward(theta)
        if return_std:
            return mean, self.predict_std(theta, include_noise=include_noise)
        return mean

    def _value_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Validated ``(..., dof)`` -> outputs ``(B, out)`` and raw Jacobian ``(B, out, dof)`` (flat batch)."""
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        values, jacs = [flat.new_zeros(0, self.out_features)], [flat.new_zeros(0, self.out_features, self.dof)]
        for part in row_slices(
            flat.shape[0],
            self._contraction_width() * (self.dof + 1),
            elements=min(self._chunk_elements(), PREDICT_CHUNK_ELEMENTS),
        ):
            t = flat[part]
            value, jac = basis.contract_with_jacobian(
                self.control_points, self._joint_basis(t, self.matrices), self._joint_basis_derivative(t, self.matrices)
            )
            values.append(value)
            jacs.append(jac)
        return torch.cat(values), torch.cat(jacs)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Analytic raw output Jacobian ``d b / d theta``, ``(..., dof) -> (..., out_features, dof)``."""
        theta = self._theta(theta)
        return self._value_and_jacobian(theta)[1].reshape(*theta.shape[:-1], self.out_features, self.dof)

    # ----------------------------------------------------------------- kinematics contract
    @property
    def has_orientation(self) -> bool:
        """Whether this model predicts poses (12 outputs, rows of ``[R | p]``)."""
        return self.out_features == 12

    def _position_columns(self, what: str) -> list[int]:
        if self.out_features == 3:
            return [0, 1, 2]
        if self.out_features == 12:
            return list(POSITION_FEATURES)
        raise ValueError(
            f"{what} needs a model with out_features=3 (positions) or 12 (rows of [R | p]), this one has "
            f"{self.out_features}; use forward() / jacobian() for other outputs"
        )

    def _require_pose(self, what: str) -> None:
        if self.out_features != 12:
            raise ValueError(
                f"{what} needs a model with out_features=12 (rows of [R | p]), this one has {self.out_features}"
                + (
                    ": it predicts positions only; use position() / position_jacobian()"
                    if self.out_features == 3
                    else ""
                )
            )

    def pose(self, theta: torch.Tensor) -> torch.Tensor:
        """Proper SE(3) poses ``(..., 4, 4)`` from a 12-output model (rotation projected onto SO(3)
        by the polar factor; differentiable, also at exact rotations)."""
        self._require_pose("pose()")
        return features_to_pose(self.forward(theta))

    def position(self, theta: torch.Tensor) -> torch.Tensor:
        """End-effector position ``(..., dof) -> (..., 3)`` of a 3- or 12-output model (differentiable)."""
        cols = self._position_columns("position()")
        out = self.forward(theta)
        return out if self.out_features == 3 else out[..., cols]

    def position_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`position` ``(..., 3)`` and :meth:`position_jacobian` ``(..., 3, dof)`` from one pass."""
        cols = self._position_columns("position_and_jacobian()")
        theta = self._theta(theta)
        value, jac = self._value_and_jacobian(theta)
        batch = theta.shape[:-1]
        return value[:, cols].reshape(*batch, 3), jac[:, cols].reshape(*batch, 3, self.dof)

    def position_jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """``d position / d theta``, ``(..., dof) -> (..., 3, dof)`` (analytic)."""
        return self.position_and_jacobian(theta)[1]

    def pose_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pose` ``(..., 4, 4)`` and :meth:`pose_jacobian` ``(..., 6, dof)`` from one pass."""
        self._require_pose("pose_and_jacobian()")
        theta = self._theta(theta)
        pose, dpose = features_to_pose_derivatives(*self._value_and_jacobian(theta))
        batch = theta.shape[:-1]
        return pose.reshape(*batch, 4, 4), twist_jacobian(pose, dpose).reshape(*batch, 6, self.dof)

    def pose_jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian ``(v; w)`` (:mod:`kbm_torch.kinematics`) of :meth:`pose`,
        ``(..., dof) -> (..., 6, dof)``, through the exact derivative of the projection onto SO(3)."""
        return self.pose_and_jacobian(theta)[1]

    # ----------------------------------------------------------------- basis rows
    def _joint_features(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-joint feature values ``(..., dof, 3)``: ``(1, cos, sin)`` of a revolute joint's angle,
        ``(1, s, s**2)`` of a prismatic joint's normalised coordinate (:func:`basis.joint_features`)."""
        if not self.has_prismatic:
            return basis.trig_features(theta)
        return basis.joint_features(theta, self.prismatic, self.stroke.to(theta))

    def _joint_basis(self, theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
        """Per-joint basis values ``(..., dof, 3)``: ``matrices`` applied to :meth:`_joint_features`.

        Revolute joints: ``M[:, :, 0] + M[:, :, 1] cos + M[:, :, 2] sin`` in two fused multiply-adds
        (no ``(1, cos, sin)`` stack and no einsum: fewer passes over the batch in ``predict``)."""
        if not self.has_prismatic:
            m = matrices.to(theta.dtype) if matrices.dtype != theta.dtype else matrices
            m0, m1, m2 = m.unbind(-1)
            return torch.addcmul(
                torch.addcmul(m0, torch.cos(theta).unsqueeze(-1), m1), torch.sin(theta).unsqueeze(-1), m2
            )
        return torch.einsum("jkl,...jl->...jk", matrices, self._joint_features(theta))

    def _joint_basis_derivative(self, theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
        """``d/dtheta_j`` of :meth:`_joint_basis`, ``(..., dof, 3)``."""
        if not self.has_prismatic:
            return torch.einsum("jkl,...jl->...jk", matrices, basis.trig_features_derivative(theta))
        dfeat = basis.joint_features_derivative(theta, self.prismatic, self.stroke.to(theta))
        return torch.einsum("jkl,...jl->...jk", matrices, dfeat)

    def basis_rows(self, theta: torch.Tensor) -> torch.Tensor:
        """Materialised normalised basis ``(n, dof) -> (n, 3**dof)`` (for fits and NLMS; chunk it)."""
        return basis.tensor_product_rows(self._joint_basis(theta, self.matrices))

    # ----------------------------------------------------------------- batch learning
    @atomic
    @torch.no_grad()
    def set_feature_map(self, theta: ArrayLike) -> KBM:
        """Precondition the fit statistics for the distribution of ``theta``: ``feature_map`` whitens
        each joint's features (:mod:`kbm_torch.solvers.whitening`; no result changes in exact
        arithmetic, only the rounding). :meth:`fit` calls it; call it yourself before streaming
        :meth:`fit_statistics` (every process of a distributed fit must use the same map).

        Args:
            theta: ``(..., dof)`` representative joint angles (e.g. the first chunk).
        """
        return self._set_feature_map(self._theta(theta))

    @atomic
    @torch.no_grad()
    def set_feature_map_box(self, low: ArrayLike, high: ArrayLike, *, points: int = 1025) -> KBM:
        """Precondition for joint angles uniform in the box ``[low, high]`` (deterministic: every
        process of a distributed fit gets the same map from the same box).

        Args:
            low, high: scalars or ``(dof,)`` bounds in radians, ``low < high``.
            points: quadrature nodes per joint (midpoint rule).
        """
        nodes = box_nodes(low, high, self.dof, points)  # (points, dof): per-joint marginals, uniform
        return self._set_feature_map(nodes.to(device=self.control_points.device, dtype=self.control_points.dtype))

    def _set_feature_map(self, theta: torch.Tensor) -> KBM:
        wmap = whitening_maps(self._joint_features, theta.reshape(-1, self.dof), elements=self._chunk_elements())
        self.feature_map.copy_(wmap)
        return self

    @atomic
    def fit_statistics(
        self, theta: ArrayLike, x: ArrayLike, stats: Statistics | None = None, *, solver: str | None = None
    ) -> Statistics:
        """Accumulate the sufficient statistics of ``(theta, x)`` for :meth:`fit_from_statistics`.

        Two kinds, both float64 on the model's device, streamed in bounded chunks and mergeable:

        - ``solver="normal"`` (default): :class:`~kbm_torch.solvers.NormalEquations` of the features
          preconditioned by ``feature_map`` (every process must use the same map). Needed by ridge,
          PLS-1 and the Bayesian fit; a plain LLMS solve of them extrapolates to ~1e-7 only (see
          :meth:`fit`). Merge with ``merge`` or by summing :meth:`~NormalEquations.tensors`.
        - ``solver="qr"``: a :class:`~kbm_torch.solvers.StreamingQR` factor of the features in the
          circle coordinates ``kron_j diag(1, sqrt2, sqrt2) (1, cos, sin)`` (independent of
          ``feature_map``): exact LLMS (and ridge) to ~1e-9. Factors do not sum: merge with
          ``merge`` or all-gather :meth:`~StreamingQR.tensors` and
          :func:`~kbm_torch.solvers.streaming_qr.merge_gathered`.

        Args:
            theta: ``(..., dof)``; x: ``(..., out_features)``.
            stats: accumulator to add to (a new one when None); its type decides the kind.
            solver: ``"normal"`` or ``"qr"`` for a new accumulator (default ``"normal"``).
        """
        if solver is not None and solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if (
            stats is not None
            and solver is not None
            and solver != ("qr" if isinstance(stats, StreamingQR) else "normal")
        ):
            raise ValueError(f"solver={solver!r} does not match the given statistics ({type(stats).__name__})")
        if stats is None and solver == "qr":
            stats = StreamingQR(
                self.n_parameters, self.out_features, dtype=torch.float64, device=self.control_points.device
            )
        theta = self._theta(theta)
        return self._accumulate(theta, self._targets(theta, x), stats)

    def _accumulate(self, theta: torch.Tensor, x: torch.Tensor, stats: Statistics | None) -> Statistics:
        if stats is None:
            p = self.n_parameters
            check_allocation(
                8 * p * p,
                what=f"the {p} x {p} float64 normal equations of a {self.dof}-joint KBM",
                device=theta.device,
                advice="with fewer samples than parameters use fit(method='lstsq' | 'bayes') (the n x n kernel route, "
                "taken automatically), or KernelKBM; otherwise a decomposition (ComposedKBM)",
            )
            stats = NormalEquations(p, self.out_features, dtype=torch.float64, device=theta.device)
        elif (stats.n_features, stats.n_outputs) != (self.n_parameters, self.out_features):
            raise ValueError(
                f"statistics of shape ({stats.n_features}, {stats.n_outputs}) do not fit this model "
                f"({self.n_parameters}, {self.out_features})"
            )
        qr = isinstance(stats, StreamingQR)
        dtype = stats.dtype if isinstance(stats, StreamingQR) else stats.gram.dtype
        # features: circle coordinates for a QR factor (exact LLMS), feature_map for the normal equations
        wmap = circle_maps(self.dof, device=self.feature_map.device) if qr else self.feature_map
        return self._design(theta, x, dtype).accumulate(wmap.to(device=theta.device, dtype=dtype), stats)

    @atomic
    def fit_from_statistics(
        self,
        stats: Statistics,
        *,
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        hyper: BayesHyper | None = None,
        prior_mean: Any = None,
    ) -> KBM:
        """Set the control points from accumulated statistics (see :meth:`fit` for the options).

        Args:
            stats: from :meth:`fit_statistics`: :class:`~kbm_torch.solvers.NormalEquations` (any
                method; under the same ``feature_map``) or :class:`~kbm_torch.solvers.StreamingQR`
                (``method="lstsq"`` with or without ridge).
            method: ``"lstsq"`` (default), ``"pls"`` or ``"bayes"`` (``"symmetry"`` needs the samples).
            ridge, ridge_space: penalty per sample and what it penalises (``method="lstsq"``).
            e_max: RMS residual at which PLS-1 stops (``method="pls"``).
            hyper, prior_mean: prior of ``method="bayes"`` (``hyper`` None: maximise the evidence).
        """
        if method == "symmetry":
            raise ValueError(
                "method='symmetry' normalises the raw samples (thesis eq. 4.20/4.21), which the statistics "
                "do not allow: call fit(theta, x, method='symmetry')"
            )
        check_statistics_options(method, ridge, ridge_space, e_max, hyper, prior_mean)
        if stats.count == 0:
            raise ValueError("no samples: fit() needs at least one (theta, x) pair")
        if isinstance(stats, StreamingQR):
            if method != "lstsq":
                raise ValueError(
                    f"method={method!r} needs the normal equations: accumulate them with fit_statistics(..., solver='normal')"
                )
            self._clear_posterior()
            solved = solve_qr(
                stats,
                ridge=ridge,
                ridge_space=ridge_space,
                matrices=self.matrices,
                feature_map=self.feature_map,
                stacklevel=3,
            )
            return self._set_from_coordinates(*solved)
        if method == "bayes":
            return self._fit_bayes(stats, hyper=hyper, prior_mean=prior_mean)
        self._clear_posterior()
        return self._set_from_coordinates(
            *solve_statistics(
                stats,
                method=method,
                ridge=ridge,
                ridge_space=ridge_space,
                e_max=e_max,
                matrices=self.matrices,
                feature_map=self.feature_map,
                stacklevel=3,
            )
        )

    @torch.no_grad()  # also when the control points are a Parameter (gradient mode)
    def _set_from_coordinates(self, v: torch.Tensor, coords: torch.Tensor, info: Any) -> KBM:
        """Set the control points from coefficients ``v (P, out)`` of the features
        ``kron(U_j) (1, cos, sin)`` (``coords`` = the ``(dof, 3, 3)`` maps ``U_j``):
        ``C = kron(A_j^-T U_j^T) v``."""
        cp = coordinates_to_control_points(v, coords, self.matrices)
        cast = cp.to(self.control_points)
        if not bool(torch.isfinite(cast).all()):
            where = "the solve" if not bool(torch.isfinite(cp).all()) else f"the cast to {self.control_points.dtype}"
            raise ValueError(
                f"the fit gave non-finite control points (in {where}; largest float64 magnitude "
                f"{float(cp.abs().nan_to_num(posinf=math.inf).amax()):.3g}): for a low-precision model use float32 / "
                "float64 or rescale the targets; the control points are unchanged (a posterior, if any, is cleared)"
            )
        self.control_points.copy_(cast)
        self.fitted.fill_(True)
        self.fit_info_ = info
        return self

    @atomic
    def fit(
        self,
        theta: ArrayLike,
        x: ArrayLike,
        *,
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        hyper: BayesHyper | None = None,
        prior_mean: Any = None,
        route: str = "auto",
        symmetry_weight: float | None = None,
        init: str | None = None,
        max_iter: int | None = None,
        tol: float | None = None,
        loss: str = "squared",
        loss_scale: float | None = None,
    ) -> KBM:
        """Batch learning from samples (thesis ch. 4.1, 4.2, 4.4; Bayesian: beyond the thesis).

        The options are checked from one table (:mod:`kbm_torch.solvers.fit_options`), the maths is
        in :mod:`kbm_torch.solvers`:

        - ``"lstsq"`` (LLMS): exact to ~1e-9 also far outside the training box
          (:func:`~kbm_torch.solvers.refined_lstsq`, memory O(9**dof)); fewer samples than ``3**dof``
          or a rank-deficient design: the minimum-norm solution and a warning
          (:func:`~kbm_torch.solvers.min_norm_lstsq`). ``ridge`` adds ``ridge * ||w||^2`` to the *mean*
          squared error. ``loss="huber"`` / ``"tukey"`` fits robustly against mislabelled frames (IRLS,
          :mod:`kbm_torch.solvers.robust`; ``fit_info_.weights``: small = suspect frame).
          Streamed or distributed: :meth:`fit_statistics` + :meth:`fit_from_statistics`.
        - ``"pls"``: PLS-1 per output, stopping once the RMS training residual is <= ``e_max``.
        - ``"bayes"``: the posterior under a Gaussian prior on the trigonometric coefficients (kernel
          ``s_o prod_j (1 + r_j cos(theta_j - theta'_j))``; :func:`~kbm_torch.solvers.fit_posterior`,
          or in function space for fewer samples than parameters:
          :func:`~kbm_torch.solvers.kernel_bayes.fit_kernel_posterior`), centred on ``prior_mean``;
          ``predict(..., return_std=True)`` gives the predictive spread.
        - ``"symmetry"`` (position models of the Bézier variant, dof <= 7): the mean squared error plus
          the residuals of the isosceles triangles of the control net, by Levenberg-Marquardt
          (:func:`~kbm_torch.solvers.symmetry_samples.symmetry_fit_samples`).

        Args:
            theta: ``(..., dof)`` joint angles (radians).
            x: ``(..., out_features)`` targets.
            method: ``"lstsq"`` (default), ``"pls"``, ``"bayes"`` or ``"symmetry"``.
            ridge: penalty per sample (``method="lstsq"``), >= 0.
            ridge_space: what the ridge penalises: ``"trig"`` (default; the trigonometric coefficients,
                the better extrapolator, KBM_NOTES §2) or ``"bezier"`` (the control points).
            e_max: RMS residual at which PLS-1 stops (``method="pls"``; default 0: all components = LLMS).
            hyper: prior hyperparameters (``method="bayes"``; None: maximise the evidence).
            prior_mean: prior mean (``method="bayes"`` or ``"lstsq"``; the fit learns the residual): a
                :class:`~kbm_torch.robots.Robot` or kinematics model (e.g. the nominal URDF / DH model), a
                KBM, control points ``(P, out)`` or any callable ``theta (n, dof) -> (n, out)``; anything
                but control points or a KBM of this basis is interpolated on the tensor grid
                (:meth:`init_from`), with a :class:`~kbm_torch.exceptions.PriorOutsideSpaceWarning` when
                it lies outside the KBM's function space.
            route: ``"auto"`` (default: the ``n x n`` kernel route for ``n < 3**dof`` samples, else the
                weights), ``"kernel"`` or ``"weight"`` (``method="lstsq"`` with the squared loss and
                ``method="bayes"``). The kernel route (:mod:`kbm_torch.models._kbm_kernel`) gives the
                same solution in ``O(n^3)`` without any ``P x P`` matrix, at any dof.
            symmetry_weight: weight nu of the symmetry term (``method="symmetry"``; default 1.0).
            init: start of ``method="symmetry"``: ``"lstsq"`` (default; with a tiny ridge when the
                normal equations are singular), ``"linear"`` (:meth:`init_linear`) or ``"current"``.
            max_iter: iteration limit: LM trial steps of ``method="symmetry"`` (default 150, as in the
                thesis), IRLS iterations of a robust loss (default 50) or iterations of the evidence
                optimisation of ``method="bayes"`` (default 40: Newton steps in weight space with at
                least as many samples as parameters, else L-BFGS iterations); reaching it warns
                (:class:`~kbm_torch.exceptions.ConvergenceWarning`).
            tol: tolerance of ``method="symmetry"`` (default 1e-10), of a robust loss (default 1e-6,
                relative change of the coefficients) or of ``method="bayes"`` (default 1e-2 nats of
                the log evidence).
            loss: ``"squared"`` (default), ``"huber"`` or ``"tukey"`` (``method="lstsq"`` without ridge).
            loss_scale: fixed positive scale ``s`` of the residual norms for a robust loss (None: the MAD
                ``1.4826 median(|r|)``, re-estimated per iteration).

        Returns:
            ``self``; ``fit_info_`` says what the solve did: a :class:`~kbm_torch.solvers.SolveInfo`,
            ``PLSInfo``, ``BayesInfo``, ``SymmetryInfo`` or ``RobustInfo``, each with ``method`` and
            ``status`` (:class:`~kbm_torch.exceptions.FitStatus`).

        Example:
            >>> import math, torch
            >>> from kbm_torch import KBM
            >>> from kbm_torch.data import sample_intra
            >>> from kbm_torch.robots import thesis_arm
            >>> arm = thesis_arm(4, dtype=torch.float64)  # the thesis's arm, 4 joints
            >>> theta = sample_intra(2 * 3**4, 4, math.radians(45), dtype=torch.float64)  # inside +-45 deg
            >>> model = KBM(4, 3, dtype=torch.float64).fit(theta, arm.position(theta))
            >>> model.fit_info_.status.ok
            True
            >>> far = torch.full((1, 4), math.radians(150), dtype=torch.float64)  # far outside the box
            >>> bool((model.predict(far) - arm.position(far)).abs().max() < 1e-9)
            True
        """
        theta = self._theta(theta)
        x = self._targets(theta, x)
        opts = check_fit_options(
            method,
            ridge=ridge,
            ridge_space=ridge_space,
            e_max=e_max,
            hyper=hyper,
            prior_mean=prior_mean,
            route=route,
            symmetry_weight=symmetry_weight,
            init=init,
            max_iter=max_iter,
            tol=tol,
            loss=loss,
            loss_scale=loss_scale,
        )
        n = theta.reshape(-1, self.dof).shape[0]
        route = fit_route(method, loss=loss, ridge=ridge, n=n, n_parameters=self.n_parameters, route=opts["route"])
        if route == "symmetry":
            return self._fit_symmetry(
                theta,
                x,
                symmetry_weight=opts["symmetry_weight"],
                init=opts["init"],
                max_iter=opts["max_iter"],
                tol=opts["tol"],
            )
        if n == 0:
            raise ValueError(
                f"no samples: fit() needs at least one (theta, x) pair, got theta of shape {tuple(theta.shape)}"
            )
        cp0 = None if prior_mean is None else self._prior_control_points(prior_mean)
        with self._restored_on_error():
            return self._fit_routes(route, method, theta, x, opts, cp0, hyper, ridge, ridge_space, e_max, loss)

    @contextlib.contextmanager
    def _restored_on_error(self) -> Iterator[None]:
        """Undo a fit that raises: the feature map, control points, fitted flag, posterior and ``fit_info_``
        come back as they were (the posterior buffers are replaced, never written in place: references
        suffice; the control points are written in place: a copy)."""
        names = [n for n in self._buffers if n not in ("control_points", "feature_map", "fitted")]
        saved = (
            self.feature_map.clone(),
            self.control_points.detach().clone(),
            self.fitted.clone(),
            {n: self._buffers[n] for n in names},
            self.fit_info_,
        )
        try:
            yield
        except BaseException:
            with torch.no_grad():
                self.feature_map.copy_(saved[0])
                self.control_points.copy_(saved[1])
                self.fitted.copy_(saved[2])
            self._buffers.update(saved[3])
            self.fit_info_ = saved[4]
            raise

    def _fit_routes(
        self,
        route: str,
        method: str,
        theta: torch.Tensor,
        x: torch.Tensor,
        opts: dict[str, Any],
        cp0: torch.Tensor | None,
        hyper: BayesHyper | None,
        ridge: float,
        ridge_space: str,
        e_max: float | None,
        loss: str,
    ) -> KBM:
        """The solves of :meth:`fit` after its checks (``cp0``: the prior's control points)."""
        self._set_feature_map(theta)
        if route == "kernel" and method == "bayes":
            return self._fit_kernel_bayes(
                theta, x, hyper=hyper, cp0=cp0, max_iter=opts["max_iter"], tol=opts["tol"], stacklevel=4
            )
        if method == "bayes":
            self._clear_posterior()
            stats = self._accumulate(theta, x, None)
            assert isinstance(stats, NormalEquations)  # a new accumulator: the normal equations
            return self._fit_bayes(
                stats,
                hyper=hyper,
                prior_mean=cp0,
                max_iter=opts["max_iter"],
                tol=opts["tol"],
                stacklevel=5,
            )
        if cp0 is not None and method == "lstsq":  # fit the residual of the prior, then add the prior back
            self._fit_lstsq_routes(
                route, theta, x - self._evaluate_control_points(cp0, theta), opts, loss, ridge, ridge_space
            )
            with torch.no_grad():
                self.control_points.add_(cp0.to(self.control_points))
            return self
        if route == "kernel" or method == "lstsq":
            return self._fit_lstsq_routes(route, theta, x, opts, loss, ridge, ridge_space)
        return self.fit_from_statistics(
            self._accumulate(theta, x, None),
            method=method,
            ridge=ridge,
            ridge_space=ridge_space,
            e_max=e_max,
            hyper=hyper,
            prior_mean=cp0,
        )

    def _fit_lstsq_routes(
        self,
        route: str,
        theta: torch.Tensor,
        x: torch.Tensor,
        opts: dict[str, Any],
        loss: str,
        ridge: float,
        ridge_space: str,
    ) -> KBM:
        """The LLMS / ridge routes of :meth:`fit` (after the feature map is set)."""
        if route == "kernel":
            self._clear_posterior()
            return self._set_from_coordinates(*self._fit_kernel_lstsq(theta, x, ridge, ridge_space, stacklevel=5))
        if route in ("robust", "min_norm"):  # min_norm: n < 3**dof, the (n, n) kernel, warned
            design = self._design(theta, x, torch.float64)
            solved = (
                robust_lstsq(
                    design,
                    self.feature_map,
                    loss=loss,
                    loss_scale=opts["loss_scale"],
                    max_iter=opts["max_iter"],
                    tol=opts["tol"],
                    stacklevel=5,
                )
                if route == "robust"
                else min_norm_lstsq(design, self.feature_map, stacklevel=5)
            )
            self._clear_posterior()
            return self._set_from_coordinates(*solved)
        stats = self._accumulate(theta, x, None)
        assert isinstance(stats, NormalEquations)  # a new accumulator: the normal equations
        if route == "refined":  # exact LLMS; singular normal equations: the minimum-norm route below
            refined = refined_lstsq(self._design(theta, x, torch.float64), stats, self.feature_map)
            if refined is not None:
                self._clear_posterior()
                return self._set_from_coordinates(*refined)
        return self.fit_from_statistics(stats, method="lstsq", ridge=ridge, ridge_space=ridge_space)

    def _evaluate_control_points(self, cp: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """This KBM's prediction ``(..., out)`` with control points ``cp`` (float64 ``(P, out)``), in theta's dtype."""
        flat = theta.reshape(-1, self.dof)
        out = map_rows(
            lambda t: basis.contract(cp.to(t), self._joint_basis(t, self.matrices.to(t))),
            flat,
            per_row=self._contraction_width(),
            empty=flat.new_zeros(0, self.out_features),
            elements=min(self._chunk_elements(), PREDICT_CHUNK_ELEMENTS),
        )
        return out.reshape(*theta.shape[:-1], self.out_features)

    @torch.no_grad()
    def _prior_control_points(self, prior: Any) -> torch.Tensor:
        """Float64 control points ``(P, out)`` of a prior mean in this KBM's basis.

        A KBM of the same basis (same size, joint kinds and matrices): its control points; an array
        ``(P, out)``: control points; a :class:`~kbm_torch.robots.Robot`, kinematics model, another KBM
        or any callable: interpolated on the tensor grid (:meth:`init_from`; exact for anything in
        the KBM's function space, e.g. a revolute chain's forward kinematics), with a
        :class:`~kbm_torch.exceptions.PriorOutsideSpaceWarning` if it differs at random angles
        (the KBM then starts from its projection: use :class:`~kbm_torch.models.KernelKBM`, which keeps
        the prior as given).
        """
        shape = (self.n_parameters, self.out_features)
        dev = self.control_points.device
        if isinstance(prior, KBM):
            same = (
                prior.dof == self.dof
                and prior.out_features == self.out_features
                and prior.joint_types == self.joint_types
                and torch.allclose(prior.matrices.double().to(dev), self.matrices.double(), rtol=1e-12, atol=1e-12)
                and torch.allclose(prior.stroke.double().to(dev), self.stroke.double(), rtol=1e-12, atol=1e-12)
            )
            if same:
                prior._require_fitted()
                # a copy: the prior may be this very model, whose control points the fit overwrites
                return prior.control_points.detach().to(device=dev, dtype=torch.float64, copy=True)
        elif isinstance(prior, (torch.Tensor, list, tuple)) or type(prior).__module__ == "numpy":
            cp = torch.as_tensor(prior).to(device=dev, dtype=torch.float64, copy=True)
            if tuple(cp.shape) != shape:
                raise ValueError(
                    f"prior_mean as an array must be control points of shape {shape}, got {tuple(cp.shape)}; "
                    "or pass a KBM, a Robot, a kinematics model or a callable theta -> (n, out_features)"
                )
            if not bool(torch.isfinite(cp).all()):
                raise ValueError("prior_mean holds NaN or inf")
            return cp
        from ._priors import prior_function, projection_check

        fn = prior_function(prior, self.dof, self.out_features)
        if hasattr(prior, "coupling"):  # a robot no KBM can represent is refused, as by init_from
            from ..robots.coupling import check_kbm_representable

            check_kbm_representable(prior, joint_types=self.joint_types)
        proj = KBM(  # the same basis in float64, without this model's (possibly large) posterior
            self.dof,
            self.out_features,
            alpha=self.alpha.double().cpu(),
            variant=self.variant,
            joint_limits=self.joint_limits.double(),
            joint_types=self.joint_types,
            stroke=self.stroke.double(),
            dtype=torch.float64,
            device=dev,
        )
        proj.init_from(fn)
        projection_check(proj, fn, stacklevel=5)
        return proj.control_points.detach().to(device=dev, dtype=torch.float64)

    @torch.no_grad()
    def _fit_symmetry(
        self, theta: torch.Tensor, x: torch.Tensor, *, symmetry_weight: float, init: str, max_iter: int, tol: float
    ) -> KBM:
        """Symmetry-constrained fit (thesis ch. 4.4; :func:`~kbm_torch.solvers.symmetry_samples.symmetry_fit_samples`:
        normalised as eq. 4.20/4.21, transformed back exactly)."""
        check_symmetry_model(
            self.variant, self.out_features, self.dof, prismatic=self.has_prismatic, max_dof=SYMMETRY_MAX_DOF
        )
        check_symmetry_options(symmetry_weight, max_iter, tol)
        check_symmetry_init(init, theta.reshape(-1, self.dof).shape[0], self.dof)
        if init == "current":
            self._require_fitted()
        alpha = self.alpha.double()
        mats = basis.bezier_matrix(alpha)  # float64 from the stored alpha (a float32 model's too)
        cp, info = symmetry_fit_samples(
            theta.reshape(-1, self.dof),
            x.reshape(-1, 3),
            alpha=alpha,
            matrices=mats,
            joint_basis=self._joint_basis,
            joint_features=self._joint_features,
            rho=basis.linear_init_points(mats),
            init=init,
            current=self.control_points if init == "current" else None,
            symmetry_weight=symmetry_weight,
            max_iter=max_iter,
            tol=tol,
            elements=self._chunk_elements(),
            stacklevel=5,
        )
        self._set_feature_map(theta)
        self._clear_posterior()
        self.control_points.copy_(cp.to(self.control_points))
        self.fitted.fill_(True)
        self.fit_info_ = info
        return self

    # ----------------------------------------------------------------- incremental learning
    @atomic
    @torch.no_grad()
    def partial_fit(
        self,
        theta: ArrayLike,
        x: ArrayLike,
        *,
        lr: float = 1.0,
        passes: int = 1,
        method: str = "nlms",
        forgetting: float = 1.0,
        loss: str = "squared",
        loss_scale: float | None = None,
    ) -> KBM:
        """Delta rule / NLMS (thesis eq. 4.9), one update per sample, in the given order.

        ``method="rls"`` instead updates the Bayesian posterior exactly, sample by sample (recursive
        least squares / Kalman; after ``fit(method="bayes")`` or :meth:`set_prior`), discounting
        old samples by ``forgetting`` in (0, 1]; ``lr`` and ``passes`` do not apply to it.

        Starting from the current control points (zeros for a new model). With ``lr = 1`` the
        model reproduces each sample right after its update. ``passes > 1`` repeats the sweep over
        this batch (the thesis's mini-batch variant).

        Args:
            theta: ``(..., dof)``; samples are taken in row-major order of the leading dims.
            x: ``(..., out_features)``.
            lr: step size nu in (0, 2); (0, 1] does not overshoot.
            passes: sweeps over the batch.
            method: ``"nlms"`` (default) or ``"rls"``.
            forgetting: RLS forgetting factor in (0, 1].
            loss: ``"squared"`` (default) or, for NLMS, ``"huber"`` / ``"tukey"``: the clipped step
                :func:`~kbm_torch.solvers.robust.robust_nlms_sequence` (each sample's error scaled by
                ``min(1, c / |e|)``, ``c = k * 1.4826 * m``, ``k`` = 1.345 / 4.685, ``m`` a running median
                of the error norms, kept in ``robust_scale_`` across calls; not in checkpoints).
            loss_scale: fixed positive scale instead of the running estimate (None: estimated).

        Returns:
            ``self``; ``fit_info_`` an :class:`~kbm_torch.solvers.IncrementalInfo` (status
            ``INCREMENTAL``, the batch fit's record kept as ``previous``).
        """
        lr, passes = check_incremental_options(method, loss=loss, loss_scale=loss_scale, lr=lr, passes=passes)
        theta = self._theta(theta)
        x = self._targets(theta, x)
        n = theta.reshape(-1, self.dof).shape[0]
        if method == "rls":
            self._partial_fit_rls(theta, x, forgetting)
        else:
            scale = None
            if loss != "squared":
                scale = getattr(self, "robust_scale_", None)
                if scale is None or (scale.loss, scale.fixed) != (
                    loss,
                    None if loss_scale is None else float(loss_scale),
                ):
                    scale = self.robust_scale_ = RunningScale(loss, loss_scale)
            self._clear_posterior()  # the control points leave the posterior behind
            design, cp = self._design(theta, x), self.control_points
            for _ in range(passes):
                for rows, target in design.chunks(self.matrices):
                    if scale is None:
                        nlms_sequence(cp, rows, target, lr)
                    else:
                        robust_nlms_sequence(cp, rows, target, scale, lr)
            if n > 0:
                self.fitted.fill_(True)
        if n > 0:  # the coefficients are no batch fit's solution any more
            self.fit_info_ = IncrementalInfo.after(self.fit_info_, method, n, passes if method == "nlms" else 1, loss)
        return self

    # ----------------------------------------------------------------- initialisation
    @atomic
    @torch.no_grad()
    def init_linear(self, theta: ArrayLike, x: ArrayLike) -> KBM:
        """Linear initialisation (thesis Alg. 8, corrected): fit ``x ~ L (theta, 1)`` on small-angle
        data and place control point ``i`` at ``L (rho_i, 1)``, where ``rho_i[j]`` makes the net
        reproduce ``sin(theta_j)`` (``+-sin(alpha)``, 0 for the Bézier variant). The model then equals
        ``L (sin theta, 1)``: the linear fit to first order.

        Args:
            theta: ``(..., dof)`` small joint angles, at least ``dof + 1`` samples.
            x: ``(..., out_features)``.
        """
        theta = self._theta(theta)
        x = self._targets(theta, x)
        rho = basis.linear_init_points(self.matrices.double(), self.joint_types, self.stroke)  # (dof, 3)
        cp = linear_init(theta.reshape(-1, self.dof).double(), x.reshape(-1, self.out_features), rho)
        self._clear_posterior()
        self.control_points.copy_(cp.to(self.control_points))
        self.fitted.fill_(True)
        return self

    @atomic
    @torch.no_grad()
    def init_from(self, fn: Callable[[torch.Tensor], torch.Tensor], *, theta: ArrayLike | None = None) -> KBM:
        """Fit a prior model exactly, e.g. a robot's nominal forward kinematics.

        On a tensor grid of 3 nodes per joint (the default, or a ``theta`` that is one, rows in any
        order) the interpolation is solved joint by joint (:func:`~kbm_torch.solvers.interpolate_on_grid`,
        ``O(dof 3**dof)``, seconds at dof 10; ``fit_info_.method == "grid"``). Any other ``theta`` goes
        to :meth:`fit`, which needs ``n >= 3**dof`` points and ``(3**dof)**2`` normal equations.

        Args:
            fn: maps ``(n, dof)`` joint angles to ``(n, out_features)`` finite targets (e.g. ``robot.position``).
            theta: ``(..., dof)`` where to sample ``fn``; default the tensor grid ``{-2pi/3, 0, 2pi/3}^dof`` (low,
                centre and high of the stroke for prismatic joints)
                (3**dof points, a perfectly conditioned interpolation: exact for any ``fn`` in the
                KBM space, i.e. any revolute serial chain's position or rotation entries).

        Raises:
            ValueError: fewer than ``3**dof`` points; no grid and normal equations over 2 GiB (dof >= 9);
                a grid whose nodes coincide (modulo 2 pi); ``fn`` returning another shape or NaN / inf.
            TypeError: ``fn`` returning no tensor.
        """
        from ..solvers.grid_interpolation import FALLBACK_GRAM_BYTES, interpolate_on_grid, tensor_grid_index
        from ..solvers.normal_equations import SolveInfo

        owner = getattr(fn, "__self__", None)  # e.g. robot.position: refuse robots no KBM can represent
        if owner is not None and hasattr(owner, "coupling"):
            from ..robots.coupling import check_kbm_representable

            check_kbm_representable(owner, joint_types=self.joint_types)
        if theta is None:
            nodes = torch.tensor(
                basis.SPLINE_CENTRES, dtype=self.control_points.dtype, device=self.control_points.device
            )
            theta = nodes[_digits(self.dof, nodes.device)]
            if self.has_prismatic:  # prismatic joints: low, centre and high of the stroke
                lo, hi = self.stroke[:, 0], self.stroke[:, 1]
                theta = torch.where(self.prismatic, (lo + hi) / 2 + (hi - lo) / 2 * torch.sign(theta), theta)
        flat = self._theta(theta).reshape(-1, self.dof)
        n, p = flat.shape[0], self.n_parameters
        grid = tensor_grid_index(flat)  # (nodes (dof, 3), grid index of each row) or None
        if grid is None and n < p:
            raise ValueError(
                f"init_from got theta with {n} points, but the KBM has {p} = 3**{self.dof} control points per "
                f"output, so fewer points leave it underdetermined: pass theta=None (the exact tensor grid), a full "
                f"tensor grid of 3 nodes per joint or >= {p} points; to start from a prior with few points use "
                "fit(theta, x, method='bayes', prior_mean=...)"
            )
        if grid is None and p * p * 8 > FALLBACK_GRAM_BYTES:
            raise ValueError(
                f"theta ({n} points) is no tensor grid of 3 nodes per joint, so init_from would fit it by least "
                f"squares with {p} x {p} float64 normal equations ({p * p * 8 / 1e9:.1f} GB): pass theta=None (the "
                "default grid, solved joint by joint without them) or a full tensor grid of 3 distinct nodes per joint"
            )
        x = fn(flat)
        if not isinstance(x, torch.Tensor) or x.is_complex():
            raise TypeError(f"fn must return a real tensor, got {type(x).__name__} {getattr(x, 'dtype', '')}".rstrip())
        if tuple(x.shape) != (n, self.out_features):
            raise ValueError(
                f"fn must map theta of shape ({n}, {self.dof}) to targets of shape ({n}, {self.out_features}) "
                f"(one row per point, out_features columns), got {tuple(x.shape)}"
            )
        check_target_scale(x, "fn(theta)")  # NaN / inf
        if grid is None:
            return self.fit(flat, x.to(self.control_points))
        nodes, index = grid
        x = x.to(device=flat.device, dtype=torch.float64)
        values = torch.empty_like(x).index_copy_(0, index, x)  # (P, out) in grid order
        node_basis = self._joint_basis(nodes.T.double(), self.matrices.double()).transpose(0, 1)  # (dof, 3, 3) Phi_j
        cp = interpolate_on_grid(values, node_basis)  # kron_j(Phi_j^-1) F
        cast = cp.to(self.control_points)
        if not bool(torch.isfinite(cast).all()):
            raise ValueError(
                f"fn's values give control points beyond {self.control_points.dtype} (largest "
                f"{float(cp.abs().amax()):.3g}): rescale fn's outputs or use a float64 model"
            )
        rms = (basis.kron_apply(node_basis, cp) - values).square().mean(0).sqrt()  # (out,)
        self._set_feature_map(flat)  # as fit() on the same points
        self._clear_posterior()
        self.control_points.copy_(cast)
        self.fitted.fill_(True)
        self.fit_info_ = SolveInfo("grid", p, n, p, rms)
        return self


_check_options = check_statistics_options  # the old private name
