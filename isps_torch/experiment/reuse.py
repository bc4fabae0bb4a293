"""A finished run reused without refitting (issue 14 item 2): :func:`load_run` and :func:`simulate_run`
(``isps-torch simulate RUN_DIR [--set sim.KEY=V ...] [--out DIR]``).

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
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from ..gp import DriftGP
from ..gp.drift import GPFileError
from ..systems import StrictFeedbackSystem
from .config import (
    ConfigError,
    ExperimentConfig,
    _resolve_paths,
    config_from_dict,
    config_to_dict,
    parse_overrides,
    yaml_load,
)
from .report import report
from .run_folder import INTEGRITY_KEY, METRICS_FILE, RunFolder, RunFolderError, verify_integrity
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
from .stages.system import input_files
from .stages.tube import CERTIFIED_SET_FILE, CERTIFIED_SET_KEYS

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


def _first_nonfinite(obj, where: str = "$") -> tuple[str, float] | None:
    """Where the first NaN/±inf of a parsed JSON tree is (a strict record holds none), or ``None``."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return where, obj
    if isinstance(obj, dict):
        items = ((f"{where}.{k}", v) for k, v in obj.items())
    elif isinstance(obj, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for w, v in items:
        found = _first_nonfinite(v, w)
        if found is not None:
            return found
    return None


def read_record(path: Path) -> dict:
    """A JSON record of a run folder (``stages/*.json``, ``metrics.json``), checked: it exists, parses, is a
    mapping and holds no NaN/Infinity (the run writes strict JSON, so one is damage or an edit).

    Args:
        path: the file.

    Returns:
        The parsed record.

    Raises:
        RunFolderError: naming the file (and the key of a non-finite value).
    """
    if not path.is_file():
        raise RunFolderError(
            f"{path}: missing (written by isps_torch before its stage records existed, or deleted): rerun the "
            "config to reuse it"
        )
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RunFolderError(f"{path}: not valid JSON ({exc}): the file is damaged or truncated") from None
    if not isinstance(rec, dict):
        raise RunFolderError(f"{path}: not a record (a JSON object), got {type(rec).__name__}")
    bad = _first_nonfinite(rec)
    if bad is not None:
        raise RunFolderError(
            f"{path}: {bad[0].removeprefix('$.')} is {json.dumps(bad[1])}: run records are strict JSON (no "
            "NaN or Infinity), so the file was edited or damaged"
        )
    return rec


# kept for the shard workers and older callers
_read_json = read_record


def _decoded(path: Path, build: Callable, *args):
    """``build(*args)`` of a record read from ``path``; a record of the wrong shape names the file."""
    try:
        return build(*args)
    except (RunFolderError, GPFileError):
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise RunFolderError(
            f"{path}: not a record this version can read ({type(exc).__name__}: {exc}): damaged or edited; "
            "rerun the config"
        ) from None


def load_config_of(run_dir: Path, overrides: Sequence[str] | None = None) -> ExperimentConfig:
    """The resolved config a run folder saved (``config.yaml``), with ``overrides`` applied.

    Relative input paths (a folder written before they were saved absolute) are resolved against the run
    folder first, then the working directory, like any config's.

    Args:
        run_dir: the run folder.
        overrides: ``--set`` overrides.

    Returns:
        The validated config.

    Raises:
        RunFolderError: no ``config.yaml``, or one that is not YAML. ConfigError: one that does not validate.
    """
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise RunFolderError(f"{run_dir}: no config.yaml: not a run folder")
    try:
        data = yaml_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RunFolderError(f"{path}: not valid YAML ({type(exc).__name__}: {exc}): damaged") from None
    cfg = config_from_dict(data, source=repr(str(path)), overrides=list(overrides or []))
    return _resolve_paths(cfg, run_dir)


def verified_integrity(run_dir: Path, metrics: dict, log: Callable[[str], None]) -> dict | None:
    """The folder's integrity record, after checking every record against it (the factory is checked when it
    is imported); ``None`` for a folder written before the hashes existed (said in the log).

    Args:
        run_dir: the run folder.
        metrics: its ``metrics.json``.
        log: where the note about a folder without hashes goes.

    Returns:
        ``metrics["integrity"]``, or ``None``.

    Raises:
        RunFolderError: a record is missing, differs from its SHA-256 or is not recorded; the message names
            each file.
    """
    record = metrics.get(INTEGRITY_KEY)
    if record is None:
        log(
            f"note: {run_dir / METRICS_FILE} holds no SHA-256 of the records (written before isps_torch recorded "
            "them): they are read unchecked"
        )
        return None
    problems = verify_integrity(run_dir, record, inputs=False)
    if problems:
        raise RunFolderError(
            f"{run_dir}: refused: {len(problems)} record(s) fail the integrity check (SHA-256 in "
            f"{METRICS_FILE}; integrity, not authentication):\n  " + "\n  ".join(problems)
        )
    return record


def factory_sha256(cfg: ExperimentConfig, record: dict | None, run_dir: Path) -> str | None:
    """The SHA-256 a reused run's factory file must have.

    Args:
        cfg: the run's config.
        record: its integrity record (``None``: a folder without hashes).
        run_dir: the run folder (for the message).

    Returns:
        The hex digest, or ``None`` (no factory, or no record to compare with).

    Raises:
        RunFolderError: the config names a factory that the record holds no SHA-256 of.
    """
    if cfg.system.factory is None or record is None:
        return None
    entry = (record.get("inputs") or {}).get("system.factory")
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        raise RunFolderError(
            f"{run_dir / METRICS_FILE}: the config names system.factory but the integrity record holds no "
            "SHA-256 of it (edited or damaged)"
        )
    return entry["sha256"]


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
    models = _decoded(paths["models"], load_models, ctx, run_dir, rec["models"])
    bounds: BoundsResult = _decoded(paths["bounds"], bounds_from_record, rec["bounds"])
    control: ControlResult = _decoded(paths["control"], control_from_record, ctx, models, rec["control"])
    certified: CertifyResult = _decoded(
        paths["certify"],
        certify_from_record,
        ctx,
        bounds,
        control,
        rec["certify"],
        load_certified_set(run_dir),
    )
    return StageResults(data=data, models=models, bounds=bounds, control=control, certify=certified)


def load_data(run_dir: Path) -> DataResult:
    """``dataset.npz`` as arrays (a reused run fits nothing, so no :class:`~isps_torch.data.DriftDataset`)."""
    path = run_dir / "dataset.npz"
    if not path.is_file():
        return DataResult(dataset=None, arrays={})
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - a truncated or damaged file: named
        raise RunFolderError(
            f"{path}: cannot be read ({type(exc).__name__}: {exc}): damaged or truncated"
        ) from None
    bad = [k for k, v in arrays.items() if v.dtype.kind == "f" and not np.isfinite(v).all()]
    if bad:
        raise RunFolderError(f"{path}: non-finite values in {bad}: damaged or edited")
    return DataResult(dataset=None, arrays=arrays)


def load_certified_set(run_dir: Path) -> dict | None:
    """``certified_set.npz`` as arrays (``None`` when the run has none)."""
    path = run_dir / CERTIFIED_SET_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - a truncated or damaged file: named
        raise RunFolderError(
            f"{path}: cannot be read ({type(exc).__name__}: {exc}): damaged or truncated"
        ) from None
    missing = [k for k in CERTIFIED_SET_KEYS if k not in arrays]
    if missing:
        raise RunFolderError(f"{path}: no {missing}: damaged or written by another version")
    # +-inf are meaningful there (terminal_time of a state not certified, margin -inf); NaN never is
    bad = [k for k, v in arrays.items() if v.dtype.kind == "f" and np.isnan(v).any()]
    if bad:
        raise RunFolderError(f"{path}: NaN in {bad}: damaged or edited")
    return arrays


def load_models(ctx: StageContext, run_dir: Path, rec: dict) -> ModelsResult:
    """``mu_i`` per subsystem: the saved GPs (``DriftGP.load``, ``weights_only``), true drifts, or zero."""
    system = ctx.system
    drift_models, gps = [], {}
    if len(rec["kinds"]) != system.h:
        raise ValueError(f"'kinds' has {len(rec['kinds'])} entries for h = {system.h} subsystems")
    for i, kind in enumerate(rec["kinds"], start=1):
        if kind == "true":
            drift_models.append(system.drifts[i - 1])
        elif kind == "zero":
            drift_models.append(None)
        elif kind == "gp":
            path = run_dir / rec["files"][str(i)]
            if not path.is_file():
                raise RunFolderError(f"{path}: missing (stages/models.json names it as the GP of f_{i})")
            gps[i] = DriftGP.load(path)
            drift_models.append(gps[i].posterior)
        else:
            raise ValueError(f"unknown model kind {kind!r} of f_{i}")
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
        progress: show progress bars.
        log: where the run's lines go (default: printed).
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
        run.finalize(metrics, inputs=input_files(cfg))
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
