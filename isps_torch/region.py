"""The old path of :mod:`isps_torch.certify.region` (the certified invariant region), kept so that existing imports work.

Every name of :mod:`isps_torch.certify.region` is reachable here, its private helpers included (module
``__getattr__``); new code imports from :mod:`isps_torch.certify.region` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .certify.region import *  # noqa: F403 - the same names, one list (its __all__)
from .certify.region import __all__  # noqa: F401


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.certify.region"), name)
