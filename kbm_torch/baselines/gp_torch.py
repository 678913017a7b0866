"""Exact GP regression with GPyTorch: one independent ARD-RBF GP per output, trained as one batch.

Inputs and outputs are standardised (training mean / std). Each output ``k`` gets its own signal
variance, noise variance and one length scale per input column (ARD), fitted by Adam on the exact
log marginal likelihood. An exact GP costs ``O(n^3)``: above ``max_train`` samples the fit uses a
seeded random subset of ``max_train`` rows (say so when you report results). The hyperparameters are
optimised on the first ``n_hyper`` rows of that subset (each step factorises an ``n_hyper`` kernel
matrix per output), then the GP is conditioned on the whole subset. GPyTorch is imported
only inside :meth:`fit` (``pip install gpytorch``).
"""

from __future__ import annotations

import torch

from .base import BaselineRegressor, check_int, require

_FEATURE = "the GPyTorch GP baseline"


def _model_class(gpytorch):
    class _BatchExactGP(gpytorch.models.ExactGP):
        def __init__(self, x, y, likelihood, n_out):
            super().__init__(x, y, likelihood)
            shape = torch.Size([n_out])
            self.mean_module = gpytorch.means.ConstantMean(batch_shape=shape)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[-1], batch_shape=shape), batch_shape=shape
            )

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    return _BatchExactGP


class TorchGPRegressor(BaselineRegressor):
    """Exact GP (GPyTorch), ``(n, d) -> (n, out)``, independent outputs, registry-style name ``"gp_torch"``.

    Args:
        max_train: largest training set used exactly; above it a random subset of this size (>= 2).
        n_hyper: rows of the subset used to optimise the hyperparameters (>= 2; None: all).
        n_iter: Adam steps on the negative log marginal likelihood.
        lr: Adam step size.
        seed: for the subset and the optimiser.
        dtype: working dtype of the GP (float64 advised for the Cholesky factorisation).

    Attributes (after fit):
        n_train_: samples actually used.
        params_: length scales ``(out, d)`` (standardised input units), output scales, noises, final loss.
    """

    name = "gp_torch"

    def __init__(
        self,
        max_train: int = 2000,
        n_hyper: int | None = 500,
        n_iter: int = 100,
        lr: float = 0.1,
        seed: int = 0,
        dtype=torch.float64,
    ):
        super().__init__()
        self.max_train = check_int(max_train, "max_train", 2)
        self.n_hyper = None if n_hyper is None else check_int(n_hyper, "n_hyper", 2)
        self.n_iter = check_int(n_iter, "n_iter", 1)
        if not (isinstance(lr, (int, float)) and lr > 0):
            raise ValueError(f"expected lr > 0 (Adam step size), got {lr!r}")
        self.lr, self.seed, self.dtype = float(lr), check_int(seed, "seed", 0), dtype
        self.n_train_ = 0

    def min_samples(self, dof: int, out: int) -> int:
        return 3

    def _fit(self, x: torch.Tensor, y: torch.Tensor) -> None:
        gpytorch = require("gpytorch", _FEATURE)
        g = torch.Generator().manual_seed(self.seed)
        torch.manual_seed(self.seed)
        idx = torch.randperm(x.shape[0], generator=g)[: self.max_train].to(x.device)
        x, y = x[idx], y[idx]
        self.n_train_ = x.shape[0]
        x, y = x.to(self.dtype), y.to(self.dtype)
        self.x_mean, self.x_std = x.mean(0), x.std(0).clamp_min(1e-12)
        self.y_mean, self.y_std = y.mean(0), y.std(0).clamp_min(1e-12)
        xs = (x - self.x_mean) / self.x_std  # (n, d)
        ys = ((y - self.y_mean) / self.y_std).T.contiguous()  # (out, n)
        n_out = ys.shape[0]
        xb = xs.expand(n_out, *xs.shape)  # (out, n, d)
        m = xs.shape[0] if self.n_hyper is None else min(self.n_hyper, xs.shape[0])
        xh, yh = xb[:, :m], ys[:, :m]  # hyperparameter subset (the rows are already shuffled)
        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([n_out])).to(xs)
        self.model = _model_class(gpytorch)(xh, yh, self.likelihood, n_out).to(xs)
        self.model.train()
        self.likelihood.train()
        opt = torch.optim.Adam(self.model.parameters(), lr=self.lr)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self.model)
        with gpytorch.settings.max_cholesky_size(100_000):
            for _ in range(self.n_iter):
                opt.zero_grad()
                loss = -mll(self.model(xh), yh).sum()
                loss.backward()
                opt.step()
        self.model.set_train_data(xb, ys, strict=False)  # condition on the whole subset
        self.model.eval()
        self.likelihood.eval()
        self._xb_shape = (n_out, xs.shape[1])
        ker = self.model.covar_module
        self.params_ = {
            "n_train": self.n_train_,
            "n_hyper": m,
            "n_iter": self.n_iter,
            "lr": self.lr,
            "seed": self.seed,
            "lengthscales": ker.base_kernel.lengthscale.detach().squeeze(-2).tolist(),
            "outputscales": ker.outputscale.detach().tolist(),
            "noises": self.likelihood.noise.detach().squeeze(-1).tolist(),
            "final_neg_mll": float(loss.detach()) / n_out,
        }

    @torch.no_grad()
    def _predict(self, x: torch.Tensor) -> torch.Tensor:
        gpytorch = require("gpytorch", _FEATURE)
        xs = (x.to(device=self.x_mean.device, dtype=self.dtype) - self.x_mean) / self.x_std
        n_out = self._xb_shape[0]
        out = []
        with gpytorch.settings.max_cholesky_size(100_000), gpytorch.settings.fast_pred_var():
            for i in range(0, xs.shape[0], 4096):
                xb = xs[i : i + 4096].expand(n_out, -1, -1)
                out.append(self.model(xb).mean.T)  # (m, out)
        return torch.cat(out) * self.y_std + self.y_mean
