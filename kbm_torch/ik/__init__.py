"""Inverse kinematics on any :class:`~kbm_torch.kinematics.KinematicsModel`: batched
Levenberg-Marquardt (:func:`solve_ik`) and, on a KBM (or one part of a ``ComposedKBM``), subdivision IK
that returns every solution of a position target in a joint box (:func:`subdivision_ik`)."""

from .lm import solve_ik
from .solution import IKSolution
from .subdivision import IncompleteSubdivisionWarning, SubdivisionResult, subdivision_ik, subdivision_ik_part

__all__ = [
    "solve_ik",
    "IKSolution",
    "subdivision_ik",
    "subdivision_ik_part",
    "SubdivisionResult",
    "IncompleteSubdivisionWarning",
]
