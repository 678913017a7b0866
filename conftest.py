"""Doctest collection over ``kbm_torch`` (``--doctest-modules``, ``testpaths`` in pyproject.toml).

Modules that import an optional extra at import time are left out when that extra is not installed,
so ``python -m pytest`` collects without them (their own tests skip in ``tests/``). This file sits at
the root because a conftest only applies below its own folder; ``tests/conftest.py`` keeps the test
helpers (the test files import them with ``from conftest import ...``, which pytest resolves to that
one).
"""

import importlib.metadata
import importlib.util


def _version(dist: str) -> tuple[int, ...]:
    try:
        text = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return ()
    return tuple(int(p) for p in text.split(".")[:2] if p.isdigit())


def _missing(*modules: str) -> bool:
    return any(importlib.util.find_spec(m) is None for m in modules)


collect_ignore = []
if _missing("lightning"):  # the lightning extra
    collect_ignore.append("kbm_torch/lightning")
if _version("scikit-learn") < (1, 6):  # the sklearn extra: kbm_torch.sklearn needs validate_data
    collect_ignore.append("kbm_torch/sklearn.py")
