"""A finished run reused without refitting (issue 14 item 2): :func:`load_run` and :func:`simulate_run`
(``isps-torch simulate RUN_DIR [--set sim.KEY=V ...] [--out DIR]``).

:func:`load_run` rebuilds a finished run's stages from its folder alone — the config (``config.yaml``), the
plant, the models (``model/gp_f<i>.pt`` by :meth:`~isps_torch.gp.DriftGP.load`, ``weights_only``), the error
bounds, the gains and Lipschitz table, the certificate and the region slot (``stages/*.json``) — estimating and
fitting nothing; it works in a fresh process (a worker that simulates a shard of pairs). :func:`simulate_run`
simulates new pairs with the parent's controller into a new run folder that records its parent; only ``sim.*``
and ``output.*`` keys may change, so its ``metrics.json`` is that of a full run of the same config and seed
(except ``timings_s`` and the ``parent`` link).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..gp import DriftGP
from ..systems import StrictFeedbackSystem
from .config import (
    ConfigError,
    ExperimentConfig,
    config_from_dict,
    config_to_dict,
    parse_overrides,
    yaml_load,
)
from .report import report
from .run_folder import METRICS_FILE, RunFolder, RunFolderError
from .runner import RunResult, result_of, stage_context
from .stages import (
    BoundsResult,
    CertifyResult,
    ControlResult,
    DataResult,
    ModelsResult,
    StageContext,
    StageResults,
    build_system,
    check_against_system,
    simulate,
)
from .stages.bounds import bounds_from_record
from .stages.certify import certify, certify_from_record, region_inputs
from .stages.common import STAGES_DIR, stderr_log
from .stages.control import control_from_record
from .stages.tube import CERTIFIED_SET_FILE

#: The config sections a reused run may change.
MUTABLE_SECTIONS = ("sim", "output")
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


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise RunFolderError(
            f"{path.parent if path.parent.name != STAGES_DIR else path.parent.parent}: no {path.name} "
            f"(written by isps_torch before its stage records existed?): rerun the config to reuse it"
        )
    return json.loads(path.read_text())


def load_config_of(run_dir: Path, overrides: Sequence[str] | None = None) -> ExperimentConfig:
    """The resolved config a run folder saved (``config.yaml``), with ``overrides`` applied."""
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunFolderError(f"{run_dir}: no config.yaml: not a run folder")
    return config_from_dict(
        yaml_load(path.read_text()), source=repr(str(path)), overrides=list(overrides or [])
    )


def load_run(run_dir: str | Path, *, log: Callable[[str], None] | None = None) -> LoadedRun:
    """Rebuild a finished run's stage results from its folder, without fitting or estimating anything.

    Raises:
        RunFolderError: the folder has no ``metrics.json`` (an incomplete or failed run: say so), or lacks
            a file the stages need.
    """
    run_dir = Path(run_dir).expanduser().resolve()
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: no such run folder")
    if not (run_dir / METRICS_FILE).is_file():
        raise RunFolderError(
            f"{run_dir}: no {METRICS_FILE}: an incomplete or failed run cannot be reused "
            f"(`isps-torch inspect {run_dir}` says what happened; rerun the config)"
        )
    cfg = load_config_of(run_dir)
    system = build_system(cfg)
    ctx = StageContext(cfg=cfg, system=system, log=log or (lambda msg: None), progress=False)
    return LoadedRun(
        run_dir=run_dir,
        config=cfg,
        system=system,
        stages=load_stages(ctx, run_dir),
        metrics=json.loads((run_dir / METRICS_FILE).read_text()),
    )


def load_stages(ctx: StageContext, run_dir: Path) -> StageResults:
    """The stages before the simulation, from ``run_dir``'s files (``ctx.cfg`` may differ in ``sim``)."""
    rec = {name: _read_json(run_dir / STAGES_DIR / f"{name}.json") for name in RECORDS}
    data = load_data(run_dir)
    models = load_models(ctx, run_dir, rec["models"])
    bounds: BoundsResult = bounds_from_record(rec["bounds"])
    control: ControlResult = control_from_record(ctx, models, rec["control"])
    certified: CertifyResult = certify_from_record(
        ctx, bounds, control, rec["certify"], load_certified_set(run_dir)
    )
    return StageResults(data=data, models=models, bounds=bounds, control=control, certify=certified)


