"""The main job: one config through the paper's data path (issue 5).

system → data → GP → bounds → controller → certificate → simulation → report, leaving a run folder
(SPEC §11) whose ``metrics.json`` is written last and atomically.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..bounds import (
    DeterministicBoundError,
    deterministic_eta,
    estimate_holder_constant,
    greedy_information_gain,
    kernel_gradient_sup,
    max_posterior_std,
    monte_carlo_inverse,
    monte_carlo_probability,
    rkhs_eta,
    rkhs_norm_bound,
)
from ..certificate import Certificate, compute_certificate
from ..control import BacksteppingController, auto_gains, check_gain_conditions, estimate_psi_lipschitz
from ..data import DriftDataset, collect_data
from ..gp import DriftGP, GPHyperparameters, fit_gp
from ..sim import PairSimulation, TrajectoryStatus, simulate_pairs
from ..sim.pairs import PairSet, concat_pairs, config_pairs, sample_pairs
from ..sim.rk4 import num_steps, save_indices
from ..systems import StrictFeedbackSystem, build_from_factory, maglev_system, manipulator_system
from .config import ConfigError, ExperimentConfig, config_to_dict
from .run_folder import RunFolder

F64 = torch.float64

#: Independent random streams, so that (e.g.) more fitting restarts never move the sampled pairs.
STREAMS = {"data": 1, "gp": 2, "bounds": 3, "lipschitz": 4, "pairs": 5, "gains": 6}


def stream_generator(seed: int, stream: str) -> torch.Generator:
    """A ``torch.Generator`` for one named stream of the run's seed."""
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + STREAMS[stream] * 7919) % (2**63 - 1))


@dataclass(frozen=True)
class RunResult:
    """What :func:`run_experiment` returns: the run folder, the metrics written, and the main objects."""

    run_dir: Path
    metrics: dict
    certificate: Certificate
    controller: BacksteppingController
    simulation: PairSimulation


# ------------------------------------------------------------------------------------------------ system
def build_system(cfg: ExperimentConfig) -> StrictFeedbackSystem:
    """The plant of ``cfg.system`` (a case study with its parameters, or a user factory)."""
    sc = cfg.system
    box = {k: v for k, v in (("lower", sc.lower), ("upper", sc.upper)) if v is not None}
    try:
        if sc.factory is not None:
            system = build_from_factory(sc.factory, sc.kwargs)
            if box:
                raise ConfigError("system.lower/upper apply to system.kind only; a factory sets its own box")
            return system
        make = {"maglev": maglev_system, "manipulator": manipulator_system}[sc.kind]
        return make(**sc.params, **box)
    except ConfigError:
        raise
    except TypeError as exc:
        raise ConfigError(f"system.params: {exc}") from None
    except ValueError as exc:
        raise ConfigError(f"system: {exc}") from None


