"""The old path of :mod:`isps_torch.data.design` (the input designs),
kept so that existing imports work.

Every name of :mod:`isps_torch.data.design` is reachable here, its private helpers
included; new code imports from :mod:`isps_torch.data.design` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .data.design import (
    MAX_CORNERS,
    MAX_EDGE_CANDIDATES,
    Design,
    DesignError,
    DesignSettings,
    design_candidates,
    greedy_variance_design,
    grid_counts,
    grid_design,
    posterior_from_design,
    sobol_design,
)

__all__ = [
    "MAX_CORNERS",
    "MAX_EDGE_CANDIDATES",
    "Design",
    "DesignError",
    "DesignSettings",
    "design_candidates",
    "greedy_variance_design",
    "grid_counts",
    "grid_design",
    "posterior_from_design",
    "sobol_design",
]


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.data.design"), name)
