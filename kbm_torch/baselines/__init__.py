"""Baseline learners with the KBM's ``fit(theta, x)`` / ``predict(theta)`` interface.

All share :class:`~kbm_torch.baselines.base.Regressor` and are made by name with
:func:`make_baseline`: ``"mlp"`` (torch), ``"gp"`` (scikit-learn exact GP), ``"gmr"`` (gmr
Gaussian mixture regression), ``"psom+"`` (curvature-penalised Lagrange lattice, torch) and
``"dh_calibration"`` (DH parameter identification, scipy). scikit-learn, gmr and scipy are imported
only when such a model is fitted (``pip install "kbm_torch[baselines]"``).

For inverse dynamics: :class:`RigidBodyIdentification` (inertial parameters and friction from joint
torques through Pinocchio's regressor, ``[dynamics]``) and :class:`TorchGPRegressor` (exact GPyTorch
GP, ``[gp]``); ``MLPRegressor`` takes any ``(n, in) -> (n, out)`` data.
"""

from .._deprecation import moved_names
from .base import BaselineRegressor, Regressor
from .calibration import DHCalibration, perturbed
from .dh_kinematics import PANDA_MODIFIED_DH, dh_positions
from .dynamics_id import RigidBodyIdentification
from .gp import GPRegressor
from .gp_torch import TorchGPRegressor
from .mixture import GMRRegressor
from .mlp import MLPRegressor
from .psom import PSOMPlusRegressor
from .registry import BASELINES, make_baseline

__all__ = [
    "Regressor",
    "BaselineRegressor",
    "make_baseline",
    "BASELINES",
    "MLPRegressor",
    "GPRegressor",
    "TorchGPRegressor",
    "RigidBodyIdentification",
    "GMRRegressor",
    "PSOMPlusRegressor",
    "DHCalibration",
    "perturbed",
    "PANDA_MODIFIED_DH",
    "dh_positions",
]

# names that left the public API in the architecture step (issue 14): still importable, with a warning
__getattr__ = moved_names(
    __name__,
    {
        "curvature_penalty": "kbm_torch.baselines.psom",
        "dh_link_transforms": "kbm_torch.baselines.dh_kinematics",
        "friction_columns": "kbm_torch.baselines.dynamics_id",
        "lagrange_basis": "kbm_torch.baselines.psom",
        "lagrange_second_derivatives": "kbm_torch.baselines.psom",
        "require": "kbm_torch.baselines.base",
    },
)
