"""Sweeps: the product of config axes, each run a task on local processes or a Ray cluster (SPEC §15; issue 13).

``isps-torch sweep CONFIG --axis KEY=V1,V2,... [--axis ...]`` expands a base config (with ``--set`` overrides)
and axes of values into runs, the product of the axes in the order given (the last axis varies fastest). Each
axis is a config key path whose values are parsed exactly like ``--set`` values (YAML); ``,`` separates values
outside brackets and quotes, so ``--axis controller.gains=auto,[1.5,3,12]`` has two values.

Everything is validated before anything runs: each run's config is loaded and checked against its system, and a
bad axis (an unknown key, a value of the wrong type, an empty axis, a repeated value) is a :class:`SweepError`
(exit status 2) naming the axis and the key.

Backends (the same tasks, the same numbers):

* ``local`` (the default, nothing new to install): ``N`` worker processes (``spawn``), each importing the package
  once and running tasks one after another, with its torch threads pinned (``threads``, 1 by default, so that
  ``workers × threads ≤ cores`` unless ``oversubscribe``). The processes are managed here, not by a
  ``ProcessPoolExecutor`` (which breaks as a whole when one worker is killed): a worker that dies (SIGKILL, the
  OOM killer, a segfault) marks its run failed with the signal, is replaced, and the other runs finish.
* ``ray``: one Ray task per run (``max_retries=0``: a killed task is reported, not retried) on
  ``ray.init(address=...)`` or, without an address, on a local cluster of ``workers × threads`` CPUs. Ray is an
  optional extra (``pip install -e ".[ray]"``). On a multi-node cluster the package must be installed on every
  node and the sweep folder should be on storage all nodes see (the headline metrics come back with the task
  result either way).

The sweep folder (``--out``; default ``<output.dir>/<name>_sweep``) is claimed atomically: a folder that holds
another sweep is never reused (``DIR_2``, ``DIR_3``, ... as for run folders), and a lock held while the sweep
runs keeps a second sweep (or ``--resume``) out of it. Each run writes its usual run folder inside it (named
``<name>-<index>_<axis values>``, created with :meth:`RunFolder.create`, so two attempts never share a folder).
The sweep writes, atomically and after every finished run:

* ``sweep.json``: the axes, every run's overrides, status (``pending``, ``running``, ``complete``, ``failed``),
  error, wall time and headline metrics (``k``, ``c_corrected``, ``rho_bar``, ``error_bound``, the Monte Carlo
  interval, violations, ``region_radius`` where the run has a region);
* ``sweep.csv``: the same, one row per run;

and at the end a figure per numeric axis (``figures/sweep_<key>.png``: the headline metrics against the axis,
seeds as spread) and TensorBoard hparams across the runs (``hparams/<run>/``), so that
``tensorboard --logdir SWEEP_DIR`` compares them in its HParams dashboard.

``resume=True`` (``--resume --out SWEEP_DIR``) reruns exactly the runs whose folder has no ``metrics.json``
(failed, killed, never started), after checking that the config, overrides and axes are those of the sweep.

Fault-injection hook for tests: ``ISPS_TORCH_SWEEP_FAULT="INDEX:MODE[,INDEX:MODE]"`` makes run ``INDEX`` (0-based)
``kill`` its own worker with SIGKILL, ``hold`` (write its worker's pid to ``SWEEP_DIR/.faults/<index>.pid`` and
sleep, so that a test can kill it), or ``raise`` an error, right after its run folder is created.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import os
import re
import shutil
import signal
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from . import _workers
from .config import ConfigError, _resolve_paths, config_from_dict, parse_overrides, yaml_load
from .run_folder import METRICS_FILE, STATUS_FILE, atomic_write, inspect_run, to_strict_json

__all__ = [
    "Axis",
    "SweepError",
    "SweepPlan",
    "SweepResult",
    "SweepRun",
    "headline_metrics",
    "parse_axis",
    "plan_sweep",
    "run_sweep",
]

SWEEP_FILE = "sweep.json"
CSV_FILE = "sweep.csv"
LOCK_FILE = ".sweep.lock"
FAULT_ENV = "ISPS_TORCH_SWEEP_FAULT"
_FORMAT = 1
#: Keys a sweep sets itself for every run; an axis on them is refused.
_RESERVED = {"name": "the sweep names each run", "output.dir": "runs go into the sweep folder (--out)"}
_RESERVED_PREFIX = ("output.dir",)


class SweepError(ConfigError):
    """A bad sweep (axes, folder, backend, workers): nothing has run. The CLI exits with status 2."""


# ---------------------------------------------------------------------------------------------- axes
@dataclass(frozen=True)
class Axis:
    """One sweep axis: a config key path and its values (parsed as ``--set`` values are, i.e. YAML).

    Attributes:
        key: the dotted config key path, e.g. ``data.samples``.
        values: the parsed values, in order.
        texts: each value as a ``--set`` value text (what ``key=text`` sets).
    """

    key: str
    values: tuple[Any, ...]
    texts: tuple[str, ...]

    @property
    def numeric(self) -> bool:
        """Whether every value is a number (not a bool): the axis then gets a figure."""
        return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in self.values)

    def to_dict(self) -> dict:
        return {"key": self.key, "values": list(self.values), "texts": list(self.texts)}


def _split_top_level(text: str) -> list[str]:
    """Split on commas that are outside ``[]``/``{}`` and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return parts


