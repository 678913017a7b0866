"""Gaussian learning of a kinematics decomposition's parts from end-effector poses: an extended
Kalman filter (one update per sample) and the MAP refit by Gauss-Newton over all samples seen.

Experiment-local (``reaching``): a candidate for :mod:`kbm_torch.decomposition`, kept here while the
library's concurrent learner is NLMS (thesis Alg. 16). The composite ``n_1 ... n_m`` is bilinear in
the parts, so the Kalman / RLS update of :class:`~kbm_torch.models.KBM` does not apply to it as it
stands; linearised at the current parts it does, jointly over every learning part and output.

Unknowns: the trigonometric coefficients ``w_i (P_i, 12)`` of each learning part i (its raw features
``f_i(theta_i) = w_i^T t_i(theta_i)``, ``t_i = kron_j (1, cos, sin)``), with the Bayesian KBM's
prior (:mod:`kbm_torch.models._bayes`) centred on the part's current control points:
``w_i ~ N(w_i0, s kron_j diag(1, r, r))``, ``s = sigma^2 / (1 + r)^d_i``, so that the prior standard
deviation of every output of the part is ``sigma`` at every ``theta``. Measurement: the 12 features
of the pose, ``y = [R | p]`` rows, with noise std ``noise`` per feature, predicted by the product of
the parts' *unprojected* ``[F_i; 0 0 0 1]`` inside their gauge, ``prefix_i L_i F_i R_i suffix_i``,
which is linear in ``w_i``:

    d y[a, b] / d w_i[p, (k, l)] = t_i[p] (prefix_i L_i)[a, k] (R_i suffix_i)[l, b].

The unprojected product has the decomposition's constant-offset ambiguity (eq. 5.15) for any
invertible linear ``M``, not only rigid ones: ``n_1 M^-1, M n_2`` fit the data equally, and the prior
alone decides ``M``. The model's parts are projected onto SO(3) before composing, so a non-rigid
``M`` costs accuracy (measured: 0.37 mm where the unprojected product is within 0.002 mm). After each
update, when every part learns, :meth:`rigidify` therefore moves the parts to the rigid member of
their family, which changes no prediction of the unprojected product.
"""

from __future__ import annotations

import torch

from kbm_torch import basis
from kbm_torch.transforms import pose_to_features

FEATURES = 12


def _homogeneous(features: torch.Tensor) -> torch.Tensor:
    """``(n, 12)`` rows of ``[F | p]`` -> ``(n, 4, 4)`` with the bottom row ``(0, 0, 0, 1)``, no projection."""
    n = features.shape[0]
    bottom = torch.zeros(n, 1, 4, dtype=features.dtype, device=features.device)
    bottom[:, 0, 3] = 1
    return torch.cat((features.reshape(n, 3, 4), bottom), dim=1)


