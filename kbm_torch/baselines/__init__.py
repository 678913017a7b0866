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
