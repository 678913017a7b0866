"""Kinematic Bézier Map: a rational tensor-product Bézier model, linear in its control points.

Thesis ch. 3.2.1; KBM_NOTES §1-2. ``b(theta) = sum_i c_i B_hat_i(theta)`` with the normalised basis
``B_hat_i = prod_j beta_hat_{i_j}(theta_j)`` and control points ``c_i`` in R^out.
"""
from __future__ import annotations

import math
import warnings
from typing import Callable

import torch
from torch import nn

from .._locks import atomic
from .. import basis
from ..exceptions import NotFittedError
from .._validation import (
    as_tensor,
    check_finite,
    check_last_dim,
    check_model_dtype,
    check_option,
    check_same_batch,
    check_target_scale,
)
from ..kinematics import check_joint_limits
from ..transforms import POSITION_FEATURES, features_to_se3, features_to_se3_derivatives, twist_jacobian
from ..solvers import (
    BayesHyper,
    NormalEquations,
    RankDeficientWarning,
    SolveInfo,
    StreamingQR,
    UnderdeterminedWarning,
    default_rtol,
    kron_transformed,
    nlms_sequence,
    pinv_eigh_apply,
    pls1,
    shift_control_points,
    symmetry_fit,
    warn_underdetermined,
)
from ..solvers.normal_equations import warn_rank_deficient_design
from ..solvers.streaming_qr import pinv_svd_apply
from ..solvers.symmetry import MAX_DOF as SYMMETRY_MAX_DOF
from ..solvers.symmetry import check_symmetry_options
from ..solvers.robust import DEFAULT_MAX_ITER as ROBUST_MAX_ITER
from ..solvers.robust import DEFAULT_TOL as ROBUST_TOL
from ..solvers.robust import RunningScale, check_robust_options, irls, robust_nlms_sequence
from ._bayes import BayesMixin

VARIANTS = ("bezier", "spline")
METHODS = ("lstsq", "pls", "bayes")
FIT_METHODS = METHODS + ("symmetry",)  # symmetry needs the samples (normalisation), not only statistics
SYMMETRY_INITS = ("lstsq", "linear", "current")
# Ridge (per sample, trigonometric coordinates, normalised data) that defines the LLMS start of a
# symmetry fit when the normal equations are singular (fewer samples than 3**dof).
_SYMMETRY_START_RIDGE = 1e-9
INCREMENTAL_METHODS = ("nlms", "rls")
RIDGE_SPACES = ("trig", "bezier")
SOLVERS = ("normal", "qr")  # statistics of fit_statistics: normal equations or a streamed QR factor
# Iterative refinement of the exact LLMS fit (fit()): at most this many passes over the samples.
REFINE_PASSES = 2

# Bound on the elements of one materialised chunk (basis rows in fits, partial contractions in
# prediction): 2**23 float64 = 64 MiB.
CHUNK_ELEMENTS = 2**23


