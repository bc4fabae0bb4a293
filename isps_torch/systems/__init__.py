"""Strict-feedback systems: the generic class, the two case studies, and user factories."""

from .base import StrictFeedbackSystem
from .factory import SystemFactoryError, build_from_factory, load_factory
from .maglev import maglev_equilibrium, maglev_system
from .manipulator import coriolis_vector, gravity_vector, inertia_matrix, manipulator_system

__all__ = [
    "StrictFeedbackSystem",
    "SystemFactoryError",
    "build_from_factory",
    "load_factory",
    "maglev_equilibrium",
    "maglev_system",
    "manipulator_system",
    "inertia_matrix",
    "coriolis_vector",
    "gravity_vector",
]
