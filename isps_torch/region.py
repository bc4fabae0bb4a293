"""The old path of :mod:`isps_torch.certify.region` (the certified invariant region),
kept so that existing imports work.

Every name of :mod:`isps_torch.certify.region` is reachable here, its private helpers
included; new code imports from :mod:`isps_torch.certify.region` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .certify.region import (
    CertifiedRegion,
    RegionError,
    RegionSettings,
    SetPoint,
    ball_points,
    certified_region,
    input_for_set_point,
    phi_inverse,
    phi_jacobian,
    region_rates,
    set_point,
    zeta_equilibrium,
)

__all__ = [
    "CertifiedRegion",
    "RegionError",
    "RegionSettings",
    "SetPoint",
    "ball_points",
    "certified_region",
    "input_for_set_point",
    "phi_inverse",
    "phi_jacobian",
    "region_rates",
    "set_point",
    "zeta_equilibrium",
]


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.certify.region"), name)
