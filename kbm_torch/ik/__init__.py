"""Inverse kinematics on any :class:`~kbm_torch.kinematics.KinematicsModel`: batched
Levenberg-Marquardt (:func:`solve_ik`) and, on a KBM, subdivision IK that returns every solution in
a joint box."""
from .lm import solve_ik
from .solution import IKSolution

__all__ = ["solve_ik", "IKSolution"]
