"""The KBM's function-space (kernel) route: LLMS, ridge and the Bayesian fit through ``n x n`` matrices.

Mixed into :class:`~kbm_torch.models.KBM`. With fewer samples than parameters (``n < P = 3**dof``: a
10-joint robot has 59,049 per output, a calibration a few hundred measurements) every fit of the
weights needs a ``P x P`` matrix (27.9 GB at 10 joints); the same fits through the samples' Gram
matrix need ``n x n``:

- LLMS / ridge (:func:`~kbm_torch.solvers.tensor_lstsq.kernel_lstsq`): the product kernel of the
  features in the coordinates the penalty acts on (or the preconditioned ones for the minimum-norm LLMS).
- Bayes (:func:`~kbm_torch.solvers.kernel_bayes.fit_kernel_posterior`): the GP with kernel
  ``s_o prod_j (1 + r_j cos(theta_j - theta'_j))`` (prismatic joints: ``1 + r_j (s s' + s^2 s'^2)``),
  which *is* the weight-space prior of :mod:`kbm_torch.solvers.bayes`; hyperparameters by evidence
  in ``O(n^3)`` per step.

The control points the duals stand for are accumulated in chunks (``O(n P out)`` time, no ``(n, P)``
matrix): the fitted model is an ordinary KBM (IK, subdivision, export, checkpoints). The Bayesian
posterior's covariance is kept in function space: the samples ``kernel_support (n, dof)``, the
Cholesky factors ``kernel_chol (out, n, n)`` of ``C_o = s_o K + noise_o^2 I``, ``kernel_ratio (dof,)``
and ``kernel_scale (out,)`` (buffers, saved in checkpoints), from which :meth:`predict_std` costs
``n`` kernel entries and a triangular solve per query.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from .. import basis
from .._chunks import map_rows
from ..solvers import BayesHyper, BayesInfo, TensorDesign
from ..solvers.kernel_bayes import KernelHyper, fit_kernel_posterior, harmonic_gram, predictive_variance
from ..solvers.product_kernel import harmonic_diagonal, harmonic_parts, weights_from_duals
from ..solvers.tensor_lstsq import kernel_lstsq, lstsq_coordinates

KERNEL_BUFFERS = ("kernel_support", "kernel_chol", "kernel_ratio", "kernel_scale")
ROUTES = ("auto", "weight", "kernel")

if TYPE_CHECKING:
    _ModuleBase = torch.nn.Module
else:
    _ModuleBase = object


class KernelRouteMixin(_ModuleBase):
    """Kernel-route fits and the function-space posterior of a KBM."""

    kernel_support: torch.Tensor | None
    kernel_chol: torch.Tensor | None
    kernel_ratio: torch.Tensor | None
    kernel_scale: torch.Tensor | None
    noise_std: torch.Tensor | None
    control_points: torch.Tensor
    matrices: torch.Tensor
    feature_map: torch.Tensor
    fitted: torch.Tensor
    dof: int
    out_features: int
    fit_info_: Any

    if TYPE_CHECKING:

        @property
        def n_parameters(self) -> int: ...

        def _joint_features(self, theta: torch.Tensor) -> torch.Tensor: ...

        def _design(self, theta: torch.Tensor, x: torch.Tensor, dtype: torch.dtype | None = None) -> TensorDesign: ...

        def _chunk_elements(self) -> int: ...

        def _clear_posterior(self) -> None: ...

        def _set_from_trig(self, w: torch.Tensor) -> None: ...

        def _trig_coefficients(self, control_points: torch.Tensor) -> torch.Tensor: ...

    @property
    def has_kernel_posterior(self) -> bool:
        """Whether the posterior is held in function space (a Bayesian fit of the kernel route)."""
        return self.kernel_chol is not None

    # ------------------------------------------------------------------ fits
    def _fit_kernel_lstsq(
        self, theta: torch.Tensor, x: torch.Tensor, ridge: float, ridge_space: str, stacklevel: int
    ) -> tuple[torch.Tensor, torch.Tensor, Any]:
        """``(v, coords, SolveInfo)`` of LLMS / ridge through the ``n x n`` kernel."""
        coords = lstsq_coordinates("lstsq", ridge, ridge_space, self.matrices.double(), self.feature_map.double())
        return kernel_lstsq(self._design(theta, x, torch.float64), coords, ridge=ridge, stacklevel=stacklevel + 1)

    @torch.no_grad()
    def _fit_kernel_bayes(
        self,
        theta: torch.Tensor,
        x: torch.Tensor,
        *,
        hyper: BayesHyper | None,
        cp0: torch.Tensor | None,
        max_iter: int = 40,
        tol: float = 1e-2,
        stacklevel: int,
    ) -> Any:
        flat_t = theta.reshape(-1, self.dof).double()
        flat_x = x.reshape(-1, self.out_features).double()
        feats = self._joint_features(flat_t)  # (n, dof, 3)
        w0 = None
        if cp0 is not None:
            w0 = self._trig_coefficients(cp0.to(flat_x))
            flat_x = flat_x - basis.contract(w0, feats)  # the residual of the prior mean
        khyper = None
        if hyper is not None:
            hyper = hyper.to(flat_x)
            if hyper.ratio.numel() != self.dof or hyper.scale.numel() != self.out_features:
                raise ValueError(
                    f"hyper must have {self.dof} ratios and {self.out_features} scales and noises, got "
                    f"{hyper.ratio.numel()}, {hyper.scale.numel()} and {hyper.noise.numel()}"
                )
            khyper = KernelHyper(hyper.ratio.reshape(-1, 1), hyper.scale.reshape(-1), hyper.noise.reshape(-1))
        parts = harmonic_parts(feats)
        mask = torch.ones(self.dof, 1, dtype=torch.bool, device=parts.device)
        post = fit_kernel_posterior(
            parts, mask, flat_x, hyper=khyper, max_iter=max_iter, tolerance=tol, stacklevel=stacklevel + 2
        )
        ratio = post.hyper.ratio[:, 0]
        weighted = feats * torch.stack((torch.ones_like(ratio), ratio, ratio), dim=-1)  # diag(1, r, r) per joint
        w = weights_from_duals(weighted, post.duals * post.hyper.scale, elements=self._chunk_elements())
        if w0 is not None:
            w = w + w0
        if not bool(torch.isfinite(w).all()):
            raise ValueError(
                "the kernel-route Bayesian fit gave non-finite coefficients: rescale the targets or pass hyper; "
                "the model is unchanged"
            )
        self._clear_posterior()
        self._set_from_trig(w)
        # float64 whatever the model's dtype: the predictive variance s k(t, t) - |L^-1 k|^2 cancels, and
        # the factor must belong to the samples it was computed from (n-sized buffers: cheap)
        dev = self.control_points.device
        self.kernel_support = flat_t.to(dtype=torch.float64, device=dev)
        self.kernel_chol = post.chol.to(dtype=torch.float64, device=dev)
        self.kernel_ratio = ratio.to(dtype=torch.float64, device=dev)
        self.kernel_scale = post.hyper.scale.to(dtype=torch.float64, device=dev)
        self.noise_std = post.hyper.noise.to(dtype=self.control_points.dtype, device=dev)
        info = post.info
        self.fit_info_ = BayesInfo(
            BayesHyper(ratio, post.hyper.scale, post.hyper.noise),
            info.log_evidence,
            info.optimised,
            info.history,
            status=info.status,
            n_iter=info.n_iter,
            route="kernel",
        )
        return self

    # ------------------------------------------------------------------ predictive spread
    def _kernel_std(self, flat: torch.Tensor, include_noise: bool) -> torch.Tensor:
        support, chol, ratio, scale, noise = (
            self.kernel_support,
            self.kernel_chol,
            self.kernel_ratio,
            self.kernel_scale,
            self.noise_std,
        )
        assert support is not None and chol is not None and ratio is not None and scale is not None
        assert noise is not None
        flat64 = flat.double()  # computed in float64 (see _fit_kernel_bayes), returned in theta's dtype
        fs = self._joint_features(support.to(flat64))
        mask = torch.ones(self.dof, 1, dtype=torch.bool, device=flat.device)
        r = ratio.to(flat64)[:, None]

        def std(t: torch.Tensor) -> torch.Tensor:
            ft = self._joint_features(t)
            cross = harmonic_gram(harmonic_parts(fs, ft), r, mask)  # (n, m)
            diag = harmonic_diagonal(ft, r, mask)  # (m,) k_r(t, t)
            var = predictive_variance(cross, diag, chol.to(flat64), scale.to(flat64))
            return (var + noise.to(flat64) ** 2 if include_noise else var).sqrt()

        n = support.shape[0]
        out = map_rows(
            std,
            flat64,
            per_row=n * (self.dof + 2 * self.out_features + 2),
            empty=flat64.new_zeros(0, self.out_features),
            elements=self._chunk_elements(),
        )
        return out.to(flat.dtype)
