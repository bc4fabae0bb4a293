"""Experiment configuration: YAML → validated, typed config (SPEC §11; issue 5 and 7).

Validation happens on load, before any work: an unknown key, a wrong type, NaN/inf, a non-positive step or a
word where a number belongs each give a :class:`ConfigError` naming the key path. YAML 1.1 reads ``1e-3`` as a
string; our loader resolves it as the float the user meant. Checks that need the system (dimensions of
``v_hat`` and ``initial_states``, hyperparameter shapes) are done by :func:`check_against_system`.
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator


class ConfigError(ValueError):
    """An invalid configuration; the message names each offending key path."""


# ---------------------------------------------------------------------------------------------- YAML
class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1e-3``/``1E5``/``-2e+4`` as floats (YAML 1.1 needs a dot)."""


_FLOAT_RE = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
_Loader.yaml_implicit_resolvers = copy.deepcopy(yaml.SafeLoader.yaml_implicit_resolvers)
for _ch in list(_Loader.yaml_implicit_resolvers):
    _Loader.yaml_implicit_resolvers[_ch] = [
        (tag, rx) for tag, rx in _Loader.yaml_implicit_resolvers[_ch] if tag != "tag:yaml.org,2002:float"
    ]
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))


def yaml_load(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


# ---------------------------------------------------------------------------------------------- schema
def _whole_number(v: Any) -> Any:
    # `samples: 1e6` means 1,000,000: accept a float with an integral value where a count is expected
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        return int(v)
    return v


#: An integer field that also takes a whole float such as ``1e6`` (never a bool or a string).
Int = Annotated[int, BeforeValidator(_whole_number)]


def _int_keys(v: Any) -> Any:
    # maps keyed by subsystem (1-based): a saved config.yaml (config_to_dict, JSON mode) writes the keys as
    # strings, which must load back (load_run, shard workers)
    if isinstance(v, dict):
        return {int(k) if isinstance(k, str) and k.strip().isdigit() else k: x for k, x in v.items()}
    return v


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class SystemConfig(_Strict):
    """``kind`` (a case study, with ``params``) or ``factory`` (``"file.py:function"``, with ``kwargs``)."""

    #: a case study built in (SPEC §10): ``maglev`` or ``manipulator``
    kind: Literal["maglev", "manipulator"] | None = None
    #: a user system: ``"path/to/file.py:function"`` returning a StrictFeedbackSystem (relative to the config)
    factory: str | None = None
    #: parameters of ``kind`` (maglev: mass, gravity, resistance, alpha; manipulator: mass, length, gravity)
    params: dict[str, float] = Field(default_factory=dict)
    #: keyword arguments of ``factory``
    kwargs: dict[str, Any] = Field(default_factory=dict)
    #: the box ``X`` (length d each), replacing the system's own
    lower: list[float] | None = None
    upper: list[float] | None = None

    @model_validator(mode="after")
    def _one_of(self):
        if (self.kind is None) == (self.factory is None):
            raise ValueError("give exactly one of system.kind (maglev | manipulator) or system.factory")
        if self.factory is not None and self.params:
            raise ValueError("system.params is for system.kind; pass factory arguments as system.kwargs")
        return self


class DesignConfig(_Strict):
    """``data.design``: options of the designed sources (SPEC §14; :class:`isps_torch.design.DesignSettings`).

    ``pilot`` and ``batches`` apply to ``greedy_variance`` with fitted hyperparameters (the refits use the
    ``gp`` section's ``restarts``, ``max_iter`` and ``learn_noise``); the rest tune the greedy maximization.
    """

    pilot: Int | None = Field(None, ge=2)  # default: a quarter of data.samples (at least 2)
    batches: Int = Field(4, ge=1)
    candidates: Int | None = Field(None, ge=1)  # default: max(4096, 8 N)
    face_points: Int = Field(256, ge=0)
    edge_points: Int = Field(8, ge=0)
    ascent_steps: Int = Field(0, ge=0)  # projected ascent per point: off by default (README, Data design)
    top_k: Int = Field(2, ge=1)
    lr: float = Field(0.05, gt=0)


class DataConfig(_Strict):
    #: where the training data come from (SPEC §4, §14; see the Theory page, data design)
    source: Literal["uniform", "trajectory", "file", "sobol", "grid", "greedy_variance"] = "uniform"
    samples: Int | None = Field(None, ge=1)  # default 200; for a file: every row
    #: ``rho_f``: the std of the measurement noise ``w`` (and the GP's fixed noise unless gp.learn_noise)
    noise_std: float = Field(0.01, ge=0)
    #: the ``.npz``/``.csv`` file of ``source: file`` (relative to the config)
    path: str | None = None
    #: the sampling time of ``source: trajectory`` (finite differences: an O(tau) bias)
    tau: float = Field(1e-3, gt=0)
    design: DesignConfig = Field(default_factory=DesignConfig)

    @model_validator(mode="after")
    def _path(self):
        if self.source == "file" and not self.path:
            raise ValueError("data.source 'file' needs data.path")
        samples = 200 if self.samples is None else self.samples
        if self.source == "greedy_variance" and self.design.pilot is not None and self.design.pilot > samples:
            raise ValueError(
                f"data.design.pilot = {self.design.pilot} exceeds data.samples = {samples} (the pilot set is "
                "part of the data)"
            )
        return self


class GPHyperConfig(_Strict):
    signal_std: list[float]
    lengthscales: list[list[float]]
    noise_std: list[float] | float | None = None


class GPConfig(_Strict):
    #: fixed hyperparameters per subsystem ``i`` (1-based; no fit for those): the paper's values, for example
    hyperparameters: Annotated[dict[int, GPHyperConfig], BeforeValidator(_int_keys)] = Field(default_factory=dict)
    #: L-BFGS-B runs per output (the first from a data-driven point); the best marginal likelihood wins
    restarts: Int = Field(3, ge=1)
    #: L-BFGS-B iterations per run
    max_iter: Int = Field(200, ge=1)
    #: fit the noise std per output instead of fixing it to data.noise_std
    learn_noise: bool = False
    #: ``independent``: n independent GPs (batch_shape=[n]); ``multitask``: correlated outputs, the ICM GP
    #: ``B ⊗ k`` with one shared kernel (isps_torch.gp.multitask; for n = 1 the same model, with a note)
    kind: Literal["independent", "multitask"] = "independent"
    #: rank of the task-correlation factor of ``kind: multitask`` (default: full, n); between 1 and n
    task_rank: Int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _task_rank_needs_multitask(self):
        if self.task_rank is not None and self.kind != "multitask":
            raise ValueError("gp.task_rank applies to gp.kind 'multitask' only")
        return self


class LipschitzConfig(_Strict):
    samples: Int = Field(2048, ge=1)
    ascent_steps: Int = Field(30, ge=0)
    margin: float = Field(0.05, ge=0)


class ControllerConfig(_Strict):
    #: ``[lambda_1..lambda_h]``, ``auto``, or a list with ``null`` where a gain is to be chosen (Theorem 4.1)
    gains: Literal["auto"] | list[float | None] = "auto"
    #: automatic gains: each ``lambda_i`` this far above its threshold (so every ``k_i`` is ``2 margin``)
    margin: float = Field(0.5, gt=0)
    lipschitz: LipschitzConfig = Field(default_factory=LipschitzConfig)
    #: how the controller differentiates psi along the nominal drift (all exact; "auto" picks the fastest)
    derivatives: Literal["auto", "taylor", "forward", "reverse"] = "auto"


class RhoBarConfig(_Strict):
    starts: Int = Field(2048, ge=1)
    ascent_steps: Int = Field(50, ge=0)


class DeterministicConfig(_Strict):
    """Lemmas 3.4–3.5: ``holder_constant`` per subsystem (estimated from samples of ``f`` when omitted)."""

    holder_constant: Annotated[dict[int, float] | None, BeforeValidator(_int_keys)] = None
    samples: Int = Field(2000, ge=2)


class RKHSConfig(_Strict):
    """Lemma 3.2: ``B`` (RKHS-norm bound per subsystem), the failure probability ``epsilon``."""

    rkhs_norm: Annotated[dict[int, float], BeforeValidator(_int_keys)]
    epsilon: float = Field(0.01, gt=0, lt=1)
    candidates: Int = Field(1000, ge=1)
    budget: Int | None = Field(None, ge=1)  # default: N, the number of observations (Lemma 3.2)


class BoundsConfig(_Strict):
    #: Monte Carlo states ``M`` (uniform in X, or the grid points of ``grid``)
    samples: Int = Field(100_000, ge=1)
    #: ``1 - delta`` of the Clopper-Pearson interval (the paper: delta = 1e-10)
    confidence: float = Field(1 - 1e-10, gt=0, lt=1)
    #: Monte Carlo on a regular grid of about ``samples`` points instead of uniform samples
    grid: bool = False
    #: a preset ``b_i = ||eta_i|| ||rho_bar_i||``: one value, a list per subsystem, or ``{i: b_i}``
    error_bound: Annotated[float | list[float | None] | dict[int, float] | None, BeforeValidator(_int_keys)] = None
    #: instead of error_bound: the smallest bounds whose Monte Carlo lower limit reaches this probability
    target_probability: float | None = Field(None, gt=0, lt=1)
    rho_bar: RhoBarConfig = Field(default_factory=RhoBarConfig)
    deterministic: DeterministicConfig | None = None
    rkhs: RKHSConfig | None = None

    @model_validator(mode="after")
    def _eb(self):
        if self.error_bound is not None and self.target_probability is not None:
            raise ValueError("give bounds.error_bound or bounds.target_probability, not both")
        eb = self.error_bound
        vals = [eb] if isinstance(eb, float) else (eb.values() if isinstance(eb, dict) else (eb or []))
        for v in vals:
            if v is not None and not v >= 0:
                raise ValueError(f"bounds.error_bound values must be >= 0, got {v}")
        return self


class VHatConfig(_Strict):
    """A time-varying input ``v_hat(t) = constant + amplitude * sin(2 pi frequency t + phase)``."""

    #: the constant part (length n)
    constant: list[float]
    #: the sine's amplitude per component (length n; none: constant input)
    amplitude: list[float] | None = None
    #: in Hz
    frequency: float = Field(0.0, ge=0)
    #: in radians
    phase: float = 0.0


class SimConfig(_Strict):
    #: the fixed RK4 step
    dt: float = Field(1e-3, gt=0)
    #: the horizon; ``dt`` must divide it
    t_final: float = Field(5.0, gt=0)
    #: the external input ``v_hat`` (length n): constant, or a section for a sine around a constant
    v_hat: list[float] | VHatConfig
    #: explicit pairs ``[[x, x'], ...]`` (each of length d), simulated first
    initial_states: list[list[list[float]]] = Field(default_factory=list)
    #: sampled pairs, split over ``families``
    pairs: Int = Field(100, ge=1)
    #: how pairs are sampled: independent, near (x' = x + delta), input-perturbed, and in the region
    families: list[Literal["uniform", "near", "input", "region", "region_near", "region_input"]] = Field(
        default_factory=lambda: ["uniform", "near", "input"]
    )
    #: ``[low, high]`` of ``||delta||`` of near pairs (log-uniform)
    near_scale: list[float] = Field(default_factory=lambda: [1e-6, 1e-1])
    #: ``[low, high]`` of ``||Delta||`` of input-perturbed pairs (log-uniform)
    input_scale: list[float] = Field(default_factory=lambda: [1e-3, 1e1])
    #: keep every ``save_every``-th step in closeness.npz (violations are counted at every step)
    save_every: Int = Field(10, ge=1)
    #: pairs integrated at once (bounds memory; default: all)
    chunk_size: Int | None = Field(None, ge=1)
    #: sharded pairs (SPEC §15): shards simulated on this many workers (1: in the run's own process)
    workers: Int = Field(1, ge=1)
    #: where the shards run: local processes, or a Ray cluster (``address``; none: a local cluster)
    backend: Literal["local", "ray"] = "local"
    address: str | None = None

    @model_validator(mode="after")
    def _scales(self):
        for key in ("near_scale", "input_scale"):
            lo_hi = getattr(self, key)
            if len(lo_hi) != 2 or not (0 < lo_hi[0] <= lo_hi[1]):
                raise ValueError(f"sim.{key} must be [low, high] with 0 < low <= high, got {lo_hi}")
        if not self.families:
            raise ValueError("sim.families must name at least one family")
        return self


class RegionConfig(_Strict):
    """``region``: the certified invariant region (SPEC §13; :func:`isps_torch.certified_region`).

    ``input_deviation`` is the ``Delta`` the region must allow beside a time variation of ``sim.v_hat``
    (default: 0.1 when ``sim.families`` has ``region_input``, whose ``||Delta||`` it caps, else 0).
    """

    #: compute the region in the certify stage (metrics.json["region"])
    enabled: bool = True
    #: region pairs asked for where no region exists: "error" (the run fails, naming the reason) or "skip"
    #: (the region families are left out of the draw, with a log line; e.g. the reproduction report)
    missing: Literal["error", "skip"] = "error"
    input_deviation: float | None = Field(None, ge=0)
    #: ``r = max(r_inf, radius_fraction * (lower bound on r_X))``: a safety gap to the boundary of X
    radius_fraction: float = Field(0.95, gt=0, lt=1)
    #: Sobol points per face of X for the sampled ``r_X``
    face_points: Int = Field(1024, ge=1)
    #: projected descent iterations per face, from the best points
    descent_steps: Int = Field(30, ge=0)
    #: the most ``phi`` evaluations of the face grid that bounds ``r_X`` from below
    grid_evaluations: Int = Field(2**18, ge=1)
    #: stop refining the face grid when the bound is within this fraction of the best value seen
    grid_tolerance: float = Field(0.02, gt=0, lt=1)
    #: samples of the estimate of ``L_phi`` (the Lipschitz constant of phi on X)
    lipschitz_samples: Int = Field(4096, ge=1)
    #: relative margin on the ``L_phi`` estimate
    lipschitz_margin: float = Field(0.05, ge=0)
    #: uniform samples of X for the volume fraction of the region
    volume_samples: Int = Field(20_000, ge=1)
    #: confidence of the volume fraction's Clopper-Pearson interval
    volume_confidence: float = Field(0.999, gt=0, lt=1)


class OutputConfig(_Strict):
    #: the run folder is ``<dir>/<name>``
    dir: str = "runs"
    #: write TensorBoard events into ``tb/``
    tensorboard: bool = True
    #: write ``figures/*.png``
    figures: bool = True


class ExperimentConfig(_Strict):
    #: names the run folder (letters, digits, ``_``, ``-``, ``.``)
    name: str = Field(min_length=1)
    #: seeds every random stream (data, fits, Monte Carlo, pairs)
    seed: Int = 0
    #: the torch device of every computation (``cpu``, ``cuda``, ``cuda:1``)
    device: str = "cpu"
    #: torch intra-op threads (default 1: the closed loop is many small ops)
    threads: Int | None = Field(None, ge=1)
    system: SystemConfig
    data: DataConfig = Field(default_factory=DataConfig)
    #: ``mu_i``: the GP means, the true drifts (``exact``, a baseline) or zero
    model: Literal["gp", "exact", "zero"] = "gp"
    gp: GPConfig = Field(default_factory=GPConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    bounds: BoundsConfig = Field(default_factory=BoundsConfig)
    sim: SimConfig
    region: RegionConfig = Field(default_factory=RegionConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)

    @model_validator(mode="after")
    def _region_needed(self):
        wanted = [f for f in self.sim.families if f.startswith("region")]
        if wanted and not self.region.enabled:
            raise ValueError(f"sim.families {wanted} sample the certified region: set region.enabled: true")
        return self

    @model_validator(mode="after")
    def _bounds_needed(self):
        if (
            self.model != "exact"
            and self.bounds.error_bound is None
            and self.bounds.target_probability is None
        ):
            raise ValueError(
                f"model {self.model!r} needs bounds.error_bound (a preset ||eta|| ||rho_bar||) or "
                "bounds.target_probability (the Monte Carlo inverse)"
            )
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", self.name):
            raise ValueError(
                f"name must use letters, digits, '_', '-', '.' only (it names the run folder): {self.name!r}"
            )
        return self


# ---------------------------------------------------------------------------------------------- loading
def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("float", "int", "list[float]", "dict[int,float]", "literal['auto']") or "[" in str(
            part
        ):
            continue  # pydantic's union-branch labels
        elif part in {cls.__name__ for cls in _Strict.__subclasses__()}:
            continue  # the label of a union branch that is a section (e.g. sim.v_hat: list | VHatConfig)
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _format_errors(err: ValidationError, source: str) -> str:
    # One line per key path: the branches of a union (e.g. ``controller.gains: 'auto' | list``) each report
    # an error at the same path; they are joined into one message.
    # A branch whose only complaint is the input's kind ("should be a valid list") is dropped when another
    # branch of the same union got further and reports errors inside that key.
    by_loc: dict[str, list[str]] = {}
    kind_only: dict[str, bool] = {}
    for e in err.errors():
        loc = _fmt_loc(tuple(e["loc"]))
        msg = e["msg"].removeprefix("Value error, ")
        got = e.get("input")
        if e["type"] not in ("missing", "value_error") and not isinstance(got, (dict, list)):
            msg += f" (got {got!r})"
        msgs = by_loc.setdefault(loc, [])
        if msg not in msgs:
            msgs.append(msg)
        mismatch = e["type"].endswith(("_type", "_parsing")) or e["type"] == "literal_error"
        kind_only[loc] = kind_only.get(loc, True) and mismatch
    deeper = {loc for loc in by_loc if any(o.startswith((loc + ".", loc + "[")) for o in by_loc)}
    lines = [
        f"  {loc}: " + "; or ".join(msgs)
        for loc, msgs in by_loc.items()
        if not (kind_only[loc] and loc in deeper)
    ]
    return f"invalid config {source}:\n" + "\n".join(lines)


def _set_path(data: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        if k not in node or node[k] is None:
            node[k] = {}
        if not isinstance(node[k], dict):
            raise ConfigError(f"--set {dotted}: {k!r} is not a section")
        node = node[k]
    node[keys[-1]] = value


def parse_overrides(overrides: list[str] | None) -> list[tuple[str, Any]]:
    """``["sim.pairs=2000", "controller.gains=[1,2]"]`` → ``[(key, value)]`` (values parsed as YAML)."""
    out = []
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*", key):
            raise ConfigError(f"--set: bad key {key!r}")
        try:
            value = yaml_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key}: cannot parse {raw!r}: {exc}") from None
        out.append((key, value))
    return out


def config_from_dict(
    data: Any, *, source: str = "(dict)", overrides: list[str] | None = None
) -> ExperimentConfig:
    """Validate a plain dict (after applying ``--set`` overrides)."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"invalid config {source}: the top level must be a mapping, got {type(data).__name__}"
        )
    data = copy.deepcopy(data)
    for key, value in parse_overrides(overrides):
        _set_path(data, key, value)
    _reject_nonfinite(data, "", source)
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(err, source)) from None


def _reject_nonfinite(node: Any, path: str, source: str = "(dict)") -> None:
    # pydantic's allow_inf_nan covers float fields; this also covers dict[str, Any] kwargs and nested lists.
    if isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(
            f"invalid config {source}:\n  {path or '(top level)'}: must be a finite number (got {node})"
        )
    if isinstance(node, dict):
        for k, v in node.items():
            _reject_nonfinite(v, f"{path}.{k}" if path else str(k), source)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _reject_nonfinite(v, f"{path}[{i}]", source)


def load_config(path: str | Path, overrides: list[str] | None = None) -> ExperimentConfig:
    """Read and validate a YAML config file; relative paths in it are taken relative to the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {exc}") from None
    cfg = config_from_dict(data, source=repr(str(path)), overrides=overrides)
    return _resolve_paths(cfg, path.parent)


def _resolve_paths(cfg: ExperimentConfig, base: Path) -> ExperimentConfig:
    upd: dict[str, Any] = {}
    if cfg.system.factory is not None:
        file_part, _, func = cfg.system.factory.rpartition(":")
        p = Path(file_part).expanduser()
        if not p.is_absolute() and not p.exists() and (base / p).exists():
            upd["system"] = cfg.system.model_copy(update={"factory": f"{base / p}:{func}"})
    if cfg.data.path is not None:
        p = Path(cfg.data.path).expanduser()
        if not p.is_absolute() and not p.exists() and (base / p).exists():
            upd["data"] = cfg.data.model_copy(update={"path": str(base / p)})
    return cfg.model_copy(update=upd) if upd else cfg


def config_to_dict(cfg: ExperimentConfig) -> dict:
    """The resolved config as plain YAML-safe data (saved in the run folder)."""
    return cfg.model_dump(mode="json")
