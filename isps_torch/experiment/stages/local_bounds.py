"""Stage 5, certify: the local model-error bounds of ``certify.local_bounds`` (``docs/theory.md``, "Local
model-error bounds"; :mod:`isps_torch.certify.local_bounds`).

With ``bounds.uniform`` every learned output obeys ``|f_ij(x) - mu_ij(x)| <= eta_ij sigma_ij(x)`` at every state
of ``X`` (the same noise event and ``B`` as the bound over ``X``), so a proven ``sup_S sigma_ij`` over a box
``S ⊂ X`` (:func:`~isps_torch.bounds.posterior_sigma_bar` at the bound's own ``lambda_j``, the budgets of
``bounds.uniform``) gives ``ē_i(S) = ‖(eta_ij sup_S sigma_ij)_j‖``, capped at the bound over ``X``. Nothing
here adds an assumption: the provenance of the bounds is that of ``bounds.uniform``.
"""

from __future__ import annotations

import math
import time
from typing import Any

import torch

from ...bounds.sigma_bar import posterior_sigma_bar
from ...bounds.sigma_map import map_shape, proven_sigma_map
from ...certify.error_map import ErrorBoundMap
from ...certify.local_bounds import LocalBox, local_ball_region, nested_boxes
from .common import F64, StageContext
from .results import BoundsResult, ControlResult

__all__ = ["LocalBounds", "local_bounds_of"]

EPS = torch.finfo(torch.float64).eps


