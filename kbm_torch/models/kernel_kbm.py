"""A KBM in function space: a prior mean plus a product-kernel residual of per-joint harmonic order.

``f(theta) = prior(theta) + s_o k_r(theta, X) alpha_o`` with the kernel of
:mod:`kbm_torch.solvers.kernel_bayes`:

    k_r(theta, theta') = prod_j (1 + r_j1 cos(theta_j - theta'_j) + r_j2 cos 2(theta_j - theta'_j)),

the Gaussian-process form of a tensor-product model with, per joint, the features ``(1, cos, sin)``
(order 1: the KBM's space, exact for rigid revolute kinematics) or ``(1, cos, sin, cos 2, sin 2)``
(order 2: products of two order-1 functions, e.g. a joint deflection under gravity mapped to the tool,
``J(q) C tau_g(q)``; the DBM's degree-4 basis). ``P = prod_j (1 + 2 order_j)`` weights are never
formed: a fit costs ``O(n^3)``, a prediction ``n`` kernel entries per query, any dof.

Use it for few measurements on top of a nominal model (``prior``: a Robot, a kinematics model,
a KBM, a calibrated model's ``predict``, any callable), where the residual is not rigid (order 2),
or where ``3**dof`` control points are too many.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from .. import basis
from .._chunks import map_rows
from .._locks import atomic
from .._typing import ArrayLike, Device
from .._validation import (
    as_tensor,
    check_finite,
    check_last_dim,
    check_model_dtype,
    check_same_batch,
    check_target_scale,
)
from ..basis.harmonic import harmonic_features
from ..basis.joint_types import polynomial_features
from ..exceptions import NotFittedError
from ..kinematics import check_joint_limits
from ..solvers.kernel import solve_kernel
from ..solvers.kernel_bayes import (
    KernelHyper,
    fit_kernel_posterior,
    harmonic_gram,
    predictive_variance,
)
from ..solvers.normal_equations import SolveInfo, default_rtol
from ..solvers.product_kernel import harmonic_diagonal, harmonic_parts
from ._priors import prior_function

METHODS = ("bayes", "lstsq")


def check_orders(order: int | Sequence[int], dof: int, joint_types: Sequence[str]) -> tuple[int, ...]:
    """Per-joint harmonic orders (1 or 2) from an int or a sequence of ``dof``."""
    orders = (order,) * dof if isinstance(order, int) and not isinstance(order, bool) else tuple(order)  # type: ignore[arg-type]
    if len(orders) != dof or any(isinstance(o, bool) or o not in (1, 2) for o in orders):
        raise ValueError(f"order must be 1 or 2, or {dof} such values (one per joint), got {order!r}")
    bad = [j for j, (o, t) in enumerate(zip(orders, joint_types)) if o == 2 and t == "prismatic"]
    if bad:
        raise ValueError(
            f"order 2 applies to revolute joints (cos 2q, sin 2q); joints {bad} are prismatic: give them order 1"
        )
    return orders


class KernelKBM(nn.Module):
    """Prior + function-space Bézier-map residual ``(..., dof) -> (..., out_features)``.

    Args:
        dof: number of joints.
        out_features: output width (3 for positions).
        order: per-joint harmonic order, 1 (the KBM's) or 2 (adds ``cos 2q, sin 2q``); an int or ``dof`` ints.
        prior: the prior mean: a :class:`~kbm_torch.robots.Robot` or kinematics model (its positions for
            3 outputs, pose features for 12), a KBM / ``nn.Module`` (kept as a submodule and saved with
            the model), or any callable ``theta (n, dof) -> (n, out_features)`` (not saved: pass it again
            when loading a checkpoint); None: zero.
        joint_types: per joint ``"revolute"`` or ``"prismatic"`` (stroke-normalised ``(1, s, s**2)``).
        stroke: strokes of the prismatic joints (as :class:`~kbm_torch.KBM`).
        joint_limits: ``(dof, 2)``; default ``[-pi, pi]``.
        dtype, device: of the buffers (fits run in float64).

    Buffers after :meth:`fit`: ``support (n, dof)``, ``duals (n, out)`` (scale included),
    ``chol (out, n, n)`` (Bayes: factors of ``s_o K + noise_o^2 I``), ``ratio (dof, 2)``, ``scale (out,)``,
    ``noise_std (out,)``.

    Example:
        >>> import torch
        >>> from kbm_torch.models import KernelKBM
        >>> q = torch.rand(60, 2, dtype=torch.float64) * 2 - 1
        >>> y = torch.stack((q[:, 0].cos() * q[:, 1].sin() ** 2, (2 * q[:, 0]).sin()), dim=1)  # order 2
        >>> m = KernelKBM(2, 2, order=2, dtype=torch.float64).fit(q, y, method="lstsq")
        >>> bool((m.predict(q + 0.1) - torch.stack(((q[:, 0] + 0.1).cos() * (q[:, 1] + 0.1).sin() ** 2,
        ...                                        (2 * (q[:, 0] + 0.1)).sin()), 1)).abs().max() < 1e-8)
        True
    """

    support: torch.Tensor
    duals: torch.Tensor
    ratio: torch.Tensor
    scale: torch.Tensor
    noise_std: torch.Tensor
    chol: torch.Tensor | None
    fitted: torch.Tensor
    joint_limits: torch.Tensor
    stroke: torch.Tensor
    prismatic: torch.Tensor

    def __init__(
        self,
        dof: int,
        out_features: int = 3,
        *,
        order: int | Sequence[int] = 1,
        prior: Any = None,
        joint_types: str | Sequence[str] | None = None,
        stroke: ArrayLike | None = None,
        joint_limits: ArrayLike | None = None,
        dtype: torch.dtype | None = None,
        device: Device = None,
    ) -> None:
        super().__init__()
        if isinstance(dof, bool) or not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof must be a positive int (the number of joints), got {dof!r}")
        if isinstance(out_features, bool) or not isinstance(out_features, int) or out_features < 1:
            raise ValueError(f"out_features must be a positive int (e.g. 3 for positions), got {out_features!r}")
        dtype = check_model_dtype(dtype)
        self.dof, self.out_features = dof, out_features
        self.joint_types = basis.check_joint_types(joint_types, dof)
        self.orders = check_orders(order, dof, self.joint_types)
        self.register_buffer("prismatic", basis.prismatic_mask(self.joint_types, device=device), persistent=False)
        self.register_buffer("stroke", basis.check_stroke(stroke, self.joint_types).to(dtype=dtype, device=device))
        self.register_buffer("joint_limits", check_joint_limits(joint_limits, dof, dtype=dtype, device=device))
        # the function-space posterior in float64 whatever the model's dtype (n-sized; the predictive
        # variance cancels, and the duals of a noiseless fit are large): predictions come back in theta's dtype
        f64 = torch.float64
        self.register_buffer("support", torch.zeros(0, dof, dtype=f64, device=device))
        self.register_buffer("duals", torch.zeros(0, out_features, dtype=f64, device=device))
        self.register_buffer("ratio", torch.ones(dof, 2, dtype=f64, device=device))
        self.register_buffer("scale", torch.ones(out_features, dtype=f64, device=device))
        self.register_buffer("noise_std", torch.zeros(out_features, dtype=f64, device=device))
        self.register_buffer("chol", None)
        self.register_buffer("fitted", torch.tensor(False, device=device))
        self.dtype = dtype
        self.prior_model: nn.Module | None = prior if isinstance(prior, nn.Module) else None
        self._prior = None if prior is None or isinstance(prior, nn.Module) else prior
        if prior is not None:
            prior_function(prior, dof, out_features)  # refuses a prior of the wrong kind or dof now
        self.fit_info_: Any = None

    @property
    def has_orientation(self) -> bool:
        return False

    @property
    def has_posterior(self) -> bool:
        return self.chol is not None

    @property
    def _prior_kind(self) -> str:
        return (
            "none"
            if self.prior_model is None and self._prior is None
            else "module"
            if self.prior_model is not None
            else "callable"
        )

    def extra_repr(self) -> str:
        prior = "none" if self._prior_kind == "none" else type(self.prior_model or self._prior).__name__
        return f"dof={self.dof}, out_features={self.out_features}, orders={self.orders}, prior={prior}, n={self.support.shape[0]}"

    def get_extra_state(self) -> dict[str, Any]:
        return {
            "orders": list(self.orders),
            "joint_types": list(self.joint_types),
            "n": int(self.support.shape[0]),
            "prior": self._prior_kind,
        }

    def set_extra_state(self, state: Any) -> None:
        """Checked in :meth:`_load_from_state_dict` before anything is copied."""

    def _check_extra_state(self, state: Any) -> None:
        if not isinstance(state, dict) or tuple(state.get("orders", ())) != self.orders:
            raise ValueError(
                f"checkpoint is for a KernelKBM with orders {state.get('orders') if isinstance(state, dict) else state}, "
                f"this model has {self.orders}; build a matching KernelKBM"
            )
        if tuple(state.get("joint_types", ())) != self.joint_types:
            raise ValueError(
                f"checkpoint joint types {state.get('joint_types')} differ from this model's {self.joint_types}"
            )
        kind = state.get("prior", "none")
        if (kind == "none") != (self._prior_kind == "none"):
            raise ValueError(
                f"the checkpoint's residual was learned {'without a prior' if kind == 'none' else 'on a prior'}, "
                f"this KernelKBM has {'none' if self._prior_kind == 'none' else 'one'}: build it with the same prior "
                "(a callable prior is not saved: pass it again)"
            )

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        """Check the whole checkpoint (structure, shapes of its ``n`` samples, finite values, the
        factor) before anything is changed, then size the buffers to it."""
        mine = {
            k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix) and "." not in k[len(prefix) :]
        }
        self._check_extra_state(mine.get("_extra_state"))
        support = mine.get("support")
        n = support.shape[0] if isinstance(support, torch.Tensor) and support.ndim == 2 else -1
        shapes = {
            "support": (n, self.dof),
            "duals": (n, self.out_features),
            "ratio": (self.dof, 2),
            "scale": (self.out_features,),
            "noise_std": (self.out_features,),
        }
        chol = mine.get("chol")
        if chol is not None:
            shapes["chol"] = (self.out_features, n, n)
        for name, shape in shapes.items():
            t = mine.get(name)
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or n < 0:
                raise ValueError(f"corrupt checkpoint: {name} has shape {getattr(t, 'shape', None)}, expected {shape}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"corrupt checkpoint: {name} contains NaN or inf")
        if not (
            bool((mine["ratio"] > 0).all()) and bool((mine["scale"] > 0).all()) and bool((mine["noise_std"] >= 0).all())
        ):
            raise ValueError("corrupt checkpoint: ratio and scale must be > 0, noise_std >= 0")
        if chol is not None:
            c = chol.double()
            if not bool(torch.equal(c, c.tril())) or not bool((c.diagonal(dim1=-2, dim2=-1) > 0).all()):
                raise ValueError("corrupt checkpoint: chol is not a lower-triangular factor with a positive diagonal")
        dev = self.ratio.device
        self.support = torch.empty(n, self.dof, dtype=torch.float64, device=dev)
        self.duals = torch.empty(n, self.out_features, dtype=torch.float64, device=dev)
        self.chol = None if chol is None else torch.empty(self.out_features, n, n, dtype=torch.float64, device=dev)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------ features
    def _features(self, theta: torch.Tensor) -> torch.Tensor:
        """Per-joint ``(1, cos, sin, cos 2, sin 2)`` (prismatic: ``(1, s, s**2, 0, 0)``), ``(n, dof, 5)``."""
        f = harmonic_features(theta)
        if bool(self.prismatic.any()):
            poly = polynomial_features(theta, self.stroke.to(theta))
            poly = torch.cat((poly, torch.zeros_like(poly[..., :2])), dim=-1)
            f = torch.where(self.prismatic.to(theta.device)[:, None], poly, f)
        return f

    def _mask(self, device: torch.device) -> torch.Tensor:
        orders = torch.tensor(self.orders, device=device)
        return torch.stack((orders >= 1, orders >= 2), dim=1)

    # ------------------------------------------------------------------ checks
    def _theta(self, theta: ArrayLike) -> torch.Tensor:
        theta = as_tensor(theta, name="theta", like=self.joint_limits)
        check_last_dim(theta, self.dof, "theta", "joint angles in radians")
        check_finite(theta, "theta")
        return theta

    def _prior_values(self, flat: torch.Tensor) -> torch.Tensor:
        prior = self.prior_model if self.prior_model is not None else self._prior
        if prior is None:
            return flat.new_zeros(flat.shape[0], self.out_features)
        return prior_function(prior, self.dof, self.out_features)(flat).to(flat)  # resolved per call: picklable

    # ------------------------------------------------------------------ learning
    @atomic
    @torch.no_grad()
    def fit(
        self,
        theta: ArrayLike,
        x: ArrayLike,
        *,
        method: str = "bayes",
        hyper: KernelHyper | None = None,
        ridge: float = 0.0,
    ) -> KernelKBM:
        """Learn the residual ``x - prior(theta)`` from ``n`` samples (``O(n^3)``, float64).

        Args:
            theta: ``(..., dof)``; x: ``(..., out_features)``.
            method: ``"bayes"`` (default: the GP posterior, hyperparameters by evidence unless
                ``hyper`` is given; predictive std) or ``"lstsq"`` (kernel ridge regression with all
                ratios 1, minimum norm without ``ridge``).
            hyper: fixed :class:`~kbm_torch.solvers.kernel_bayes.KernelHyper` (``ratio (dof, 2)``) for ``"bayes"``.
            ridge: penalty per sample of ``"lstsq"`` (mean squared error + ``ridge ||w||^2``).

        Returns:
            ``self``; ``fit_info_`` a :class:`~kbm_torch.solvers.kernel_bayes.KernelBayesInfo` or a
            :class:`~kbm_torch.solvers.SolveInfo`.
        """
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if method == "lstsq" and hyper is not None:
            raise ValueError("hyper applies to method='bayes'; method='lstsq' takes ridge")
        if method == "bayes" and ridge:
            raise ValueError("method='bayes' takes no ridge: the prior (hyper) regularises")
        if not (isinstance(ridge, (int, float)) and ridge >= 0):
            raise ValueError(f"ridge must be a number >= 0, got {ridge!r}")
        theta = self._theta(theta)
        x = as_tensor(x, name="x", like=self.joint_limits)
        check_last_dim(x, self.out_features, "x", "targets, one column per output")
        check_same_batch(theta, x, "theta", "x")
        check_target_scale(x, "x")
        flat_t = theta.reshape(-1, self.dof).double()
        flat_x = x.reshape(-1, self.out_features).double()
        n = flat_t.shape[0]
        if n == 0:
            raise ValueError(
                f"no samples: fit() needs at least one (theta, x) pair, got theta of shape {tuple(theta.shape)}"
            )
        y = flat_x - self._prior_values(flat_t)
        feats = self._features(flat_t)
        parts = harmonic_parts(feats)
        mask = self._mask(parts.device)
        p = 1
        for o in self.orders:
            p *= 1 + 2 * o
        chol = None
        info: Any
        if method == "bayes":
            if hyper is not None:
                hyper = hyper.to(y)
                if tuple(hyper.ratio.shape) == (self.dof,):
                    hyper = KernelHyper(torch.stack((hyper.ratio, hyper.ratio), 1), hyper.scale, hyper.noise)
            post = fit_kernel_posterior(parts, mask, y, hyper=hyper, stacklevel=3)
            ratio, scale, noise = post.hyper.ratio, post.hyper.scale, post.hyper.noise
            duals, chol, info = post.duals * scale, post.chol, post.info
        else:
            ratio = torch.ones(self.dof, 2, dtype=y.dtype, device=y.device)
            gram = harmonic_gram(parts, ratio, mask)
            duals, kinfo = solve_kernel(
                gram, y, ridge=ridge * n, n_parameters=p, rtol=default_rtol(p, gram.dtype), stacklevel=3
            )
            scale = torch.ones(self.out_features, dtype=y.dtype, device=y.device)
            noise = torch.zeros_like(scale)
            rms = (gram @ duals - y).pow(2).mean(0).sqrt()
            info = SolveInfo(kinfo.method, kinfo.rank, n, p, rms, status=kinfo.status)
        if not bool(torch.isfinite(duals).all()):
            raise ValueError("the kernel fit gave non-finite coefficients: rescale the targets; the model is unchanged")
        dt, dev = torch.float64, self.ratio.device
        self.support = flat_t.to(dtype=dt, device=dev)
        self.duals = duals.to(dtype=dt, device=dev)
        self.ratio = ratio.to(dtype=dt, device=dev)
        self.scale = scale.to(dtype=dt, device=dev)
        self.noise_std = noise.to(dtype=dt, device=dev)
        self.chol = None if chol is None else chol.to(dtype=dt, device=dev)
        self.fitted.fill_(True)
        self.fit_info_ = info
        return self

    # ------------------------------------------------------------------ prediction
    def _require_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError("KernelKBM is not fitted yet: call fit() first")

    def residual(self, theta: torch.Tensor) -> torch.Tensor:
        """The learned residual ``s_o k_r(theta, X) alpha_o`` alone, ``(..., dof) -> (..., out)``."""
        theta = self._theta(theta)
        self._require_fitted()
        flat = theta.reshape(-1, self.dof)
        f64 = torch.float64
        fs = self._features(self.support.to(device=flat.device, dtype=f64))
        mask = self._mask(flat.device)
        n = self.support.shape[0]

        def res(t: torch.Tensor) -> torch.Tensor:  # in float64, differentiable in t
            t64 = t.to(f64)
            cross = harmonic_gram(harmonic_parts(self._features(t64), fs), self.ratio.to(t64), mask)  # (m, n)
            return (cross @ self.duals.to(t64)).to(t.dtype)

        out = map_rows(res, flat, per_row=n * (2 * self.dof + 2), empty=flat.new_zeros(0, self.out_features))
        return out.reshape(*theta.shape[:-1], self.out_features)

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """``prior(theta) + residual(theta)``; differentiable in theta."""
        theta = self._theta(theta)
        flat = theta.reshape(-1, self.dof)
        out = self._prior_values(flat) + self.residual(flat)
        return out.reshape(*theta.shape[:-1], self.out_features)

    def predict(self, theta: ArrayLike, *, return_std: bool = False, include_noise: bool = True) -> Any:
        """The mean ``(..., out)`` (and with ``return_std`` the predictive std, after a Bayesian fit)."""
        with torch.no_grad():
            mean = self(self._theta(theta))
        return (mean, self.predict_std(theta, include_noise=include_noise)) if return_std else mean

    @torch.no_grad()
    def predict_std(self, theta: ArrayLike, *, include_noise: bool = True) -> torch.Tensor:
        """Predictive standard deviation per output (Bayesian fits); with ``include_noise`` of a new measurement."""
        theta = self._theta(theta)
        self._require_fitted()
        if self.chol is None:
            raise RuntimeError("no posterior: fit with method='bayes' first (method='lstsq' has no predictive spread)")
        flat = theta.reshape(-1, self.dof).double()  # in float64, returned in theta's dtype
        fs = self._features(self.support.to(flat))
        mask = self._mask(flat.device)
        chol = self.chol

        def std(t: torch.Tensor) -> torch.Tensor:
            ft = self._features(t)
            r = self.ratio.to(t)
            cross = harmonic_gram(harmonic_parts(fs, ft), r, mask)  # (n, m)
            diag = harmonic_diagonal(ft, r, mask)  # k_r(t, t)
            var = predictive_variance(cross, diag, chol.to(t), self.scale.to(t))
            return (var + self.noise_std.to(t) ** 2 if include_noise else var).sqrt()

        n = self.support.shape[0]
        out = map_rows(
            std,
            flat,
            per_row=n * (2 * self.dof + 2 * self.out_features + 2),
            empty=flat.new_zeros(0, self.out_features),
        )
        return out.reshape(*theta.shape[:-1], self.out_features).to(theta.dtype)

    # ------------------------------------------------------------------ kinematics (positions)
    def position(self, theta: torch.Tensor) -> torch.Tensor:
        """End-effector position ``(..., 3)`` of a 3-output model."""
        if self.out_features != 3:
            raise ValueError(f"position needs a 3-output model (positions), this one has {self.out_features}")
        return self(theta)

    def position_jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """``d position / d theta`` ``(..., 3, dof)`` by automatic differentiation (the prior must be differentiable)."""
        return self.position_and_jacobian(theta)[1]

    def position_and_jacobian(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        theta = self._theta(theta)
        flat = theta.reshape(-1, self.dof).detach().requires_grad_(True)
        with torch.enable_grad():
            p = self.position(flat)
            rows = [torch.autograd.grad(p[:, k].sum(), flat, retain_graph=k < 2)[0] for k in range(3)]
        jac = torch.stack(rows, dim=1)
        return p.detach().reshape(*theta.shape[:-1], 3), jac.reshape(*theta.shape[:-1], 3, self.dof)
