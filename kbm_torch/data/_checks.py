"""Argument checks shared by the samplers."""

from __future__ import annotations

import math


def check_count(n, name: str = "n", minimum: int = 0) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < minimum:
        raise ValueError(f"expected {name} as an int >= {minimum}, got {n!r}")
    return n


def check_positive(x, name: str, unit: str = "radians") -> float:
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise TypeError(f"expected {name} as a number ({unit}), got {type(x).__name__}") from None
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"expected {name} > 0 and finite ({unit}), got {x!r}")
    return value
