"""Deferred work an online learner holds for a model (``kbm_torch.online.OnlineRLS``'s pending
downdates of the posterior covariance).

Whatever reads that state on the model first calls :func:`flush_pending` (``predict_std``,
``partial_fit(method="rls")``, ``state_dict`` through :func:`flush_before_state_dict`), so no reader
sees a covariance with downdates missing. The table is weak on both sides: it keeps neither the
model nor the learner's state alive, and it is not part of the model (models still pickle and copy).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Any

_FLUSH: weakref.WeakKeyDictionary[object, weakref.WeakMethod] = weakref.WeakKeyDictionary()


def register_pending(model: object, flush: Callable[[], None]) -> None:
    """Let ``flush`` (a bound method) apply the deferred work on ``model`` before it is read."""
    _FLUSH[model] = weakref.WeakMethod(flush)


def flush_pending(model: object) -> None:
    """Apply the deferred work registered for ``model``, if any."""
    ref = _FLUSH.get(model)
    if ref is None:
        return
    flush = ref()
    if flush is None:
        _FLUSH.pop(model, None)
    else:
        flush()


def flush_before_state_dict(module: Any, prefix: str, keep_vars: bool) -> None:
    """``nn.Module`` state-dict pre-hook: :func:`flush_pending` first."""
    flush_pending(module)
