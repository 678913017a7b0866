"""Loaders and the train/test protocol for real robot inverse-dynamics data (``tau = f(q, qd, qdd)``),
and the laser-tracker poses of an industrial arm for kinematic identification (:func:`load_laser_tracker`).

The data are not shipped: pass the directory that holds each set's folder (in this repository's CI
``../shared/data/external``); ``datasets/README.md`` says where each file comes from. Every
dynamics loader returns a float64 :class:`DynamicsData`. scipy (for the .mat files) is imported only when a file is read.
"""

from ._files import DataIntegrityWarning
from ._types import DynamicsData
from .differencing import central_difference, estimate_dt
from .laser_tracker import LaserTrackerData, find_sweeps, load_laser_tracker, sweep_axes
from .polydoros import load_baxter, load_kuka
from .protocol import block_split, contiguous_split, nmse, trajectory_split
from .sarcos import load_sarcos
from .ur10 import UR_JOINT_NAMES, load_ur10

LOADERS = {"sarcos": load_sarcos, "ur10": load_ur10, "kuka": load_kuka, "baxter": load_baxter}

__all__ = [
    "DynamicsData",
    "DataIntegrityWarning",
    "LOADERS",
    "load_sarcos",
    "load_ur10",
    "load_kuka",
    "load_baxter",
    "UR_JOINT_NAMES",
    "estimate_dt",
    "central_difference",
    "contiguous_split",
    "block_split",
    "trajectory_split",
    "nmse",
    "LaserTrackerData",
    "load_laser_tracker",
    "find_sweeps",
    "sweep_axes",
]
