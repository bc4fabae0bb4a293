"""Stage 3, bound errors, from the data alone (``bounds.uniform``; ``docs/theory.md``, model-error bounds from data
alone): one :func:`~isps_torch.bounds.uniform_error_bound` per learned subsystem with the run's fitted GP.

Each bound is on the mean the controller uses: ``lambda`` is the posterior's own noise variance plus its jitter
(the energy bound holds for every ``lambda``; a searched ``lambda`` would bound ``mu_lambda``, another mean, and
on maglev it gains under 6 %). ``delta`` is split evenly over every output of every learned subsystem; the
proven ``sigma_bar`` (the paper's ``rho_bar``) is seeded with the sampled search's maximisers, and
``ē_i = ||(eta_j sigma_bar_j)_j||_2``. A ``B`` that the data falsify is a :class:`FalsifiedBoundError` (a
:class:`~isps_torch.experiment.config.ConfigError`, naming ``bounds.uniform.rkhs_norm`` and the smallest
consistent ``B``): the run fails after the fit, its folder marked failed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from ...bounds import FalsifiedRKHSNormError, SEKernel, polynomial_drift_warning, uniform_error_bound
from ...bounds.kernels import PolynomialDriftWarning, SEPolyKernel
from ...gp import SEPolyPosterior
from ..config import ConfigError
from .results import ModelsResult

#: The case studies' drifts known to be polynomials (``docs/theory.md``: no SE ball holds them): maglev's
#: ``f_2 = -M g`` and ``f_3 ∝ (1 - xi_1) xi_3``.
POLYNOMIAL_DRIFTS = {"maglev": (2, 3)}
#: What ``B`` refers to (``provenance.assumptions.kernel``), per ``gp.kernel``.
KERNEL_NOTES = {
    "se": "squared exponential (ARD) with each f_i's fitted hyperparameters (signal std, lengthscales): B bounds "
    "||f_ij|| in the RKHS of that kernel",
    "se_poly": "squared exponential (ARD) plus polynomial sigma_p^2 (1 + u^T u')^d, u = (x - z)/s (z, s the "
    "box's centre and half-widths), with each f_i's fitted hyperparameters (signal std, lengthscales, sigma_p): "
    "B bounds ||f_ij|| in the RKHS of that sum kernel, which holds every polynomial of degree <= d",
}
KERNEL_NOTE = KERNEL_NOTES["se"]


class FalsifiedBoundError(ConfigError):
    """The data falsify ``bounds.uniform.rkhs_norm``: no ``f`` with ``||f||_k <= B`` fits them under the noise
    model (exit 2; the run folder is marked failed)."""


@dataclass(frozen=True)
class UniformChoice:
    """The uniform bounds of a run's learned subsystems.

    Attributes:
        error_bounds: per subsystem ``ē_i`` (``None`` where known).
        rho_bar: per subsystem the proven ``sigma_bar`` as a ``rho_bar`` entry (``None`` where known).
        rho_norm: ``{i: ||sigma_bar_i||}``.
        record: ``metrics.json["uniform_bounds"]``.
        fitted_kernel: the sub-Gaussian method with hyperparameters fitted on the same data (its theorem does
            not apply: the bound is then an estimate).
    """

    error_bounds: list[float | None]
    rho_bar: list[dict | None]
    rho_norm: dict[int, float]
    record: dict[str, Any]
    fitted_kernel: bool


def rkhs_spec(cfg, i: int, n: int):
    """``bounds.uniform.rkhs_norm`` for subsystem ``i`` as :func:`~isps_torch.bounds.uniform_error_bound` takes
    it: ``{"relative": c}`` or ``{"absolute": [B_i1, ...]}``.

    Raises:
        ConfigError: no value for ``i``, or a list that is not one per output (naming the key).
    """
    rc = cfg.bounds.uniform.rkhs_norm
    if rc.relative is not None:
        return {"relative": float(rc.relative)}
    a = rc.absolute
    if isinstance(a, dict):
        if i not in a:
            raise ConfigError(f"bounds.uniform.rkhs_norm.absolute: no value for unknown subsystem {i}")
        a = a[i]
    vals = [float(v) for v in a] if isinstance(a, list) else [float(a)] * n
    if len(vals) != n:
        raise ConfigError(
            f"bounds.uniform.rkhs_norm.absolute[{i}]: one B per output of f_{i} ({n}), got {len(vals)}"
        )
    return {"absolute": vals}


def uniform_config_errors(cfg, system) -> list[str]:
    """The ``bounds.uniform`` problems that need the system (before any work): an absolute ``B`` missing for an
    unknown subsystem or of the wrong length, ``polynomial_drifts`` naming a subsystem that is not unknown."""
    uc = cfg.bounds.uniform
    if uc is None:
        return []
    errors = []
    for i in range(1, system.h + 1):
        if system.unknown[i - 1]:
            try:
                rkhs_spec(cfg, i, system.n)
            except ConfigError as exc:
                errors.append(str(exc))
    for i in uc.polynomial_drifts or []:
        if not (1 <= i <= system.h and system.unknown[i - 1]):
            errors.append(f"bounds.uniform.polynomial_drifts: {i} is not an unknown subsystem")
    return errors


def polynomial_drifts(cfg, system) -> tuple[int, ...]:
    """The unknown drifts known to be polynomials: ``bounds.uniform.polynomial_drifts``, else the case study's."""
    given = cfg.bounds.uniform.polynomial_drifts
    if given is not None:
        return tuple(given)
    return POLYNOMIAL_DRIFTS.get(cfg.system.kind or "", ())


