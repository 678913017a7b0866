"""Exact Gaussian-process regression (scikit-learn), the standard non-parametric baseline.

Kernel ``ConstantKernel * RBF(length_scale=ones(dof)) + WhiteKernel``: one ARD length scale per joint,
a signal variance and a noise variance, all chosen by maximising the log marginal likelihood
(L-BFGS-B, ``n_restarts_optimizer`` extra random starts). The joint angles are standardised
(training mean / std per joint) so that the initial length scales of 1 and the bounds are
relative to the spread of the data; ``normalize_y`` standardises each output. All outputs share one
kernel (scikit-learn sums their log marginal likelihoods), as in the KBM, where all outputs share
one basis.

An exact GP stores and factorises the ``n x n`` kernel matrix: ``O(n^3)`` time, ``O(n^2)`` memory.
Above ``max_samples`` (default 5000) :meth:`GPRegressor.fit` refuses, unless ``subsample=True``, which
fits on a seeded random subset of ``max_samples`` samples and warns.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from .base import BaselineRegressor, check_int, plain, require

_FEATURE = "the GP baseline (scikit-learn GaussianProcessRegressor)"


class GPRegressor(BaselineRegressor):
    """scikit-learn ``GaussianProcessRegressor`` with an ARD RBF + white-noise kernel, name ``"gp"``.

    Args:
        n_restarts_optimizer: extra random restarts of the marginal-likelihood optimiser (>= 0).
        max_samples: largest training set fitted exactly (>= 2).
        subsample: above ``max_samples``, fit a random subset (with a warning) instead of raising.
        constant_bounds: bounds of the signal variance (of the standardised outputs).
        length_scale_bounds: bounds of the length scales (in standardised joint units).
        noise_bounds: bounds of the noise variance (of the standardised outputs); the small lower
            bound lets noise-free data be interpolated.
        alpha: jitter added to the kernel diagonal (scikit-learn's ``alpha``).
        seed: seeds the optimiser restarts and the subset.

    Attributes (after fit):
        gp_: the fitted ``sklearn.gaussian_process.GaussianProcessRegressor``.
        params_: learned kernel hyperparameters (length scales also in radians), log marginal
            likelihood, number of training samples, optimiser warnings.
    """

    name = "gp"

    def __init__(
        self,
        n_restarts_optimizer: int = 2,
        max_samples: int = 5000,
        subsample: bool = False,
        constant_bounds=(1e-3, 1e3),
        length_scale_bounds=(1e-2, 1e3),
        noise_bounds=(1e-10, 1.0),
        alpha: float = 1e-10,
        seed: int = 0,
    ):
        super().__init__()
        self.n_restarts_optimizer = check_int(n_restarts_optimizer, "n_restarts_optimizer", 0)
        self.max_samples = check_int(max_samples, "max_samples", 2)
        self.subsample = bool(subsample)
        self.constant_bounds = _bounds(constant_bounds, "constant_bounds")
        self.length_scale_bounds = _bounds(length_scale_bounds, "length_scale_bounds")
        self.noise_bounds = _bounds(noise_bounds, "noise_bounds")
        if not (isinstance(alpha, (int, float)) and alpha >= 0):
            raise ValueError(f"expected alpha >= 0 (kernel jitter), got {alpha!r}")
        self.alpha = float(alpha)
        self.seed = check_int(seed, "seed", 0)

    def kernel(self, dof: int):
        """The initial scikit-learn kernel for ``dof`` joints (hyperparameters before the fit)."""
        kernels = require("sklearn.gaussian_process.kernels", _FEATURE)
        return kernels.ConstantKernel(1.0, self.constant_bounds) * kernels.RBF(
            np.ones(dof), self.length_scale_bounds
        ) + kernels.WhiteKernel(1e-2, self.noise_bounds)

    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:
        gaussian_process = require("sklearn.gaussian_process", _FEATURE)
        exceptions = require("sklearn.exceptions", _FEATURE)
        n = theta.shape[0]
        subsampled = False
        if n > self.max_samples:
            if not self.subsample:
                raise ValueError(
                    f"exact GP regression is O(n^3) in time and O(n^2) in memory; got n = {n} samples "
                    f"> max_samples = {self.max_samples}. Raise max_samples (expect minutes to hours), or "
                    "pass subsample=True to fit a random subset of max_samples samples"
                )
            g = torch.Generator().manual_seed(self.seed)
            keep = torch.randperm(n, generator=g)[: self.max_samples].to(theta.device)
            warnings.warn(
                f"GP: fitting a random subset of {self.max_samples} of the {n} samples (subsample=True)",
                UserWarning,
                stacklevel=3,
            )
            theta, x = theta[keep], x[keep]
            subsampled = True
        t = theta.detach().cpu().double().numpy()
        y = x.detach().cpu().double().numpy()
        self.t_mean_ = t.mean(0)
        self.t_std_ = np.maximum(t.std(0), 1e-12)
        self.gp_ = gaussian_process.GaussianProcessRegressor(
            kernel=self.kernel(t.shape[1]),
            alpha=self.alpha,
            normalize_y=True,
            n_restarts_optimizer=self.n_restarts_optimizer,
            random_state=self.seed,
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            self.gp_.fit(self._standardise(t), y)
        messages = []
        for w in caught:
            msg = str(w.message)
            messages.append(msg)
            if not issubclass(w.category, exceptions.ConvergenceWarning) or "bound" not in msg:
                # a hyperparameter at its bound (e.g. the noise of noise-free data) is expected and
                # only recorded; anything else (an optimiser failure) is passed on
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        k = self.gp_.kernel_
        length = np.atleast_1d(k.k1.k2.length_scale)
        self.params_ = {
            "kernel": str(k),
            "constant_value": float(k.k1.k1.constant_value),
            "length_scale_standardised": plain(length),
            "length_scale_rad": plain(length * self.t_std_),
            "noise_level_standardised": float(k.k2.noise_level),
            "log_marginal_likelihood": float(self.gp_.log_marginal_likelihood_value_),
            "n_restarts_optimizer": self.n_restarts_optimizer,
            "n_train": int(t.shape[0]),
            "subsampled": subsampled,
            "optimizer_warnings": messages,
        }

    def _standardise(self, t: np.ndarray) -> np.ndarray:
        return (t - self.t_mean_) / self.t_std_

    def _sk_predict(self, theta: torch.Tensor, return_std: bool):
        t = self._standardise(theta.detach().cpu().double().numpy())
        step = 2048  # bounds the (rows, n_train) cross-kernel
        means, stds = [], []
        for i in range(0, t.shape[0], step):
            if return_std:
                m, s = self.gp_.predict(t[i : i + step], return_std=True)
                stds.append(np.asarray(s).reshape(m.shape[0], -1))
            else:
                m = self.gp_.predict(t[i : i + step])
            means.append(np.asarray(m).reshape(-1, self.out_))
        mean = torch.from_numpy(np.concatenate(means))
        if not return_std:
            return mean, None
        std = torch.from_numpy(np.concatenate(stds))
        return mean, std.expand_as(mean) if std.shape[1] == 1 else std

    def _predict(self, theta: torch.Tensor) -> torch.Tensor:
        return self._sk_predict(theta, False)[0]

    def predict(self, theta, return_std: bool = False):
        """Posterior mean ``(..., out)``; with ``return_std`` also the predictive std ``(..., out)``.

        The std includes the learned observation noise (the WhiteKernel is part of the kernel) and
        is in output units (scikit-learn undoes ``normalize_y``). Both follow the dtype and device
        of ``theta``.
        """
        if not return_std:
            return super().predict(theta)
        theta = self._check_predict_input(theta)
        flat = theta.reshape(-1, self.dof_)
        shape = (*theta.shape[:-1], self.out_)
        if flat.shape[0] == 0:
            empty = flat.new_zeros(shape)
            return empty, empty.clone()
        mean, std = self._sk_predict(flat, True)
        kw = dict(dtype=theta.dtype, device=theta.device)
        return mean.to(**kw).reshape(shape), std.to(**kw).reshape(shape)


def _bounds(value, name: str) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"expected {name} as a pair (low, high) of positive numbers, got {value!r}") from None
    if not (0 < low < high < float("inf")):
        raise ValueError(f"expected {name} with 0 < low < high < inf, got {value!r}")
    return low, high
