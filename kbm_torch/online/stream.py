"""Run a learner on a stream of samples under a fixed time budget per sample, as a control loop would.

Sample i arrives at ``i * budget`` (a fixed-rate stream, e.g. 1 ms at 1 kHz); the learner starts it
when it has arrived and the previous update has finished, and its deadline is the next sample's
arrival. An update that finishes after its deadline is *missed* (it still lands: the learner is
late). With ``drop_late=True`` a sample whose deadline has passed before the learner could start
it is skipped instead (*dropped*), as a real-time loop that cannot fall behind would do. The
clock is virtual: arrivals are not waited for (nothing sleeps), so a stream of 10^5 samples takes
only as long as its updates; only the updates are timed (``time.perf_counter``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class StreamReport:
    """What :func:`run_stream` measured.

    Attributes:
        budget_s: the time budget per sample (seconds).
        n_samples: samples in the stream; updated: those the learner took (``n_samples - dropped``).
        missed: updates that finished after their deadline; dropped: samples skipped (``drop_late``).
        latency_s: ``(updated,)`` wall time of each update.
        error: each update's prediction error before it (what the learner returned: ``(out,)`` per
            sample; OnlineComposed's position and rotation error), stacked, or None when the learner
            returns nothing.
        refused: samples the learner refused with ``on_invalid="skip"`` (counted in ``updated``).
    """

    budget_s: float
    n_samples: int
    updated: int
    missed: int
    dropped: int
    latency_s: torch.Tensor
    error: torch.Tensor | None
    refused: int = 0

    def quantile_us(self, q: float) -> float:
        """The ``q`` quantile of the update latency, microseconds (NaN for an empty stream)."""
        if self.latency_s.numel() == 0:
            return math.nan
        return float(torch.quantile(self.latency_s, q)) * 1e6

    @property
    def median_us(self) -> float:
        return self.quantile_us(0.5)

    @property
    def p99_us(self) -> float:
        return self.quantile_us(0.99)

    @property
    def max_us(self) -> float:
        return float(self.latency_s.max()) * 1e6 if self.latency_s.numel() else math.nan

    @property
    def miss_rate(self) -> float:
        """Missed or dropped samples per sample of the stream."""
        return (self.missed + self.dropped) / self.n_samples if self.n_samples else 0.0

    def __str__(self) -> str:
        return (
            f"{self.n_samples} samples at {self.budget_s * 1e6:g} us each: {self.updated} updated, "
            f"{self.missed} missed, {self.dropped} dropped, {self.refused} refused; latency median {self.median_us:.1f} us, "
            f"p99 {self.p99_us:.1f} us, max {self.max_us:.1f} us"
        )


def _step_function(learner: Any) -> Callable[[Any, Any], Any]:
    step = getattr(learner, "step", None)
    if callable(step):
        return step
    partial = getattr(learner, "partial_fit", None)
    if callable(partial):  # a model: one partial_fit call per sample (the slow path, for comparison)
        return lambda t, x: partial(t, x)
    raise TypeError(
        f"run_stream needs a learner with step(theta, x) (kbm_torch.online.OnlineNLMS / OnlineRLS / "
        f"OnlineComposed) or partial_fit(theta, x), got {type(learner).__name__}"
    )


def run_stream(
    learner: Any,
    theta: torch.Tensor,
    x: torch.Tensor,
    *,
    budget_s: float = 1e-3,
    drop_late: bool = False,
    on_invalid: str = "raise",
    progress: Callable[[int, int], None] | None = None,
    progress_every: int = 10000,
) -> StreamReport:
    """Feed ``theta[i], x[i]`` to ``learner`` one sample at a time under a per-sample time budget.

    Args:
        learner: an online learner (``step(theta_i, x_i)``, e.g. :class:`OnlineNLMS`) or a model with
            ``partial_fit(theta_i, x_i)``.
        theta: ``(n, dof)`` joint values, in stream order; x: ``(n, ...)`` the targets.
        budget_s: time per sample, seconds (1e-3 for a 1 kHz loop).
        drop_late: skip a sample whose deadline passed before it could start (see the module docstring).
        on_invalid: what a sample the learner refuses (a ``ValueError``: NaN / inf, a wrong shape) does:
            ``"raise"`` (default; the learner is synced first) or ``"skip"`` (counted in ``refused``;
            its time still counts against the deadline).
        progress: called as ``progress(done, n)`` every ``progress_every`` samples and at the end.

    Returns:
        :class:`StreamReport`. The learner's ``sync()`` (when it has one) is called at the end.
    """
    if not (isinstance(budget_s, (int, float)) and not isinstance(budget_s, bool) and budget_s > 0):
        raise ValueError(f"expected budget_s as a positive number of seconds, got {budget_s!r}")
    if not (isinstance(theta, torch.Tensor) and isinstance(x, torch.Tensor)):
        raise TypeError("run_stream expects theta and x as tensors with one sample per row")
    if theta.ndim != 2 or x.ndim < 2 or theta.shape[0] != x.shape[0]:
        raise ValueError(
            f"expected theta (n, dof) and x (n, ...) with the same n, got {tuple(theta.shape)} and {tuple(x.shape)}"
        )
    if on_invalid not in ("raise", "skip"):
        raise ValueError(f"expected on_invalid as 'raise' or 'skip', got {on_invalid!r}")
    if not (isinstance(progress_every, int) and progress_every > 0):
        raise ValueError(f"expected progress_every as a positive int, got {progress_every!r}")
    step = _step_function(learner)
    n = theta.shape[0]
    latency: list[float] = []
    errors: list[Any] = []
    missed = dropped = refused = 0
    clock = 0.0  # virtual time at which the learner is free
    rows_t, rows_x = theta.unbind(0), x.unbind(0)
    try:
        for i in range(n):
            arrival, deadline = i * budget_s, (i + 1) * budget_s
            start = max(arrival, clock)
            if drop_late and start >= deadline:
                dropped += 1
            else:
                t0 = time.perf_counter()
                try:
                    err = step(rows_t[i], rows_x[i])
                except ValueError:
                    if on_invalid == "raise":
                        raise
                    err, refused = None, refused + 1
                dt = time.perf_counter() - t0
                latency.append(dt)
                if isinstance(err, tuple):  # OnlineComposed: (position error, rotation error)
                    err = torch.tensor(err, dtype=torch.float64)
                if isinstance(err, torch.Tensor):
                    errors.append(err)
                clock = start + dt
                if clock > deadline:
                    missed += 1
            if progress is not None and ((i + 1) % progress_every == 0 or i + 1 == n):
                progress(i + 1, n)
    finally:
        sync = getattr(learner, "sync", None)
        if callable(sync):
            sync()
    error = torch.stack([e.detach().to(theta.device, torch.float64) for e in errors]) if errors else None
    return StreamReport(
        float(budget_s),
        n,
        len(latency),
        missed,
        dropped,
        torch.tensor(latency, dtype=torch.float64),
        error,
        refused,
    )
