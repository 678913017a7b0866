"""A small MLP regressor with the ``fit(theta, x)`` / ``predict(theta)`` interface of the KBM.

The learner a practitioner would reach for first: inputs and targets standardised, two hidden
layers, Adam, mini-batches, early stopping on a held-out validation split (best weights kept).
Trains in float32 on the device of the training data (predictions come back in the input's dtype).
"""

from __future__ import annotations

import copy
import time

import torch
from torch import nn

from .base import BaselineRegressor, check_fraction, check_int


class MLPRegressor(BaselineRegressor):
    """Two-hidden-layer SiLU MLP, ``(n, dof) -> (n, out)``, registry name ``"mlp"``.

    Args:
        hidden: width of the two hidden layers.
        lr: Adam step size.
        max_epochs, patience: early stopping on the validation loss (``patience // 3`` epochs
            without improvement also halve the step size).
        val_fraction: share of the samples held out for early stopping.
        batch_size: mini-batch size.
        seed: for the weight init and the split.
        time_limit: stop after this many seconds (the best weights so far are kept); None: no limit.

    Attributes (after fit):
        epochs_run: epochs trained.
        fit_seconds_, params_: see :class:`~kbm_torch.baselines.base.Regressor`.
    """

    name = "mlp"

    def __init__(
        self,
        hidden=128,
        lr=3e-3,
        max_epochs=2000,
        patience=100,
        val_fraction=0.1,
        batch_size=128,
        seed=0,
        time_limit=None,
    ):
        super().__init__()
        self.hidden = check_int(hidden, "hidden", 1)
        if not (isinstance(lr, (int, float)) and lr > 0):
            raise ValueError(f"expected lr > 0 (Adam step size), got {lr!r}")
        self.lr = float(lr)
        self.max_epochs = check_int(max_epochs, "max_epochs", 1)
        self.patience = check_int(patience, "patience", 1)
        self.val_fraction = check_fraction(val_fraction, "val_fraction")
        self.batch_size = check_int(batch_size, "batch_size", 1)
        self.seed = check_int(seed, "seed", 0)
        if time_limit is not None and not (isinstance(time_limit, (int, float)) and time_limit > 0):
            raise ValueError(f"expected time_limit as seconds > 0 or None, got {time_limit!r}")
        self.time_limit = time_limit
        self.epochs_run = 0

    def min_samples(self, dof: int, out: int) -> int:
        return 3  # one validation sample and two to train on (a std needs two)

    def _fit(self, theta: torch.Tensor, x: torch.Tensor) -> None:
        g = torch.Generator().manual_seed(self.seed)
        torch.manual_seed(self.seed)
        theta, x = theta.float(), x.float()
        self.t_mean, self.t_std = theta.mean(0), theta.std(0).clamp_min(1e-8)
        self.x_mean, self.x_std = x.mean(0), x.std(0).clamp_min(1e-8)
        t, y = (theta - self.t_mean) / self.t_std, (x - self.x_mean) / self.x_std
        perm = torch.randperm(t.shape[0], generator=g).to(t.device)
        n_val = max(1, int(self.val_fraction * t.shape[0]))
        val, tr = perm[:n_val], perm[n_val:]
        self.net = nn.Sequential(
            nn.Linear(t.shape[1], self.hidden),
            nn.SiLU(),
            nn.Linear(self.hidden, self.hidden),
            nn.SiLU(),
            nn.Linear(self.hidden, y.shape[1]),
        ).to(t.device)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=self.patience // 3)
        best, best_state, since = float("inf"), None, 0
        start = time.perf_counter()
        for epoch in range(self.max_epochs):
            order = tr[torch.randperm(tr.shape[0], generator=g).to(t.device)]
            for i in range(0, order.shape[0], self.batch_size):
                idx = order[i : i + self.batch_size]
                loss = ((self.net(t[idx]) - y[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                v = float(((self.net(t[val]) - y[val]) ** 2).mean())
            sched.step(v)
            self.epochs_run = epoch + 1
            if v < best:
                best, best_state, since = v, copy.deepcopy(self.net.state_dict()), 0
            else:
                since += 1
            if since >= self.patience or (self.time_limit and time.perf_counter() - start > self.time_limit):
                break
        if best_state is None:
            raise RuntimeError("MLP training diverged (validation loss NaN from the first epoch); lower lr")
        self.net.load_state_dict(best_state)
        self.params_ = {
            "hidden": self.hidden,
            "lr": self.lr,
            "max_epochs": self.max_epochs,
            "patience": self.patience,
            "val_fraction": self.val_fraction,
            "batch_size": self.batch_size,
            "seed": self.seed,
            "time_limit": self.time_limit,
            "epochs_run": self.epochs_run,
            "best_val_mse_standardised": best,
        }

    @torch.no_grad()
    def _predict(self, theta: torch.Tensor) -> torch.Tensor:
        dev = self.t_mean.device
        t = (theta.float().to(dev) - self.t_mean) / self.t_std
        return self.net(t) * self.x_std + self.x_mean
