"""Stage 1, collect data (SPEC §4): the training data of each unknown ``f_i`` -> ``dataset.npz``.

A new ``data.source`` is dispatched in :func:`isps_torch.data.collect_data`; a source that needs GP
hyperparameters or a fit of its own (e.g. a variance-driven design, SPEC §14) is called here instead, with the
``data`` stream's generator, and must return a :class:`~isps_torch.data.DriftDataset`.
"""

from __future__ import annotations

from ...data import DriftDataset, collect_data
from .common import StageContext, stream_generator
from .results import DataResult


def needs_data(ctx: StageContext) -> bool:
    """Whether the run learns or reads anything (a model, or a data file)."""
    cfg, system = ctx.cfg, ctx.system
    return cfg.model == "gp" or cfg.data.source == "file" or any(system.unknown)


def collect(ctx: StageContext) -> DataResult:
    """Collect the data the config asks for and write ``dataset.npz`` (empty when nothing is learned)."""
    dc = ctx.cfg.data
    with ctx.timed("data"):
        dataset: DriftDataset | None = None
        if needs_data(ctx):
            dataset = collect_data(
                ctx.system,
                source=dc.source,
                samples=dc.samples,
                noise_std=dc.noise_std,
                path=dc.path,
                tau=dc.tau,
                generator=stream_generator(ctx.cfg.seed, "data"),
            )
        arrays = dataset.arrays() if dataset is not None else {}
        if ctx.run is not None:
            ctx.run.write_npz("dataset.npz", **arrays)
    return DataResult(dataset=dataset, arrays=arrays)
