"""Module-level ``__getattr__`` for names that left a package's public surface (PEP 562)."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any


def moved_names(package: str, moved: dict[str, str]) -> Callable[[str], Any]:
    """A ``__getattr__`` for ``package`` that still resolves each name in ``moved`` (name -> the
    absolute module that defines it), with a :class:`DeprecationWarning` naming the new import."""

    def __getattr__(name: str) -> Any:
        if name in moved:
            warnings.warn(
                f"{package}.{name} is no longer part of {package}'s public API: import it from {moved[name]}",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(importlib.import_module(moved[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
