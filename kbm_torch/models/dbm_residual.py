"""A structured dynamics prior plus an unstructured residual: :class:`ResidualDynamics`.

The prior (a :class:`~kbm_torch.DBM` or :class:`~kbm_torch.LagrangianDBM`) carries the rigid-body
structure and friction; a regressor on ``x = [q, qd, qdd]`` learns what the prior leaves over.
Everything chosen is chosen on a validation set given to :meth:`ResidualDynamics.fit`, never on the
training rows' own fit:

1. the prior's ridge (when ``ridges`` are given): each candidate fitted on the training rows, the
   best validation mean nMSE kept;
2. the residual's targets are *out-of-fold* residuals: the training rows are cut into ``n_folds``
   contiguous folds and each fold's residual is taken from a prior fitted on the other folds (an
   in-sample residual of a flexible kernel fit is much smaller than the error it makes on new rows,
   so a residual learnt from it learns too little);
3. the built-in MLP residual stops early on the validation residual (best weights kept);
4. per torque, the combination (``combine``): ``"best"``, one candidate and a shrink factor ``a_j``
   from ``shrink`` (0 keeps the prior alone); ``"simplex"``, non-negative weights of all candidates
   summing to at most 1; ``"stack"``, unconstrained least-squares weights; each with the smallest
   validation MSE. A candidate named in ``blend`` is fitted to the torques instead of the residual,
   which makes its weight that of a blend ``(1 - a_j) prior + a_j f`` (stacking).

The prediction is ``prior(q, qd, qdd) + sum_k w_kj r_kj(q, qd, qdd)`` (``r_k = f_k - prior`` for a
blend). The built-in residual is a plain-torch MLP (SiLU layers, Adam, standardised inputs and
targets, the loss of output ``j`` weighted as its share of torque ``j``'s nMSE, so that a joint the
prior already explains adds no standardised noise); any object with ``fit(x, y)`` and ``predict(x)``
(say a :mod:`kbm_torch.baselines` regressor) can be given instead. No optional extra is imported here.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from .._locks import atomic
from .._typing import ArrayLike
from ..exceptions import FitStatus
from ._dynamics_base import KINDS, DynamicsEstimator, DynamicsFitInfo, FitPart

__all__ = ["ResidualDynamics", "ResidualMLP"]

SHRINK = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)  # the default candidate factors of a residual


def _mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-output mean squared error, ``(out,)``."""
    return (pred.to(target) - target).pow(2).mean(0)


def _simplex_grid(k: int, steps: int) -> torch.Tensor:
    """All ``(k,)`` weight vectors of multiples of ``1 / steps``, non-negative, summing to at most 1: ``(G, k)``."""
    rows: list[list[int]] = [[]]
    for _ in range(k):
        rows = [r + [i] for r in rows for i in range(steps + 1 - sum(r))]
    return torch.tensor(rows, dtype=torch.float64) / steps


