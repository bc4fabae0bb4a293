"""Stage 1, collect data (paper Assumption 3.3): the training data of each unknown ``f_i`` -> ``dataset.npz``.

A new ``data.source`` is dispatched in :func:`isps_torch.data.collect_data`; a source that needs GP
hyperparameters or a fit of its own (e.g. a variance-driven design, ``docs/theory.md#data-design``) is called
here instead, with the ``data`` stream's generator, and must return a :class:`~isps_torch.data.DriftDataset`.
"""

from __future__ import annotations

from typing import Any

from ...data import DESIGNED_SOURCES, DriftDataset, collect_data
from ...data.design import DesignSettings
from .common import StageContext, stream_generator
from .models import fixed_hyperparameters
from .results import DataResult


def needs_data(ctx: StageContext) -> bool:
    """Whether the run learns or reads anything (a model, or a data file)."""
    cfg, system = ctx.cfg, ctx.system
    return cfg.model == "gp" or cfg.data.source == "file" or any(system.unknown)


def collect(ctx: StageContext) -> DataResult:
    """Collect the data the config asks for and write ``dataset.npz`` (empty when nothing is learned).

    Args:
        ctx: the run's :class:`StageContext`.

    Returns:
        The :class:`DataResult`.
    """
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
                **design_arguments(ctx),
            )
        arrays = dataset.arrays() if dataset is not None else {}
        if ctx.run is not None:
            ctx.run.write_npz("dataset.npz", **arrays)
    design = design_record(ctx, dataset)
    return DataResult(dataset=dataset, arrays=arrays, design=design)


def design_arguments(ctx: StageContext) -> dict[str, Any]:
    """The extra arguments of the designed sources (``docs/theory.md#data-design``): ``gp.hyperparameters``
    where fixed, the ``data.design`` options with the ``gp`` section's fitting options for the pilot fit and
    refits, the seed and the progress bars. Empty for the other sources (``uniform`` etc. are called exactly
    as before)."""
    cfg = ctx.cfg
    if cfg.data.source not in DESIGNED_SOURCES:
        return {}
    unknown = [i for i in range(1, ctx.system.h + 1) if ctx.system.unknown[i - 1]]
    fixed = {i: hp for i in unknown if (hp := fixed_hyperparameters(cfg, i)) is not None}
    d = cfg.data.design
    settings = DesignSettings(
        pilot=d.pilot,
        batches=d.batches,
        candidates=d.candidates,
        face_points=d.face_points,
        edge_points=d.edge_points,
        ascent_steps=d.ascent_steps,
        top_k=d.top_k,
        lr=d.lr,
        restarts=cfg.gp.restarts,
        max_iter=cfg.gp.max_iter,
        learn_noise=cfg.gp.learn_noise,
    )
    if cfg.data.source == "greedy_variance":
        how = ", ".join(
            f"f_{i}: {'fixed hyperparameters' if i in fixed else 'pilot fit + refits'}" for i in unknown
        )
        ctx.log(f"data: greedy maximum-variance design ({how})")
    return {
        "hyperparameters": fixed,
        "design": settings,
        "seed": int(stream_generator(cfg.seed, "gp").initial_seed() % (2**31)),
        "progress": ctx.progress,
    }


def design_record(ctx: StageContext, dataset: DriftDataset | None) -> dict[str, Any] | None:
    """``metrics.json["data_design"]`` for a designed source: per subsystem the design's record with its wall
    times moved to ``timings_s`` (``data_design_f<i>``), so that the metrics stay reproducible; and the actual
    ``N`` (a grid may hold fewer than ``data.samples`` points). ``None`` for the other sources."""
    if dataset is None or dataset.source not in DESIGNED_SOURCES:
        return None
    out: dict[str, Any] = {"source": dataset.source, "subsystems": {}}
    for key, info in dataset.meta.get("design", {}).items():
        info = dict(info)
        for t in ("duration_s", "design_s", "fit_s"):
            if t in info:
                ctx.timings[f"data_design_f{key}{'' if t == 'duration_s' else '_' + t[:-2]}"] = round(
                    float(info.pop(t)), 4
                )
        info["N"] = dataset[int(key)].size
        out["subsystems"][key] = info
        ctx.log(f"data: f_{key}: {info.get('method', dataset.source)} design, N = {info['N']}")
    return out
