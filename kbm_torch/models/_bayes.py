"""Bayesian KBM: Gaussian prior on the trigonometric coefficients, posterior, evidence, RLS.

Mixed into :class:`~kbm_torch.models.KBM`. The coefficients ``w`` of ``t(theta) = kron_j (1, cos, sin)``
(the KBM's control points are ``C = kron_j A_j^-T w``) get the prior ``N(w0, s_o S)``,
``S = kron_j diag(1, r_j, r_j)``: a GP with kernel ``s_o prod_j (1 + r_j cos(theta_j - theta'_j))``, computed
in weight space from the streaming normal equations. See :mod:`kbm_torch.solvers.bayes`.

Prismatic joints (``KBM(joint_types=...)``): their coordinates are ``(1, s, s**2)`` of the stroke-normalised
``s = (d - centre) / half_width`` instead of ``(1, cos, sin)``, with the same prior ``diag(1, r_j, r_j)``:
kernel factor ``1 + r_j (s s' + s**2 s'**2)``. On the stroke ``s`` and ``s**2`` have the range of ``cos``
and ``sin`` on the circle (|.| <= 1), so one ratio per joint means the same thing for both kinds and the
evidence optimisation is unchanged; the quadratic term is not shrunk further because the data
already pin its coefficient near 0 on rigid robots (forward kinematics is affine in d), and a smaller
variance would only bias fits of real, non-rigid prismatic axes (e.g. sag along a gantry beam).

Besides the posterior (``posterior_mean``, ``posterior_cov``, ``noise_std``) the model keeps the prior it
came from (``prior_mean (P, out)``, ``prior_var (out, P)``, its diagonal covariance): RLS with forgetting
< 1 forgets the data, not the prior, which bounds the covariance by it (:mod:`kbm_torch.solvers.rls`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch

from .. import basis
from .._chunks import map_rows, row_slices
from .._locks import atomic
from .._pending import flush_pending
from .._typing import ArrayLike
from .._validation import check_allocation
from ..solvers import NormalEquations
from ..solvers.bayes import BayesHyper, fit_posterior, prior_variances
from ..solvers.normal_equations import kron_transformed
from ..solvers.rls import rls_sequence
from ._kbm_kernel import KERNEL_BUFFERS

POSTERIOR_BUFFERS = ("posterior_mean", "posterior_cov", "noise_std")
# The prior the posterior came from (trigonometric coordinates): RLS forgetting relaxes to it and is
# bounded by it. Optional in checkpoints (those from before it was stored load without it).
PRIOR_BUFFERS = ("prior_mean", "prior_var")


def _kron_left(mats: torch.Tensor, x: torch.Tensor, group: int = 4) -> torch.Tensor:
    """``kron_j(M_j) x`` for ``x (k**dof, m)``, as :func:`~kbm_torch.basis.kron_apply` (same ordering:
    joint ``j`` is digit ``j`` of the row index, stride ``k**j``), by batched products on contiguous views
    with the matrices of ``group`` joints combined (``k**group`` square): no permuted copies, two passes
    over a ``P x P`` matrix at dof 7 instead of fourteen."""
    dof, k, _ = mats.shape
    p, m = x.shape
    t = x.contiguous()
    j = 0
    while j < dof:
        g = min(group, dof - j)
        block = mats[j]
        for i in range(j + 1, j + g):
            block = torch.kron(mats[i], block)
        t = torch.matmul(block, t.view(k ** (dof - j - g), k**g, k**j * m))
        j += g
    return t.reshape(p, m)


if TYPE_CHECKING:  # the mixin is only ever mixed into an nn.Module (the KBM)
    from typing_extensions import Self

    _ModuleBase = torch.nn.Module
else:
    _ModuleBase = object


class BayesMixin(_ModuleBase):
    """Bayesian fit, predictive standard deviation and recursive (Kalman) updates."""

    # posterior / prior buffers (None until a Bayesian fit or set_prior)
    posterior_mean: torch.Tensor | None
    posterior_cov: torch.Tensor | None
    noise_std: torch.Tensor | None
    prior_mean: torch.Tensor | None
    prior_var: torch.Tensor | None
    # provided by the KBM this is mixed into
    control_points: torch.Tensor
    matrices: torch.Tensor
    feature_map: torch.Tensor
    fitted: torch.Tensor
    dof: int
    out_features: int
    fit_info_: Any  # the record of the last fit: SolveInfo, PLSInfo, BayesInfo, ... or None

    if TYPE_CHECKING:

        @property
        def n_parameters(self) -> int: ...

        def _theta(self, theta: Any) -> torch.Tensor: ...

        def _joint_features(self, theta: torch.Tensor) -> torch.Tensor: ...

        def _chunk_elements(self) -> int: ...

        def _prior_control_points(self, prior: Any) -> torch.Tensor: ...

        def _kernel_std(self, flat: torch.Tensor, include_noise: bool) -> torch.Tensor: ...

    def _init_posterior(self) -> None:
        for name in POSTERIOR_BUFFERS + PRIOR_BUFFERS + KERNEL_BUFFERS:
            self.register_buffer(name, None)

    def _clear_posterior(self) -> None:
        buffers = self._buffers
        for name in POSTERIOR_BUFFERS + PRIOR_BUFFERS + KERNEL_BUFFERS:
            if buffers.get(name) is not None:  # nn.Module.__setattr__ costs ~20 us: only where needed
                buffers[name] = None

    @property
    def has_posterior(self) -> bool:
        """Whether a posterior is held: in weight space (``posterior_cov``) or in function space
        (``kernel_chol``, a Bayesian fit of the kernel route)."""
        return self.posterior_cov is not None or self._buffers.get("kernel_chol") is not None

    def _prepare_posterior_load(self, state_dict: Mapping[str, Any], prefix: str) -> None:
        """Make the optional posterior buffers match a checkpoint before it is loaded."""
        shapes = {
            "posterior_mean": (self.n_parameters, self.out_features),
            "posterior_cov": (self.out_features, self.n_parameters, self.n_parameters),
            "noise_std": (self.out_features,),
            "prior_mean": (self.n_parameters, self.out_features),
            "prior_var": (self.out_features, self.n_parameters),
        }
        self._prepare_kernel_load(state_dict, prefix)
        if any(prefix + n in state_dict for n in KERNEL_BUFFERS):
            return
        present = [prefix + n in state_dict for n in POSTERIOR_BUFFERS]
        if any(present) and not all(present):
            raise ValueError("corrupt checkpoint: it holds only part of a KBM posterior " + str(POSTERIOR_BUFFERS))
        with_prior = [prefix + n in state_dict for n in PRIOR_BUFFERS]
        if any(with_prior) and not (all(with_prior) and all(present)):
            raise ValueError(
                "corrupt checkpoint: it holds only part of a KBM prior and posterior "
                + str(POSTERIOR_BUFFERS + PRIOR_BUFFERS)
            )
        for name in POSTERIOR_BUFFERS + PRIOR_BUFFERS:  # check every shape before changing anything
            t = state_dict.get(prefix + name)
            if t is not None and (not isinstance(t, torch.Tensor) or tuple(t.shape) != shapes[name]):
                raise ValueError(
                    f"corrupt checkpoint: {name} has shape {getattr(t, 'shape', None)}, expected {shapes[name]}"
                )
        for name in POSTERIOR_BUFFERS + PRIOR_BUFFERS:
            key = prefix + name
            if key in state_dict:
                if getattr(self, name) is None:
                    setattr(
                        self,
                        name,
                        torch.empty(shapes[name], dtype=self.control_points.dtype, device=self.control_points.device),
                    )
            else:
                setattr(self, name, None)

    def _prepare_kernel_load(self, state_dict: Mapping[str, Any], prefix: str) -> None:
        """Check and allocate the function-space posterior buffers of a checkpoint (shapes from its ``n``)."""
        present = [prefix + n in state_dict for n in KERNEL_BUFFERS]
        if not any(present):
            for name in KERNEL_BUFFERS:
                setattr(self, name, None)
            return
        if not all(present) or prefix + "noise_std" not in state_dict:
            raise ValueError(
                "corrupt checkpoint: it holds only part of a KBM kernel posterior "
                + str(KERNEL_BUFFERS + ("noise_std",))
            )
        if any(prefix + n in state_dict for n in ("posterior_mean", "posterior_cov")):
            raise ValueError("corrupt checkpoint: it holds both a weight-space and a kernel posterior")
        support = state_dict[prefix + "kernel_support"]
        n = support.shape[0] if isinstance(support, torch.Tensor) and support.ndim == 2 else -1
        shapes = {
            "kernel_support": (n, self.dof),
            "kernel_chol": (self.out_features, n, n),
            "kernel_ratio": (self.dof,),
            "kernel_scale": (self.out_features,),
            "noise_std": (self.out_features,),
        }
        for name, shape in shapes.items():
            t = state_dict.get(prefix + name)
            if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or n < 1:
                raise ValueError(f"corrupt checkpoint: {name} has shape {getattr(t, 'shape', None)}, expected {shape}")
        chol = state_dict[prefix + "kernel_chol"].double()
        positive = [state_dict[prefix + k] for k in ("kernel_ratio", "kernel_scale")]
        if not all(bool((v > 0).all()) for v in positive) or not bool((state_dict[prefix + "noise_std"] >= 0).all()):
            raise ValueError("corrupt checkpoint: kernel_ratio / kernel_scale must be > 0 and noise_std >= 0")
        if not bool(torch.equal(chol, chol.tril())) or not bool((chol.diagonal(dim1=-2, dim2=-1) > 0).all()):
            raise ValueError(
                "corrupt checkpoint: kernel_chol is not a lower-triangular factor with a positive diagonal"
            )
        dev = self.control_points.device
        for name, shape in shapes.items():  # float64 as fitted (see models._kbm_kernel), noise in the model's dtype
            dt = self.control_points.dtype if name == "noise_std" else torch.float64
            setattr(self, name, torch.empty(shape, dtype=dt, device=dev))
        for name in POSTERIOR_BUFFERS[:2] + PRIOR_BUFFERS:
            setattr(self, name, None)

    # ------------------------------------------------------------------ coordinates
    def _trig_to_cp(self) -> torch.Tensor:
        """Per-joint maps of ``C = kron_j M_j w``: ``M_j = A_j^-T``."""
        return torch.linalg.inv(self.matrices.double()).transpose(-1, -2)

    def _trig_coefficients(self, control_points: torch.Tensor) -> torch.Tensor:
        """``w = kron_j A_j^T C`` of control points ``(P, out)``."""
        return basis.kron_apply(self.matrices.double().transpose(-1, -2), control_points.double())

    @torch.no_grad()
    def _set_from_trig(self, w: torch.Tensor) -> None:
        self.control_points.copy_(basis.kron_apply(self._trig_to_cp().to(w), w).to(self.control_points))
        self.fitted.fill_(True)

    def trig_statistics(self, stats: NormalEquations) -> NormalEquations:
        """Statistics of the plain ``(1, cos, sin)`` features from those accumulated by :meth:`fit_statistics`.

        :func:`~kbm_torch.solvers.normal_equations.kron_transformed`, with the ``P x P`` Gram matrix mapped
        by :func:`_kron_left` (~5x faster at dof 7: 0.4 s instead of 1.8 s on one core)."""
        mats = torch.linalg.inv(self.feature_map.to(stats.gram))
        gram = stats.gram
        if gram.ndim != 2 or gram.shape[0] != mats.shape[-1] ** mats.shape[0]:
            return kron_transformed(stats, mats)
        out = NormalEquations(1, stats.n_outputs, dtype=gram.dtype, device=gram.device)
        out.gram = _kron_left(mats, _kron_left(mats, gram).T.contiguous())
        out.moment = basis.kron_apply(mats, stats.moment)
        out.sq = stats.sq.clone()
        out.count = stats.count
        return out

    # ------------------------------------------------------------------ batch posterior
    def _fit_bayes(
        self,
        stats: NormalEquations,
        *,
        hyper: BayesHyper | None,
        prior_mean: Any,
        max_iter: int = 40,
        tol: float = 1e-2,
        stacklevel: int = 4,
    ) -> Self:
        trig = self.trig_statistics(stats)
        w0 = None
        if prior_mean is not None:
            w0 = self._trig_coefficients(self._prior_control_points(prior_mean).to(device=trig.gram.device))
        mean, cov, hyper, info = fit_posterior(
            trig, self.dof, hyper=hyper, prior_mean=w0, max_iter=max_iter, tolerance=tol, stacklevel=stacklevel
        )
        w0 = torch.zeros_like(mean) if w0 is None else w0
        self._store_posterior(mean, cov, hyper.noise, prior=(w0, prior_variances(hyper, mean)))
        self.fit_info_ = info
        return self

    def _store_posterior(
        self,
        mean: torch.Tensor,
        cov: torch.Tensor,
        noise: torch.Tensor | float,
        *,
        prior: tuple[torch.Tensor, torch.Tensor],
    ) -> None:
        """``prior = (w0 (P, out), variances (out, P))``: the diagonal Gaussian prior of this posterior."""
        for name in KERNEL_BUFFERS:  # a weight-space posterior replaces a function-space one
            if self._buffers.get(name) is not None:
                self._buffers[name] = None
        dt, dev = self.control_points.dtype, self.control_points.device
        # copies: RLS updates the posterior in place, and .to() returns the same tensor when nothing
        # changes, so a prior mean passed in as the posterior mean would move with it
        self.posterior_mean = mean.to(dtype=dt, device=dev, copy=True)
        self.posterior_cov = cov.to(dtype=dt, device=dev, copy=True)
        self.noise_std = torch.as_tensor(noise).to(dtype=dt, device=dev, copy=True)
        self.prior_mean = prior[0].to(dtype=dt, device=dev, copy=True)
        self.prior_var = prior[1].to(dtype=dt, device=dev, copy=True)
        self._set_from_trig(mean)

    @atomic
    def set_prior(self, hyper: BayesHyper, *, prior_mean: Any = None) -> Self:
        """Start a posterior from the prior alone (no data), e.g. for :meth:`partial_fit` with
        ``method="rls"``. ``prior_mean``: a KBM of the same size (default: the current control points
        if the model is fitted, else zero)."""
        hyper = hyper.to(torch.float64)
        p = self.n_parameters
        check_allocation(
            8 * self.out_features * p * p,
            what=f"the ({self.out_features}, {p}, {p}) prior covariance of a {self.dof}-joint KBM",
            device=self.control_points.device,
            advice="RLS needs the P x P covariance (dof <= 8 in practice): for few samples at high dof use "
            "fit(method='bayes', prior_mean=...) (the kernel route) or KernelKBM",
        )
        if (
            hyper.ratio.numel() != self.dof
            or hyper.scale.numel() != self.out_features
            or hyper.noise.numel() != self.out_features
        ):
            raise ValueError("hyper must have dof ratios and out_features scales and noises")
        if prior_mean is not None:
            w0 = self._trig_coefficients(self._prior_control_points(prior_mean))
        elif bool(self.fitted):
            w0 = self._trig_coefficients(self.control_points)
        else:
            w0 = torch.zeros(
                self.n_parameters, self.out_features, dtype=torch.float64, device=self.control_points.device
            )
        var = prior_variances(hyper, w0)
        self._store_posterior(w0, torch.diag_embed(var), hyper.noise, prior=(w0, var))
        return self

    # ------------------------------------------------------------------ prediction
    def _trig_rows(self, theta: torch.Tensor) -> torch.Tensor:
        return basis.tensor_product_rows(self._joint_features(theta))

    @atomic
    @torch.no_grad()
    def predict_std(self, theta: ArrayLike, *, include_noise: bool = True) -> torch.Tensor:
        """Predictive standard deviation per output, ``(..., dof) -> (..., out_features)``.

        Epistemic ``sqrt(t^T S_o t)`` from the posterior covariance, plus the observation noise when
        ``include_noise`` (the spread of a new *measurement*, not of the mean function).
        """
        if not self.has_posterior:
            raise RuntimeError("no posterior: fit with method='bayes' (or set_prior + partial_fit(method='rls')) first")
        flush_pending(self)  # an OnlineRLS's pending downdates of the covariance
        theta = self._theta(theta)
        flat = theta.reshape(-1, self.dof)
        if self._buffers.get("kernel_chol") is not None:
            return self._kernel_std(flat, include_noise).reshape(*theta.shape[:-1], self.out_features)
        cov, noise_std = self.posterior_cov, self.noise_std
        assert cov is not None and noise_std is not None  # stored together (has_posterior)

        def std(t: torch.Tensor) -> torch.Tensor:
            rows = self._trig_rows(t)  # (n, P)
            var = torch.einsum("np,opq,nq->no", rows, cov, rows).clamp_min(0)
            return (var + noise_std**2 if include_noise else var).sqrt()

        out = map_rows(
            std,
            flat,
            per_row=self.n_parameters * (self.out_features + 1),
            empty=flat.new_zeros(0, self.out_features),
            elements=self._chunk_elements(),
        )
        return out.reshape(*theta.shape[:-1], self.out_features)

    # ------------------------------------------------------------------ recursive update
    @torch.no_grad()
    def _partial_fit_rls(self, theta: torch.Tensor, x: torch.Tensor, forgetting: float) -> None:
        flush_pending(self)  # an OnlineRLS's pending downdates first
        if not self.has_posterior:
            raise RuntimeError(
                "partial_fit(method='rls') updates a posterior: fit(method='bayes') or set_prior(hyper) first"
            )
        if self._buffers.get("kernel_chol") is not None:
            raise RuntimeError(
                "partial_fit(method='rls') updates a P x P weight-space posterior, but this one is held in function "
                "space (the kernel route of fit(method='bayes'), taken for fewer samples than parameters): refit "
                "with fit(..., method='bayes', route='weight') where P x P fits in memory (dof <= 7), or use "
                "partial_fit(method='nlms')"
            )
        if not (0 < forgetting <= 1):
            raise ValueError(f"forgetting factor must lie in (0, 1], got {forgetting}")
        if forgetting < 1 and self.prior_var is None:
            raise RuntimeError(
                "partial_fit(method='rls', forgetting < 1) relaxes the posterior to its prior, but this "
                "posterior has none stored (a checkpoint from before priors were saved): call "
                "fit(method='bayes') or set_prior(hyper) again"
            )
        flat_t = theta.reshape(-1, self.dof)
        flat_x = x.reshape(-1, self.out_features)
        # stored together (has_posterior)
        assert self.posterior_mean is not None and self.posterior_cov is not None and self.noise_std is not None
        noise_var = self.noise_std**2
        for part in row_slices(flat_t.shape[0], self.n_parameters, elements=self._chunk_elements()):
            rls_sequence(
                self.posterior_mean,
                self.posterior_cov,
                self._trig_rows(flat_t[part]),
                flat_x[part],
                noise_var,
                forgetting,
                prior_mean=self.prior_mean,
                prior_var=self.prior_var,
            )
        self._set_from_trig(self.posterior_mean)
