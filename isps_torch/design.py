"""The old path of :mod:`isps_torch.data.design` (the input designs), kept so that existing imports work.

Every name of :mod:`isps_torch.data.design` is reachable here, its private helpers included (module
``__getattr__``); new code imports from :mod:`isps_torch.data.design` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .data.design import *  # noqa: F403 - the same names, one list (its __all__)
from .data.design import __all__  # noqa: F401


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.data.design"), name)