def load_data(run_dir: Path) -> DataResult:
    """``dataset.npz`` as arrays (a reused run fits nothing, so no :class:`~isps_torch.data.DriftDataset`)."""
    path = run_dir / "dataset.npz"
    if not path.is_file():
        return DataResult(dataset=None, arrays={})
    with np.load(path) as z:
        return DataResult(dataset=None, arrays={k: z[k] for k in z.files})


def load_certified_set(run_dir: Path) -> dict | None:
    """``certified_set.npz`` as arrays (``None`` when the run has none)."""
    path = run_dir / CERTIFIED_SET_FILE
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def load_models(ctx: StageContext, run_dir: Path, rec: dict) -> ModelsResult:
    """``mu_i`` per subsystem: the saved GPs (``DriftGP.load``, ``weights_only``), true drifts, or zero."""
    system = ctx.system
    drift_models, gps = [], {}
    for i, kind in enumerate(rec["kinds"], start=1):
        if kind == "true":
            drift_models.append(system.drifts[i - 1])
        elif kind == "zero":
            drift_models.append(None)
        else:
            gps[i] = DriftGP.load(run_dir / rec["files"][str(i)])
            drift_models.append(gps[i].posterior)
    return ModelsResult(
        drift_models=tuple(drift_models),
        gps=gps,
        kinds=tuple(rec["kinds"]),
        fit_info=rec["fit_info"],
        roundoff={int(i): r for i, r in rec["roundoff"].items()},
    )


def check_reuse_overrides(overrides: Sequence[str]) -> None:
    """Only ``sim.*`` and ``output.*`` may change: anything else is a :class:`ConfigError` naming the key."""
    for key, _ in parse_overrides(list(overrides)):
        if key.split(".", 1)[0] not in MUTABLE_SECTIONS or "." not in key:
            raise ConfigError(
                f"--set {key}: a reused run may change only sim.* and output.* keys (the data, models, bounds, "
                "controller and certificate are the parent run's); run the config again to change it"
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
        overrides: ``["sim.pairs=10000", ...]``: ``sim.*`` and ``output.*`` keys only.
        out_dir: where the new run folder goes (default: ``output.dir`` if overridden, else beside the parent).
    """
    log = log or stderr_log
    check_reuse_overrides(overrides)
    t0 = time.perf_counter()
    parent = load_run(run_dir, log=log)
    where = [f"output.dir={out_dir}"] if out_dir is not None else []
    if out_dir is None and not any(o.strip().startswith("output.dir=") for o in overrides):
        where = [f"output.dir={parent.run_dir.parent}"]
    cfg = config_from_dict(
        config_to_dict(parent.config), source="(reused run)", overrides=[*overrides, *where]
    )
    check_against_system(cfg, parent.system)
    torch.set_num_threads(cfg.threads or 1)
    load_s = round(time.perf_counter() - t0, 4)
    run = RunFolder.create(cfg.output.dir, cfg.name)
    log(f"run folder: {run.root} (reusing {parent.run_dir}: no data collected, no GP fitted)")
    link = {"run_dir": str(parent.run_dir), "reused": ["data", *RECORDS], "gp_fit": False}
    with run:
        run.annotate(parent=link)
        _copy_parent_files(run, parent.run_dir)
        run.write_yaml("config.yaml", config_to_dict(cfg))
        with stage_context(cfg, parent.system, run, progress=progress, log=log) as ctx:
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
        run.finalize(metrics)
    return result_of(run, metrics, stages)


def certify_again(parent: LoadedRun, cfg: ExperimentConfig) -> str | None:
    """Why a reused run must run the certify stage again (``None``: the parent's serves): its region and
    certified set were computed for another input (``sim.v_hat``, the input deviation of its families), or
    the new families need a certified set the parent did not build."""
    if region_inputs(parent.config) != region_inputs(cfg):
        return "sim.v_hat or the input deviation of the pairs changed"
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
