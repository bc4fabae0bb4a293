"""isps_torch — learning-based incremental stabilization (δ-ISpS) of strict-feedback systems.

The data path follows the paper: system → data → GP → bounds → controller → certificate → simulation → report.
This module is the one place a user imports from.
"""

from .sim import RK4, RK4Solution, TimeGridError, odeint_rk4
from .systems import StrictFeedbackSystem, build_from_factory, maglev_system, manipulator_system

__all__ = [
    "StrictFeedbackSystem",
    "maglev_system",
    "manipulator_system",
    "build_from_factory",
    "RK4",
    "RK4Solution",
    "TimeGridError",
    "odeint_rk4",
]

__version__ = "0.1.0"
