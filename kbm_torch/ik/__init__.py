"""Inverse kinematics on any :class:`~kbm_torch.kinematics.KinematicsModel`: batched
Levenberg-Marquardt (:func:`solve_ik`) and, on a KBM (or one part of a ``ComposedKBM``), subdivision IK
that returns every solution of a position target in a joint box (:func:`subdivision_ik`)."""

from .._deprecation import moved_names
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

# names that left the public API in the architecture step (issue 14): still importable, with a warning
__getattr__ = moved_names(
    __name__,
    {
        "net_excludes_ball": "kbm_torch.ik.nets",
        "part_position_net": "kbm_torch.ik.nets",
        "position_net": "kbm_torch.ik.nets",
    },
)
