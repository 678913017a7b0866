"""The L-BFGS run both evidence optimisations share (weight space, :mod:`kbm_torch.solvers.bayes`;
function space, :mod:`kbm_torch.solvers.kernel_bayes`): the best point evaluated is kept, trial steps
that leave the well-posed region count as infinite, and how the run stopped is reported."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..exceptions import ConvergenceWarning


@dataclass
class LBFGSRun:
    """Result of :func:`minimise`.

    Attributes:
        params: the best parameters evaluated (detached copies).
        history: the loss of every evaluation (``inf`` for a failed one).
        n_iter: L-BFGS iterations.
        stopped: how the run stopped early (``"on a failed step"``, ``"at its iteration limit"``),
            ``""`` when it converged.
    """

    params: list[torch.Tensor]
    history: list[float]
    n_iter: int
    stopped: str


def minimise(
    params: list[torch.Tensor],
    loss_of: Callable[[list[torch.Tensor]], Any],
    *,
    max_iter: int,
    tolerance: float,
    step_errors: tuple[type[BaseException], ...] = (torch.linalg.LinAlgError, ValueError),
    gradient: bool = False,
) -> LBFGSRun:
    """Minimise ``loss_of(params)`` by L-BFGS (strong Wolfe line search) from ``params`` (leaf tensors).

    An evaluation at non-finite parameters, one that raises ``LinAlgError`` / ``ValueError`` or gives a
    non-finite loss counts as ``inf`` (the line search backs off); ``step_errors`` raised by the step
    itself end the run as failed, keeping the best point. A run where no evaluation succeeded is failed.

    With ``gradient`` ``loss_of`` returns ``(loss, grads)``, the gradient computed by the caller (one
    tensor per parameter, e.g. in closed form), and no autograd graph is built; else the loss is
    differentiated by autograd.
    """
    dt, dev = params[0].dtype, params[0].device
    opt = torch.optim.LBFGS(
        params,
        lr=1.0,
        max_iter=max_iter,
        tolerance_change=tolerance,
        tolerance_grad=1e-5,
        line_search_fn="strong_wolfe",
    )
    history: list[float] = []
    best: dict = {"loss": float("inf"), "params": [p.detach().clone() for p in params]}
    bad = torch.tensor(float("inf"), dtype=dt, device=dev)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        if not all(bool(torch.isfinite(p).all()) for p in params):
            history.append(float("inf"))
            return bad
        try:
            if gradient:
                loss, grads = loss_of(params)
            else:
                loss = loss_of(params)
        except (torch.linalg.LinAlgError, ValueError):  # a trial step left the well-posed region
            history.append(float("inf"))
            return bad
        if not bool(torch.isfinite(loss)) or (gradient and not all(bool(torch.isfinite(g).all()) for g in grads)):
            history.append(float("inf"))
            return bad
        if gradient:
            for p, g in zip(params, grads):
                p.grad = g.detach().to(p).reshape(p.shape).clone()
        else:
            loss.backward()
        value = float(loss.detach())
        history.append(value)
        if value < best["loss"]:
            best["loss"], best["params"] = value, [p.detach().clone() for p in params]
        return loss

    failed = False
    try:
        opt.step(closure)
    except step_errors:
        failed = True  # keep the best point evaluated so far
    failed = failed or not math.isfinite(best["loss"])  # no evaluation succeeded: the start is kept, and said
    state = opt.state[opt.param_groups[0]["params"][0]]
    n_iter = int(state.get("n_iter", 0))
    limit = n_iter >= max_iter or int(state.get("func_evals", 0)) >= opt.param_groups[0]["max_eval"]
    stopped = "on a failed step" if failed else "at its iteration limit" if limit else ""
    return LBFGSRun(best["params"], history, n_iter, stopped)


def warn_stopped(
    stopped: str,
    *,
    max_iter: int,
    evaluations: int,
    tolerance: float,
    advice: str,
    stacklevel: int,
    optimiser: str = "L-BFGS",
) -> None:
    """The :class:`~kbm_torch.exceptions.ConvergenceWarning` of an evidence optimisation that stopped early."""
    if stopped:
        warnings.warn(
            f"evidence optimisation stopped {stopped} (max_iter={max_iter} {optimiser} iterations, {evaluations} "
            f"evaluations) before the change of the log evidence fell below tolerance={tolerance:g} nats; the best "
            f"point evaluated is kept ({advice})",
            ConvergenceWarning,
            stacklevel=stacklevel + 1,
        )