def parse_axis(spec: str) -> Axis:
    """``"KEY=V1,V2,..."`` → :class:`Axis` (values parsed like ``--set`` values).

    Raises:
        SweepError: no ``=``, a bad key, an empty axis or an empty value, a value that is not YAML, brackets
            that do not close, a repeated value; the message names the axis.
    """
    if "=" not in spec:
        raise SweepError(f"--axis expects KEY=V1,V2,..., got {spec!r}")
    key, raw = spec.split("=", 1)
    key = key.strip()
    if not raw.strip():
        raise SweepError(f"--axis {key}: the axis is empty (give at least one value: {key}=V1,V2,...)")
    texts = [t.strip() for t in _split_top_level(raw)]
    if any(not t for t in texts):
        raise SweepError(f"--axis {key}: an empty value in {raw!r} (values are separated by ',')")
    values = []
    for t in texts:
        try:
            ((k, v),) = parse_overrides([f"{key}={t}"])
        except ConfigError as exc:
            raise SweepError(f"--axis {key}: {exc}") from None
        values.append(v)
    return _make_axis(key, values, texts)


def _make_axis(key: str, values: Sequence[Any], texts: Sequence[str]) -> Axis:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*", key):
        raise SweepError(f"--axis: bad key {key!r} (a dotted config key path such as data.samples)")
    if key in _RESERVED or key.startswith(tuple(p + "." for p in _RESERVED_PREFIX)) or key == "output":
        raise SweepError(f"--axis {key}: this key cannot be swept ({_RESERVED.get(key, 'set by the sweep')})")
    if not values:
        raise SweepError(f"--axis {key}: the axis is empty (give at least one value)")
    seen = []
    for v in values:
        if any(v == s and type(v) is type(s) for s in seen):
            raise SweepError(f"--axis {key}: the value {v!r} appears twice")
        seen.append(v)
    return Axis(key=key, values=tuple(values), texts=tuple(texts))


def _as_axes(axes: Sequence[str | Axis] | Mapping[str, Sequence[Any]]) -> list[Axis]:
    if isinstance(axes, Mapping):
        out = []
        for key, vals in axes.items():
            if isinstance(vals, (str, bytes)) or not isinstance(vals, Sequence):
                raise SweepError(f"axis {key}: give a list of values, got {vals!r}")
            out.append(_make_axis(key, list(vals), [json.dumps(v) for v in vals]))
    else:
        out = [a if isinstance(a, Axis) else parse_axis(a) for a in axes]
    keys = [a.key for a in out]
    for i, a in enumerate(keys):
        for b in keys[:i]:
            if a == b:
                raise SweepError(f"--axis {a}: given twice (put all its values in one axis)")
            if a.startswith(b + ".") or b.startswith(a + "."):
                raise SweepError(f"--axis {a} and --axis {b} overlap (one is inside the other)")
    return out


# ---------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its index in the product, its name (the run folder's) and its axis values."""

    index: int
    name: str
    values: dict
    sets: tuple[str, ...]  # the axis overrides "key=text"


@dataclass(frozen=True)
class SweepPlan:
    """The validated expansion of a base config and its axes (nothing has run).

    Attributes:
        config_path: the base config file (absolute).
        config_text: its text (sent to the workers, which need not see the file).
        base_overrides: the ``--set`` overrides applied to every run (before the axis values).
        axes: the axes.
        runs: one :class:`SweepRun` per element of the product, the last axis fastest.
        base_name: the base config's ``name``.
        output_dir: the base config's ``output.dir`` (the default parent of the sweep folder).
    """

    config_path: Path
    config_text: str
    base_overrides: tuple[str, ...]
    axes: tuple[Axis, ...]
    runs: tuple[SweepRun, ...]
    base_name: str
    output_dir: str

    def identity(self) -> dict:
        """What must match for ``--resume``: config, overrides and axes."""
        return {
            "config": str(self.config_path),
            "base_overrides": list(self.base_overrides),
            "axes": [{"key": a.key, "texts": list(a.texts)} for a in self.axes],
        }


