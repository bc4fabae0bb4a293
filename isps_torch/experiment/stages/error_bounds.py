"""Stage 3, bound errors (``docs/concepts.md#error-bounds``): ``rho_bar``, the Monte Carlo bound (or its
inverse), and the optional deterministic (Lemmas 3.4–3.5) and RKHS (Lemma 3.2) bounds ->
``stages/bounds.json``.

``rho_bar`` and the optional bounds are computed for the fitted GPs in ``models.gps``; the deterministic and
RKHS bounds need the kernel of a :class:`~isps_torch.gp.DriftGP` (Cholesky, signal variance, lengthscales): for
a model without them (another ``gp.kind``) they report ``{"error": ...}`` for that subsystem instead.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ...bounds import (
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
from ...gp import DriftGP
from ..config import ConfigError
from .common import F64, StageContext, stream_generator
from .results import BoundsResult, ModelsResult


def bound_errors(ctx: StageContext, models: ModelsResult) -> BoundsResult:
    """``rho_bar``, the error bounds ``ē_i`` with their probability, and the optional bounds.

    Args:
        ctx: the run's :class:`StageContext`.
        models: the models stage's result.

    Returns:
        The :class:`BoundsResult`.
    """
    with ctx.timed("rho_bar"):
        rho_bar, rho_norm = rho_bars(ctx, models)
    with ctx.timed("monte_carlo"):
        error_bounds, mc, prob_lower, prob_source = monte_carlo(ctx, models, rho_norm)
    extra = optional_bounds(ctx, models, rho_norm)
    result = BoundsResult(
        rho_bar=tuple(rho_bar),
        rho_norm=rho_norm,
        error_bounds=tuple(error_bounds),
        mc=mc,
        probability_lower=prob_lower,
        probability_source=prob_source,
        extra=extra,
        roundoff_notes=tuple(roundoff_notes(ctx, models, error_bounds)),
        negative_variances_clamped={
            str(i): int(gp.posterior.negative_variance_count) for i, gp in models.gps.items()
        },
    )
    ctx.write_record("bounds", bounds_record(result))
    return result


def rho_bars(ctx: StageContext, models: ModelsResult) -> tuple[list[dict | None], dict[int, float]]:
    """``rho_bar_{i,j} = max_{N_i} rho_{i,j}`` for each fitted subsystem (global search,
    ``docs/concepts.md#error-bounds``)."""
    system, rc = ctx.system, ctx.cfg.bounds.rho_bar
    rho_bar: list[dict | None] = [None] * system.h
    rho_norm: dict[int, float] = {}
    for i, gp in models.gps.items():
        lo, hi = system.subsystem_box(i)
        rb = max_posterior_std(
            gp.posterior, lo, hi, starts=rc.starts, ascent_steps=rc.ascent_steps, seed=ctx.cfg.seed + i
        )
        rho_norm[i] = float(rb.norm)
        rho_bar[i - 1] = {
            "norm": float(rb.norm),
            "values": [float(v) for v in rb.rho_bar],
            "argmax": [[float(a) for a in row] for row in rb.argmax],
        }
    return rho_bar, rho_norm


def _mean_or_zero(model, nu: Tensor, n: int) -> Tensor:
    if model is None:
        return torch.zeros(nu.shape[:-1] + (n,), dtype=nu.dtype, device=nu.device)
    return model(nu)


def model_means(ctx: StageContext, models: ModelsResult) -> dict:
    """``{i: mu_i}`` of the unknown subsystems (zero for ``model: zero``), as the Monte Carlo bound takes them."""
    system = ctx.system
    return {
        i: (lambda nu, m=models.drift_models[i - 1]: _mean_or_zero(m, nu, system.n))
        for i in range(1, system.h + 1)
        if system.unknown[i - 1]
    }


def monte_carlo(ctx: StageContext, models: ModelsResult, rho_norm: dict[int, float]):
    """The error bounds ``ē_i`` and the Clopper–Pearson probability that they hold on ``X`` (Remark 4.3).

    Returns ``(error_bounds, mc, probability_lower, probability_source)``.
    """
    cfg, system, bc = ctx.cfg, ctx.system, ctx.cfg.bounds
    if cfg.model == "exact" or not any(system.unknown):
        mc = {
            "lower": 1.0,
            "upper": 1.0,
            "confidence": bc.confidence,
            "samples": 0,
            "note": "exact model: the drift models are the true f_i, no model error",
        }
        error_bounds = [0.0 if u else None for u in system.unknown]
        return error_bounds, mc, 1.0, "exact model (no model error): the certificate holds deterministically"
    means = model_means(ctx, models)
    mc_kw = {
        "samples": bc.samples,
        "confidence": bc.confidence,
        "generator": stream_generator(cfg.seed, "bounds"),
    }
    if bc.target_probability is not None:
        scales = {i: (rho_norm[i] if cfg.model == "gp" else 1.0) for i in means}
        inv = monte_carlo_inverse(system, means, scales, target=bc.target_probability, grid=bc.grid, **mc_kw)
        error_bounds = [
            inv.error_bounds.get(i) if system.unknown[i - 1] else None for i in range(1, system.h + 1)
        ]
        result = inv.result
        how = (
            f"Monte Carlo inverse: smallest common eta with e_bar_i = eta*||rho_bar_i|| whose "
            f"Clopper-Pearson lower limit reaches {bc.target_probability}"
        )
    else:
        error_bounds = error_bounds_from_config(ctx)
        bounds = {i: error_bounds[i - 1] for i in means}
        result = monte_carlo_probability(system, means, bounds, grid=bc.grid, **mc_kw)
        how = "preset error bound (bounds.error_bound)"
    mc = {
        "lower": float(result.lower),
        "upper": float(result.upper),
        "confidence": bc.confidence,
        "samples": int(result.samples),
        "successes": int(result.successes),
        "grid": bc.grid,
        "how": how,
        # the largest ||f_i - mu_i|| over the same states: the certified set's tubes need a bound at every
        # state of X, not with a probability (Theory, "Certified set by tubes")
        "max_error": {str(i): float(v) for i, v in result.max_error.items()},
    }
    prob_lower = float(result.lower)
    prob_source = (
        f"Monte Carlo (Remark 4.3): P(||f_i - mu_i|| <= e_bar_i on X for all i) >= {prob_lower:.6g} "
        f"with confidence {bc.confidence} ({result.samples} samples; {how})"
    )
    return error_bounds, mc, prob_lower, prob_source


def error_bounds_from_config(ctx: StageContext) -> list[float | None]:
    """The preset ``bounds.error_bound`` per subsystem (``None`` where known)."""
    eb, system = ctx.cfg.bounds.error_bound, ctx.system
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


def roundoff_notes(ctx: StageContext, models: ModelsResult, error_bounds) -> list[str]:
    """The Monte Carlo bound is on ``||f_i - mu_i||`` as computed, round-off included; but round-off above
    1 % of ``ē_i`` also perturbs the controller's derivatives of ``mu_i``: say so (degenerate hyperparameters)."""
    notes = []
    for i, r_i in models.roundoff.items():
        r, b = max(r_i), error_bounds[i - 1]
        if b is not None and r > 0.01 * b:
            notes.append(
                f"f_{i}: float64 round-off in mu_{i} ({r:.1e}) is {r / b:.0%} of its error bound {b:.3g}; "
                "the kernel matrix is ill conditioned (signal std and lengthscales far above the data's "
                "scales): fix or bound the hyperparameters (gp.hyperparameters)"
            )
            ctx.log("warning: " + notes[-1])
    return notes


# ------------------------------------------------------------------------------------------ optional bounds
def optional_bounds(ctx: StageContext, models: ModelsResult, rho_norm: dict[int, float]) -> dict:
    """The deterministic (Lemmas 3.4–3.5) and RKHS (Lemma 3.2) bounds, when the config asks for them."""
    out: dict[str, Any] = {}
    bc = ctx.cfg.bounds
    if bc.deterministic is not None and models.gps:
        with ctx.timed("deterministic_bound"):
            out["deterministic_bound"] = {
                str(i): deterministic_entry(ctx, i, gp, rho_norm[i]) for i, gp in models.gps.items()
            }
    if bc.rkhs is not None and models.gps:
        with ctx.timed("rkhs_bound"):
            gen = stream_generator(ctx.cfg.seed, "bounds")
            out["rkhs_bound"] = {
                str(i): rkhs_entry(ctx, i, gp, rho_norm[i], gen) for i, gp in models.gps.items()
            }
    return out


def _no_kernel(gp) -> dict | None:
    if isinstance(gp, DriftGP):
        return None
    if getattr(gp, "kind", None) == "multitask":
        from ...gp.multitask import UNAVAILABLE_BOUNDS_NOTE

        return {"error": "not available for gp.kind = multitask", "note": UNAVAILABLE_BOUNDS_NOTE}
    return {"error": f"needs the kernel of an exact DriftGP; not available for {type(gp).__name__}"}


def deterministic_entry(ctx: StageContext, i: int, gp: DriftGP, rho_norm: float) -> dict:
    """``B = L / sqrt(2 ||dk/dn||)`` and ``eta~ = sqrt(B^2 - y^T (K + s^2 I)^-1 y + N)`` for ``f_i``."""
    if (missing := _no_kernel(gp)) is not None:
        return missing
    system, dc = ctx.system, ctx.cfg.bounds.deterministic
    lo, hi = system.subsystem_box(i)
    post = gp.posterior
    given = (dc.holder_constant or {}).get(i)
    if given is not None:
        holder = [float(given)] * system.n
        how = "given (bounds.deterministic.holder_constant)"
    else:
        est = estimate_holder_constant(
            system.drifts[i - 1], lo, hi, samples=dc.samples, seed=ctx.cfg.seed + i
        )
        holder = list(est.constants)
        how = f"estimated from {est.samples} samples of the true f_{i} (a lower estimate of L)"
    entry: dict[str, Any] = {"holder_constant": holder, "holder_constant_source": how}
    try:
        B = [
            rkhs_norm_bound(
                holder[j], kernel_gradient_sup(float(post.signal_variance[j]), post.lengthscales[j], lo, hi)
            )
            for j in range(system.n)
        ]
        etas = deterministic_eta(B, gp.train_y.T.contiguous(), post.cholesky)
        etas = [float(e) for e in (etas if isinstance(etas, tuple) else (etas,))]
        norm = float(np.linalg.norm(etas))
        entry.update(
            {"rkhs_norm_bound": B, "eta_tilde": etas, "eta_tilde_norm": norm, "bound": norm * rho_norm}
        )
    except DeterministicBoundError as exc:
        entry["error"] = str(exc)
    return entry


def rkhs_entry(ctx: StageContext, i: int, gp: DriftGP, rho_norm: float, gen: torch.Generator) -> dict:
    """``eta = B + sigma sqrt(2 (gamma + 1 + ln(n h / eps)))`` for ``f_i``, ``gamma`` by the greedy estimate."""
    system, rc = ctx.system, ctx.cfg.bounds.rkhs
    B = rc.rkhs_norm.get(i)
    if B is None:
        return {"error": f"bounds.rkhs.rkhs_norm has no value for subsystem {i}"}
    if (missing := _no_kernel(gp)) is not None:
        return missing
    lo, hi = system.subsystem_box(i)
    cand = lo + (hi - lo) * torch.rand(rc.candidates, lo.numel(), generator=gen, dtype=F64)
    etas, gammas = [], []
    for j in range(system.n):
        # gamma is the information gain of N observations (Lemma 3.2): budget N unless set
        ig = greedy_information_gain(gp.posterior, cand, output=j, budget=rc.budget or gp.num_train)
        gammas.append(float(ig.upper_estimate))
        sigma = ctx.cfg.data.noise_std or math.sqrt(float(gp.posterior.noise_variance[j]))
        etas.append(float(rkhs_eta(B, sigma, ig.upper_estimate, system.n, system.h, rc.epsilon)))
    norm = float(np.linalg.norm(etas))
    return {"gamma_upper": gammas, "eta": etas, "eta_norm": norm, "bound": norm * rho_norm, "note": ig.scope}


# ------------------------------------------------------------------------------------------ persistence
def bounds_record(b: BoundsResult) -> dict:
    """``stages/bounds.json``: everything :class:`BoundsResult` holds (JSON floats are exact)."""
    return {
        "rho_bar": list(b.rho_bar),
        "rho_norm": {str(i): v for i, v in b.rho_norm.items()},
        "error_bounds": list(b.error_bounds),
        "mc": b.mc,
        "probability_lower": b.probability_lower,
        "probability_source": b.probability_source,
        "extra": b.extra,
        "roundoff_notes": list(b.roundoff_notes),
        "negative_variances_clamped": b.negative_variances_clamped,
    }


def bounds_from_record(rec: dict) -> BoundsResult:
    """The inverse of :func:`bounds_record`."""
    return BoundsResult(
        rho_bar=tuple(rec["rho_bar"]),
        rho_norm={int(i): float(v) for i, v in rec["rho_norm"].items()},
        error_bounds=tuple(rec["error_bounds"]),
        mc=rec["mc"],
        probability_lower=float(rec["probability_lower"]),
        probability_source=rec["probability_source"],
        extra=rec["extra"],
        roundoff_notes=tuple(rec["roundoff_notes"]),
        negative_variances_clamped=rec["negative_variances_clamped"],
    )