class ResidualMLP(nn.Module):
    """``(n, d) -> (n, out)`` SiLU MLP with input and output standardisation, trained by :meth:`fit`.

    Args:
        hidden: width of each hidden layer.
        n_layers: hidden layers (>= 1).
        lr: Adam step size (halved after ``patience // 3`` epochs without validation progress).
        weight_decay: Adam's L2 weight decay.
        max_epochs, patience: stop after ``patience`` epochs without a better validation loss.
        batch_size: mini-batch size.
        time_limit: seconds of training at most (best weights so far kept); None: no limit.
        seed: for the weights and the batches.

    Attributes (after fit): ``epochs_run``, ``best_validation_mse`` (the weighted loss), ``fit_seconds_``.
    """

    x_mean: torch.Tensor  # buffers, registered by fit
    x_std: torch.Tensor
    y_mean: torch.Tensor
    y_std: torch.Tensor

    def __init__(
        self,
        hidden: int = 128,
        n_layers: int = 2,
        *,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        max_epochs: int = 1000,
        patience: int = 50,
        batch_size: int = 64,
        time_limit: float | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if hidden < 1 or n_layers < 1 or max_epochs < 1 or patience < 1 or batch_size < 1:
            raise ValueError("hidden, n_layers, max_epochs, patience and batch_size must be >= 1")
        if not lr > 0 or weight_decay < 0:
            raise ValueError(f"expected lr > 0 and weight_decay >= 0, got {lr!r}, {weight_decay!r}")
        self.hidden, self.n_layers, self.lr, self.weight_decay = (
            int(hidden),
            int(n_layers),
            float(lr),
            float(weight_decay),
        )
        self.max_epochs, self.patience, self.batch_size = int(max_epochs), int(patience), int(batch_size)
        self.time_limit, self.seed = time_limit, int(seed)
        self.net: nn.Sequential | None = None
        self.epochs_run, self.best_validation_mse, self.fit_seconds_ = 0, float("nan"), 0.0

    def _build(self, d: int, out: int) -> nn.Sequential:
        layers: list[nn.Module] = []
        width = d
        for _ in range(self.n_layers):
            layers += [nn.Linear(width, self.hidden), nn.SiLU()]
            width = self.hidden
        layers.append(nn.Linear(width, out))
        return nn.Sequential(*layers)

    def fit(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        x_val: torch.Tensor | None = None,
        y_val: torch.Tensor | None = None,
        *,
        y_scale: torch.Tensor | None = None,
    ) -> ResidualMLP:
        """Train on ``(x, y)``; early stopping on ``(x_val, y_val)`` (default: a random tenth of the rows).

        ``y_scale``: ``(out,)`` per-output scale of the loss (default the std of ``y``); the loss is the
        MSE of ``y / y_scale``. :class:`ResidualDynamics` passes the torques' std, so that each joint's
        residual counts as its share of that joint's nMSE (a joint the prior already explains adds no
        standardised noise to fit).
        """
        start = time.perf_counter()
        g = torch.Generator().manual_seed(self.seed)
        x, y = x.detach().float().cpu(), y.detach().float().cpu()
        if x_val is None or y_val is None:
            perm = torch.randperm(x.shape[0], generator=g)
            n_val = max(1, x.shape[0] // 10)
            x, y, x_val, y_val = x[perm[n_val:]], y[perm[n_val:]], x[perm[:n_val]], y[perm[:n_val]]
        x_val, y_val = x_val.detach().float().cpu(), y_val.detach().float().cpu()
        self.register_buffer("x_mean", x.mean(0))
        self.register_buffer("x_std", x.std(0).clamp_min(1e-8))
        self.register_buffer("y_mean", y.mean(0))
        self.register_buffer("y_std", y.std(0).clamp_min(1e-12))
        # the loss weighs output k by (std y_k / y_scale_k)^2, normalised to mean 1: the MSE of y / y_scale
        # on well-scaled (standardised) targets
        scale = self.y_std if y_scale is None else torch.as_tensor(y_scale).detach().float().cpu().clamp_min(1e-12)
        w = (self.y_std / scale).pow(2)
        w = w / w.mean().clamp_min(1e-30)
        t, z = (x - self.x_mean) / self.x_std, (y - self.y_mean) / self.y_std
        tv, zv = (x_val - self.x_mean) / self.x_std, (y_val - self.y_mean) / self.y_std
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            net = self._build(x.shape[1], y.shape[1])
        opt = torch.optim.Adam(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, self.patience // 3))
        best, best_state, since = float("inf"), copy.deepcopy(net.state_dict()), 0
        for epoch in range(self.max_epochs):
            order = torch.randperm(t.shape[0], generator=g)
            net.train()
            for i in range(0, t.shape[0], self.batch_size):
                idx = order[i : i + self.batch_size]
                loss = ((net(t[idx]) - z[idx]).pow(2) * w).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                v = float(((net(tv) - zv).pow(2) * w).mean())
            sched.step(v)
            self.epochs_run = epoch + 1
            if v < best:
                best, best_state, since = v, copy.deepcopy(net.state_dict()), 0
            else:
                since += 1
            if since >= self.patience or (
                self.time_limit is not None and time.perf_counter() - start > self.time_limit
            ):
                break
        net.load_state_dict(best_state)
        net.requires_grad_(False)
        self.net, self.best_validation_mse = net, best
        self.fit_seconds_ = time.perf_counter() - start
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.net is None:
            raise RuntimeError("ResidualMLP is not fitted")
        t = (x.float().to(self.x_mean.device) - self.x_mean) / self.x_std
        return (self.net(t) * self.y_std + self.y_mean).to(x)

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)

    @property
    def n_parameters(self) -> int:
        return 0 if self.net is None else sum(p.numel() for p in self.net.parameters())


class ResidualDynamics(DynamicsEstimator):
    """A dynamics prior plus a residual regressor on ``[q, qd, qdd]``, selected on validation (module docstring).

    Args:
        prior: an unfitted :class:`~kbm_torch.DBM` or :class:`~kbm_torch.LagrangianDBM` (any
            :class:`~kbm_torch.models._dynamics_base.DynamicsEstimator` whose ``fit(q, qd, qdd, tau, **options)``
            fits it); deep copies of it are fitted on the folds and the ridge candidates.
        residual: the candidate residual regressors, by name: ``None`` gives ``{"mlp": ResidualMLP()}``;
            a :class:`ResidualMLP` is trained with the validation residual for early stopping, any other
            object by ``fit(x, y)`` (``x = [q, qd, qdd]``, ``y`` the out-of-fold residual) and ``predict(x)``.
        n_folds: contiguous folds of the training rows for the out-of-fold residuals (< 2: in-sample residuals).
        max_prior_samples: the prior is fitted on at most this many rows (an evenly spaced subset; None: all),
            for priors whose fit cost grows fast with the rows (the kernel route).
        shrink: the candidate factors ``a_j`` of the residual, chosen per torque on validation (include 0
            so that a residual that does not help is switched off).
        blend: names of candidates fitted to the torques themselves rather than to the residual: their
            "residual" is ``f(x) - prior(x)``, so ``a_j`` blends ``(1 - a_j) prior + a_j f`` (stacking chosen on
            validation; ``f`` is then a learner of its own, say so when you report it).
        combine: ``"best"``: per torque one candidate and one factor from ``shrink`` (the smallest validation
            MSE); ``"stack"``: per torque a least-squares weight of every candidate on the validation rows
            (linear stacking; ``shrink`` is not used); ``"simplex"``: per torque non-negative weights of the
            candidates summing to at most 1 (the rest stays on the prior), on a grid of steps of 1/10, the
            smallest validation MSE (a convex blend of the prior, prior + residual and blend learners: fewer
            ways to fit the validation rows' own noise than ``"stack"``). Either way a torque whose validation MSE does not drop
            enough (``min_gain``) keeps the prior alone.
        min_gain: a torque keeps a residual only where it lowers the prior's validation MSE by more than
            this fraction (and by more than 1e-10 of the validation variance: no residual for rounding-level gains).
        seed: of the default :class:`ResidualMLP`.

    Attributes (after fit):
        prior: the fitted prior (the final fit, on the training rows).
        residuals: the fitted candidate residuals (an ``nn.ModuleDict`` for the MLPs, the others in ``other_residuals``).
        choice_: per torque, the chosen residual's name (``None`` where the shrink is 0; ``"stack"`` /
            ``"simplex"`` with those ``combine``).
        shrink_: ``(dof,)`` buffer, the chosen factors (``combine="best"``).
        coef_: ``(candidates, dof)`` buffer, the weight of each candidate in each torque (for ``"best"`` one
            non-zero entry, the shrink factor, per torque at most).
        ridge_: the prior's ridge (None when ``ridges`` were not given).
        validation_: a record of every choice: the ridges' validation mean nMSE, per candidate and factor
            the per-torque validation MSE, the prior's and the final validation nMSE per torque.

    The kinds of terms (:meth:`gravity`, :meth:`mass_matrix`, :meth:`coriolis`, :meth:`friction_torque`) are
    the prior's: the residual has no structure and is added to the full torque (``forward`` / ``predict``) only.
    """

    def __init__(
        self,
        prior: DynamicsEstimator,
        residual: Any = None,
        *,
        n_folds: int = 3,
        max_prior_samples: int | None = None,
        shrink: Sequence[float] = SHRINK,
        blend: Sequence[str] = (),
        combine: str = "best",
        min_gain: float = 1e-3,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not isinstance(prior, DynamicsEstimator):
            raise TypeError(f"prior must be a DBM / LagrangianDBM (a DynamicsEstimator), got {type(prior).__name__}")
        if residual is None:
            residual = {"mlp": ResidualMLP(seed=seed)}
        elif not isinstance(residual, Mapping):
            residual = {"residual": residual}
        if not residual:
            raise ValueError("give at least one residual regressor")
        for name, r in residual.items():
            if not (callable(getattr(r, "fit", None)) and callable(getattr(r, "predict", None))):
                raise TypeError(f"residual {name!r} needs fit(x, y) and predict(x)")
        if not shrink or any(not 0 <= a for a in shrink):
            raise ValueError(f"shrink must be non-negative factors, got {shrink!r}")
        if max_prior_samples is not None and max_prior_samples < 1:
            raise ValueError(f"max_prior_samples must be >= 1 or None, got {max_prior_samples!r}")
        self.prior = prior
        self._unfitted_prior = copy.deepcopy(prior)
        self.dof, self.friction = prior.dof, prior.friction
        self.residuals = nn.ModuleDict({k: v for k, v in residual.items() if isinstance(v, nn.Module)})
        self.other_residuals = {k: v for k, v in residual.items() if not isinstance(v, nn.Module)}
        self._names = list(residual)
        self.n_folds, self.max_prior_samples, self.seed = int(n_folds), max_prior_samples, int(seed)
        self.shrink = tuple(float(a) for a in shrink)
        unknown = set(blend) - set(residual)
        if unknown:
            raise ValueError(f"blend names {sorted(unknown)} are not among the residuals {list(residual)}")
        self.blend = tuple(blend)
        self.min_gain = float(min_gain)
        self.register_buffer("fitted", torch.tensor(False))
        self.register_buffer("shrink_", torch.zeros(self.dof, dtype=prior._like.dtype))
        if combine not in ("best", "stack", "simplex"):
            raise ValueError(f"combine must be 'best', 'stack' or 'simplex', got {combine!r}")
        self.combine = combine
        self.register_buffer("coef_", torch.zeros(len(residual), self.dof, dtype=prior._like.dtype))
        self.choice_: list[str | None] = [None] * self.dof
        self.ridge_: float | None = None
        self.validation_: dict[str, Any] = {}
        self.fit_info_: DynamicsFitInfo | None = None

    # ------------------------------------------------------------- state
    @property
    def _like(self) -> torch.Tensor:
        return self.prior._like

    def _weight_tensors(self) -> list[torch.Tensor]:
        return self.prior._weight_tensors() + [p for m in self.residuals.values() for p in m.parameters()]

    @property
    def n_parameters(self) -> int:  # type: ignore[override]
        """The prior's parameters (per torque for a DBM) plus those of the residual MLPs."""
        return int(self.prior.n_parameters) + sum(
            int(getattr(self._residual(k), "n_parameters", 0)) for k in self._names
        )

    def _residual(self, name: str) -> Any:
        return self.residuals[name] if name in self.residuals else self.other_residuals[name]

    def extra_repr(self) -> str:
        return f"dof={self.dof}, residuals={self._names}, n_folds={self.n_folds}"

    # ------------------------------------------------------------- fit
    def _rows(self, n: int) -> torch.Tensor:
        m = self.max_prior_samples
        if m is None or n <= m:
            return torch.arange(n)
        return torch.linspace(0, n - 1, m).round().long()

    def _fit_prior(self, q, qd, qdd, tau, options: dict[str, Any]) -> DynamicsEstimator:
        rows = self._rows(q.shape[0])
        model: Any = copy.deepcopy(self._unfitted_prior)
        return model.fit(q[rows], qd[rows], qdd[rows], tau[rows], **options)

    @atomic
    def fit(
        self,
        q: ArrayLike,
        qd: ArrayLike,
        qdd: ArrayLike,
        tau: ArrayLike,
        *,
        validation: Sequence[ArrayLike],
        ridges: Sequence[float] | None = None,
        prior_options: Mapping[str, Any] | None = None,
    ) -> ResidualDynamics:
        """Fit the prior, its out-of-fold residuals, the residual candidates and the per-torque choice.

        Args:
            q, qd, qdd, tau: ``(n, dof)`` training samples, in time order (the folds are contiguous).
            validation: ``(q, qd, qdd, tau)`` of held-out rows: every choice is made on them.
            ridges: candidate ``ridge`` options of the prior's fit (the best validation mean nMSE kept);
                None: ``prior_options`` as given.
            prior_options: keyword options of the prior's ``fit`` (``method="kernel"``, ``ridge=`` ...).

        Returns:
            ``self``.
        """
        q, qd, qdd, tau = self._samples(q, qd, qdd, tau)
        if len(validation) != 4:
            raise ValueError("validation must be (q, qd, qdd, tau)")
        vq, vqd, vqdd, vtau = self._samples(*validation)
        options = dict(prior_options or {})
        var = vtau.var(0, unbiased=False).clamp_min(torch.finfo(vtau.dtype).tiny)
        record: dict[str, Any] = {}
        # 1. the prior's ridge, on validation
        prior = None
        if ridges:
            scores, models = {}, {}
            for ridge in ridges:
                models[ridge] = self._fit_prior(q, qd, qdd, tau, {**options, "ridge": float(ridge)})
                scores[float(ridge)] = float((_mse(models[ridge].predict(vq, vqd, vqdd), vtau) / var).mean())
            best = min(scores, key=scores.__getitem__)
            self.ridge_, options["ridge"], prior = best, best, models[best]
            record["ridge_validation_mean_nmse"] = scores
        elif "ridge" in options:
            self.ridge_ = float(options["ridge"])
        if prior is None:
            prior = self._fit_prior(q, qd, qdd, tau, options)
        # 2. out-of-fold residuals of the training rows
        n = q.shape[0]
        if self.n_folds >= 2 and n >= 2 * self.n_folds:
            oof = torch.empty_like(tau)
            edges = torch.linspace(0, n, self.n_folds + 1).round().long().tolist()
            for a, b in zip(edges[:-1], edges[1:]):
                rest = torch.cat([torch.arange(0, a), torch.arange(b, n)])
                fold = self._fit_prior(q[rest], qd[rest], qdd[rest], tau[rest], options)
                oof[a:b] = fold.predict(q[a:b], qd[a:b], qdd[a:b])
        else:
            oof = prior.predict(q, qd, qdd)
        resid = tau - oof
        # 3. the residual candidates
        x, xv = torch.cat([q, qd, qdd], 1), torch.cat([vq, vqd, vqdd], 1)
        prior_val = prior.predict(vq, vqd, vqdd)
        vres = vtau - prior_val
        preds = {}
        for name in self._names:
            r = self._residual(name)
            y, yv = (tau, vtau) if name in self.blend else (resid, vres)
            if isinstance(r, ResidualMLP):
                r.fit(x, y, xv, yv, y_scale=tau.std(0))
            else:
                r.fit(x, y)
            with torch.no_grad():
                preds[name] = torch.as_tensor(r.predict(xv)).to(vtau)
            if name in self.blend:
                preds[name] = preds[name] - prior_val
        # 4. per torque: residual and shrink with the smallest validation MSE (shrink 0: the prior alone)
        base = _mse(prior_val, vtau)
        best_mse, shrink, index = base.clone(), torch.zeros(self.dof, dtype=vtau.dtype), torch.full((self.dof,), -1)
        table: dict[str, dict[float, list[float]]] = {}
        for i, name in enumerate(self._names):
            table[name] = {}
            for a in self.shrink:
                m = _mse(prior_val + a * preds[name], vtau)
                table[name][a] = (m / var).tolist()
                better = (m < best_mse) & (base - m > self.min_gain * base + 1e-10 * var)
                best_mse = torch.where(better, m, best_mse)
                shrink = torch.where(better, torch.full_like(shrink, a), shrink)
                index = torch.where(better, torch.full_like(index, i), index)
        index = torch.where(shrink > 0, index, torch.full_like(index, -1))
        coef = torch.zeros(len(self._names), self.dof, dtype=vtau.dtype)
        for j in range(self.dof):
            if index[j] >= 0:
                coef[index[j], j] = shrink[j]
        choice = [self._names[int(i)] if i >= 0 else None for i in index]
        if self.combine == "stack":
            shrink.zero_()
            coef.zero_()
            best_mse = base.clone()
            for j in range(self.dof):
                a = torch.stack([preds[k][:, j] for k in self._names], 1)
                b = vtau[:, j] - prior_val[:, j]
                gram = a.T @ a
                lam = 1e-8 * gram.diagonal().sum().clamp_min(1e-300) / len(self._names)
                w = torch.linalg.solve(gram + lam * torch.eye(len(self._names), dtype=a.dtype), a.T @ b)
                m = (b - a @ w).pow(2).mean()
                ok = bool(base[j] - m > self.min_gain * base[j] + 1e-10 * var[j])
                choice[j] = "stack" if ok else None
                if ok:
                    coef[:, j], best_mse[j] = w, m
            record["stack_coef"] = {k: coef[i].tolist() for i, k in enumerate(self._names)}
        elif self.combine == "simplex":
            shrink.zero_()
            coef.zero_()
            best_mse = base.clone()
            grid = _simplex_grid(len(self._names), 10).to(vtau)  # (G, K)
            p = torch.stack([preds[k] for k in self._names], 1)  # (n, K, dof)
            for j in range(self.dof):
                err = (vtau[:, j] - prior_val[:, j])[None, :] - grid @ p[:, :, j].T  # (G, n)
                m = err.pow(2).mean(1)
                g = int(m.argmin())
                ok = bool(base[j] - m[g] > self.min_gain * base[j] + 1e-10 * var[j])
                choice[j] = "simplex" if ok else None
                if ok:
                    coef[:, j], best_mse[j] = grid[g], m[g]
            record["stack_coef"] = {k: coef[i].tolist() for i, k in enumerate(self._names)}
        self.prior = prior
        self.shrink_ = shrink.to(self._like)
        self.coef_ = coef.to(self._like)
        self.choice_ = choice
        record.update(
            residual_validation_nmse=table,
            prior_validation_nmse=(base / var).tolist(),
            validation_nmse=(best_mse / var).tolist(),
            residual_train_rms=resid.pow(2).mean(0).sqrt().tolist(),
            n_folds=self.n_folds if self.n_folds >= 2 and n >= 2 * self.n_folds else 0,
        )
        self.validation_ = record
        self.fitted.fill_(True)
        self.fit_info_ = DynamicsFitInfo.of(
            [FitPart(tuple(range(self.dof)), KINDS, "residual", record, FitStatus.SOLVED)], n
        )
        return self

    # ------------------------------------------------------------- prediction
    def _evaluate(self, kinds: Sequence[str], q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        out = self.prior._evaluate(kinds, q, qd, qdd)
        if set(kinds) != set(KINDS):
            return out
        x, prior = torch.cat([q, qd, qdd], 1), out
        for i, name in enumerate(self._names):
            w = self.coef_[i].to(out)
            if bool((w != 0).any()):
                r = self._residual(name)
                y = (r(x) if isinstance(r, nn.Module) else torch.as_tensor(r.predict(x))).to(out)
                out = out + w * (y - prior if name in self.blend else y)
        return out
