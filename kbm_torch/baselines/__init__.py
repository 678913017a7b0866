"""Baseline learners with the KBM's ``fit(theta, x)`` / ``predict(theta)`` interface (torch only)."""
from .mlp import MLPRegressor

__all__ = ["MLPRegressor"]
