"""The old path of :mod:`isps_torch.certify.certificate` (the certificate of Theorem 4.1),
kept so that existing imports work.

Every name of :mod:`isps_torch.certify.certificate` is reachable here, its private helpers
included; new code imports from :mod:`isps_torch.certify.certificate` (or from :mod:`isps_torch`).
"""

from importlib import import_module as _import_module

from .certify.certificate import (
    Certificate,
    compute_certificate,
    decay_rates,
    practical_constant,
)

__all__ = [
    "Certificate",
    "compute_certificate",
    "decay_rates",
    "practical_constant",
]


def __getattr__(name: str):
    return getattr(_import_module("isps_torch.certify.certificate"), name)
