"""Bayesian KBM: Gaussian prior on the trigonometric coefficients, posterior, evidence, RLS.

Mixed into :class:`~kbm_torch.models.KBM`. The coefficients ``w`` of ``t(theta) = kron_j (1, cos, sin)``
(the KBM's control points are ``C = kron_j A_j^-T w``) get the prior ``N(w0, s_o S)``,
``S = kron_j diag(1, r_j, r_j)``: a GP with kernel ``s_o prod_j (1 + r_j cos(theta_j - theta'_j))``, computed
in weight space from the streaming normal equations. See :mod:`kbm_torch.solvers.bayes`.
"""
from __future__ import annotations

import torch

from .. import basis
from ..solvers import NormalEquations, kron_transformed
from ..solvers.bayes import BayesHyper, BayesInfo, log_evidence, optimise_evidence, posterior, prior_shape, residual_statistics
from ..solvers.rls import rls_sequence

POSTERIOR_BUFFERS = ("posterior_mean", "posterior_cov", "noise_std")


class BayesMixin:
    """Bayesian fit, predictive standard deviation and recursive (Kalman) updates."""

    def _init_posterior(self) -> None:
        for name in POSTERIOR_BUFFERS:
            self.register_buffer(name, None)

    def _clear_posterior(self) -> None:
        for name in POSTERIOR_BUFFERS:
            setattr(self, name, None)

    @property
    def has_posterior(self) -> bool:
        return self.posterior_cov is not None

    def _prepare_posterior_load(self, state_dict, prefix) -> None:
        """Make the optional posterior buffers match a checkpoint before it is loaded."""
        shapes = {
            "posterior_mean": (self.n_parameters, self.out_features),
            "posterior_cov": (self.out_features, self.n_parameters, self.n_parameters),
            "noise_std": (self.out_features,),
        }
        present = [prefix + n in state_dict for n in POSTERIOR_BUFFERS]
        if any(present) and not all(present):
            raise ValueError("corrupt checkpoint: it holds only part of a KBM posterior " + str(POSTERIOR_BUFFERS))
        for name in POSTERIOR_BUFFERS:
            key = prefix + name
            if key in state_dict:
                t = state_dict[key]
                if not isinstance(t, torch.Tensor) or tuple(t.shape) != shapes[name]:
                    raise ValueError(f"corrupt checkpoint: {name} has shape {getattr(t, 'shape', None)}, expected {shapes[name]}")
                if getattr(self, name) is None:
                    setattr(self, name, torch.empty(shapes[name], dtype=self.control_points.dtype, device=self.control_points.device))
            else:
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
        """Statistics of the plain ``(1, cos, sin)`` features from those accumulated by :meth:`fit_statistics`."""
        return kron_transformed(stats, torch.linalg.inv(self.feature_map.to(stats.gram)))

    # ------------------------------------------------------------------ batch posterior
    def _fit_bayes(self, stats: NormalEquations, *, hyper: BayesHyper | None, prior_mean) -> "BayesMixin":
        trig = self.trig_statistics(stats)
        w0 = None
        if prior_mean is not None:
            cp0 = prior_mean.control_points if hasattr(prior_mean, "control_points") else torch.as_tensor(prior_mean)
            if tuple(cp0.shape) != (self.n_parameters, self.out_features):
                raise ValueError(
                    f"prior_mean must be a KBM of the same size or control points of shape "
                    f"({self.n_parameters}, {self.out_features}), got {tuple(cp0.shape)}"
                )
            w0 = self._trig_coefficients(cp0.to(device=trig.gram.device))
            trig = residual_statistics(trig, w0)
        if hyper is None:
            hyper, info = optimise_evidence(trig, self.dof)
        else:
            hyper = hyper.to(trig.gram)
            with torch.no_grad():
                info = BayesInfo(hyper, log_evidence(trig, hyper), False)
        with torch.no_grad():
            mean, cov = posterior(trig, hyper)
        if w0 is not None:
            mean = mean + w0
        self._store_posterior(mean, cov, hyper.noise)
        self.fit_info_ = info
        return self

    def _store_posterior(self, mean, cov, noise) -> None:
        dt, dev = self.control_points.dtype, self.control_points.device
        self.posterior_mean = mean.to(dtype=dt, device=dev)
        self.posterior_cov = cov.to(dtype=dt, device=dev)
        self.noise_std = torch.as_tensor(noise).to(dtype=dt, device=dev)
        self._set_from_trig(mean)

    def set_prior(self, hyper: BayesHyper, *, prior_mean=None) -> "BayesMixin":
        """Start a posterior from the prior alone (no data), e.g. for :meth:`partial_fit` with
        ``method="rls"``. ``prior_mean``: a KBM of the same size (default: the current control points
        if the model is fitted, else zero)."""
        hyper = hyper.to(torch.float64)
        if hyper.ratio.numel() != self.dof or hyper.scale.numel() != self.out_features or hyper.noise.numel() != self.out_features:
            raise ValueError("hyper must have dof ratios and out_features scales and noises")
        if prior_mean is not None:
            w0 = self._trig_coefficients(prior_mean.control_points)
        elif bool(self.fitted):
            w0 = self._trig_coefficients(self.control_points)
        else:
            w0 = torch.zeros(self.n_parameters, self.out_features, dtype=torch.float64, device=self.control_points.device)
        shape = prior_shape(hyper.ratio.to(w0))
        cov = hyper.scale.to(w0)[:, None, None] * torch.diag(shape)[None]
        self._store_posterior(w0, cov, hyper.noise)
        return self

    # ------------------------------------------------------------------ prediction
    def _trig_rows(self, theta: torch.Tensor) -> torch.Tensor:
        return basis.tensor_product_rows(basis.trig_features(theta))

    @torch.no_grad()
    def predict_std(self, theta, *, include_noise: bool = True) -> torch.Tensor:
        """Predictive standard deviation per output, ``(..., dof) -> (..., out_features)``.

        Epistemic ``sqrt(t^T S_o t)`` from the posterior covariance, plus the observation noise when
        ``include_noise`` (the spread of a new *measurement*, not of the mean function).
        """
        if not self.has_posterior:
            raise RuntimeError(
                "no posterior: fit with method='bayes' (or set_prior + partial_fit(method='rls')) first"
            )
        theta = self._theta(theta)
        flat = theta.reshape(-1, self.dof)
        step = self._chunk_rows(self.n_parameters * (self.out_features + 1))
        parts = []
        for i in range(0, flat.shape[0], step):
            rows = self._trig_rows(flat[i : i + step])  # (n, P)
            var = torch.einsum("np,opq,nq->no", rows, self.posterior_cov, rows).clamp_min(0)
            if include_noise:
                var = var + self.noise_std**2
            parts.append(var.sqrt())
        std = torch.cat(parts) if parts else flat.new_zeros(0, self.out_features)
        return std.reshape(*theta.shape[:-1], self.out_features)

    # ------------------------------------------------------------------ recursive update
    @torch.no_grad()
    def _partial_fit_rls(self, theta: torch.Tensor, x: torch.Tensor, forgetting: float) -> None:
        if not self.has_posterior:
            raise RuntimeError(
                "partial_fit(method='rls') updates a posterior: fit(method='bayes') or set_prior(hyper) first"
            )
        flat_t = theta.reshape(-1, self.dof)
        flat_x = x.reshape(-1, self.out_features)
        noise_var = self.noise_std**2
        step = self._chunk_rows(self.n_parameters)
        for i in range(0, flat_t.shape[0], step):
            rows = self._trig_rows(flat_t[i : i + step])
            rls_sequence(self.posterior_mean, self.posterior_cov, rows, flat_x[i : i + step], noise_var, forgetting)
        self._set_from_trig(self.posterior_mean)