def check_against_system(cfg: ExperimentConfig, system: StrictFeedbackSystem) -> None:
    """Checks that need the system's dimensions (before any work is done)."""
    h, n, d = system.h, system.n, system.d
    errors = []
    base = cfg.sim.v_hat.constant if not isinstance(cfg.sim.v_hat, list) else cfg.sim.v_hat
    if len(base) != n:
        errors.append(f"sim.v_hat: expected {n} values (n = {n}), got {len(base)}")
    if (
        not isinstance(cfg.sim.v_hat, list)
        and cfg.sim.v_hat.amplitude is not None
        and len(cfg.sim.v_hat.amplitude) != n
    ):
        errors.append(f"sim.v_hat.amplitude: expected {n} values, got {len(cfg.sim.v_hat.amplitude)}")
    for p, pair in enumerate(cfg.sim.initial_states):
        if len(pair) != 2:
            errors.append(f"sim.initial_states[{p}]: a pair [x, x'] needs 2 states, got {len(pair)}")
            continue
        for q, state in enumerate(pair):
            if len(state) != d:
                errors.append(
                    f"sim.initial_states[{p}][{q}]: expected {d} values (d = h*n = {d}), got {len(state)}"
                )
            elif not bool(system.contains(torch.tensor(state, dtype=F64))):
                errors.append(f"sim.initial_states[{p}][{q}]: {state} is outside the box X")
    if cfg.controller.gains != "auto" and len(cfg.controller.gains) != h:
        errors.append(f"controller.gains: expected h = {h} values, got {len(cfg.controller.gains)}")
    eb = cfg.bounds.error_bound
    if isinstance(eb, list) and len(eb) != h:
        errors.append(f"bounds.error_bound: expected h = {h} values (null where f_i is known), got {len(eb)}")
    if isinstance(eb, dict):
        for i in eb:
            if not 1 <= i <= h or not system.unknown[i - 1]:
                errors.append(f"bounds.error_bound.{i}: subsystem {i} is not an unknown subsystem")
    for i, hp in cfg.gp.hyperparameters.items():
        if not 1 <= i <= h or not system.unknown[i - 1]:
            errors.append(
                f"gp.hyperparameters.{i}: subsystem {i} is not an unknown subsystem of {system.name!r}"
            )
            continue
        if len(hp.signal_std) != n:
            errors.append(
                f"gp.hyperparameters.{i}.signal_std: expected n = {n} values, got {len(hp.signal_std)}"
            )
        if len(hp.lengthscales) != n or any(len(row) != i * n for row in hp.lengthscales):
            errors.append(f"gp.hyperparameters.{i}.lengthscales: expected {n} rows of i*n = {i * n} values")
    if cfg.model == "gp" and not any(system.unknown):
        errors.append("model: 'gp' but the system has no unknown drift (use model: exact)")
    try:
        steps = num_steps(cfg.sim.t_final, cfg.sim.dt)
    except ValueError as exc:
        errors.append(f"sim.dt / sim.t_final: {exc}")
        steps = None
    if steps is not None and cfg.sim.save_every > steps:
        errors.append(f"sim.save_every: {cfg.sim.save_every} exceeds the {steps} steps of the horizon")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        errors.append(f"device: {cfg.device!r} requested but CUDA is not available")
    if errors:
        raise ConfigError("invalid config for system " + repr(system.name) + ":\n  " + "\n  ".join(errors))


# ------------------------------------------------------------------------------------------------ helpers
@contextmanager
def _timed(timings: dict, key: str):
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[key] = round(time.perf_counter() - t0, 4)


def _v_hat_function(cfg: ExperimentConfig, device) -> tuple[Callable[[Tensor], Tensor], Tensor, bool]:
    """``v_hat(t)`` (n,) from the config, its value at 0, and whether it varies in time."""
    vc = cfg.sim.v_hat
    if isinstance(vc, list):
        const = torch.tensor(vc, dtype=F64, device=device)
        return (lambda t: const), const, False
    const = torch.tensor(vc.constant, dtype=F64, device=device)
    if vc.amplitude is None or vc.frequency == 0:
        return (lambda t: const), const, False
    amp = torch.tensor(vc.amplitude, dtype=F64, device=device)
    w, ph = 2 * math.pi * vc.frequency, vc.phase

    def v(t):
        return const + amp * torch.sin(w * torch.as_tensor(t, dtype=F64, device=device) + ph)

    return v, v(0.0), True


def _error_bounds_from_config(cfg, system) -> list[float | None]:
    eb = cfg.bounds.error_bound
    out: list[float | None] = []
    for i in range(1, system.h + 1):
        if not system.unknown[i - 1]:
            out.append(None)
        elif isinstance(eb, float):
            out.append(eb)
        elif isinstance(eb, list):
            v = eb[i - 1]
            if v is None:
                raise ConfigError(f"bounds.error_bound[{i - 1}]: f_{i} is unknown and needs a bound")
            out.append(float(v))
        else:
            if i not in eb:
                raise ConfigError(f"bounds.error_bound: no value for unknown subsystem {i}")
            out.append(float(eb[i]))
    return out


