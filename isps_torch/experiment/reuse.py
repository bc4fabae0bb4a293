"""Kept for older imports: a finished run reused is :mod:`isps_torch.experiment.load`, the readers of its
records :mod:`isps_torch.experiment.run_records`."""

from .load import *  # noqa: F403 - the same names, one list (load.__all__)
from .load import __all__  # noqa: F401
