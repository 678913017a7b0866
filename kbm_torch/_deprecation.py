"""Module-level ``__getattr__`` for names that left a package's public surface (PEP 562)."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any


def moved_names(package: str, moved: dict[str, str | tuple[str, str]]) -> Callable[[str], Any]:
    """A ``__getattr__`` for ``package`` that still resolves each old name in ``moved``, with a
    :class:`DeprecationWarning` naming the new import.

    Args:
        package: the module's ``__name__``.
        moved: old name -> the absolute module that now defines it (same name), or
            ``(module, new_name)`` for a renamed one.
    """

    def __getattr__(name: str) -> Any:
        if name in moved:
            where = moved[name]
            module, new = (where, name) if isinstance(where, str) else where
            warnings.warn(
                f"{package}.{name} is deprecated: use {new}, i.e. {module}.{new} (import it from {module})",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(importlib.import_module(module), new)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
