"""Gaussian mixture regression (GMR, the ``gmr`` package): a joint GMM over (theta, x), conditioned on theta.

GMR (Calinon et al.; used for sensorimotor maps since Ghahramani and Jordan 1994) fits a Gaussian
mixture with full covariances to the joint vectors ``z = (theta, x)`` and predicts the conditional
mean ``E[x | theta] = sum_k h_k(theta) (mu_x,k + S_xt,k S_tt,k^-1 (theta - mu_t,k))``: a soft blend of
local linear models, with the responsibilities ``h_k`` of the marginal GMM over theta. The
conditioning is ``gmr.GMM.predict``.

The number of components is chosen on a seeded validation split: each candidate (default 1..64,
about sqrt(2)-spaced) is fitted on the training part and scored by the validation MSE of its
predictions; candidates with fewer than ``min_samples_per_component`` training samples per component
(default: the number of free parameters of one full-covariance Gaussian, ``D + D (D + 1) / 2`` for
``D = dof + out``) are skipped. The smallest candidate within ``tie_tolerance`` of the best score
wins, and the mixture is refitted on all samples with that many components.

EM on standardised ``z``. ``em="sklearn"`` (default) runs scikit-learn's ``GaussianMixture`` (k-means
initialisation, ``n_init`` starts) with ``reg_covar`` added to every covariance diagonal; this is the
regularisation that keeps EM alive on small or degenerate data (a noise-free ``x`` is a deterministic
function of theta, so a component's covariance is nearly singular). The fitted priors, means and
covariances are handed to ``gmr.GMM``. ``em="gmr"`` runs gmr 2.0's own EM instead
(``GMM.from_samples`` with k-means++ initialisation and ``oracle_approximating_shrinkage=True``):
gmr 2.0.3 has no ``reg_covar`` option, only this OAS shrinkage towards a scaled identity, which
keeps the covariances positive definite but biases the local regressions on small components.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .base import BaselineRegressor, check_choice, check_fraction, check_int, plain, require, validation_split

DEFAULT_CANDIDATES = (1, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64)
EM_ENGINES = ("sklearn", "gmr")


class GMRRegressor(BaselineRegressor):
    """Gaussian mixture regression with validated number of components, registry name ``"gmr"``.

    Args:
        n_components: a fixed number of components, or None to choose from ``candidates``.
        candidates: numbers of components to try when ``n_components`` is None.
        val_fraction: share of the samples held out to choose the number of components.
        min_samples_per_component: fewest training samples per component; None: ``D + D(D+1)/2``.
        tie_tolerance: the smallest candidate whose validation MSE is within ``(1 + tie_tolerance)``
            of the best is chosen (fewer components when the difference is noise).
        em: ``"sklearn"`` or ``"gmr"`` (see the module docstring).
        reg_covar: added to the covariance diagonals of the standardised data (``em="sklearn"``).
        n_init: EM starts per fit (``em="sklearn"``); the best likelihood is kept.
        max_iter: EM iterations.
        seed: seeds the split and EM.

    Attributes (after fit):
        gmm_: the fitted ``gmr.GMM`` (standardised coordinates).
        validation_mse_: ``{n_components: validation MSE}`` of the candidates tried (x units squared).
    """

    name = "gmr"

    def __init__(
        self,
        n_components: int | None = None,
        candidates=DEFAULT_CANDIDATES,
        val_fraction: float = 0.2,
        min_samples_per_component: int | None = None,
        tie_tolerance: float = 0.02,
        em: str = "sklearn",
        reg_covar: float = 1e-6,
        n_init: int = 2,
        max_iter: int = 500,
        seed: int = 0,
    ):
        super().__init__()
        self.n_components = None if n_components is None else check_int(n_components, "n_components", 1)
        cands = tuple(candidates)
        if not cands or any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in cands):
            raise ValueError(f"expected candidates as a non-empty list of ints >= 1, got {candidates!r}")
        self.candidates = tuple(sorted(set(cands)))
        self.val_fraction = check_fraction(val_fraction, "val_fraction")
        self.min_samples_per_component = (
            None
            if min_samples_per_component is None
            else check_int(min_samples_per_component, "min_samples_per_component", 1)
        )
        if not (isinstance(tie_tolerance, (int, float)) and tie_tolerance >= 0):
            raise ValueError(f"expected tie_tolerance >= 0, got {tie_tolerance!r}")
        self.tie_tolerance = float(tie_tolerance)
        self.em = check_choice(em, EM_ENGINES, "em")
        if not (isinstance(reg_covar, (int, float)) and reg_covar >= 0):
            raise ValueError(f"expected reg_covar >= 0, got {reg_covar!r}")
        self.reg_covar = float(reg_covar)
        self.n_init = check_int(n_init, "n_init", 1)
        self.max_iter = check_int(max_iter, "max_iter", 1)
        self.seed = check_int(seed, "seed", 0)
        self.validation_mse_: dict[int, float] = {}

    def per_component(self, dof: int, out: int) -> int:
        """Fewest training samples per component (free parameters of one full Gaussian by default)."""
        if self.min_samples_per_component is not None:
            return self.min_samples_per_component
        d = dof + out
        return d + d * (d + 1) // 2

    def min_samples(self, dof: int, out: int) -> int:
        k = self.n_components or 1
        if self.n_components is not None:
            return max(2, k * self.per_component(dof, out))
        # the smallest candidate must fit on the training part of the split
        need = min(self.candidates) * self.per_component(dof, out)
        return max(2, math.ceil(need / (1.0 - self.val_fraction)) + 1)

    # ------------------------------------------------------------------ fit
    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:
        gmr = require("gmr", "the GMR baseline (gmr package)")
        z = torch.cat((theta, x), dim=1).detach().cpu().double().numpy()  # (n, dof + out)
        self.z_mean_ = z.mean(0)
        self.z_std_ = np.maximum(z.std(0), 1e-12)
        zs = (z - self.z_mean_) / self.z_std_
        dof = theta.shape[1]
        self.validation_mse_ = {}
        if self.n_components is None:
            train, val = (i.numpy() for i in validation_split(zs.shape[0], self.val_fraction, self.seed))
            cap = len(train) // self.per_component(dof, self.out_)
            tried = [k for k in self.candidates if k <= cap]
            for k in tried:
                gmm = self._em(gmr, zs[train], k)
                pred = self._condition(gmm, zs[val, :dof])
                err = (pred - z[val, dof:]) ** 2
                self.validation_mse_[k] = float(err.mean())
            best = min(self.validation_mse_.values())
            chosen = min(k for k, v in self.validation_mse_.items() if v <= best * (1.0 + self.tie_tolerance))
        else:
            chosen, cap = self.n_components, None
        self.gmm_ = self._em(gmr, zs, chosen)
        self.params_ = {
            "n_components": chosen,
            "selected": self.n_components is None,
            "validation_mse": dict(self.validation_mse_),
            "max_components_by_samples": cap,
            "em": self.em,
            "reg_covar": self.reg_covar if self.em == "sklearn" else None,
            "n_init": self.n_init if self.em == "sklearn" else 1,
            "seed": self.seed,
            "priors": plain(self.gmm_.priors),
        }

    def _em(self, gmr, zs: np.ndarray, k: int):
        if self.em == "sklearn":
            mixture = require("sklearn.mixture", "the GMR baseline (scikit-learn GaussianMixture EM)")
            gm = mixture.GaussianMixture(
                n_components=k,
                covariance_type="full",
                reg_covar=self.reg_covar,
                n_init=self.n_init,
                max_iter=self.max_iter,
                init_params="kmeans",
                random_state=self.seed,
            ).fit(zs)
            return gmr.GMM(k, priors=gm.weights_, means=gm.means_, covariances=gm.covariances_, random_state=self.seed)
        gmm = gmr.GMM(k, random_state=self.seed)
        return gmm.from_samples(zs, n_iter=self.max_iter, init_params="kmeans++", oracle_approximating_shrinkage=True)

    def _condition(self, gmm, ts: np.ndarray) -> np.ndarray:
        """Conditional mean in x units from standardised joint angles ``(n, dof)``."""
        dof = ts.shape[1]
        ys = gmm.predict(np.arange(dof), ts)  # (n, out), standardised
        return ys * self.z_std_[dof:] + self.z_mean_[dof:]

    def _predict(self, theta: torch.Tensor) -> torch.Tensor:
        t = theta.detach().cpu().double().numpy()
        ts = (t - self.z_mean_[: self.dof_]) / self.z_std_[: self.dof_]
        step = 8192
        parts = [self._condition(self.gmm_, ts[i : i + step]) for i in range(0, ts.shape[0], step)]
        return torch.from_numpy(np.concatenate(parts))
