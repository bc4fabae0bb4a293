"""A finished run reused without refitting (``docs/how-to.md#reusing-a-run``): :func:`load_run` and
:func:`simulate_run` (``isps-torch simulate RUN_DIR [--set sim.KEY=V ...] [--out DIR]``).

:func:`load_run` rebuilds a finished run's stages from its folder alone — the config (``config.yaml``), the
plant, the models (``model/gp_f<i>.pt`` by :meth:`~isps_torch.gp.DriftGP.load`, ``weights_only``), the error
bounds, the gains and Lipschitz table, the certificate and the region slot (``stages/*.json``) — estimating and
fitting nothing; it works in a fresh process (a worker that simulates a shard of pairs). :func:`simulate_run`
simulates new pairs with the parent's controller into a new run folder that records its parent; only ``sim.*``
and ``output.*`` keys may change, so its ``metrics.json`` is that of a full run of the same config and seed
(except ``timings_s``, the ``parent`` link and the ``integrity`` record).

Before anything is read, the folder's records are checked against the SHA-256 its ``metrics.json`` holds
(:func:`~isps_torch.experiment.run_folder.verify_integrity`), and a factory file against its own: a mismatch,
a missing, truncated or non-finite record is a :class:`~isps_torch.experiment.run_folder.RunFolderError`
naming the file (exit status 2), before anything is written. This is integrity, not authentication: a run
folder's factory is Python code that runs like a script, so reuse only folders whose factory you would run.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..systems import StrictFeedbackSystem
from .config import ConfigError, ExperimentConfig, config_from_dict, config_to_dict, parse_overrides
from .inspection import folder_of_runs
from .integrity import METRICS_FILE, RunFolderError
from .memory import memory_problem
from .report import report
from .run_folder import RunFolder
from .run_records import (
    decoded,
    factory_sha256,
    load_certified_set,
    load_config_of,
    load_data,
    load_models,
    read_record,
    verified_integrity,
)
from .runner import RunResult, result_of, stage_context
from .stages import (
    BoundsResult,
    CertifyResult,
    ControlResult,
    DataResult,
    StageContext,
    StageResults,
    build_system,
    check_against_system,
    simulate,
)
from .stages.certify import certify, certify_from_record
from .stages.common import STAGES_DIR, stderr_log
from .stages.error_bounds import bounds_from_record
from .stages.inputs import region_inputs
from .stages.synthesize import control_from_record
from .stages.system import build_evaluation_plant, input_files
from .stages.tube import CERTIFIED_SET_FILE

__all__ = [
    "LoadedRun",
    "MUTABLE_KEYS",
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

#: The config sections a reused run may change (``certify``: the certify stage runs again with the parent's data,
#: models, bounds and controller).
MUTABLE_SECTIONS = ("sim", "output", "certify")
#: Single keys outside those sections that a reused run may change: they are read by the certify stage only.
MUTABLE_KEYS = ("bounds.uniform.coverage_scan",)
#: The stage records a reused run reads (and copies into its own folder, with the models and the data).
RECORDS = ("models", "bounds", "control", "certify")


@dataclass(frozen=True)
class LoadedRun:
    """A finished run's stages, rebuilt from its folder (:func:`load_run`).

    Attributes:
        run_dir: the folder. config: its validated config. system: the plant.
        stages: data, models, bounds, control, certify (``simulation`` is ``None``).
        metrics: its ``metrics.json``.
    """

    run_dir: Path
    config: ExperimentConfig
    system: StrictFeedbackSystem
    stages: StageResults
    metrics: dict

    @property
    def controller(self):
        return self.stages.control.controller

    @property
    def certificate(self):
        return self.stages.certify.certificate


def load_run(run_dir: str | Path, *, log: Callable[[str], None] | None = None) -> LoadedRun:
    """Rebuild a finished run's stage results from its folder, without fitting or estimating anything.

    The records are checked first against the SHA-256 that ``metrics.json`` holds, the factory file (imported:
    its code runs) against its own; then each record is read and checked (strict JSON, the shapes this version
    writes).

    Args:
        run_dir: the run folder.
        log: where notes go (the factory file imported, a folder without hashes); default: nowhere.

    Returns:
        The :class:`LoadedRun`.

    Raises:
        RunFolderError: the folder has no ``metrics.json`` (an incomplete or failed run: say so), or a record
            is missing, damaged or edited (the message names the file).
        SystemFactoryError: the factory file is missing, or differs from its recorded SHA-256.
    """
    log = log or (lambda msg: None)
    run_dir = Path(run_dir).expanduser().resolve()
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: no such run folder")
    if (holds := folder_of_runs(run_dir)) is not None:
        raise RunFolderError(holds)
    if not (run_dir / METRICS_FILE).is_file():
        raise RunFolderError(
            f"{run_dir}: no {METRICS_FILE}: an incomplete or failed run cannot be reused "
            f"(`isps-torch inspect {run_dir}` says what happened; rerun the config)"
        )
    metrics = read_record(run_dir / METRICS_FILE)
    record = verified_integrity(run_dir, metrics, log)
    cfg = load_config_of(run_dir)
    # every record read and checked before the factory's code runs
    records = {name: read_record(run_dir / STAGES_DIR / f"{name}.json") for name in RECORDS}
    data = load_data(run_dir)
    system = build_system(cfg, factory_sha256=factory_sha256(cfg, record, run_dir), log=log)
    ctx = StageContext(cfg=cfg, system=system, log=log, progress=False)
    return LoadedRun(
        run_dir=run_dir,
        config=cfg,
        system=system,
        stages=load_stages(ctx, run_dir, records=records, data=data),
        metrics=metrics,
    )


def load_stages(
    ctx: StageContext, run_dir: Path, *, records: dict | None = None, data: DataResult | None = None
) -> StageResults:
    """The stages before the simulation, from ``run_dir``'s files (``ctx.cfg`` may differ in ``sim``).

    Args:
        ctx: the context (config and plant) of the run.
        run_dir: the run folder.
        records: the stage records already read (:func:`read_record`), else read here.
        data: ``dataset.npz`` already read (:func:`load_data`), else read here.

    Returns:
        The data, models, bounds, control and certify results (``simulation`` is ``None``).
    """
    paths = {name: run_dir / STAGES_DIR / f"{name}.json" for name in RECORDS}
    rec = records if records is not None else {name: read_record(path) for name, path in paths.items()}
    data = data if data is not None else load_data(run_dir)
    models = decoded(paths["models"], load_models, ctx, run_dir, rec["models"])
    bounds: BoundsResult = decoded(paths["bounds"], bounds_from_record, rec["bounds"])
    control: ControlResult = decoded(paths["control"], control_from_record, ctx, models, rec["control"])
    certified: CertifyResult = decoded(
        paths["certify"],
        certify_from_record,
        ctx,
        bounds,
        control,
        rec["certify"],
        load_certified_set(run_dir),
    )
    return StageResults(data=data, models=models, bounds=bounds, control=control, certify=certified)


def check_reuse_overrides(overrides: Sequence[str]) -> None:
    """Only ``sim.*``, ``certify.*``, ``output.*`` and :data:`MUTABLE_KEYS` may change: anything else is a
    :class:`ConfigError` naming the key."""
    for key, _ in parse_overrides(list(overrides)):
        if key in MUTABLE_KEYS:
            continue
        if key.split(".", 1)[0] not in MUTABLE_SECTIONS or "." not in key:
            raise ConfigError(
                f"--set {key}: a reused run may change only sim.*, certify.* and output.* keys and "
                f"{', '.join(MUTABLE_KEYS)} (the data, models, bounds, controller and certificate are the parent "
                "run's); run the config again to change it"
            )


def simulate_run(
    run_dir: str | Path,
    overrides: Sequence[str] = (),
    *,
    out_dir: str | Path | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> RunResult:
    """Simulate new pairs with a finished run's controller and certificate into a new run folder.

    Args:
        run_dir: the parent run (must have ``metrics.json``).
        overrides: ``["sim.pairs=10000", ...]``: ``sim.*``, ``certify.*``, ``output.*`` keys and
            ``bounds.uniform.coverage_scan`` only (a ``certify.*`` or scan change runs the certify stage again).
        out_dir: where the new run folder goes (default: ``output.dir`` if overridden, else beside the parent).
        progress: show progress bars.
        log: where the run's lines go (default: printed).

    Returns:
        The new run's :class:`~isps_torch.experiment.runner.RunResult`.
    """
    log = log or stderr_log
    check_reuse_overrides(overrides)
    t0 = time.perf_counter()
    parent = load_run(run_dir, log=log)  # every record checked, nothing written yet
    where = [f"output.dir={out_dir}"] if out_dir is not None else []
    if out_dir is None and not any(o.strip().startswith("output.dir=") for o in overrides):
        where = [f"output.dir={parent.run_dir.parent}"]
    cfg = config_from_dict(
        config_to_dict(parent.config), source="(reused run)", overrides=[*overrides, *where]
    )
    check_against_system(cfg, parent.system, data_file=False)  # the data are the parent's dataset.npz
    if (problem := memory_problem(cfg)) is not None:
        raise ConfigError(f"invalid overrides of {parent.run_dir}:\n  {problem}")
    plant = build_evaluation_plant(cfg, parent.system, log=log)  # a structure-only system's, if any
    torch.set_num_threads(cfg.threads or 1)
    load_s = round(time.perf_counter() - t0, 4)
    run = RunFolder.create(cfg.output.dir, cfg.name)
    log(f"run folder: {run.root} (reusing {parent.run_dir}: no data collected, no GP fitted)")
    link = {"run_dir": str(parent.run_dir), "reused": ["data", *RECORDS], "gp_fit": False}
    with run:
        run.annotate(parent=link)
        _copy_parent_files(run, parent.run_dir)
        run.write_yaml("config.yaml", config_to_dict(cfg))
        with stage_context(
            cfg, parent.system, run, progress=progress, log=log, evaluation_plant=plant
        ) as ctx:
            ctx.timings.update({"load_parent": load_s, "gp_fit": 0.0})
            ctx = dataclasses.replace(ctx, started=ctx.started - load_s)
            certified = parent.stages.certify
            why = certify_again(parent, cfg)
            if why:  # the region and the certified set are those of the input asked for
                log(f"certify: the stage runs again ({why})")
                certified = certify(ctx, parent.stages.bounds, parent.stages.control)
            simulation = simulate(ctx, parent.stages.control, certified)
            stages = dataclasses.replace(parent.stages, certify=certified, simulation=simulation)
            metrics = report(ctx, stages, config_path=parent.metrics.get("config_path"))
        metrics["parent"] = link
        run.finalize(metrics, inputs=input_files(cfg))
    return result_of(run, metrics, stages)


def certify_again(parent: LoadedRun, cfg: ExperimentConfig) -> str | None:
    """Why a reused run must run the certify stage again (``None``: the parent's serves): its region and
    certified set were computed for another input (``sim.v_hat``, the input deviation of its families), or
    the new families need a certified set the parent did not build."""
    if region_inputs(parent.config) != region_inputs(cfg):
        return "sim.v_hat or the input deviation of the pairs changed"
    if parent.config.certify != cfg.certify:
        return "certify.* changed"
    scan = [u.coverage_scan if u is not None else None for u in (parent.config.bounds.uniform, cfg.bounds.uniform)]
    if scan[0] != scan[1]:
        return "bounds.uniform.coverage_scan changed"
    cs = parent.stages.certify.certified_set
    if cfg.certify.enabled and "certified_input" in cfg.sim.families and (cs is None or cs.input_set is None):
        return "certified_input pairs need the certified set of their input deviation"
    return None


def _copy_parent_files(run: RunFolder, parent_dir: Path) -> None:
    """The parent's data, models and stage records, byte for byte: the new folder is a complete run too."""
    names = ["dataset.npz", CERTIFIED_SET_FILE, *(f"{STAGES_DIR}/{r}.json" for r in RECORDS)]
    names += [p.relative_to(parent_dir).as_posix() for p in sorted((parent_dir / "model").glob("*.pt"))]
    for rel in names:
        src = parent_dir / rel
        if src.is_file():
            run.write_bytes(rel, src.read_bytes())
