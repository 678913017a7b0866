"""Calibration from real measurements: registration of the tracker's frame and the marker offset, and a
simulated "real" robot to test calibration methods on.

:func:`register` estimates, from nominal forward kinematics and measured marker positions, the
transform from the robot's base to the measurement frame and the marker's offset on the end effector
(Kabsch, then Gauss-Newton, optionally robust to mislabelled samples): the first step before comparing
or learning any model on tracker data. :class:`RealRobot` simulates such data from a nominal robot (DH
errors, joint offsets, gravity compliance, an unknown frame and marker, noise, mislabelled samples).
"""

from .registration import Registration, kabsch, register
from .simulator import RealRobot, compliance_for_deflection, dh_description

__all__ = ["Registration", "kabsch", "register", "RealRobot", "compliance_for_deflection", "dh_description"]