class LocalBounds:
    """``ē_i`` over boxes of ``X`` from one run's uniform bounds (module docstring), with a record of every box.

    Args:
        ctx: the run's stage context.
        bounds: the bounds stage's result (``extra["uniform_bounds"]``: ``eta`` and ``lambda`` per output).
        control: the control stage's result (the controller's GP posteriors).
    """

    def __init__(self, ctx: StageContext, bounds: BoundsResult, control: ControlResult) -> None:
        self.ctx, self.cfg = ctx, ctx.cfg
        self.global_bounds = list(bounds.error_bounds)
        self.per = bounds.extra["uniform_bounds"]["per_subsystem"]
        self.models = control.controller.drift_models
        self.n = ctx.system.n
        self.records: list[dict[str, Any]] = []
        self.map_record: dict[str, Any] | None = None
        #: per learned subsystem the proven sigma map of each output (``error_map``), for other etas
        self.sigma_maps: dict[str, list[torch.Tensor]] = {}
        #: the ball's enclosure and its proven sigma sups (``region``), for other etas
        self.ball_sigma: tuple[list[float], list[float], dict[str, Any]] | None = None

    def __call__(self, lower: torch.Tensor, upper: torch.Tensor) -> list[float | None]:
        """``ē_i`` over the box ``[lower, upper]`` (``None`` where ``f_i`` is known; the bound over ``X`` where
        the subsystem has no uniform record)."""
        uc = self.cfg.bounds.uniform
        out: list[float | None] = []
        start = time.perf_counter()
        sigma: dict[str, Any] = {}
        for i, g in enumerate(self.global_bounds, start=1):
            entry = self.per.get(str(i))
            if g is None or entry is None:
                out.append(g)
                continue
            post = getattr(self.models[i - 1], "posterior", self.models[i - 1])
            D = i * self.n
            sb = posterior_sigma_bar(
                post, lower[:D].to(F64), upper[:D].to(F64), regularization=entry["regularization"],
                tol=uc.tol, max_boxes=uc.max_boxes, seed=self.cfg.seed + i,
                max_seconds=uc.max_seconds if uc.max_seconds is not None else math.inf,
            )  # fmt: skip
            e = math.sqrt(sum((eta * s) ** 2 for eta, s in zip(entry["eta"], sb.upper, strict=True)))
            out.append(min(e, float(g)))
            sigma[str(i)] = {"upper": list(sb.upper), "lower": list(sb.lower), "converged": sb.converged}
        self.records.append({
            "lower": lower.tolist(), "upper": upper.tolist(), "error_bounds": out, "sigma_bar": sigma,
            "seconds": round(time.perf_counter() - start, 3),
        })  # fmt: skip
        return out

    def ladder(self, x_star, scales) -> list[LocalBox]:
        """One :class:`~isps_torch.certify.local_bounds.LocalBox` per scale: ``x* + s (X - x*)`` with its bounds."""
        lo, hi = self.ctx.system.box(dtype=F64)
        boxes = []
        for s, (a, b) in zip(scales, nested_boxes(x_star, lo, hi, scales), strict=True):
            eb = self(a, b)
            boxes.append(LocalBox(tuple(a.tolist()), tuple(b.tolist()), tuple(eb), float(s)))
            self.ctx.log(f"local bounds: box x* + {s:g} (X - x*): e_bar = {_fmt(eb)}")
        return boxes

    def error_map(self) -> ErrorBoundMap:
        """The map of the bounds along the tubes (``certify.local_bounds.along_tubes``): per learned subsystem a
        grid of its inputs (:func:`~isps_torch.bounds.sigma_map.map_shape` of its outputs' lengthscales), each
        cell's ``ē_i(c) = ‖(eta_ij sup_c sigma_ij)_j‖`` from a proven ``sup_c sigma_ij``
        (:func:`~isps_torch.bounds.sigma_map.proven_sigma_map`, at the bound's own ``lambda_j``); a subsystem
        without a uniform record has one cell with its bound over ``X``. ``self.map_record`` says what was done."""
        from .uniform_bounds import run_kernels

        ac = self.cfg.certify.local_bounds.along_tubes
        lo, hi = self.ctx.system.box(dtype=F64)
        cells: list[torch.Tensor | None] = []
        record: dict[str, Any] = {}
        for i, g in enumerate(self.global_bounds, start=1):
            entry = self.per.get(str(i))
            D = i * self.n
            if g is None:
                cells.append(None)
                continue
            if entry is None:
                cells.append(torch.full((1,) * D, float(g), dtype=F64))
                continue
            post = getattr(self.models[i - 1], "posterior", self.models[i - 1])
            kernels = run_kernels(post)
            scales = [getattr(k, "se", k).lengthscales for k in kernels]
            shape = map_shape(
                scales, lo[:D], hi[:D], rho_max=ac.rho_max, max_cells=ac.max_cells, min_cells=ac.min_cells
            )
            total = torch.zeros(shape, dtype=F64)
            outs, ubs = [], []
            for j, k in enumerate(kernels):
                sm = proven_sigma_map(
                    post.train_x, k, entry["regularization"][j], lo[:D].to(post.train_x), hi[:D].to(post.train_x),
                    shape=shape, tol=ac.tol, order=ac.order, max_boxes=ac.max_boxes, seed=self.cfg.seed + i,
                    progress=self.ctx.progress,
                )  # fmt: skip
                total += (entry["eta"][j] * sm.upper_bounds.to(F64)) ** 2
                outs.append(sm.summary())
                ubs.append(sm.upper_bounds.to(F64))
            self.sigma_maps[str(i)] = ubs
            e = torch.sqrt(total * (1 + 4 * EPS)) * (1 + 4 * EPS)  # rounded up
            cells.append(torch.minimum(e, torch.tensor(float(g), dtype=F64)))
            record[str(i)] = {"shape": list(shape), "outputs": outs, "median": float(e.median()),
                              "max": float(e.max()), "global": float(g)}  # fmt: skip
            self.ctx.log(
                f"local bounds: map of f_{i} over {math.prod(shape)} cells {list(shape)}: e_bar median "
                f"{float(e.median()):.4g}, max {float(e.max()):.4g} (over X {float(g):.4g})"
            )
        self.map_record = record
        return ErrorBoundMap(lo, hi, self.n, cells, self.global_bounds)

    def rescaled(self, etas: dict[str, list[float]], global_bounds: list[float | None]):
        """The ball's bound function and the error map at other ``eta`` (a coverage-scan point of
        ``bounds.uniform.coverage_scan``): the proven sups of ``sigma`` do not depend on ``B``, so
        ``ē_i(S) = ‖(eta'_ij sup_S sigma_ij)_j‖`` from the sups already proven, capped at ``global_bounds``.

        Returns:
            ``(ball, error_map)``: ``ball(lower, upper)`` the bounds over the ball's enclosure (the bounds over
            ``X`` for any other box), and the :class:`~isps_torch.certify.error_map.ErrorBoundMap` (``None``
            without a map in the run).
        """

        def combine(i: int, sups) -> float:
            return math.sqrt(sum((eta * float(s)) ** 2 for eta, s in zip(etas[str(i)], sups, strict=True)))

        def ball(lower: torch.Tensor, upper: torch.Tensor) -> list[float | None]:
            same = self.ball_sigma is not None and (lower.tolist(), upper.tolist()) == self.ball_sigma[:2]
            out: list[float | None] = []
            for i, g in enumerate(global_bounds, start=1):
                rec = self.ball_sigma[2].get(str(i)) if same else None
                out.append(g if g is None or rec is None else min(combine(i, rec["upper"]), float(g)))
            return out

        if not self.sigma_maps:
            return ball, None
        lo, hi = self.ctx.system.box(dtype=F64)
        cells: list[torch.Tensor | None] = []
        for i, g in enumerate(global_bounds, start=1):
            ubs = self.sigma_maps.get(str(i))
            if g is None:
                cells.append(None)
            elif ubs is None:
                cells.append(torch.full((1,) * (i * self.n), float(g), dtype=F64))
            else:
                total = sum((eta * ub) ** 2 for eta, ub in zip(etas[str(i)], ubs, strict=True))
                e = torch.sqrt(total * (1 + 4 * EPS)) * (1 + 4 * EPS)
                cells.append(torch.minimum(e, torch.tensor(float(g), dtype=F64)))
        return ball, ErrorBoundMap(lo, hi, self.n, cells, global_bounds)

    def region(self, region, compute):
        """:func:`~isps_torch.certify.local_bounds.local_ball_region` of ``region`` (the log line says which)."""
        new, rec = local_ball_region(region, self, compute, self.n)
        if "enclosure" in rec:  # the box was bounded: its record is the last
            self.ball_sigma = (rec["enclosure"][0], rec["enclosure"][1], self.records[-1]["sigma_bar"])
        if rec["used"]:
            self.ctx.log(f"local bounds: the ball's e_bar over its enclosure = {_fmt(rec['error_bounds'])}")
        else:
            self.ctx.log(f"local bounds: the ball keeps the bounds over X ({rec.get('why_not')})")
        return new, rec


def _fmt(eb) -> str:
    return "[" + ", ".join("known" if v is None else f"{v:.4g}" for v in eb) + "]"


def local_bounds_of(ctx: StageContext, bounds: BoundsResult, control: ControlResult) -> LocalBounds | None:
    """The :class:`LocalBounds` of the run, or ``None``: ``certify.local_bounds.enabled`` false, no
    ``bounds.uniform``, or no uniform record (nothing learned)."""
    lc = ctx.cfg.certify.local_bounds
    if not lc.enabled or ctx.cfg.bounds.uniform is None:
        return None
    rec = (bounds.extra or {}).get("uniform_bounds")
    if not rec or not rec.get("per_subsystem"):
        return None
    return LocalBounds(ctx, bounds, control)