def uniform_bounds(ctx, models: ModelsResult, rho_bar: list[dict | None]) -> UniformChoice:
    """``ē_i`` of every learned subsystem from its fitted GP, the noise model and ``B`` (module docstring).

    Args:
        ctx: the run's stage context.
        models: the models stage's result (exact independent GPs).
        rho_bar: the sampled search's entries (their maximisers seed the proven ``sigma_bar``).

    Returns:
        The :class:`UniformChoice`.

    Raises:
        FalsifiedBoundError: the data falsify ``B`` (naming ``bounds.uniform.rkhs_norm`` and
            ``min_consistent_rkhs_norm``).
    """
    cfg, system = ctx.cfg, ctx.system
    uc = cfg.bounds.uniform
    events = system.n * len(models.gps)
    error_bounds: list[float | None] = [None] * system.h
    entries: list[dict | None] = [None] * system.h
    per: dict[str, Any] = {}
    poly = polynomial_drifts(cfg, system)
    warned: list[int] = []
    for i, gp in models.gps.items():
        post = gp.posterior
        kernels = run_kernels(post)
        if _warn_polynomial(ctx, kernels, i in poly, i) or _poly_part_vanished(ctx, kernels, i in poly, i):
            warned.append(i)
        lam = [float(v) for v in (post.noise_variance + post.jitter).tolist()]
        lo, hi = system.subsystem_box(i)
        seeds = rho_bar[i - 1]["argmax"] if rho_bar[i - 1] is not None else None
        try:
            ub = uniform_error_bound(
                post.train_x, gp.train_y, kernels, uc.noise.as_dict(), rkhs_spec(cfg, i, system.n), uc.delta,
                lo, hi, method=uc.method, noise_variance=lam, noise_events=events, regularization=lam,
                seed=cfg.seed + i, tol=uc.tol, max_boxes=uc.max_boxes,
                max_seconds=uc.max_seconds if uc.max_seconds is not None else math.inf,
                points=None if seeds is None else torch.tensor(seeds, dtype=post.train_x.dtype),
            )  # fmt: skip
        except FalsifiedRKHSNormError as exc:
            raise FalsifiedBoundError(_falsified_message(cfg, i, exc)) from None
        error_bounds[i - 1] = ub.e_bar
        per[str(i)] = subsystem_record(ub)
        entries[i - 1] = proven_rho_bar(ub, rho_bar[i - 1])
        ctx.log(uniform_line(i, ub))
    fitted = uc.method == "subgaussian" and any(i not in cfg.gp.hyperparameters for i in models.gps)
    record = run_record(cfg, events, poly, per)
    # the subsystems whose polynomial drift met a pure SE kernel: B cannot hold for them (docs/theory.md)
    record["polynomial_drift_warning"] = warned
    rho_norm = {i: float(e["norm"]) for i, e in enumerate(entries, start=1) if e is not None}
    return UniformChoice(error_bounds, entries, rho_norm, record, fitted)