def _slug(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    text = re.sub(r"[^A-Za-z0-9.\-]+", "-", text).strip("-.")
    return text or "x"


def _run_name(base: str, index: int, axes: Sequence[Axis], values: Sequence[Any]) -> str:
    tails = [a.key.rsplit(".", 1)[-1] for a in axes]
    labels = [a.key if tails.count(t) > 1 else t for a, t in zip(axes, tails, strict=True)]
    parts = [f"{lab}-{_slug(v)}" for lab, v in zip(labels, values, strict=True)]
    name = f"{base}-{index:03d}" + ("_" + "_".join(parts) if parts else "")
    return name[:120]


def _load_run_config(config_text: str, config_path: Path, overrides: Sequence[str]):
    """Exactly :func:`~isps_torch.experiment.config.load_config`, from the file's text."""
    try:
        data = yaml_load(config_text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {str(config_path)!r} is not valid YAML: {exc}") from None
    cfg = config_from_dict(data, source=repr(str(config_path)), overrides=list(overrides))
    return _resolve_paths(cfg, config_path.parent)


def plan_sweep(
    config: str | os.PathLike,
    axes: Sequence[str | Axis] | Mapping[str, Sequence[Any]],
    *,
    overrides: Sequence[str] = (),
    check_systems: bool = True,
) -> SweepPlan:
    """Expand and validate a sweep: every run's config is loaded (and checked against its system).

    Args:
        config: the base config file.
        axes: ``["seed=0,1,2", "data.samples=60,100"]`` (CLI form), :class:`Axis` objects, or a mapping
            ``{"seed": [0, 1, 2]}``.
        overrides: ``--set`` overrides for every run (applied before the axis values).
        check_systems: also build each run's system and run the checks that need its dimensions.

    Raises:
        SweepError: a bad axis, or a run whose config is invalid (the message names the axis values).
        ConfigError: the base config itself is invalid.
    """
    path = Path(config).expanduser()
    if not path.is_file():
        raise SweepError(f"config file {str(path)!r} does not exist")
    text = path.read_text()
    path = path.resolve()
    ax = _as_axes(axes)
    base_cfg = _load_run_config(text, path, overrides)  # the base config alone must be valid
    runs = []
    built: dict[str, Any] = {}
    for index, combo in enumerate(itertools.product(*[range(len(a.values)) for a in ax])):
        values = [a.values[j] for a, j in zip(ax, combo, strict=True)]
        sets = tuple(f"{a.key}={a.texts[j]}" for a, j in zip(ax, combo, strict=True))
        name = _run_name(base_cfg.name, index, ax, values)
        where = ", ".join(sets) or "(no axes)"
        try:
            cfg = _load_run_config(text, path, [*overrides, *sets, f"name={name}"])
            if check_systems:
                _check_system(cfg, built)
        except ConfigError as exc:
            raise SweepError(f"sweep run {index} ({where}): {_axis_hint(exc, ax)}{exc}") from None
        except Exception as exc:  # e.g. a user factory that fails: a bad config all the same
            raise SweepError(f"sweep run {index} ({where}): {type(exc).__name__}: {exc}") from None
        runs.append(
            SweepRun(
                index=index, name=name, values=dict(zip([a.key for a in ax], values, strict=True)), sets=sets
            )
        )
    return SweepPlan(
        config_path=path,
        config_text=text,
        base_overrides=tuple(overrides),
        axes=tuple(ax),
        runs=tuple(runs),
        base_name=base_cfg.name,
        output_dir=base_cfg.output.dir,
    )


def _axis_hint(exc: Exception, axes: Sequence[Axis]) -> str:
    msg = str(exc)
    for a in axes:
        # the config error names the key path: say which axis it is
        if re.search(rf"(^|\s|\.){re.escape(a.key)}(\b|:|\[|\.)", msg) or a.key in msg:
            return f"--axis {a.key}: "
    return ""


def _check_system(cfg, cache: dict) -> None:
    from ..systems import SystemFactoryError
    from .runner import build_system, check_against_system

    key = json.dumps(cfg.system.model_dump(mode="json"), sort_keys=True)
    try:
        system = cache.get(key) or build_system(cfg)
    except SystemFactoryError as exc:
        raise ConfigError(str(exc)) from None
    cache[key] = system
    check_against_system(cfg, system)


# ---------------------------------------------------------------------------------------------- headline
def headline_metrics(metrics: Mapping[str, Any]) -> dict:
    """The sweep's summary of one run's ``metrics.json`` (SPEC §11 keys; ``None`` where absent or undefined).

    ``k``, ``c_corrected``, ``c_tilde``, ``certified``, ``rho_bar`` and ``error_bound`` (per subsystem, ``None``
    where known), the Monte Carlo interval (``mc_lower``, ``mc_upper``, ``mc_confidence``), the violation
    counts, ``pairs``, ``status_counts``, ``final_closeness_max``, ``region_radius`` (``metrics["region"]
    ["radius"]`` where the run has a region) and the run's own wall time ``wall_s`` (``timings_s.total``).
    """
    mc = metrics.get("mc_probability") or {}
    v = metrics.get("violations") or {}
    region = metrics.get("region")
    radius = region.get("radius") if isinstance(region, Mapping) else None
    return {
        "k": metrics.get("k"),
        "c_corrected": metrics.get("c_corrected"),
        "c_tilde": metrics.get("c_tilde"),
        "certified": metrics.get("certified"),
        "rho_bar": metrics.get("rho_bar"),
        "error_bound": metrics.get("error_bound"),
        "mc_lower": mc.get("lower"),
        "mc_upper": mc.get("upper"),
        "mc_confidence": mc.get("confidence"),
        "violations_paper": v.get("paper"),
        "violations_corrected": v.get("corrected"),
        "violations_paper_in_box": v.get("paper_in_box"),
        "violations_corrected_in_box": v.get("corrected_in_box"),
        "pairs": metrics.get("pairs"),
        "status_counts": metrics.get("status_counts"),
        "final_closeness_max": metrics.get("final_closeness_max"),
        "region_radius": radius if isinstance(radius, (int, float)) else None,
        "wall_s": (metrics.get("timings_s") or {}).get("total"),
    }


# ---------------------------------------------------------------------------------------------- one task
def _task_dict(plan: SweepPlan, run: SweepRun, sweep_dir: Path, threads: int, fault: str | None) -> dict:
    return {
        "index": run.index,
        "name": run.name,
        "config_path": str(plan.config_path),
        "config_text": plan.config_text,
        "overrides": [
            *plan.base_overrides,
            *run.sets,
            f"name={run.name}",
            f"output.dir={json.dumps(str(sweep_dir))}",
            f"threads={threads}",
        ],
        "threads": threads,
        "log_path": str(sweep_dir / "logs" / f"{run.name}.log"),
        "fault": fault,
        "fault_dir": str(sweep_dir / ".faults"),
    }


def execute_task(task: Mapping[str, Any]) -> dict:
    """Run one sweep task in this process (a local worker or a Ray worker); never raises on a failed run.

    The run's messages and warnings go to ``task["log_path"]``. Returns ``{"status": "complete" | "failed",
    "run_dir", "metrics" (the headline), "error", "traceback", "wall_s", "pid"}``.
    """
    import torch

    from .runner import run_experiment

    t0 = time.perf_counter()
    threads = int(task["threads"])
    torch.set_num_threads(threads)
    out: dict[str, Any] = {
        "status": "failed",
        "run_dir": None,
        "metrics": None,
        "error": None,
        "pid": os.getpid(),
    }
    log_path = Path(task["log_path"])
    log_path.parent.mkdir(parents=True, exist_ok=True)
    fault = task.get("fault")
    first = [True]
    with (
        open(log_path, "a", encoding="utf-8") as log_fh,
        contextlib.redirect_stderr(log_fh),
        contextlib.redirect_stdout(log_fh),
    ):

        def log(msg: str) -> None:
            print(msg, file=log_fh, flush=True)
            if first[0]:
                first[0] = False
                if fault:
                    _inject_fault(fault, task)

        try:
            cfg = _load_run_config(task["config_text"], Path(task["config_path"]), task["overrides"])
            result = run_experiment(cfg, progress=False, log=log, config_path=task["config_path"])
            out.update(
                status="complete", run_dir=str(result.run_dir), metrics=headline_metrics(result.metrics)
            )
        except Exception as exc:  # noqa: BLE001 - a failed run is a result, not a crash of the sweep
            out.update(error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            print(out["traceback"], file=log_fh, flush=True)
    out["wall_s"] = round(time.perf_counter() - t0, 4)
    return out


def _inject_fault(fault: str, task: Mapping[str, Any]) -> None:
    if fault == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif fault == "hold":
        d = Path(task["fault_dir"])
        d.mkdir(parents=True, exist_ok=True)
        atomic_write(d / f"{task['index']}.pid", lambda fh: fh.write(str(os.getpid()).encode()))
        time.sleep(600)
    elif fault == "raise":
        raise RuntimeError(f"injected failure ({FAULT_ENV})")


def _faults_from_env() -> dict[int, str]:
    raw = os.environ.get(FAULT_ENV, "").strip()
    out = {}
    for item in filter(None, (s.strip() for s in raw.split(","))):
        idx, _, mode = item.partition(":")
        if not idx.isdigit() or mode not in ("kill", "hold", "raise"):
            raise SweepError(f"{FAULT_ENV}: expected INDEX:kill|hold|raise, got {item!r}")
        out[int(idx)] = mode
    return out


# ---------------------------------------------------------------------------------------------- folder
def _claim_folder(out: Path) -> tuple[Path, int]:
    """A sweep folder no other sweep holds: ``out`` or ``out_2``, ... (the lock file is created atomically)."""
    for k in range(1, 10_000):
        cand = out if k == 1 else out.with_name(f"{out.name}_{k}")
        try:
            cand.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SweepError(f"cannot create the sweep folder {cand}: {exc.strerror or exc}") from None
        if (cand / SWEEP_FILE).exists():
            continue
        try:
            fd = os.open(cand / LOCK_FILE, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
        except FileExistsError:
            continue
        except OSError as exc:
            raise SweepError(f"sweep folder {cand} is not writable: {exc.strerror or exc}") from None
        return cand, fd
    raise SweepError(f"no free sweep folder name for {out}")


def _lock(fd: int, folder: Path) -> None:
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SweepError(f"sweep folder {folder} is in use by another running sweep") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())


def _write_json(path: Path, obj: Any) -> None:
    text = json.dumps(to_strict_json(obj), allow_nan=False, indent=2) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode()))


def _find_run_dirs(sweep_dir: Path, name: str) -> list[Path]:
    """Run folders of ``sweep_dir`` created for run ``name`` (every attempt), oldest first."""
    out = []
    for p in sweep_dir.iterdir():
        if not p.is_dir() or not (p.name == name or p.name.startswith(name + "_")):
            continue
        try:
            st = json.loads((p / STATUS_FILE).read_text())
        except (OSError, ValueError):
            st = {}
        if st.get("requested_name", p.name) == name:
            out.append(p)

    def order(p: Path) -> int:
        tail = p.name[len(name) :]
        return int(tail[1:]) if tail[1:].isdigit() else 1

    return sorted(out, key=order)


# ---------------------------------------------------------------------------------------------- the sweep
@dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` returns.

    Attributes:
        sweep_dir: the sweep folder.
        runs: one record per run, as in ``sweep.json`` (``index``, ``name``, ``values``, ``sets``, ``status``,
            ``run_dir``, ``error``, ``wall_s``, ``metrics``).
        ran: the indices of the runs this call ran (all of them, or the incomplete ones on resume).
        figures: the figures written.
    """

    sweep_dir: Path
    runs: tuple[dict, ...]
    ran: tuple[int, ...]
    figures: tuple[Path, ...] = field(default=())

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.runs if r["status"] != "complete"]

    @property
    def ok(self) -> bool:
        """Whether every run of the sweep is complete."""
        return not self.failed


def run_sweep(
    config: str | os.PathLike,
    axes: Sequence[str | Axis] | Mapping[str, Sequence[Any]],
    *,
    overrides: Sequence[str] = (),
    backend: str = "local",
    workers: int | None = None,
    threads: int = 1,
    address: str | None = None,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    oversubscribe: bool = False,
    log: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run a sweep (SPEC §15): validate every run, run them on ``backend``, write the sweep folder.

    Args:
        config: the base config file.
        axes: the axes (see :func:`plan_sweep`).
        overrides: ``--set`` overrides for every run.
        backend: ``"local"`` (processes) or ``"ray"``.
        workers: concurrent runs; default: ``cores // threads`` (local), the cluster's capacity (Ray).
        threads: torch threads per worker (1 by default).
        address: the Ray cluster (``ray.init(address=...)``); none: a local cluster.
        out: the sweep folder; default ``<output.dir>/<name>_sweep``. With ``resume``, the existing sweep.
        resume: rerun only the runs of ``out`` without ``metrics.json``.
        oversubscribe: allow ``workers × threads`` above the number of cores.
        log: where progress lines go (default: stderr).

    Returns:
        A :class:`SweepResult`; failed runs are in it (and in ``sweep.json``), never raised.

    Raises:
        SweepError: bad axes or run configs, a bad backend/workers/threads, a folder in use, Ray missing:
            before anything runs.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if backend not in ("local", "ray"):
        raise SweepError(f"--backend must be 'local' or 'ray', got {backend!r}")
    if threads < 1:
        raise SweepError(f"--threads must be >= 1, got {threads}")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    if address and backend != "ray":
        raise SweepError("--address is for --backend ray")
    faults = _faults_from_env()
    plan = plan_sweep(config, axes, overrides=overrides)
    cores = _workers.cores()
    if backend == "local" or not address:
        workers_eff = workers or max(1, cores // threads)
        if workers_eff * threads > cores and not oversubscribe:
            raise SweepError(
                f"--workers {workers_eff} x --threads {threads} = {workers_eff * threads} exceeds the {cores} "
                "cores of this machine (use fewer, or --oversubscribe)"
            )
    else:
        workers_eff = workers
    if backend == "local":
        workers_eff = min(workers_eff, max(1, len(plan.runs)))
        engine: Any = None  # made once the folder is known
    else:
        engine = _workers.RayPool(workers_eff, threads, address)

    # ------------------------------------------------------------------ the folder and the records
    if resume:
        if out is None:
            raise SweepError("--resume needs --out SWEEP_DIR (the folder of the sweep to complete)")
        sweep_dir = Path(out).expanduser().resolve()
        state = _read_sweep_json(sweep_dir)
        there = {
            "config": state.get("config"),
            "base_overrides": state.get("base_overrides"),
            "axes": [{"key": a.get("key"), "texts": a.get("texts")} for a in state.get("axes") or []],
        }
        if there != plan.identity():
            diff = [k for k in there if there[k] != plan.identity()[k]]
            raise SweepError(
                f"--resume: {sweep_dir} holds a different sweep (its {', '.join(diff)} differ):\n"
                f"  there: {json.dumps(there)}\n  here:  {json.dumps(plan.identity())}"
            )
        fd = os.open(sweep_dir / LOCK_FILE, os.O_CREAT | os.O_RDWR, 0o644)
        _lock(fd, sweep_dir)
        records = {r["index"]: r for r in state["runs"]}
        started = state.get("started")
    else:
        base = Path(out) if out is not None else Path(plan.output_dir) / f"{plan.base_name}_sweep"
        sweep_dir, fd = _claim_folder(base.expanduser().resolve())
        _lock(fd, sweep_dir)
        if out is not None and sweep_dir.name != Path(out).name:
            log(f"sweep: {Path(out)} holds another sweep; this one goes to {sweep_dir}")
        records = {}
        started = _now()
    try:
        for run in plan.runs:
            rec = records.get(run.index) or {
                "index": run.index,
                "name": run.name,
                "values": run.values,
                "sets": list(run.sets),
                "status": "pending",
                "run_dir": None,
                "error": None,
                "wall_s": None,
                "attempts": 0,
                "metrics": None,
            }
            records[run.index] = rec
            _refresh_record(sweep_dir, rec)
        todo = [r for r in plan.runs if records[r.index]["status"] != "complete"]
        meta = {
            "format": _FORMAT,
            "config": str(plan.config_path),
            "base_overrides": list(plan.base_overrides),
            "axes": [a.to_dict() for a in plan.axes],
            "backend": backend,
            "address": address,
            "workers": workers_eff,
            "threads": threads,
            "cores": cores,
            "started": started,
        }

        def save() -> None:
            runs = [records[i] for i in sorted(records)]
            counts: dict[str, int] = {}
            for r in runs:
                counts[r["status"]] = counts.get(r["status"], 0) + 1
            _write_json(
                sweep_dir / SWEEP_FILE, {**meta, "updated": _now(), "status_counts": counts, "runs": runs}
            )
            _write_csv(sweep_dir / CSV_FILE, plan.axes, runs)

        save()
        log(
            f"sweep folder: {sweep_dir}\nsweep: {len(plan.runs)} runs ({len(todo)} to run) on {backend} "
            f"with {workers_eff or 'the cluster'} worker(s) x {threads} thread(s)"
        )
        done = [0]

        def on_start(task: dict, pid: int | None) -> None:
            rec = records[task["index"]]
            rec.update(status="running", error=None, pid=pid, attempts=rec.get("attempts", 0) + 1)
            save()

        def on_done(task: dict, result: dict) -> None:
            rec = records[task["index"]]
            rec.pop("pid", None)
            rec["wall_s"] = result.get("wall_s")
            rec["error"] = result.get("error")
            rec["status"] = result.get("status", "failed")
            run_dir = result.get("run_dir")
            if run_dir is None:
                attempts = _find_run_dirs(sweep_dir, rec["name"])
                run_dir = str(attempts[-1]) if attempts else None
            rec["run_dir"] = _rel(run_dir, sweep_dir)
            rec["metrics"] = result.get("metrics") if rec["status"] == "complete" else None
            done[0] += 1
            save()
            log(_progress_line(done[0], len(todo), rec))

        tasks = [_task_dict(plan, r, sweep_dir, threads, faults.get(r.index)) for r in todo]
        if engine is None:
            engine = _workers.LocalPool(workers_eff, threads, sweep_dir / "logs")
        try:
            if tasks:
                engine.run(tasks, on_start, on_done)
        except KeyboardInterrupt:
            for rec in records.values():
                if rec["status"] == "running":
                    rec.update(status="failed", error="interrupted (Ctrl-C): the run folder is incomplete")
            save()
            raise
        for rec in records.values():  # a worker that never answered (should not happen): say so
            if rec["status"] == "running":
                rec.update(status="failed", error="no result came back from the worker")
        meta["finished"] = _now()
        save()
        figures = _write_figures(sweep_dir, plan.axes, [records[i] for i in sorted(records)], log)
        _write_hparams(sweep_dir, plan.axes, [records[i] for i in sorted(records)], log)
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)
    runs = tuple(records[i] for i in sorted(records))
    n_fail = sum(r["status"] != "complete" for r in runs)
    log(
        f"sweep: {len(runs) - n_fail} of {len(runs)} runs complete"
        + (f", {n_fail} failed" if n_fail else "")
        + f"\nsweep folder: {sweep_dir}"
    )
    return SweepResult(
        sweep_dir=sweep_dir, runs=runs, ran=tuple(t["index"] for t in tasks), figures=tuple(figures)
    )


def _now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.timezone.utc).astimezone().isoformat(timespec="seconds")


def _rel(path: str | None, root: Path) -> str | None:
    if path is None:
        return None
    p = Path(path)
    try:
        return p.resolve().relative_to(root).as_posix()
    except ValueError:
        return str(p)


def _read_sweep_json(sweep_dir: Path) -> dict:
    path = sweep_dir / SWEEP_FILE
    if not path.is_file():
        raise SweepError(f"--resume: {sweep_dir} is not a sweep folder (no {SWEEP_FILE})")
    try:
        state = json.loads(path.read_text())
    except ValueError as exc:
        raise SweepError(f"--resume: {path} is not valid JSON: {exc}") from None
    if not isinstance(state, dict) or not isinstance(state.get("runs"), list):
        raise SweepError(f"--resume: {path} is not a sweep record")
    return state


def _refresh_record(sweep_dir: Path, rec: dict) -> None:
    """Trust the run folders, not the record: a run is complete exactly when its folder has metrics.json."""
    candidates = []
    if rec.get("run_dir"):
        candidates.append(sweep_dir / rec["run_dir"])
    candidates += [p for p in reversed(_find_run_dirs(sweep_dir, rec["name"])) if p not in candidates]
    for p in candidates:
        if p.is_dir() and inspect_run(p).complete:
            if rec["status"] != "complete" or rec.get("metrics") is None:
                metrics = json.loads((p / METRICS_FILE).read_text())
                rec.update(status="complete", error=None, metrics=headline_metrics(metrics))
            rec["run_dir"] = _rel(str(p), sweep_dir)
            return
    if rec["status"] in ("complete", "running"):
        rec.update(status="failed" if rec["status"] == "running" else "pending", metrics=None)
        rec["error"] = rec.get("error") or "no metrics.json in its run folder (an incomplete run)"


def _progress_line(done: int, total: int, rec: dict) -> str:
    head = f"sweep: [{done}/{total}] {rec['name']} {rec['status']}"
    if rec.get("wall_s") is not None:
        head += f" in {rec['wall_s']:.1f} s"
    m = rec.get("metrics")
    if rec["status"] == "complete" and m:
        k = m.get("k")
        head += f" (k = {k:.4g}" if isinstance(k, (int, float)) else " (no certificate"
        head += f", violations corrected {m.get('violations_corrected')})"
    elif rec.get("error"):
        head += f": {rec['error'].splitlines()[0]}"
    return head


# ---------------------------------------------------------------------------------------------- outputs
_SCALARS = [
    "k",
    "c_corrected",
    "c_tilde",
    "certified",
    "mc_lower",
    "mc_upper",
    "violations_paper",
    "violations_corrected",
    "violations_paper_in_box",
    "violations_corrected_in_box",
    "pairs",
    "final_closeness_max",
    "region_radius",
    "wall_s",
]


def _flat_metrics(m: Mapping[str, Any] | None, h: int) -> dict:
    m = m or {}
    row = {k: m.get(k) for k in _SCALARS}
    for name in ("rho_bar", "error_bound"):
        vals = m.get(name) or []
        for i in range(h):
            row[f"{name}_{i + 1}"] = vals[i] if i < len(vals) else None
    for s, c in (m.get("status_counts") or {}).items():
        row[f"status_{s}"] = c
    return row


def _subsystems(runs: Sequence[dict]) -> int:
    return max((len((r.get("metrics") or {}).get("rho_bar") or []) for r in runs), default=0)


def _write_csv(path: Path, axes: Sequence[Axis], runs: Sequence[dict]) -> None:
    h = _subsystems(runs)
    rows = []
    for r in runs:
        row = {"index": r["index"], "name": r["name"], "status": r["status"]}
        row.update({a.key: _csv_value(r["values"].get(a.key)) for a in axes})
        row.update(_flat_metrics(r.get("metrics"), h))
        row.update(
            {
                "task_wall_s": r.get("wall_s"),
                "run_dir": r.get("run_dir"),
                "error": (r.get("error") or "").splitlines()[0] if r.get("error") else "",
            }
        )
        rows.append(row)
    cols: list[str] = []
    for row in rows:
        cols += [c for c in row if c not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, restval="", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if v is None else v for k, v in row.items()})
    atomic_write(path, lambda fh: fh.write(buf.getvalue().encode()))


def _csv_value(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def _write_figures(sweep_dir: Path, axes: Sequence[Axis], runs: Sequence[dict], log) -> list[Path]:
    from ..viz.sweep import plot_sweep_axis

    out = []
    done = [r for r in runs if r["status"] == "complete" and r.get("metrics")]
    if not done:
        return out
    h = _subsystems(done)
    for a in axes:
        if not a.numeric:
            continue
        try:
            out.append(
                plot_sweep_axis(
                    a.key,
                    [r["values"] for r in done],
                    [_flat_metrics(r["metrics"], h) for r in done],
                    sweep_dir / "figures" / f"sweep_{_slug(a.key)}.png",
                    other_axes=[b.key for b in axes if b.key != a.key],
                )
            )
        except Exception as exc:  # noqa: BLE001 - a figure must not lose the sweep's records
            log(f"sweep: warning: no figure for axis {a.key}: {type(exc).__name__}: {exc}")
    return out


def _write_hparams(sweep_dir: Path, axes: Sequence[Axis], runs: Sequence[dict], log) -> None:
    """One TensorBoard HParams session per run under ``hparams/<run>/``: the axis values against the headline."""
    from ..viz.tensorboard import TensorBoardLogger

    root = sweep_dir / "hparams"
    try:
        if root.exists():
            shutil.rmtree(root)  # rewritten as a whole (a resumed sweep has new results)
        h = _subsystems(runs)
        for r in runs:
            hp = {a.key: _hp_value(r["values"].get(a.key)) for a in axes}
            hp["status"] = r["status"]
            metrics = {
                k: v for k, v in _flat_metrics(r.get("metrics"), h).items() if isinstance(v, (int, float))
            }
            with TensorBoardLogger(root / r["name"]) as tb:
                tb.log_certificate(hp, metrics)
    except Exception as exc:  # noqa: BLE001
        log(f"sweep: warning: TensorBoard hparams not written: {type(exc).__name__}: {exc}")


def _hp_value(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else v


# ---------------------------------------------------------------------------------------------- CLI
def add_sweep_parser(sub) -> None:
    """The ``sweep`` subcommand's arguments (called by :mod:`isps_torch.cli`)."""
    s = sub.add_parser(
        "sweep",
        help="run the product of config axes (seeds, sample sizes, ...) on local processes or Ray",
        description="Run a base config over the product of --axis values; write one run folder per run plus "
        "sweep.json, sweep.csv, figures and TensorBoard hparams in the sweep folder.",
    )
    s.add_argument("config", help="the base YAML config")
    s.add_argument(
        "--axis",
        dest="axes",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a config key path and its values (parsed like --set; repeatable; the runs are the product)",
    )
    s.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override for every run",
    )
    s.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local processes (default) or a Ray cluster",
    )
    s.add_argument("--workers", type=int, default=None, help="concurrent runs (default: cores / threads)")
    s.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    s.add_argument("--oversubscribe", action="store_true", help="allow workers x threads above the cores")
    s.add_argument(
        "--address", default=None, help="Ray cluster address for ray.init (default: a local cluster)"
    )
    s.add_argument("--out", default=None, help="the sweep folder (default <output.dir>/<name>_sweep)")
    s.add_argument("--resume", action="store_true", help="rerun only the runs of --out without metrics.json")


def cli_sweep(args) -> int:
    """``isps-torch sweep``: 0 when every run completed, 1 when some failed, 2 for bad input (nothing ran)."""
    try:
        result = run_sweep(
            args.config,
            args.axes,
            overrides=args.overrides,
            backend=args.backend,
            workers=args.workers,
            threads=args.threads,
            address=args.address,
            out=args.out,
            resume=args.resume,
            oversubscribe=args.oversubscribe,
        )
    except ConfigError as exc:
        print(f"isps-torch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("isps-torch: sweep interrupted (rerun with --resume --out SWEEP_DIR)", file=sys.stderr)
        return 130
    for r in result.failed:
        print(f"failed: {r['name']}: {(r.get('error') or 'unknown').splitlines()[0]}", file=sys.stderr)
    print(result.sweep_dir)
    if result.failed:
        print(f"(complete the sweep with --resume --out {result.sweep_dir})", file=sys.stderr)
    return 0 if result.ok else 1
