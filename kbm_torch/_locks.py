"""One re-entrant lock per model: fits and predictions of one model from several threads run one at
a time, so no thread sees (or leaves) a half-updated model.

The locks live in a weak-keyed table, not on the model, so models still pickle, deep-copy and
``torch.save`` as before. Different models never wait for each other.
"""

from __future__ import annotations

import functools
import threading
import weakref
from collections.abc import Callable
from typing import Any, TypeVar, cast

_LOCKS: weakref.WeakKeyDictionary[object, threading.RLock] = weakref.WeakKeyDictionary()
_GUARD = threading.Lock()

_F = TypeVar("_F", bound=Callable[..., Any])


def model_lock(obj: object) -> threading.RLock:
    """The lock of ``obj`` (created on first use)."""
    with _GUARD:
        lock = _LOCKS.get(obj)
        if lock is None:
            lock = _LOCKS[obj] = threading.RLock()
        return lock


def atomic(method: _F) -> _F:
    """Run ``method`` while holding its object's :func:`model_lock` (re-entrant: atomic methods may
    call each other)."""

    @functools.wraps(method)
    def wrapper(self: object, *args: Any, **kwargs: Any) -> Any:
        with model_lock(self):
            return method(self, *args, **kwargs)

    return cast(_F, wrapper)  # functools.wraps keeps the signature
