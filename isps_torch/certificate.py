"""The old path of :mod:`isps_torch.certify.certificate` (the certificate of Theorem 4.1), kept so that existing imports work.

Every name of :mod:`isps_torch.certify.certificate` is reachable here, its private helpers included (module
``__getattr__``); new code imports from :mod:`isps_torch.certify.certificate` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .certify.certificate import *  # noqa: F403 - the same names, one list (its __all__)
from .certify.certificate import __all__  # noqa: F401


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.certify.certificate"), name)
