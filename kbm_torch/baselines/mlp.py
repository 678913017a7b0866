"""A small MLP regressor with the ``fit(theta, x)`` / ``predict(theta)`` interface of the KBM.

The learner a practitioner would reach for first: inputs and targets standardised, two hidden
layers, Adam, mini-batches, early stopping on a held-out validation split (best weights kept).
"""
from __future__ import annotations

import copy
import time

import torch
from torch import nn


class MLPRegressor:
    """Args:
        hidden: width of the two hidden layers.
        lr: Adam step size.
        max_epochs, patience: early stopping on the validation loss.
        val_fraction: share of the samples held out for early stopping.
        batch_size: mini-batch size.
        seed: for the weight init and the split.
        time_limit: stop after this many seconds (the best weights so far are kept).
    """

    def __init__(self, hidden=128, lr=3e-3, max_epochs=2000, patience=100, val_fraction=0.1,
                 batch_size=128, seed=0, time_limit=None):
        self.hidden, self.lr, self.max_epochs, self.patience = hidden, lr, max_epochs, patience
        self.val_fraction, self.batch_size, self.seed, self.time_limit = val_fraction, batch_size, seed, time_limit
        self.epochs_run = 0

    def fit(self, theta: torch.Tensor, x: torch.Tensor) -> "MLPRegressor":
        g = torch.Generator().manual_seed(self.seed)
        torch.manual_seed(self.seed)
        theta, x = theta.float(), x.float()
        self.t_mean, self.t_std = theta.mean(0), theta.std(0).clamp_min(1e-8)
        self.x_mean, self.x_std = x.mean(0), x.std(0).clamp_min(1e-8)
        t, y = (theta - self.t_mean) / self.t_std, (x - self.x_mean) / self.x_std
        perm = torch.randperm(t.shape[0], generator=g)
        n_val = max(1, int(self.val_fraction * t.shape[0]))
        val, tr = perm[:n_val], perm[n_val:]
        self.net = nn.Sequential(
            nn.Linear(t.shape[1], self.hidden), nn.SiLU(),
            nn.Linear(self.hidden, self.hidden), nn.SiLU(),
            nn.Linear(self.hidden, y.shape[1]),
        )
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=self.patience // 3)
        best, best_state, since = float("inf"), None, 0
        start = time.perf_counter()
        for epoch in range(self.max_epochs):
            order = tr[torch.randperm(tr.shape[0], generator=g)]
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
        self.net.load_state_dict(best_state)
        return self

    @torch.no_grad()
    def predict(self, theta: torch.Tensor) -> torch.Tensor:
        t = (theta.float() - self.t_mean) / self.t_std
        return (self.net(t) * self.x_std + self.x_mean).to(theta.dtype)
