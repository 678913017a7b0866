"""Calibration from real measurements: registration of the tracker's frame and the marker offset.

:func:`register` estimates, from nominal forward kinematics and measured marker positions, the
transform from the robot's base to the measurement frame and the marker's offset on the end effector
(Kabsch, then Gauss-Newton, optionally robust to mislabelled samples): the first step before comparing
or learning any model on tracker data.
"""

from .registration import Registration, kabsch, register

__all__ = ["Registration", "kabsch", "register"]