class KBM(BayesMixin, nn.Module):
    """Kinematic Bézier Map ``(..., dof) -> (..., out_features)``.

    Args:
        dof: number of revolute joints.
        out_features: output width: 3 (position), 9 (rotation entries), 12 (3x4 pose), any.
        alpha: opening angle(s) of the Bézier variant, scalar or ``(dof,)``, radians in (0, pi),
            not pi/2. Least-squares predictions do not depend on it; NLMS, PLS-1 and the
            geometry of the control net do.
        variant: ``"bezier"`` (thesis eq. 3.16) or ``"spline"`` (hyperparameter-free, eq. 3.25 ff.).
        joint_limits: ``(dof, 2)`` ``[lower, upper]`` of the robot it models (IK and subdivision
            respect them); default ``[-pi, pi]`` per joint.
        dtype, device: of the buffers.

    Buffers: ``control_points (3**dof, out_features)``, ``matrices (dof, 3, 3)`` (per-joint map from
    ``(1, cos, sin)`` to the normalised basis), ``alpha (dof,)``, ``fitted ()``, ``joint_limits (dof, 2)``.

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

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        *,
        alpha: float | torch.Tensor = math.pi / 4,
        variant: str = "bezier",
        joint_limits=None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ):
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
        self.register_buffer("alpha", a.to(dtype=dtype, device=device))
        self.register_buffer("matrices", mats.to(dtype=dtype, device=device))
        self.register_buffer("control_points", torch.zeros(3**dof, out_features, dtype=dtype, device=device))
        # Per-joint preconditioner of the fit statistics: features W_j (1, cos, sin). Set from the
        # training angles by set_feature_map(); default: orthonormal for uniform angles on the circle.
        uniform = torch.diag(torch.tensor([1.0, math.sqrt(2.0), math.sqrt(2.0)], dtype=torch.float64))
        self.register_buffer("feature_map", uniform.expand(dof, 3, 3).to(dtype=torch.float64, device=device).clone())
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.register_buffer("joint_limits", check_joint_limits(joint_limits, dof, dtype=dtype, device=device))
        self._init_posterior()  # posterior_mean, posterior_cov, noise_std: set by Bayesian fits
        self.fit_info_ = None

    # ----------------------------------------------------------------- gradient mode
    @atomic
    def trainable(self, mode: bool = True) -> "KBM":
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

    def get_extra_state(self):
        return {"dof": self.dof, "out_features": self.out_features, "variant": self.variant}

    def set_extra_state(self, state):
        if not isinstance(state, dict):
            raise ValueError(f"corrupt KBM checkpoint: extra state is {type(state).__name__}, expected dict")
        mine = self.get_extra_state()
        if state != mine:
            raise ValueError(f"checkpoint is for a KBM with {state}, this model has {mine}; build a matching KBM")

    def _check_checkpoint(self, state_dict, prefix) -> None:
        """Refuse a state dict this model cannot take whole (checked before anything is copied, so a
        refused load leaves the model as it was): no extra state (dof / outputs / variant), another
        structure, non-finite tensors, or derived buffers (``matrices``) that do not follow from the
        hyperparameters (``alpha``, ``variant``)."""
        mine = {k: v for k, v in state_dict.items() if k.startswith(prefix) and "." not in k[len(prefix):]}
        if not mine:
            return
        extra = state_dict.get(prefix + "_extra_state")
        if extra is None:
            raise ValueError(
                "corrupt or foreign checkpoint: it has no '_extra_state' (dof, out_features, variant), so it "
                "cannot be checked against this KBM; save it with KBM.state_dict() and load it whole"
            )
        self.set_extra_state(extra)  # raises on another structure, changes nothing
        for key, value in mine.items():
            name = key[len(prefix):]
            if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(f"corrupt checkpoint: {name} contains NaN or inf")
            current = self._buffers.get(name, self._parameters.get(name))
            if isinstance(current, torch.Tensor) and isinstance(value, torch.Tensor) and value.shape != current.shape:
                # torch would copy the other tensors and report this one afterwards: refuse it first
                raise ValueError(f"corrupt or mismatched checkpoint: {name} has shape {tuple(value.shape)}, expected "
                                 f"{tuple(current.shape)} for this KBM")
        alpha, mats = state_dict.get(prefix + "alpha"), state_dict.get(prefix + "matrices")
        if alpha is None or mats is None:
            return  # strict loading reports the missing key
        if alpha.shape != self.alpha.shape or mats.shape != self.matrices.shape:
            raise ValueError(
                f"corrupt checkpoint: alpha {tuple(alpha.shape)} / matrices {tuple(mats.shape)}, expected "
                f"{tuple(self.alpha.shape)} / {tuple(self.matrices.shape)}"
            )
        a = alpha.detach().to("cpu", torch.float64)
        if self.variant == "bezier":
            basis.check_alpha(a)
            expected = basis.bezier_matrix(a)
        else:
            expected = basis.spline_matrix(dtype=torch.float64).expand(self.dof, 3, 3)
        # rounding of the stored alpha and matrices: ~eps of their dtype (float16: 1e-3), amplified a little
        tol = max(1e-10, 64 * torch.finfo(mats.dtype).eps)
        if self.variant == "spline" and not torch.allclose(a, self.alpha.detach().to("cpu", torch.float64), rtol=tol, atol=tol):
            raise ValueError("corrupt checkpoint: a spline KBM's 'alpha' is fixed at pi/3, the file holds another value")
        if not torch.allclose(mats.detach().to("cpu", torch.float64), expected, rtol=tol, atol=tol):
            raise ValueError(
                "corrupt checkpoint: 'matrices' do not follow from 'alpha' and the variant (they are derived "
                "from them); the file was altered or damaged, refit or use an intact checkpoint"
            )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        self._check_checkpoint(state_dict, prefix)
        key = prefix + "control_points"
        if key in state_dict:
            cp = state_dict[key]
            if not isinstance(cp, torch.Tensor) or cp.shape != self.control_points.shape:
                got = tuple(cp.shape) if isinstance(cp, torch.Tensor) else type(cp).__name__
                raise ValueError(
                    f"corrupt or mismatched checkpoint: control_points {got}, expected "
                    f"{tuple(self.control_points.shape)} for dof={self.dof}, out_features={self.out_features}"
                )
            if not bool(torch.isfinite(cp).all()):
                raise ValueError("corrupt checkpoint: control_points contain NaN or inf")
        self._prepare_posterior_load(state_dict, prefix)
        # checkpoints from before joint_limits was a buffer: keep this model's limits
        state_dict.setdefault(prefix + "joint_limits", self.joint_limits.clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ----------------------------------------------------------------- validation
    def _theta(self, theta) -> torch.Tensor:
        theta = as_tensor(theta, name="theta", like=self.control_points)
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _targets(self, theta: torch.Tensor, x) -> torch.Tensor:
        x = as_tensor(x, name="x", like=self.control_points)
        check_last_dim(x, self.out_features, "x", "targets, one column per output")
        check_same_batch(theta, x, "theta", "x")
        check_target_scale(x, "x")  # also refuses NaN / inf
        return x

    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError(
                "KBM is not fitted yet: call fit(), partial_fit(), init_linear() or init_from() first"
            )

    def _contraction_width(self) -> int:
        """Elements per sample of the intermediates of :func:`basis.contract`."""
        h = basis.split_point(self.dof)
        return 3**h * self.out_features + 3 ** (self.dof - h) + 3**h

    def _chunk_rows(self, per_row: int) -> int:
        return max(1, CHUNK_ELEMENTS // max(per_row, 1))

    # ----------------------------------------------------------------- prediction
    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """Predict ``(..., dof) -> (..., out_features)``; differentiable in theta and control points."""
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        step = self._chunk_rows(self._contraction_width())
        parts = [
            basis.contract(self.control_points, self._joint_basis(flat[i : i + step], self.matrices))
            for i in range(0, flat.shape[0], step)
        ]
        out = torch.cat(parts) if parts else flat.new_zeros(0, self.out_features)
        return out.reshape(*theta.shape[:-1], self.out_features)

    @atomic
    @torch.no_grad()
    def predict(self, theta: torch.Tensor, *, return_std: bool = False, include_noise: bool = True):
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
        step = self._chunk_rows(self._contraction_width() * (self.dof + 1))
        values, jacs = [flat.new_zeros(0, self.out_features)], [flat.new_zeros(0, self.out_features, self.dof)]
        for i in range(0, flat.shape[0], step):
            t = flat[i : i + step]
            phi = self._joint_basis(t, self.matrices)
            dphi = self._joint_basis_derivative(t, self.matrices)
            value, jac = basis.contract_with_jacobian(self.control_points, phi, dphi)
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
                + (": it predicts positions only; use position() / position_jacobian()" if self.out_features == 3 else "")
            )

    def pose(self, theta: torch.Tensor) -> torch.Tensor:
        """Proper SE(3) poses ``(..., 4, 4)`` from a 12-output model (rotation projected onto SO(3)
        by the polar factor; differentiable, also at exact rotations)."""
        self._require_pose("pose()")
        return features_to_se3(self.forward(theta))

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
        pose, dpose = features_to_se3_derivatives(*self._value_and_jacobian(theta))
        batch = theta.shape[:-1]
        return pose.reshape(*batch, 4, 4), twist_jacobian(pose, dpose).reshape(*batch, 6, self.dof)

    def pose_jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian ``(v; w)`` (:mod:`kbm_torch.kinematics`) of :meth:`pose`,
        ``(..., dof) -> (..., 6, dof)``, through the exact derivative of the projection onto SO(3)."""
        return self.pose_and_jacobian(theta)[1]

    # ----------------------------------------------------------------- basis rows
    def _joint_features(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-joint feature values ``(..., dof, 3)`` (``(1, cos, sin)`` of each joint angle)."""
        return basis.trig_features(theta)

    def _joint_basis(self, theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
        """Per-joint basis values ``(..., dof, 3)``: ``matrices`` applied to :meth:`_joint_features`."""
        return torch.einsum("jkl,...jl->...jk", matrices, self._joint_features(theta))

    def _joint_basis_derivative(self, theta: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
        """``d/dtheta_j`` of :meth:`_joint_basis`, ``(..., dof, 3)``."""
        return torch.einsum("jkl,...jl->...jk", matrices, basis.trig_features_derivative(theta))

    def basis_rows(self, theta: torch.Tensor) -> torch.Tensor:
        """Materialised normalised basis ``(n, dof) -> (n, 3**dof)`` (for fits and NLMS; chunk it)."""
        return basis.tensor_product_rows(self._joint_basis(theta, self.matrices))

    # ----------------------------------------------------------------- batch learning
    @atomic
    @torch.no_grad()
    def set_feature_map(self, theta) -> "KBM":
        """Precondition the fit statistics for the distribution of ``theta``.

        Normal equations square the condition number, and in the plain ``(1, cos, sin)`` or Bézier
        coordinates small training regions are badly conditioned (for |theta| <= 45 deg the 6-joint
        Gram matrix has condition ~1e15 in trig coordinates). The statistics are therefore
        accumulated for the features ``W_j (1, cos theta_j, sin theta_j)`` with ``W_j`` whitening the
        empirical per-joint second moments. This changes no result in exact arithmetic, only the
        rounding. :meth:`fit` calls it; call it yourself before streaming :meth:`fit_statistics`
        (every process of a distributed fit must use the same map).

        Args:
            theta: ``(..., dof)`` representative joint angles (e.g. the first chunk).
        """
        return self._set_feature_map(self._theta(theta))

    @atomic
    @torch.no_grad()
    def set_feature_map_box(self, low, high, *, points: int = 1025) -> "KBM":
        """Precondition for joint angles uniform in the box ``[low, high]`` (deterministic: every
        process of a distributed fit gets the same map from the same box).

        Args:
            low, high: scalars or ``(dof,)`` bounds in radians, ``low < high``.
            points: quadrature nodes per joint (midpoint rule).
        """
        lo = torch.as_tensor(low, dtype=torch.float64).expand(self.dof)
        hi = torch.as_tensor(high, dtype=torch.float64).expand(self.dof)
        if not bool((hi > lo).all()):
            raise ValueError(f"need low < high for every joint, got low={lo.tolist()}, high={hi.tolist()}")
        u = (torch.arange(points, dtype=torch.float64) + 0.5) / points  # (points,)
        nodes = lo + (hi - lo) * u[:, None]  # (points, dof): per-joint marginals, uniform
        return self._set_feature_map(nodes.to(device=self.control_points.device, dtype=self.control_points.dtype))

    def _set_feature_map(self, theta: torch.Tensor) -> "KBM":
        flat = theta.reshape(-1, self.dof)
        if flat.shape[0] == 0:
            raise ValueError("set_feature_map needs at least one sample")
        second = torch.zeros(self.dof, 3, 3, dtype=torch.float64, device=flat.device)
        step = self._chunk_rows(3 * self.dof)
        for i in range(0, flat.shape[0], step):
            t = self._joint_features(flat[i : i + step].double())  # (n, dof, 3)
            second += torch.einsum("njk,njl->jkl", t, t)
        second /= flat.shape[0]
        jitter = 1e-10 * second.diagonal(dim1=-2, dim2=-1).sum(-1)
        eye = torch.eye(3, dtype=second.dtype, device=second.device)
        chol = torch.linalg.cholesky(second + jitter[:, None, None] * eye)
        self.feature_map.copy_(torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False))
        return self

    @atomic
    def fit_statistics(self, theta, x, stats=None, *, solver: str | None = None):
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
        if stats is not None and solver is not None and solver != ("qr" if isinstance(stats, StreamingQR) else "normal"):
            raise ValueError(f"solver={solver!r} does not match the given statistics ({type(stats).__name__})")
        if stats is None and solver == "qr":
            stats = StreamingQR(self.n_parameters, self.out_features, dtype=torch.float64, device=self.control_points.device)
        theta = self._theta(theta)
        return self._accumulate(theta, self._targets(theta, x), stats)

    def _circle_map(self) -> torch.Tensor:
        """``(dof, 3, 3)`` maps ``diag(1, sqrt2, sqrt2)``: features orthonormal for angles uniform on the
        circle and bounded by ``sqrt2`` per joint everywhere (the coordinates of exact LLMS)."""
        d = torch.tensor([1.0, math.sqrt(2.0), math.sqrt(2.0)], dtype=torch.float64, device=self.feature_map.device)
        return torch.diag(d).expand(self.dof, 3, 3)

    def _accumulate(self, theta: torch.Tensor, x: torch.Tensor, stats):
        if stats is None:
            stats = NormalEquations(self.n_parameters, self.out_features, dtype=torch.float64, device=theta.device)
        elif (stats.n_features, stats.n_outputs) != (self.n_parameters, self.out_features):
            raise ValueError(
                f"statistics of shape ({stats.n_features}, {stats.n_outputs}) do not fit this model "
                f"({self.n_parameters}, {self.out_features})"
            )
        qr = isinstance(stats, StreamingQR)
        dtype = stats.dtype if qr else stats.gram.dtype
        flat_t = theta.reshape(-1, self.dof).to(dtype)
        flat_x = x.reshape(-1, self.out_features)
        wmap = (self._circle_map() if qr else self.feature_map).to(device=flat_t.device, dtype=dtype)
        step = self._chunk_rows(self.n_parameters)
        for i in range(0, flat_t.shape[0], step):
            phi = self._joint_basis(flat_t[i : i + step], wmap)  # (n, dof, 3)
            stats.update(basis.tensor_product_rows(phi), flat_x[i : i + step])
        return stats

    @atomic
    def fit_from_statistics(
        self,
        stats,
        *,
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        hyper: BayesHyper | None = None,
        prior_mean=None,
    ) -> "KBM":
        """Set the control points from accumulated statistics (see :meth:`fit` for the options).

        Args:
            stats: from :meth:`fit_statistics`: :class:`~kbm_torch.solvers.NormalEquations` (any
                method; under the same ``feature_map``) or :class:`~kbm_torch.solvers.StreamingQR`
                (``method="lstsq"`` with or without ridge).
        """
        if method == "symmetry":
            raise ValueError(
                "method='symmetry' normalises the raw samples (thesis eq. 4.20/4.21), which the statistics "
                "do not allow: call fit(theta, x, method='symmetry')"
            )
        _check_options(method, ridge, ridge_space, e_max, hyper, prior_mean)
        if stats.count == 0:
            raise ValueError("no samples: fit() needs at least one (theta, x) pair")
        if isinstance(stats, StreamingQR):
            if method != "lstsq":
                raise ValueError(
                    f"method={method!r} needs the normal equations: accumulate them with fit_statistics(..., solver='normal')"
                )
            self._clear_posterior()
            return self._fit_from_qr(stats, ridge=ridge, ridge_space=ridge_space)
        if method == "bayes":
            return self._fit_bayes(stats, hyper=hyper, prior_mean=prior_mean)
        self._clear_posterior()
        bez = self.matrices.to(stats.gram)  # A_j: Bézier basis = A_j (1, cos, sin)
        wmap = self.feature_map.to(stats.gram)  # W_j: accumulated features = W_j (1, cos, sin)
        # Solve in coordinates u = kron(U_j) (1, cos, sin): the preconditioned ones for plain LLMS,
        # those the penalty acts on for ridge (trig: U = I; control points: U = A), the Bézier basis
        # for PLS-1 (defined there). Control points are then C = kron(A_j^-T U_j^T) v.
        if method == "pls" or (ridge > 0 and ridge_space == "bezier"):
            coords = bez
        elif ridge > 0:
            coords = torch.eye(3, dtype=bez.dtype, device=bez.device).expand_as(bez)
        else:
            coords = wmap
        if coords is not wmap:
            stats = kron_transformed(stats, coords @ torch.linalg.inv(wmap))
        if method == "lstsq":
            # ridge is per sample: mean squared error + ridge * ||v||^2.
            v, info = stats.solve(ridge * stats.count if ridge > 0 else None)
        else:
            v, info = pls1(stats, e_max=0.0 if e_max is None else float(e_max))
        return self._set_from_coordinates(v, coords, info)

    def _fit_from_qr(self, stats: StreamingQR, *, ridge: float, ridge_space: str) -> "KBM":
        """LLMS / ridge from a QR factor in the circle coordinates (see :meth:`fit_statistics`).

        Ridge adds the rows ``sqrt(ridge n) L`` to the factor, with ``L v`` the trigonometric
        coefficients (diagonal) or the control points. Without ridge, a factor that is singular in
        the circle coordinates (e.g. a narrow training box) is judged as the normal equations judge
        it, in the ``feature_map`` coordinates: full rank there gives the plain solution, otherwise
        the minimum-norm solution in those coordinates, with the usual warning.
        """
        circle = self._circle_map().to(stats.dtype)
        p = self.n_parameters
        if ridge > 0:
            if ridge_space == "trig":  # w_trig = kron(diag(1, sqrt2, sqrt2)) v: weights kron(1, 2, 2)
                rows = ridge * stats.count * basis.tensor_product_rows(circle.diagonal(dim1=-2, dim2=-1)[None] ** 2)[0]
            else:  # control points C = T v with T = kron(A_j^-T U_j^T)
                rows = (ridge * stats.count) ** 0.5 * basis.kron_apply(self._to_control_points(circle), torch.eye(p, dtype=stats.dtype, device=stats.device))
            v, info = stats.solve(rows)
            return self._set_from_coordinates(v, circle, info)
        r, qty = stats.r, stats.qty
        rtol = default_rtol(p, stats.dtype)
        if r.shape[0] == p:
            diag = r.diagonal().abs()
            if float(diag.min()) > rtol * float(diag.max()):
                v = torch.linalg.solve_triangular(r, qty, upper=True)
                return self._set_from_coordinates(v, circle, stats._info("qr", p, v))
        # Singular in circle coordinates: decide and solve in the feature_map coordinates
        # f_w = kron(M_j) f_u, M_j = W_j U_j^-1, whose R factor is R M^T; cut-off sqrt(rtol) on its
        # singular values = rtol on the eigenvalues of the normal equations (NormalEquations.solve).
        mk = self.feature_map.to(stats.dtype) @ torch.linalg.inv(circle)
        r_w = basis.kron_apply(mk, r.T).T
        v_w, rank = pinv_svd_apply(r_w, qty, rtol**0.5)
        if rank < p:
            if stats.count < p:
                warn_underdetermined(stats.count, p, stacklevel=4)
            else:
                warn_rank_deficient_design(stats.count, p, stacklevel=4)
        v = basis.kron_apply(mk.transpose(-1, -2), v_w)
        return self._set_from_coordinates(v, circle, stats._info("svd", rank, v))

    @torch.no_grad()
    def _fit_refined(self, theta: torch.Tensor, x: torch.Tensor) -> "KBM":
        """Exact LLMS for ``n >= 3**dof`` samples: the preconditioned normal equations, then iterative
        refinement of the solution in the circle coordinates with residuals from the samples.

        Where precision goes (6R thesis arm, 3 * 3**6 samples in +-45 deg, every joint at +-160 deg):
        not in the Cholesky factor (it agrees with an SVD solve to 1e-14 in those coordinates), but
        in the coordinates themselves. The whitened per-joint features that make the normal
        equations well conditioned (condition ~50 for the design) grow ~20x per joint outside the
        training box, so their rounding-level errors extrapolate to ~1e-7 whatever the solver. In the
        circle coordinates ``kron_j diag(1, sqrt2, sqrt2) (1, cos, sin)`` (bounded everywhere, design
        condition ~1e7) the same errors stay ~1e-9, but the normal equations there are singular in
        float64. So the whitened Cholesky factor serves as the preconditioner of a refinement
        ``v <- v + M^T G_w^-1 M F_u^T (x - F_u v)`` whose residuals are computed in circle
        coordinates: each pass streams the samples in chunks again (memory O(P^2)), about 10 % of
        the accumulation, and the passes stop when a correction no longer shrinks
        (at most ``REFINE_PASSES``). Singular normal equations take the minimum-norm route of
        :meth:`fit_from_statistics` unchanged.
        """
        stats = self._accumulate(theta, x, None)
        gram = stats.gram
        p = self.n_parameters
        chol, bad = torch.linalg.cholesky_ex(gram)
        if int(bad) != 0 or float((chol.diagonal() ** 2).min()) <= default_rtol(p, gram.dtype) * float(gram.diagonal().max()):
            return self.fit_from_statistics(stats)  # singular: minimum norm + warning, as before
        self._clear_posterior()
        circle = self._circle_map().to(gram)
        mk = self.feature_map.to(gram) @ torch.linalg.inv(circle)  # f_w = kron(M_j) f_u
        v = basis.kron_apply(mk.transpose(-1, -2), torch.cholesky_solve(stats.moment, chol))  # circle coordinates
        flat_t = theta.reshape(-1, self.dof).to(gram.dtype)
        flat_x = x.reshape(-1, self.out_features).to(gram.dtype)
        step = self._chunk_rows(self.n_parameters)
        previous = math.inf
        # Samples that fit in one chunk: build their rows once for every pass (the rows dominate a pass).
        one_chunk = basis.tensor_product_rows(self._joint_basis(flat_t, circle)) if flat_t.shape[0] <= step else None
        for _ in range(REFINE_PASSES):
            g = torch.zeros_like(v)
            sse = v.new_zeros(self.out_features)
            for i in range(0, flat_t.shape[0], step):
                rows = one_chunk if one_chunk is not None else basis.tensor_product_rows(
                    self._joint_basis(flat_t[i : i + step], circle))
                res = flat_x[i : i + step] - rows @ v
                g.addmm_(rows.T, res)
                sse += res.pow(2).sum(0)
            delta = basis.kron_apply(mk.transpose(-1, -2), torch.cholesky_solve(basis.kron_apply(mk, g), chol))
            size = float(delta.abs().max())
            if size >= previous:  # stagnated at the rounding level
                break
            v += delta
            previous = size / 2  # continue only while corrections at least halve
        info = SolveInfo("cholesky", p, stats.count, p, (sse / stats.count).sqrt())
        return self._set_from_coordinates(v, circle, info)

    def _to_control_points(self, coords: torch.Tensor) -> torch.Tensor:
        """Per-joint ``A_j^-T U_j^T`` mapping coefficients in ``coords`` (``U_j``) to control points."""
        bez = self.matrices.to(coords)
        return torch.linalg.solve(bez.transpose(-1, -2), coords.transpose(-1, -2))

    @torch.no_grad()  # also when the control points are a Parameter (gradient mode)
    def _set_from_coordinates(self, v: torch.Tensor, coords: torch.Tensor, info) -> "KBM":
        """Set the control points from coefficients ``v (P, out)`` of the features
        ``kron(U_j) (1, cos, sin)`` (``coords`` = the ``(dof, 3, 3)`` maps ``U_j``):
        ``C = kron(A_j^-T U_j^T) v``."""
        to_cp = self._to_control_points(coords.to(v))
        cp = basis.kron_apply(to_cp, v)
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
        theta,
        x,
        *,
        method: str = "lstsq",
        ridge: float = 0.0,
        ridge_space: str = "trig",
        e_max: float | None = None,
        hyper: BayesHyper | None = None,
        prior_mean=None,
        symmetry_weight: float | None = None,
        init: str | None = None,
        max_iter: int | None = None,
        tol: float | None = None,
        loss: str = "squared",
        loss_scale: float | None = None,
    ) -> "KBM":
        """Batch learning from samples (thesis ch. 4.1, 4.2, 4.4; Bayesian: beyond the thesis).

        ``"lstsq"`` (LLMS) is exact to ~1e-9 also far outside the training box (:meth:`_fit_refined`):
        the normal equations of the preconditioned features, streamed in bounded chunks and solved by
        Cholesky, give the start, and refinement passes over the samples with residuals in the
        bounded circle coordinates remove the ~1e-7 extrapolation error of that solve (memory
        O(9**dof)). With fewer samples than ``3**dof`` or a rank-deficient design it returns the
        minimum-norm solution and warns. Streamed or distributed, ``fit_statistics(...,
        solver="qr")`` + :meth:`fit_from_statistics` reach the same accuracy in one pass with a
        mergeable QR factor (slower: QR costs ~3x the normal equations). ``ridge`` adds ``ridge * ||w||^2`` to the *mean* squared error, acting on
        the trigonometric coefficients ``w`` (``ridge_space="trig"``, the default and the better
        extrapolator, KBM_NOTES §2) or on the control points (``"bezier"``). ``"pls"`` is PLS-1 per
        output, stopping once the RMS training residual is <= ``e_max`` (0: all components = LLMS).
        ``"bayes"`` is the posterior under a Gaussian prior on the trigonometric coefficients
        (kernel ``s_o prod_j (1 + r_j cos(theta_j - theta'_j))``, mean ``prior_mean``, e.g. a nominal
        KBM), with hyperparameters ``hyper`` or, when None, those maximising the evidence
        (``fit_info_`` is then a :class:`~kbm_torch.solvers.BayesInfo`); ``predict(...,
        return_std=True)`` gives the predictive spread.

        ``"symmetry"`` (thesis ch. 4.4, position models of the Bézier variant, dof <= 7) adds to the
        mean squared error the residuals of the isosceles triangles of the control net, weighted by
        ``symmetry_weight`` (nu, default 1.0), and minimises by Levenberg-Marquardt (at most
        ``max_iter`` trial steps, default 150 as in the thesis; tolerance ``tol``, default 1e-10),
        starting from ``init``: ``"lstsq"`` (default; LLMS, with a tiny ridge when the normal
        equations are singular), ``"linear"`` (:meth:`init_linear`) or ``"current"`` (the present
        control points). See :meth:`_fit_symmetry`; ``fit_info_`` is a
        :class:`~kbm_torch.solvers.SymmetryInfo`.

        ``loss="huber"`` / ``"tukey"`` (``method="lstsq"`` without ridge) fits robustly against
        mislabelled frames: IRLS from the LLMS fit, weights from the norm of each sample's residual
        row, threshold ``1.345 s`` / ``4.685 s`` with ``s = loss_scale`` or, by default, the MAD
        ``1.4826 median(|r|)`` re-estimated per iteration; weighted normal equations streamed in
        chunks (memory O(9**dof)); at most ``max_iter`` iterations (default 50), converged when the
        largest coefficient change is <= ``tol`` (default 1e-6) times the largest coefficient, else a
        :class:`~kbm_torch.solvers.robust.ConvergenceWarning`. ``fit_info_`` is a
        :class:`~kbm_torch.solvers.robust.RobustInfo` (``weights``: per-sample, small = suspect frame).
        See :mod:`kbm_torch.solvers.robust`.

        Args:
            theta: ``(..., dof)`` joint angles (radians).
            x: ``(..., out_features)`` targets.
            method: ``"lstsq"`` (default), ``"pls"``, ``"bayes"`` or ``"symmetry"``.
            ridge: penalty per sample (``method="lstsq"``), >= 0.
            ridge_space: ``"trig"`` (default) or ``"bezier"``: what the ridge penalises.
            e_max: RMS residual at which PLS-1 stops (``method="pls"``).
            hyper: prior hyperparameters (``method="bayes"``; None: maximise the evidence).
            prior_mean: prior mean (``method="bayes"``).
            symmetry_weight, init: of ``method="symmetry"``.
            max_iter, tol: iteration limit and tolerance of ``method="symmetry"`` or of a robust loss.
            loss: ``"squared"`` (default), ``"huber"`` or ``"tukey"``.
            loss_scale: fixed positive scale ``s`` of the residual norms for a robust loss (None: MAD).

        Returns:
            ``self``; details of the solve in ``self.fit_info_``.
        """
        theta = self._theta(theta)
        x = self._targets(theta, x)
        if method not in FIT_METHODS:
            raise ValueError(f"method must be one of {FIT_METHODS}, got {method!r}")
        robust = loss != "squared"
        check_robust_options(loss, loss_scale, max_iter if robust else None, tol if robust else None)
        if robust and (method != "lstsq" or ridge != 0):
            raise ValueError(f"loss={loss!r} applies to method='lstsq' without ridge, got method={method!r}, ridge={ridge}")
        if method == "symmetry":
            if ridge != 0 or e_max is not None or hyper is not None or prior_mean is not None:
                raise ValueError(
                    "method='symmetry' takes no ridge / e_max / hyper / prior_mean: the symmetry term regularises"
                )
            return self._fit_symmetry(
                theta,
                x,
                symmetry_weight=1.0 if symmetry_weight is None else symmetry_weight,
                init="lstsq" if init is None else init,
                max_iter=150 if max_iter is None else max_iter,
                tol=1e-10 if tol is None else tol,
            )
        options = dict(symmetry_weight=symmetry_weight, init=init, max_iter=max_iter, tol=tol)
        if robust:  # the robust loss takes max_iter / tol
            options = dict(symmetry_weight=symmetry_weight, init=init)
        given = [k for k, v in options.items() if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to method='symmetry' only")
        _check_options(method, ridge, ridge_space, e_max, hyper, prior_mean)
        n = theta.reshape(-1, self.dof).shape[0]
        if n == 0:
            raise ValueError("no samples: fit() needs at least one (theta, x) pair, got theta of shape "
                             f"{tuple(theta.shape)}")
        self._set_feature_map(theta)
        if robust:
            return self._fit_robust(
                theta, x, loss=loss, loss_scale=loss_scale,
                max_iter=ROBUST_MAX_ITER if max_iter is None else max_iter, tol=ROBUST_TOL if tol is None else tol,
            )
        if method == "lstsq" and ridge == 0 and 0 < n < self.n_parameters:
            return self._fit_min_norm(theta, x)
        if method == "lstsq" and ridge == 0:
            return self._fit_refined(theta, x)
        stats = self._accumulate(theta, x, None)
        return self.fit_from_statistics(
            stats, method=method, ridge=ridge, ridge_space=ridge_space, e_max=e_max, hyper=hyper, prior_mean=prior_mean
        )

    @torch.no_grad()
    def _fit_robust(self, theta: torch.Tensor, x: torch.Tensor, *, loss: str, loss_scale, max_iter: int, tol: float) -> "KBM":
        """Huber / Tukey IRLS (:func:`kbm_torch.solvers.robust.irls`) on the ``feature_map`` features,
        their rows streamed in chunks every pass (built once when the samples fit in one chunk)."""
        flat_t = theta.reshape(-1, self.dof).double()
        flat_x = x.reshape(-1, self.out_features).double()
        wmap = self.feature_map.to(device=flat_t.device, dtype=torch.float64)
        step = self._chunk_rows(self.n_parameters)
        one_chunk = basis.tensor_product_rows(self._joint_basis(flat_t, wmap)) if flat_t.shape[0] <= step else None

        def chunks():
            if one_chunk is not None:
                yield one_chunk, flat_x
                return
            for i in range(0, flat_t.shape[0], step):
                yield basis.tensor_product_rows(self._joint_basis(flat_t[i : i + step], wmap)), flat_x[i : i + step]

        v, info = irls(chunks, n_features=self.n_parameters, n_outputs=self.out_features, loss=loss,
                       loss_scale=loss_scale, max_iter=max_iter, tol=tol, device=flat_t.device)
        self._clear_posterior()
        return self._set_from_coordinates(v, wmap, info)

    @torch.no_grad()
    def _fit_min_norm(self, theta: torch.Tensor, x: torch.Tensor) -> "KBM":
        """Minimum-norm LLMS for ``n < 3**dof`` samples through the ``(n, n)`` kernel ``U U^T``.

        The same solution as the ``eigh`` pseudo-inverse of the ``(P, P)`` normal equations that
        :meth:`fit_from_statistics` computes (``v = U^T (U U^T)^+ X`` = ``(U^T U)^+ U^T X``, the same
        nonzero eigenvalues and cut-off), in the same preconditioned coordinates, at ``O(n^2 P + n^3)``
        instead of ``O(P^3)`` (an 8-joint fit on 181 samples: about a second instead of minutes).
        """
        p = self.n_parameters
        wmap = self.feature_map.double()
        flat_t = theta.reshape(-1, self.dof).double()
        flat_x = x.reshape(-1, self.out_features).double()
        n = flat_t.shape[0]
        warn_underdetermined(n, p, stacklevel=3)
        rows = basis.tensor_product_rows(self._joint_basis(flat_t, wmap))  # (n, P), n < P: smaller than B^T B
        kernel = rows @ rows.T  # (n, n)
        coef, rank = pinv_eigh_apply(kernel, flat_x, default_rtol(p, kernel.dtype))  # NormalEquations.solve's cut-off
        v = rows.T @ coef  # (P, out)
        rms = (rows @ v - flat_x).pow(2).mean(0).sqrt()
        self._clear_posterior()
        return self._set_from_coordinates(v, wmap, SolveInfo("eigh", rank, n, p, rms))

    @torch.no_grad()
    def _fit_symmetry(
        self, theta: torch.Tensor, x: torch.Tensor, *, symmetry_weight: float, init: str, max_iter: int, tol: float
    ) -> "KBM":
        """Symmetry-constrained fit (thesis ch. 4.4; :mod:`kbm_torch.solvers.symmetry`).

        The optimisation runs in normalised coordinates: ``theta~ = theta - mean(theta)`` (eq. 4.21)
        and ``x~ = (x - mean(x)) / s`` with ONE scalar ``s = max - min`` of all coordinates of the
        centred targets (eq. 4.20). A scale per coordinate would distort the triangles of the net
        (isosceles and opening angle are invariant only under similarities). A shift of the angles
        keeps the model in the KBM space, so the result is transformed back exactly
        (:func:`~kbm_torch.solvers.shift_control_points`): ``predict`` takes raw angles and gives
        the targets' units. The residual guard is ``1e-6 s**2`` (``DEFAULT_GUARD``).
        """
        if self.variant != "bezier":
            raise ValueError(
                "method='symmetry' needs variant='bezier': the spline variant's control net has another "
                "geometry (three congruent segments), without the isosceles triangles of eq. 3.19"
            )
        if self.out_features != 3:
            raise ValueError(
                "method='symmetry' constrains a net of positions: it needs out_features=3, "
                f"this model has {self.out_features}"
            )
        if self.dof > SYMMETRY_MAX_DOF:
            raise ValueError(
                f"method='symmetry' supports dof <= {SYMMETRY_MAX_DOF} (a dense system of 3 * 3**dof unknowns), "
                f"this model has dof = {self.dof}; use lstsq / ridge or a decomposition"
            )
        check_symmetry_options(symmetry_weight, max_iter, tol)
        if init not in SYMMETRY_INITS:
            raise ValueError(f"init must be one of {SYMMETRY_INITS}, got {init!r}")
        t = theta.reshape(-1, self.dof).double()
        y = x.reshape(-1, 3).double()
        if init == "linear" and t.shape[0] < self.dof + 1:
            raise ValueError(f"init='linear' needs at least dof + 1 = {self.dof + 1} samples, got {t.shape[0]}")
        if init == "current":
            self._require_fitted()
        if t.shape[0] == 0:
            raise ValueError("no samples: fit() needs at least one (theta, x) pair")
        shift = t.mean(0)  # (dof,) eq. 4.21
        centre = y.mean(0)  # (3,)
        scale = float((y - centre).max() - (y - centre).min())  # eq. 4.20: one scalar for all coordinates
        if not scale > 0:
            raise ValueError("method='symmetry' needs targets that vary: all x are equal")
        t_n, y_n = t - shift, (y - centre) / scale
        # A float64 helper on the normalised data gives the statistics, the start and the basis maps.
        helper = KBM(self.dof, 3, alpha=self.alpha.double(), dtype=torch.float64, device=t.device)
        mats = helper.matrices  # (dof, 3, 3)
        helper._set_feature_map(t_n)
        stats = helper._accumulate(t_n, y_n, None)
        if init == "lstsq":
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", (UnderdeterminedWarning, RankDeficientWarning))
                helper.fit_from_statistics(stats)
            if helper.fit_info_.method != "cholesky":  # singular: a tiny ridge defines the start
                helper.fit_from_statistics(stats, ridge=_SYMMETRY_START_RIDGE)
            start = helper.control_points
        elif init == "linear":
            start = helper.init_linear(t_n, y_n).control_points
        else:
            start = (shift_control_points(self.control_points.double(), mats, shift) - centre) / scale
        bezier = kron_transformed(stats, mats @ torch.linalg.inv(helper.feature_map))  # Bézier basis rows
        cp, info = symmetry_fit(
            bezier, torch.tan(helper.alpha) ** 2, start, symmetry_weight=symmetry_weight, max_iter=max_iter, tol=tol
        )
        cp = scale * shift_control_points(cp, mats, -shift) + centre  # b(theta) = s b~(theta - mean) + mean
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
        self, theta, x, *, lr: float = 1.0, passes: int = 1, method: str = "nlms", forgetting: float = 1.0,
        loss: str = "squared", loss_scale: float | None = None,
    ) -> "KBM":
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
        """
        if method not in INCREMENTAL_METHODS:
            raise ValueError(f"method must be one of {INCREMENTAL_METHODS}, got {method!r}")
        check_robust_options(loss, loss_scale)
        if loss != "squared" and method != "nlms":
            raise ValueError(f"loss={loss!r} applies to method='nlms' only (RLS has no robust step yet)")
        if method == "rls":
            theta = self._theta(theta)
            self._partial_fit_rls(theta, self._targets(theta, x), forgetting)
            return self
        lr = check_option(lr, "lr", low=0.0, high=2.0, low_open=True, high_open=True,
                          what="NLMS step size nu; (0, 2) gives a stable update")
        check_option(passes, "passes", low=1, integer=True, what="sweeps over the batch")
        theta = self._theta(theta)
        x = self._targets(theta, x)
        flat_t = theta.reshape(-1, self.dof)
        flat_x = x.reshape(-1, self.out_features)
        step = self._chunk_rows(self.n_parameters)
        cp = self.control_points
        scale = None
        if loss != "squared":
            scale = getattr(self, "robust_scale_", None)
            if scale is None or (scale.loss, scale.fixed) != (loss, None if loss_scale is None else float(loss_scale)):
                scale = self.robust_scale_ = RunningScale(loss, loss_scale)
        self._clear_posterior()  # the control points leave the posterior behind
        for _ in range(passes):
            for i in range(0, flat_t.shape[0], step):
                if scale is None:
                    nlms_sequence(cp, self.basis_rows(flat_t[i : i + step]), flat_x[i : i + step], lr)
                else:
                    robust_nlms_sequence(cp, self.basis_rows(flat_t[i : i + step]), flat_x[i : i + step], scale, lr)
        if flat_t.shape[0] > 0:
            self.fitted.fill_(True)
        return self

    # ----------------------------------------------------------------- initialisation
    @atomic
    @torch.no_grad()
    def init_linear(self, theta, x) -> "KBM":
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
        a = theta.reshape(-1, self.dof).double()
        if a.shape[0] < self.dof + 1:
            raise ValueError(f"init_linear needs at least dof + 1 = {self.dof + 1} samples, got {a.shape[0]}")
        design = torch.cat((a, torch.ones_like(a[:, :1])), dim=1)
        if int(torch.linalg.matrix_rank(design)) < self.dof + 1:
            raise ValueError("init_linear: the joint angles do not span all joints (rank-deficient design)")
        lin = torch.linalg.lstsq(design, x.reshape(-1, self.out_features).double()).solution  # (dof+1, out)
        rho = basis.linear_init_points(self.matrices.double())  # (dof, 3)
        digits = _digits(self.dof, a.device)  # (3**dof, dof)
        points = torch.gather(rho.T, 0, digits)  # (3**dof, dof): rho[j, i_j]
        cp = points @ lin[: self.dof] + lin[self.dof]
        self._clear_posterior()
        self.control_points.copy_(cp.to(self.control_points))
        self.fitted.fill_(True)
        return self

    @atomic
    @torch.no_grad()
    def init_from(self, fn: Callable[[torch.Tensor], torch.Tensor], *, theta=None) -> "KBM":
        """Fit a prior model exactly, e.g. a robot's nominal forward kinematics.

        Args:
            fn: maps ``(n, dof)`` joint angles to ``(n, out_features)`` targets (e.g. ``robot.position``).
            theta: where to sample ``fn``; default the tensor grid ``{-2pi/3, 0, 2pi/3}^dof``
                (3**dof points, a perfectly conditioned interpolation: exact for any ``fn`` in the
                KBM space, i.e. any revolute serial chain's position or rotation entries).
        """
        owner = getattr(fn, "__self__", None)  # e.g. robot.position: refuse robots no KBM can represent
        if owner is not None and hasattr(owner, "coupling"):
            from ..robots.coupling import check_kbm_representable

            check_kbm_representable(owner)
        if theta is None:
            nodes = torch.tensor(basis.SPLINE_CENTRES, dtype=self.control_points.dtype, device=self.control_points.device)
            theta = nodes[_digits(self.dof, nodes.device)]
        theta = self._theta(theta)
        x = fn(theta)
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"fn must return a tensor, got {type(x).__name__}")
        return self.fit(theta, x.to(self.control_points))


def _check_options(method, ridge, ridge_space, e_max, hyper, prior_mean) -> None:
    """Validate the solver options of :meth:`KBM.fit` / :meth:`KBM.fit_from_statistics`."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if ridge_space not in RIDGE_SPACES:
        raise ValueError(f"ridge_space must be one of {RIDGE_SPACES}, got {ridge_space!r}")
    check_option(ridge, "ridge", low=0.0)
    if e_max is not None:
        check_option(e_max, "e_max", low=0.0, what="RMS training residual at which PLS-1 stops")
    if method == "lstsq" and e_max is not None:
        raise ValueError("e_max applies to method='pls' only")
    if method == "pls" and ridge > 0:
        raise ValueError("ridge applies to method='lstsq' only; PLS-1 regularises by stopping early (e_max)")
    if method != "bayes" and (hyper is not None or prior_mean is not None):
        raise ValueError("hyper and prior_mean apply to method='bayes' only")
    if method == "bayes" and (ridge > 0 or e_max is not None):
        raise ValueError("method='bayes' takes no ridge / e_max: the prior (hyper) regularises")


def _digits(dof: int, device) -> torch.Tensor:
    """Base-3 digits of every control point index, ``(3**dof, dof)``; column j is joint j."""
    idx = torch.arange(3**dof, device=device)
    return torch.stack([(idx // 3**j) % 3 for j in range(dof)], dim=1)

