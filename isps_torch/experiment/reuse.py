"""Kept for older imports: a finished run reused is :mod:`isps_torch.experiment.load`, the readers of its
records :mod:`isps_torch.experiment.run_records`."""

from .load import (
    MUTABLE_SECTIONS,
    RECORDS,
    LoadedRun,
    RunFolderError,
    certify_again,
    check_reuse_overrides,
    factory_sha256,
    load_certified_set,
    load_config_of,
    load_data,
    load_models,
    load_run,
    load_stages,
    read_record,
    simulate_run,
    verified_integrity,
)

__all__ = [
    "LoadedRun",
    "MUTABLE_SECTIONS",
    "RECORDS",
    "RunFolderError",
    "certify_again",
    "check_reuse_overrides",
    "factory_sha256",
    "load_certified_set",
    "load_config_of",
    "load_data",
    "load_models",
    "load_run",
    "load_stages",
    "read_record",
    "simulate_run",
    "verified_integrity",
]