def run_record(cfg, events: int, poly, per: dict) -> dict[str, Any]:
    """``metrics.json["uniform_bounds"]``: the settings and ``per_subsystem``."""
    uc = cfg.bounds.uniform
    return {
        "method": uc.method,
        "delta": uc.delta,
        "noise": uc.noise.as_dict(),
        "noise_events": events,
        "rkhs_norm": uc.rkhs_norm.model_dump(exclude_none=True, mode="json"),
        "data_dependent": uc.rkhs_norm.relative is not None,
        "kernel": KERNEL_NOTES[cfg.gp.kernel],
        "regularization_choice": "the posterior's own noise variance plus jitter (the bound is on the mean the "
        "controller uses)",
        "polynomial_drifts": list(poly),
        "per_subsystem": per,
    }


def run_kernels(post) -> list:
    """The kernel of each output of a fitted posterior as the bounds see it: an
    :class:`~isps_torch.bounds.kernels.SEPolyKernel` for ``gp.kernel: se_poly``, else an
    :class:`~isps_torch.bounds.kernels.SEKernel` (the one ``B`` refers to)."""
    n = post.num_outputs
    se = [SEKernel(tuple(post.lengthscales[j].tolist()), float(post.signal_variance[j])) for j in range(n)]
    if not isinstance(post, SEPolyPosterior):
        return se
    z, s, d = tuple(post.offset.tolist()), tuple(post.scale.tolist()), int(post.degree)
    return [SEPolyKernel(se[j], float(post.poly_variance[j]), d, z, s) for j in range(n)]


#: ``sigma_p`` at or below this (the fit's floor is ``1e-6``): the polynomial part carries (almost) nothing.
POLY_STD_VANISHED = 1e-5


def _poly_part_vanished(ctx, kernels, polynomial: bool, i: int) -> bool:
    """Log when a drift known to be a polynomial met an SE + polynomial kernel whose fitted ``sigma_p`` is at its
    floor: the sum kernel holds the drift, but only with the norm ``~ |coefficients| / sigma_p`` (the SE part
    holds no polynomial), far above a ``B`` chosen from ``||mu||_k``; whether it warned."""
    vanished = [
        j + 1
        for j, k in enumerate(kernels)
        if isinstance(k, SEPolyKernel) and math.sqrt(k.poly_variance) <= POLY_STD_VANISHED
    ]
    if not (polynomial and vanished):
        return False
    ctx.log(
        f"warning: f_{i} is a polynomial but the fitted polynomial part of its SE + polynomial kernel vanished "
        f"(sigma_p at its floor for output(s) {vanished}): its RKHS norm is about |coefficients| / sigma_p, far "
        "above a B chosen from ||mu||_k (docs/theory.md, model-error bounds from data alone)"
    )
    return True


def _warn_polynomial(ctx, kernels, polynomial: bool, i: int) -> bool:
    """Log the :class:`~isps_torch.bounds.kernels.PolynomialDriftWarning` of ``f_i``; whether it warned."""
    import warnings  # noqa: PLC0415

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PolynomialDriftWarning)
        warned = polynomial_drift_warning(kernels, polynomial, name=f"f_{i}")
    for w in caught:
        ctx.log(f"warning: {w.message} (docs/theory.md, model-error bounds from data alone)")
    return warned


def _falsified_message(cfg, i: int, exc: FalsifiedRKHSNormError) -> str:
    return (
        f"bounds.uniform.rkhs_norm: the data of f_{i} (output {exc.output + 1}) falsify B = "
        f"{exc.rkhs_norm:.6g} under bounds.uniform.noise {cfg.bounds.uniform.noise.as_dict()}: "
        f"min_consistent_rkhs_norm = {exc.min_consistent_rkhs_norm:.6g} (attained at lambda = "
        f"{exc.regularization:.3g}); give a larger B (the run folder is marked failed: no metrics.json)"
    )


def subsystem_record(ub) -> dict[str, Any]:
    """``metrics.json["uniform_bounds"]["per_subsystem"]["i"]`` of one :class:`~isps_torch.bounds.UniformBound`."""
    d = ub.to_dict()
    out = {
        "error_bound": ub.e_bar,
        "error_bound_per_output": d["error_bound"],
        "eta": d["eta"],
        "rkhs_norm": d["rkhs_norm"],
        "mu_norm": d["mu_norm"],
        "min_consistent_rkhs_norm": d["min_consistent_rkhs_norm"],
        "regularization": d["regularization"],
        "noise_energy": [o.noise_energy for o in ub.outputs],
        "sigma_bar": _sigma_record(ub.sigma_bar),
    }
    if ub.sigma_bar_regularized is not None:
        out["sigma_bar_regularized"] = _sigma_record(ub.sigma_bar_regularized)
    return out