class CompositeGaussian:
    """EKF / MAP (Gauss-Newton) learner of the parts of a :class:`~kbm_torch.decomposition.ComposedKBM`.

    Args:
        model: the decomposition (fitted: e.g. ``fit_independent`` on the nominal robot); its learning
            parts must be KBMs. Their control points are overwritten after every update.
        parts: indices of the learning parts (None: all).
        sigma: prior standard deviation of each output of a learning part (m for positions, unitless
            for rotation entries) around its current value.
        ratio: ``r``, the prior variance of a joint's (cos, sin) coefficients relative to its constant.
        noise: ``(12,)`` or scalar observation noise standard deviation per pose feature.

    Attributes:
        x: the stacked coefficients ``(sum_i P_i * 12,)``; x0 its prior mean; cov the EKF covariance.
        thetas, features: the samples seen (for :meth:`refit`).
    """

    def __init__(self, model, parts=None, *, sigma: float = 0.1, ratio: float = 1.0, noise=1e-4):
        self.model = model
        m = model.n_parts
        eye = torch.eye(4, dtype=model.gauge_left.dtype, device=model.gauge_left.device)
        if not (
            torch.equal(model.gauge_left, eye.expand_as(model.gauge_left))
            and torch.equal(model.gauge_right, eye.expand_as(model.gauge_right))
        ):
            raise ValueError(
                "CompositeGaussian needs the identity gauge (as after fit_independent): call model.reset_gauge()"
            )
        self.parts = tuple(range(m)) if parts is None else tuple(p % m for p in parts)
        ref = model.reference
        self.blocks, coeffs, variances, start = [], [], [], 0
        for i in self.parts:
            part, d = model.parts[i], model.splits[i]
            w = basis.kron_apply(part.matrices.double().transpose(-1, -2), part.control_points.double())  # (P, 12)
            r = torch.full((d,), float(ratio), dtype=torch.float64, device=ref.device)
            shape = basis.tensor_product_rows(torch.stack((torch.ones_like(r), r, r), dim=-1)[None])[0]  # (P,)
            var = sigma**2 / (1 + ratio) ** d * shape  # prior variance of w[p, o], the same for every output o
            self.blocks.append((i, slice(start, start + w.numel()), w.shape[0]))
            start += w.numel()
            coeffs.append(w.reshape(-1))
            variances.append(var[:, None].expand(-1, FEATURES).reshape(-1))
        self.x0 = torch.cat(coeffs)
        self.x = self.x0.clone()
        self.prior_var = torch.cat(variances)
        self.cov = torch.diag(self.prior_var)
        self.noise_var = torch.as_tensor(noise, dtype=torch.float64, device=ref.device).expand(FEATURES) ** 2
        self.thetas: list[torch.Tensor] = []
        self.features: list[torch.Tensor] = []

    # ------------------------------------------------------------------ model <-> coefficients
    @torch.no_grad()
    def _write(self) -> None:
        for i, sl, p in self.blocks:
            part = self.model.parts[i]
            to_cp = torch.linalg.inv(part.matrices.double()).transpose(-1, -2)
            part.control_points.copy_(basis.kron_apply(to_cp, self.x[sl].reshape(p, FEATURES)).to(part.control_points))

    def predict_and_jacobian(self, theta: torch.Tensor):
        """Predicted features ``(n, 12)`` at ``theta (n, dof)`` and, per learning part, its trig rows
        ``t_i (n, P_i)`` and the output map ``G_i (n, 12, 12)`` (outputs x the part's features): the
        Jacobian block is ``t_i[p] G_i[o, f]`` for coefficient ``w_i[p, f]``."""
        model = self.model
        theta = theta.double()
        eff = []
        for i, (part, sl) in enumerate(zip(model.parts, model.slices)):
            raw = part.predict(theta[:, sl])  # (n, 12), unprojected
            eff.append(model.gauge_left[i] @ _homogeneous(raw) @ model.gauge_right[i])
        eye = torch.eye(4, dtype=theta.dtype, device=theta.device).expand(theta.shape[0], 4, 4)
        prefix, acc = [], eye
        for e in eff:
            prefix.append(acc)
            acc = acc @ e
        pred = acc[:, :3].reshape(-1, FEATURES)
        suffix, acc = [None] * len(eff), eye
        for i in range(len(eff) - 1, -1, -1):
            suffix[i] = acc
            acc = eff[i] @ acc
        terms = []
        for i, _, _ in self.blocks:
            left = (prefix[i] @ model.gauge_left[i])[:, :3, :3]  # (n, 3, 3): output row a <- feature row k
            right = model.gauge_right[i] @ suffix[i]  # (n, 4, 4): feature column l -> output column b
            g = torch.einsum("nak,nlb->nabkl", left, right).reshape(-1, FEATURES, FEATURES)
            t = basis.tensor_product_rows(basis.trig_features(theta[:, model.slices[i]]))  # (n, P_i)
            terms.append((t, g))
        return pred, terms

    # ------------------------------------------------------------------ learning
    def observe(self, theta: torch.Tensor, pose: torch.Tensor) -> None:
        """Store a sample ``theta (dof,)``, ``pose (4, 4)`` for :meth:`refit`."""
        self.thetas.append(theta.detach().double().reshape(-1))
        self.features.append(pose_to_features(pose.detach().double()))

    @torch.no_grad()
    def ekf_update(self, theta: torch.Tensor, pose: torch.Tensor) -> None:
        """One extended-Kalman step with the sample ``theta (dof,)``, ``pose (4, 4)``, linearised at
        the current parts (for linear measurements, the RLS update of the Bayesian KBM)."""
        self.observe(theta, pose)
        pred, terms = self.predict_and_jacobian(theta.reshape(1, -1))
        h = torch.cat(
            [(t[0][None, :, None] * g[0][:, None, :]).reshape(FEATURES, -1) for t, g in terms], dim=1
        )  # (12, nx)
        ph = self.cov @ h.T  # (nx, 12)
        s = h @ ph + torch.diag(self.noise_var)
        gain = torch.linalg.solve(s, ph.T).T  # (nx, 12)
        self.x = self.x + gain @ (self.features[-1] - pred[0])
        self.cov = self.cov - gain @ ph.T
        self.cov = 0.5 * (self.cov + self.cov.T)
        self.rigidify(transform_cov=True)
        self._write()

    @torch.no_grad()
    def rigidify(self, *, transform_cov: bool = False) -> None:
        """Make the parts' rotation blocks rigid without changing the unprojected product: from the
        last part to the second, ``S = mean F_i F_i^T`` over the part's 3-node grid, ``M = S^-1/2``,
        ``F_i <- M F_i`` and the part before ``<- n_{i-1} diag(M^-1, 1)`` (only when every part learns)."""
        m = self.model.n_parts
        if self.parts != tuple(range(m)):
            return
        nodes = torch.tensor((-2 * torch.pi / 3, 0.0, 2 * torch.pi / 3), dtype=torch.float64, device=self.x.device)
        blocks = {i: (sl, p) for i, sl, p in self.blocks}
        maps = {i: torch.eye(FEATURES, dtype=torch.float64, device=self.x.device) for i in range(m)}
        for i in range(m - 1, 0, -1):
            sl, p = blocks[i]
            d = self.model.splits[i]
            grid = torch.cartesian_prod(*([nodes] * d)).reshape(-1, d)  # (3**d, d)
            t = basis.tensor_product_rows(basis.trig_features(grid))  # (3**d, P)
            f = (t @ self.x[sl].reshape(p, FEATURES)).reshape(-1, 3, 4)[:, :, :3]  # (3**d, 3, 3)
            evals, evecs = torch.linalg.eigh((f @ f.transpose(-1, -2)).mean(0))
            mat = evecs @ torch.diag(evals.rsqrt()) @ evecs.T  # S^-1/2
            inv = evecs @ torch.diag(evals.sqrt()) @ evecs.T
            left = torch.kron(mat, torch.eye(4, dtype=mat.dtype, device=mat.device))  # features of M [F | p]
            right = torch.eye(4, dtype=mat.dtype, device=mat.device)
            right[:3, :3] = inv
            right = torch.kron(
                torch.eye(3, dtype=mat.dtype, device=mat.device), right.T.contiguous()
            )  # of [F | p] diag(M^-1, 1)
            for j, a in ((i, left), (i - 1, right)):
                sj, pj = blocks[j]
                self.x[sj] = (self.x[sj].reshape(pj, FEATURES) @ a.T).reshape(-1)
                maps[j] = a @ maps[j]
        if transform_cov:
            for i, si, pi in self.blocks:
                for j, sj, pj in self.blocks:
                    block = self.cov[si, sj].reshape(pi, FEATURES, pj, FEATURES)
                    self.cov[si, sj] = torch.einsum("ab,pbqc,dc->paqd", maps[i], block, maps[j]).reshape(
                        pi * FEATURES, pj * FEATURES
                    )

    @torch.no_grad()
    def refit(self, iterations: int = 2) -> float:
        """Gauss-Newton steps on the MAP objective over every sample seen:
        ``sum_n |y_n - h(x, theta_n)|^2_noise + |x - x0|^2_prior``; returns the last step's norm."""
        theta = torch.stack(self.thetas)  # (n, dof)
        y = torch.stack(self.features)  # (n, 12)
        step = float("nan")
        for _ in range(iterations):
            pred, terms = self.predict_and_jacobian(theta)
            resid = (y - pred) / self.noise_var  # (n, 12), weighted
            a = torch.diag(1.0 / self.prior_var)
            grad = -(self.x - self.x0) / self.prior_var
            for (ti, gi), (_, si, pi) in zip(terms, self.blocks):
                grad[si] += torch.einsum("np,nok,no->pk", ti, gi, resid).reshape(-1)
                for (tj, gj), (_, sj, pj) in zip(terms, self.blocks):
                    gg = torch.einsum("nok,nol->nkl", gi / self.noise_var[:, None], gj)  # (n, 12, 12)
                    tt = (ti[:, :, None] * tj[:, None, :]).reshape(ti.shape[0], -1)  # (n, P_i P_j)
                    block = (tt.T @ gg.reshape(gg.shape[0], -1)).reshape(pi, pj, FEATURES, FEATURES)
                    block = block.permute(0, 2, 1, 3).reshape(pi * FEATURES, pj * FEATURES)
                    a[si, sj] += block
            chol = torch.linalg.cholesky(a)
            delta = torch.cholesky_solve(grad[:, None], chol)[:, 0]
            self.x = self.x + delta
            self._write()  # predict_and_jacobian evaluates the parts
            step = float(delta.norm())
        self.rigidify()
        self._write()
        return step