def _json_float(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------------------------------------ main job
def run_experiment(
    cfg: ExperimentConfig,
    *,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    config_path: str | None = None,
) -> RunResult:
    """Run the whole data path for ``cfg`` and write the run folder (SPEC §11)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    # One intra-op thread by default: the closed loop is many small ops, for which torch's thread pool costs
    # more than it gains (and is ruinous on a loaded machine); set `threads` for large batches.
    torch.set_num_threads(cfg.threads or 1)
    system = build_system(cfg)
    check_against_system(cfg, system)
    device = torch.device(cfg.device)
    run = RunFolder.create(cfg.output.dir, cfg.name)
    log(f"run folder: {run.root}")
    with run:
        return _run(cfg, system, run, device, progress=progress, log=log, config_path=config_path)


def _run(cfg, system, run, device, *, progress, log, config_path) -> RunResult:
    from ..viz import TensorBoardLogger, plot_closeness, plot_envelope, plot_states, plot_violations

    timings: dict[str, float] = {}
    h, n = system.h, system.n
    resolved = config_to_dict(cfg)
    run.write_yaml("config.yaml", resolved)
    t_start = time.perf_counter()
    tb = TensorBoardLogger(run.tensorboard_dir) if cfg.output.tensorboard else None
    try:
        # ---------------------------------------------------------------- data
        with _timed(timings, "data"):
            if cfg.model == "gp" or cfg.data.source == "file" or any(system.unknown):
                dataset: DriftDataset | None = collect_data(
                    system,
                    source=cfg.data.source,
                    samples=cfg.data.samples,
                    noise_std=cfg.data.noise_std,
                    path=cfg.data.path,
                    tau=cfg.data.tau,
                    generator=stream_generator(cfg.seed, "data"),
                )
            else:
                dataset = None
            arrays = dataset.arrays() if dataset is not None else {}
            run.write_npz("dataset.npz", **arrays)
        # ---------------------------------------------------------------- models
        drift_models: list[Any] = []
        gps: dict[int, DriftGP] = {}
        fit_info: dict[str, Any] = {}
        roundoff: dict[int, list[float]] = {}  # ExactPosterior.mean_roundoff per fitted subsystem
        with _timed(timings, "gp_fit"):
            for i in range(1, h + 1):
                if not system.unknown[i - 1] or cfg.model == "exact":
                    drift_models.append(system.drifts[i - 1])
                    continue
                if cfg.model == "zero":
                    drift_models.append(None)
                    continue
                sub = dataset[i]
                hp_cfg = cfg.gp.hyperparameters.get(i)
                hp = None
                if hp_cfg is not None:
                    noise = hp_cfg.noise_std if hp_cfg.noise_std is not None else cfg.data.noise_std
                    hp = GPHyperparameters.from_dict(
                        {"signal_std": hp_cfg.signal_std, "lengthscales": hp_cfg.lengthscales},
                        noise_std=noise,
                    )
                log(
                    f"GP f_{i}: {'fixed hyperparameters' if hp else f'fitting ({cfg.gp.restarts} restarts)'}, "
                    f"N = {sub.size}"
                )
                gp = fit_gp(
                    sub.inputs,
                    sub.targets,
                    hyperparameters=hp,
                    noise_std=max(cfg.data.noise_std, 1e-6),
                    learn_noise=cfg.gp.learn_noise,
                    restarts=cfg.gp.restarts,
                    max_iter=cfg.gp.max_iter,
                    seed=int(stream_generator(cfg.seed, "gp").initial_seed() % (2**31)) + i,
                    progress=progress,
                )
                gp.save(run.path(f"model/gp_f{i}.pt"))
                gps[i] = gp
                roundoff[i] = gp.posterior.mean_roundoff().tolist()
                log(
                    f"GP f_{i}: float64 round-off in mu_{i} about {max(roundoff[i]):.1e} (eps sigma_k^2 ||alpha||_1)"
                )
                drift_models.append(gp.posterior)  # on the CPU for the bounds; moved with the controller
                fr = gp.fit_result
                # Wall-clock durations go to timings_s only, so that metrics.json is reproducible otherwise.
                fit_info[str(i)] = (
                    _split_durations(fr.to_dict(), timings, f"gp_fit_f{i}") if fr is not None else None
                )
                if tb is not None and fr is not None:
                    losses = [-r.mll for r in fr.restarts if r.mll is not None]
                    if losses:
                        tb.log_fit_losses(i, losses)
        # ---------------------------------------------------------------- bounds
        rho_bar: list[dict | None] = [None] * h
        rho_norm: dict[int, float] = {}
        with _timed(timings, "rho_bar"):
            for i, gp in gps.items():
                lo, hi = system.subsystem_box(i)
                rb = max_posterior_std(
                    gp.posterior,
                    lo,
                    hi,
                    starts=cfg.bounds.rho_bar.starts,
                    ascent_steps=cfg.bounds.rho_bar.ascent_steps,
                    seed=cfg.seed + i,
                )
                rho_norm[i] = float(rb.norm)
                rho_bar[i - 1] = {
                    "norm": float(rb.norm),
                    "values": [float(v) for v in rb.rho_bar],
                    "argmax": [[float(a) for a in row] for row in rb.argmax],
                }
        means = {
            i: (lambda nu, m=drift_models[i - 1], i=i: _mean_or_zero(m, nu, n))
            for i in range(1, h + 1)
            if system.unknown[i - 1]
        }
        error_bounds: list[float | None]
        mc: dict[str, Any]
        mc_gen = stream_generator(cfg.seed, "bounds")
        with _timed(timings, "monte_carlo"):
            if cfg.model == "exact" or not any(system.unknown):
                error_bounds = [0.0 if u else None for u in system.unknown]
                mc = {
                    "lower": 1.0,
                    "upper": 1.0,
                    "confidence": cfg.bounds.confidence,
                    "samples": 0,
                    "note": "exact model: the drift models are the true f_i, no model error",
                }
                prob_source = "exact model (no model error): the certificate holds deterministically"
                prob_lower = 1.0
            else:
                if cfg.bounds.target_probability is not None:
                    scales = {i: (rho_norm[i] if cfg.model == "gp" else 1.0) for i in means}
                    inv = monte_carlo_inverse(
                        system,
                        means,
                        scales,
                        target=cfg.bounds.target_probability,
                        samples=cfg.bounds.samples,
                        confidence=cfg.bounds.confidence,
                        generator=mc_gen,
                        grid=cfg.bounds.grid,
                    )
                    error_bounds = [
                        inv.error_bounds.get(i) if system.unknown[i - 1] else None for i in range(1, h + 1)
                    ]
                    result = inv.result
                    how = (
                        f"Monte Carlo inverse: smallest common eta with b_i = eta*||rho_bar_i|| whose "
                        f"Clopper-Pearson lower limit reaches {cfg.bounds.target_probability}"
                    )
                else:
                    error_bounds = _error_bounds_from_config(cfg, system)
                    result = monte_carlo_probability(
                        system,
                        means,
                        {i: error_bounds[i - 1] for i in means},
                        samples=cfg.bounds.samples,
                        confidence=cfg.bounds.confidence,
                        generator=mc_gen,
                        grid=cfg.bounds.grid,
                    )
                    how = "preset error bound (bounds.error_bound)"
                mc = {
                    "lower": float(result.lower),
                    "upper": float(result.upper),
                    "confidence": cfg.bounds.confidence,
                    "samples": int(result.samples),
                    "successes": int(result.successes),
                    "grid": cfg.bounds.grid,
                    "how": how,
                }
                prob_lower = float(result.lower)
                prob_source = (
                    f"Monte Carlo (Remark 4.3): P(||f_i - mu_i|| <= b_i on X for all i) >= {prob_lower:.6g} "
                    f"with confidence {cfg.bounds.confidence} ({result.samples} samples; {how})"
                )
        extra_bounds = _optional_bounds(cfg, system, gps, rho_norm, timings)
        # The Monte Carlo bound is on ||f_i - mu_i|| as computed, round-off included; but round-off above 1 %
        # of b_i also perturbs the controller's derivatives of mu_i: say so (degenerate hyperparameters).
        roundoff_notes = []
        for i, r_i in roundoff.items():
            r, b = max(r_i), error_bounds[i - 1]
            if b is not None and r > 0.01 * b:
                roundoff_notes.append(
                    f"f_{i}: float64 round-off in mu_{i} ({r:.1e}) is {r / b:.0%} of its error bound {b:.3g}; "
                    "the kernel matrix is ill conditioned (signal std and lengthscales far above the data's "
                    "scales): fix or bound the hyperparameters (gp.hyperparameters)"
                )
                log("warning: " + roundoff_notes[-1])
        # ---------------------------------------------------------------- controller and certificate
        with _timed(timings, "controller"):
            lip_kw = {
                "samples": cfg.controller.lipschitz.samples,
                "ascent_steps": cfg.controller.lipschitz.ascent_steps,
                "margin": cfg.controller.lipschitz.margin,
            }
            gains_cfg = cfg.controller.gains
            if gains_cfg == "auto" or any(g is None for g in gains_cfg):
                fixed = None if gains_cfg == "auto" else list(gains_cfg)
                auto = auto_gains(
                    system,
                    drift_models,
                    margin=cfg.controller.margin,
                    fixed=fixed,
                    seed=cfg.seed,
                    samples=lip_kw["samples"],
                    ascent_steps=lip_kw["ascent_steps"],
                    lipschitz_margin=lip_kw["margin"],
                    derivatives=cfg.controller.derivatives,
                )
                gains = [float(g) for g in auto.gains]
                lipschitz = auto.lipschitz
            else:
                gains = [float(g) for g in gains_cfg]
                lipschitz = None
            controller = BacksteppingController(
                system, drift_models, gains, derivatives=cfg.controller.derivatives
            )
            if lipschitz is None:
                lipschitz = estimate_psi_lipschitz(controller, seed=cfg.seed, **lip_kw)
            check = check_gain_conditions(gains, lipschitz)
            cert = compute_certificate(
                gains, lipschitz, error_bounds, probability=prob_lower, probability_source=prob_source
            )
        log(_certificate_line(cert, check))
        # ---------------------------------------------------------------- simulation
        v_fn, v0, varying = _v_hat_function(cfg, device)
        with _timed(timings, "pairs"):
            explicit = (
                config_pairs(cfg.sim.initial_states, torch.zeros(n, dtype=F64))
                if cfg.sim.initial_states
                else None
            )
            sampled = sample_pairs(
                system,
                count=cfg.sim.pairs,
                v_hat=torch.zeros(n, dtype=F64),
                families=tuple(cfg.sim.families),
                generator=stream_generator(cfg.seed, "pairs"),
                near_scale=tuple(cfg.sim.near_scale),
                input_scale=tuple(cfg.sim.input_scale),
            )
            pairs: PairSet = concat_pairs([explicit, sampled]) if explicit is not None else sampled
            off_a, off_b = pairs.v_hat.to(device), pairs.v_hat_prime.to(device)

            def v_a(t):
                return v_fn(t) + off_a

            def v_b(t):
                return v_fn(t) + off_b

        # Fitting, bounds and gains ran on the CPU; the hot loop runs on the configured device.
        controller = controller.to(device)
        n_cfg = len(cfg.sim.initial_states)
        log(
            f"simulating {pairs.x.shape[0]} pairs ({n_cfg} from the config), t_final = {cfg.sim.t_final}, "
            f"dt = {cfg.sim.dt}"
        )
        with _timed(timings, "simulation"):
            sim = simulate_pairs(
                system,
                controller,
                pairs.x.to(device),
                pairs.x_prime.to(device),
                v_a,
                v_b,
                t_final=cfg.sim.t_final,
                dt=cfg.sim.dt,
                record_states=tuple(range(n_cfg)),
                state_every=cfg.sim.save_every,
                chunk_size=cfg.sim.chunk_size,
                progress=progress,
            )
        # ---------------------------------------------------------------- falsification
        with _timed(timings, "report"):
            t = sim.t.detach().cpu()
            clos = sim.closeness.detach().cpu()
            d0 = sim.d0.detach().cpu()
            dv = sim.dv_inf.detach().cpu()
            status = sim.status.detach().cpu().clone()
            # A pair whose closeness is NaN while both states stayed finite (phi itself failed, e.g. a user model
            # that blows up in X) is counted as non-finite, never passed off as ok nor fed to the bounds.
            phi_failed = (torch.isnan(clos).any(0) | ~torch.isfinite(d0)) & (
                status != int(TrajectoryStatus.NON_FINITE)
            )
            status[phi_failed] = int(TrajectoryStatus.NON_FINITE)
            d0_safe = torch.where(torch.isfinite(d0), d0, torch.zeros_like(d0))
            b_paper = cert.bound_paper(d0_safe, t, dv)
            b_corr = cert.bound_corrected(d0_safe, t, dv)
            ok = status == int(TrajectoryStatus.OK)
            finite_pairs = status != int(TrajectoryStatus.NON_FINITE)
            viol_paper_pair = _exceeds(clos, b_paper)
            viol_corr_pair = _exceeds(clos, b_corr)
            final = clos[-1]
            violations = {
                # SPEC §8/§11: over all pairs (and all times) whose closeness is defined, i.e. every finite pair
                "paper": int((viol_paper_pair & finite_pairs).sum()),
                "corrected": int((viol_corr_pair & finite_pairs).sum()),
                "pairs_counted": int(finite_pairs.sum()),
                "counted_over": "every pair whose two trajectories stayed finite (statuses ok and left_box)",
                # where the certificate applies: both trajectories stayed in X
                "paper_in_box": int((viol_paper_pair & ok).sum()),
                "corrected_in_box": int((viol_corr_pair & ok).sum()),
                "pairs_in_box": int(ok.sum()),
                "pairs_excluded": int((~finite_pairs).sum()),
                "excluded_because": "non_finite: a trajectory (or phi) became NaN/inf, closeness undefined after",
                "phi_nonfinite_pairs": int(phi_failed.sum()),
            }
            families = list(pairs.family_labels)
            fam_arr = np.array(families)
            by_family = {}
            for fam in sorted(set(families)):
                m = torch.from_numpy(fam_arr == fam)
                by_family[fam] = {
                    "pairs": int(m.sum()),
                    "ok": int((m & ok).sum()),
                    "finite": int((m & finite_pairs).sum()),
                    "paper": int((viol_paper_pair & finite_pairs & m).sum()),
                    "corrected": int((viol_corr_pair & finite_pairs & m).sum()),
                    "paper_in_box": int((viol_paper_pair & ok & m).sum()),
                    "corrected_in_box": int((viol_corr_pair & ok & m).sum()),
                }
            violations["by_family"] = by_family
            keep = save_indices(sim.steps, cfg.sim.save_every)
            status_labels = np.array([TrajectoryStatus(int(s)).label for s in status])
            run.write_npz(
                "closeness.npz",
                t=t[keep].numpy(),
                closeness=clos[keep].numpy(),
                bound_paper=b_paper[keep].numpy(),
                bound_corrected=b_corr[keep].numpy(),
                family=fam_arr,
                status=status_labels,
                d0=d0.numpy(),
                dv_inf=dv.numpy(),
                exit_step=sim.exit_step.cpu().numpy(),
                nonfinite_step=sim.nonfinite_step.cpu().numpy(),
                exceeds_paper=viol_paper_pair.numpy(),
                exceeds_corrected=viol_corr_pair.numpy(),
            )
            # per-config-pair details
            config_pair_info = []
            for p in range(n_cfg):
                info = {
                    "x": cfg.sim.initial_states[p][0],
                    "x_prime": cfg.sim.initial_states[p][1],
                    "status": status_labels[p],
                    "status_x": TrajectoryStatus(int(sim.status_a[p])).label,
                    "status_x_prime": TrajectoryStatus(int(sim.status_b[p])).label,
                    "exit_step": _step(sim.exit_step[p]),
                    "exit_time": _time(sim.exit_step[p], cfg.sim.dt),
                    "nonfinite_step": _step(sim.nonfinite_step[p]),
                    "nonfinite_time": _time(sim.nonfinite_step[p], cfg.sim.dt),
                    "d0": float(d0[p]),
                    "final_closeness": _json_float(final[p]),
                    "exceeds_paper_bound": bool(viol_paper_pair[p]),
                    "exceeds_corrected_bound": bool(viol_corr_pair[p]),
                }
                config_pair_info.append(info)
            figures = []
            if cfg.output.figures:
                names = _state_names(system)
                for p in range(n_cfg):
                    figures.append(
                        plot_states(
                            sim.state_t.cpu(),
                            sim.states[:, p].cpu(),
                            run.path(f"figures/states_pair{p}.png"),
                            state_names=names,
                            title=f"{system.name}: states from the config's pair {p}"
                            + (f" ({config_pair_info[p]['status']})" if not bool(ok[p]) else ""),
                        )
                    )
                    figures.append(
                        plot_closeness(
                            t,
                            clos[:, p],
                            run.path(f"figures/closeness_pair{p}.png"),
                            bound_paper=b_paper[:, p],
                            bound_corrected=b_corr[:, p],
                            c_paper=_json_float(cert.c_paper),
                            c_corrected=_json_float(cert.c_corrected),
                            title=f"{system.name}: closeness, pair {p}",
                        )
                    )
                sampled_mask = torch.zeros_like(ok)
                sampled_mask[n_cfg:] = True
                env_mask, env_title = ok & sampled_mask, "status ok: stayed in X"
                if not bool(env_mask.any()):
                    # e.g. the manipulator, whose velocity box is left at once: show the finite pairs, and say so
                    env_mask = finite_pairs & sampled_mask
                    env_title = "none stayed in X: all finite pairs shown, the certificate does not apply"
                figures.append(
                    plot_envelope(
                        t[
                            keep
                        ],  # the saved grid: quantiles over (T, P) at full resolution cost GiBs at 10k pairs
                        clos[keep],
                        run.path("figures/closeness_envelope.png"),
                        bound_paper=b_paper[keep],
                        bound_corrected=b_corr[keep],
                        mask=env_mask,
                        title=f"{system.name}: {int(env_mask.sum())} sampled pairs ({env_title})",
                    )
                )
                figures.append(
                    plot_violations(
                        t,
                        clos,
                        b_paper,
                        b_corr,
                        run.path("figures/violations.png"),
                        d0=d0,
                        mask=ok,
                    )
                )
            if tb is not None:
                # summaries on the saved grid (violations were counted on every step above)
                tk, ck, bpk, bck = t[keep], clos[keep], b_paper[keep], b_corr[keep]
                tb.log_closeness(tk, ck, bpk, bck, mask=ok)  # where the certificate applies
                tb.log_closeness(tk, ck, bpk, bck, mask=finite_pairs, prefix="all_finite/")
                for p in range(n_cfg):
                    tb.log_pair(p, tk, ck[:, p], bpk[:, p], bck[:, p])
                fin = final[ok & torch.isfinite(final) & (final > 0)]
                if fin.numel():
                    tb.log_histogram("final_closeness/log10", torch.log10(fin))
                for fig in figures:
                    tb.log_figure(f"figures/{Path(fig).stem}", fig)
        # ---------------------------------------------------------------- metrics (last)
        status_counts = {
            label: int((status == int(code)).sum())
            for code, label in ((s_, s_.label) for s_ in TrajectoryStatus)
        }
        fcm = final[ok]
        metrics = {
            "system": system.name,
            "h": h,
            "n": n,
            "model": cfg.model,
            "gains": gains,
            "gain_conditions_ok": bool(check.ok),
            "gain_conditions": check.to_dict()["conditions"],
            "k": _json_float(cert.k),
            "k_i": [_json_float(k) for k in cert.k_i],
            "c_tilde": _json_float(cert.c_tilde),
            "c_paper": _json_float(cert.c_paper),
            "c_corrected": _json_float(cert.c_corrected),
            "certified": bool(cert.certified),
            "probability_source": prob_source,
            "lipschitz": _lipschitz_dict(lipschitz),
            "rho_bar": [None if r is None else r["norm"] for r in rho_bar],
            "rho_bar_detail": rho_bar,
            "gp_mean_roundoff": {str(i): r for i, r in roundoff.items()},
            "gp_roundoff_warnings": roundoff_notes,
            "negative_variances_clamped": {
                str(i): int(gp.posterior.negative_variance_count) for i, gp in gps.items()
            },
            "error_bound": [None if b is None else float(b) for b in error_bounds],
            "mc_probability": mc,
            **extra_bounds,
            "pairs": int(pairs.x.shape[0]),
            "config_pairs": config_pair_info,
            "final_closeness_max": _json_float(fcm.max()) if fcm.numel() else None,
            "final_closeness_median": _json_float(fcm.median()) if fcm.numel() else None,
            "violations": violations,
            "status_counts": status_counts,
            "v_hat_time_varying": varying,
            "gp_fit": fit_info,
            "seed": cfg.seed,
            "device": str(device),
            "config_path": config_path,
            "timings_s": {**timings, "total": round(time.perf_counter() - t_start, 4)},
        }
        if tb is not None:
            tb.log_certificate(
                {
                    "system": system.name,
                    "model": cfg.model,
                    "pairs": metrics["pairs"],
                    **{f"lambda_{i + 1}": g for i, g in enumerate(gains)},
                },
                {
                    "k": metrics["k"],
                    "c_tilde": metrics["c_tilde"],
                    "c_corrected": metrics["c_corrected"],
                    "c_paper": metrics["c_paper"],
                    "violations_paper": violations["paper"],
                    "violations_corrected": violations["corrected"],
                    "mc_lower": mc["lower"],
                },
            )
    finally:
        if tb is not None:
            tb.close()
    run.finalize(metrics)
    return RunResult(
        run_dir=Path(run.root), metrics=metrics, certificate=cert, controller=controller, simulation=sim
    )


# ------------------------------------------------------------------------------------------------ pieces
def _split_durations(d: Any, timings: dict, key: str) -> Any:
    """``d`` without its ``duration_s`` entries (at any depth); the top-level one goes to ``timings[key]``."""
    if isinstance(d, dict):
        if key and isinstance(d.get("duration_s"), (int, float)):
            timings[key] = round(float(d["duration_s"]), 4)
        return {k: _split_durations(v, timings, "") for k, v in d.items() if k != "duration_s"}
    if isinstance(d, list):
        return [_split_durations(v, timings, "") for v in d]
    return d


def _mean_or_zero(model, nu: Tensor, n: int) -> Tensor:
    if model is None:
        return torch.zeros(nu.shape[:-1] + (n,), dtype=nu.dtype, device=nu.device)
    return model(nu)


def _step(v) -> int | None:
    v = int(v)
    return v if v >= 0 else None


def _time(v, dt: float) -> float | None:
    v = int(v)
    return v * dt if v >= 0 else None


def _exceeds(closeness: Tensor, bound: Tensor, *, rtol: float = 1e-9, atol: float = 1e-12) -> Tensor:
    """Per pair: whether closeness exceeded the bound at some time (beyond round-off). NaN never counts."""
    over = closeness > bound * (1 + rtol) + atol
    return over.any(dim=0)


def _state_names(system: StrictFeedbackSystem) -> list[str]:
    return [
        f"xi_{i}" + (f"[{j + 1}]" if system.n > 1 else "")
        for i in range(1, system.h + 1)
        for j in range(system.n)
    ]


def _lipschitz_dict(lip) -> dict:
    return lip.to_dict()


def _certificate_line(cert: Certificate, check) -> str:
    if not cert.certified:
        return (
            f"certificate: NONE (k = {cert.k:.4g} <= 0); gain conditions "
            f"{'hold' if check.ok else 'fail'}: the bounds are infinite"
        )
    return (
        f"certificate: k = {cert.k:.4g}, c_tilde = {cert.c_tilde:.4g}, c (corrected) = {cert.c_corrected:.4g}, "
        f"c (paper) = {cert.c_paper:.4g}"
    )


def _optional_bounds(cfg, system, gps, rho_norm, timings) -> dict:
    """The deterministic (Lemmas 3.4–3.5) and RKHS (Lemma 3.2) bounds, when the config asks for them."""
    out: dict[str, Any] = {}
    if cfg.bounds.deterministic is not None and gps:
        with _timed(timings, "deterministic_bound"):
            det = {}
            for i, gp in gps.items():
                lo, hi = system.subsystem_box(i)
                post = gp.posterior
                given = (cfg.bounds.deterministic.holder_constant or {}).get(i)
                if given is not None:
                    holder = [float(given)] * system.n
                    how = "given (bounds.deterministic.holder_constant)"
                else:
                    est = estimate_holder_constant(
                        system.drifts[i - 1],
                        lo,
                        hi,
                        samples=cfg.bounds.deterministic.samples,
                        seed=cfg.seed + i,
                    )
                    holder = list(est.constants)
                    how = f"estimated from {est.samples} samples of the true f_{i} (a lower estimate of L)"
                entry: dict[str, Any] = {"holder_constant": holder, "holder_constant_source": how}
                try:
                    B = [
                        rkhs_norm_bound(
                            holder[j],
                            kernel_gradient_sup(float(post.signal_variance[j]), post.lengthscales[j], lo, hi),
                        )
                        for j in range(system.n)
                    ]
                    etas = deterministic_eta(B, gp.train_y.T.contiguous(), post.cholesky)
                    etas = [float(e) for e in (etas if isinstance(etas, tuple) else (etas,))]
                    norm = float(np.linalg.norm(etas))
                    entry.update(
                        {
                            "rkhs_norm_bound": B,
                            "eta_tilde": etas,
                            "eta_tilde_norm": norm,
                            "bound": norm * rho_norm[i],
                        }
                    )
                except DeterministicBoundError as exc:
                    entry["error"] = str(exc)
                det[str(i)] = entry
            out["deterministic_bound"] = det
    if cfg.bounds.rkhs is not None and gps:
        with _timed(timings, "rkhs_bound"):
            rk = {}
            gen = stream_generator(cfg.seed, "bounds")
            for i, gp in gps.items():
                B = cfg.bounds.rkhs.rkhs_norm.get(i)
                if B is None:
                    rk[str(i)] = {"error": f"bounds.rkhs.rkhs_norm has no value for subsystem {i}"}
                    continue
                lo, hi = system.subsystem_box(i)
                cand = lo + (hi - lo) * torch.rand(
                    cfg.bounds.rkhs.candidates, lo.numel(), generator=gen, dtype=F64
                )
                etas, gammas = [], []
                for j in range(system.n):
                    # gamma is the information gain of N observations (Lemma 3.2): budget N unless set
                    budget = cfg.bounds.rkhs.budget or gp.num_train
                    ig = greedy_information_gain(gp.posterior, cand, output=j, budget=budget)
                    gammas.append(float(ig.upper_estimate))
                    sigma = cfg.data.noise_std or math.sqrt(float(gp.posterior.noise_variance[j]))
                    etas.append(
                        float(
                            rkhs_eta(B, sigma, ig.upper_estimate, system.n, system.h, cfg.bounds.rkhs.epsilon)
                        )
                    )
                norm = float(np.linalg.norm(etas))
                rk[str(i)] = {
                    "gamma_upper": gammas,
                    "eta": etas,
                    "eta_norm": norm,
                    "bound": norm * rho_norm[i],
                    "note": ig.scope,
                }
            out["rkhs_bound"] = rk
    return out