def _sigma_record(s) -> dict[str, Any]:
    d = s.to_dict()
    return {k: d[k] for k in ("lower", "upper", "boxes", "seconds", "converged")}


def proven_rho_bar(ub, sampled: dict | None) -> dict[str, Any]:
    """The ``rho_bar`` entry of a subsystem with its proven ``sigma_bar``: ``norm`` and ``values`` the proven
    upper bounds, ``argmax`` where the branch and bound's lower bound was found, ``sampled`` the search's values."""
    own = ub.sigma_bar
    upper = [float(v) for v in own.upper]
    return {
        "norm": float(math.sqrt(sum(v * v for v in upper))),
        "values": upper,
        "argmax": [list(s.argmax) for s in own.outputs],
        "lower": [float(v) for v in own.lower],
        "sampled": None if sampled is None else list(sampled["values"]),
        "proven": True,
    }


def uniform_line(i: int, ub) -> str:
    """One log line per subsystem; a spent ``sigma_bar`` budget is said (the looser upper bound is used)."""
    s = ub.sigma_bar
    line = (
        f"bounds.uniform f_{i}: e_bar = {ub.e_bar:.4g} (eta {_fmt(ub.eta)}, sigma_bar {_fmt(s.upper)} proven, "
        f"sampled {_fmt(s.lower)}; B {_fmt(ub.rkhs_norm)}, ||mu||_k {_fmt(ub.mu_norm)}, min consistent "
        f"{_fmt(ub.min_consistent_rkhs_norm)}; {s.boxes} boxes, {s.seconds:.3g} s)"
    )
    spent = [j + 1 for j, o in enumerate(s.outputs) if not o.converged]
    if spent:
        line += (
            f"; sigma_bar budget spent for output(s) {spent} (bounds.uniform.max_boxes / max_seconds): the current "
            "upper bound is used (proven, looser)"
        )
    return line


def _fmt(v) -> str:
    return "(" + ", ".join(f"{float(x):.4g}" for x in v) + ")"


def scan_etas(record: dict[str, Any], relative: float) -> tuple[dict[str, list[float]], list[str]]:
    """Per learned subsystem (1-based keys) and output the ``eta'`` of ``B = relative * ||mu||_k`` from a run's
    ``uniform_bounds`` record (no new solve): energy ``eta'^2 = eta^2 + B'^2 - B^2``, sub-Gaussian
    ``beta' = beta + B' - B``; and the outputs whose ``B'`` the data falsify (their ``eta'`` is ``nan``).

    Args:
        record: ``metrics.json["uniform_bounds"]``.
        relative: ``c`` of ``B = c ||mu||_k``.

    Returns:
        ``({i: [eta'_j]}, falsified outputs)``.
    """
    etas: dict[str, list[float]] = {}
    falsified = []
    for key, e in record["per_subsystem"].items():
        row = []
        for j, (eta, b, mu, m) in enumerate(
            zip(e["eta"], e["rkhs_norm"], e["mu_norm"], e["min_consistent_rkhs_norm"], strict=True)
        ):
            b2 = relative * mu
            if record["method"] == "energy":
                if b2 < m:
                    falsified.append(f"f_{key}[{j + 1}]")
                    row.append(math.nan)
                    continue
                row.append(math.sqrt(max(0.0, eta * eta + b2 * b2 - b * b)))
            else:
                row.append(eta + b2 - b)
        etas[key] = row
    return etas, falsified


def scan_error_bounds(
    record: dict[str, Any], relative: float, h: int
) -> tuple[list[float | None], list[str]]:
    """``ē_i`` at ``B = relative * ||mu||_k`` from a run's ``uniform_bounds`` record, at the run's ``lambda`` and
    ``sigma_bar`` (no new solve; :func:`scan_etas`).

    Args:
        record: ``metrics.json["uniform_bounds"]``.
        relative: ``c`` of ``B = c ||mu||_k``.
        h: the number of subsystems.

    Returns:
        ``(ē per subsystem (None where known or falsified), the outputs whose B the data falsify)``.
    """
    etas, falsified = scan_etas(record, relative)
    if falsified:
        return [None] * h, falsified
    out: list[float | None] = [None] * h
    for key, e in record["per_subsystem"].items():
        sig = e["sigma_bar"]["upper"]
        out[int(key) - 1] = math.sqrt(sum((eta * s) ** 2 for eta, s in zip(etas[key], sig, strict=True)))
    return out, falsified
