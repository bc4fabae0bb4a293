"""A *proven* map of the posterior std over a grid of cells of a box: per cell ``c`` an upper bound of
``sup_c sigma_lambda`` (``docs/theory.md``, "Local model-error bounds", *Along each tube*).

:func:`~isps_torch.bounds.sigma_bar.proven_sigma_bar` bounds the sup over the whole box and refines only where the
std is near its maximum; the tubes need the std *everywhere* along their paths, so this module bounds it on every
cell of a grid, each to its own tolerance. The per-box bounds are those of :mod:`isps_torch.bounds.sigma_box`
(Taylor bound (b) for SE and SE + polynomial kernels, with the same round-off allowance; the metric bound (a)
otherwise):

* the grid (:func:`map_shape`) halves the side with the largest half-width in lengthscales until every cell's
  scaled half-diagonal ``‖w / l‖`` is at most ``rho_max``, so that an expansion at a cell's centre has a small
  Taylor remainder (``∝ rho^{m+1}``);
* each cell is expanded at its centre (one triangular solve) and bounded over its own box; the cell's lower
  estimate is the largest std evaluated in it (its centre and ``samples`` random points);
* a cell whose bound is above ``(1 + tol)`` times its lower estimate is bisected (each half bounded from the
  cell's expansion, re-expanded: no solve), and its halves again, until every part is within the tolerance or
  the box budget is spent. The cell's bound is the largest of its parts' — proven in either case.

Cells are processed in chunks, so the expansions kept at once stay bounded in memory.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..utils.progress import progress_bar
from .kernels import SEKernel, SEPolyKernel
from .sigma_bar import _bisect, _check_inputs, _evaluator
from .sigma_box import _Factor

F64 = torch.float64

__all__ = ["SigmaMap", "map_shape", "proven_sigma_map"]

#: Cells expanded and refined at once (bounds the expansions kept in memory).
CELL_CHUNK = 512


@dataclass(frozen=True, eq=False)
class SigmaMap:
    """Proven upper bounds of one output's posterior std on each cell of a grid.

    Attributes:
        lower, upper: the box (``D`` entries each).
        upper_bounds: ``shape`` tensor: per cell a proven upper bound of ``sup_cell sigma_lambda``.
        lower_bounds: ``shape`` tensor: per cell the largest std evaluated in it.
        boxes: boxes bounded; expansions: posterior solves (one per cell, and per re-expanded part).
        seconds: wall time; converged: every cell met the tolerance (else the budget ran out: still proven).
        tolerance: ``tol``; regularization: ``lambda``; order: the Taylor order.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    upper_bounds: Tensor
    lower_bounds: Tensor
    boxes: int
    expansions: int
    seconds: float
    converged: bool
    tolerance: float
    regularization: float
    order: int

    @property
    def shape(self) -> tuple[int, ...]:
        """Cells per side."""
        return tuple(self.upper_bounds.shape)

    def summary(self) -> dict:
        """Plain Python values (not the cells): shape, the largest bound and ratio, budgets."""
        ratio = self.upper_bounds / self.lower_bounds.clamp_min(1e-300)
        return {
            "shape": list(self.shape),
            "cells": int(self.upper_bounds.numel()),
            "max_upper": float(self.upper_bounds.max()),
            "median_ratio": float(ratio.median()),
            "max_ratio": float(ratio.max()),
            "boxes": self.boxes,
            "expansions": self.expansions,
            "seconds": round(self.seconds, 3),
            "converged": self.converged,
            "tolerance": self.tolerance,
            "order": self.order,
        }


def map_shape(
    lengthscales: Sequence[Sequence[float]],
    lower: Sequence[float] | Tensor,
    upper: Sequence[float] | Tensor,
    *,
    rho_max: float = 0.12,
    max_cells: int = 1 << 14,
    min_cells: int = 1,
) -> tuple[int, ...]:
    """Cells per side (powers of two): halve the side with the largest half-width in lengthscales (the smallest
    lengthscale over the outputs) until ``‖w / l‖ <= rho_max`` and there are at least ``min_cells`` cells, or the
    next halving would pass ``max_cells``. (With long lengthscales the std still varies between the data points,
    on a finer scale than the kernel's: ``min_cells`` resolves that.)

    Args:
        lengthscales: per output the ``D`` lengthscales of its kernel.
        lower, upper: the box (``D`` entries each).
        rho_max: the largest scaled half-diagonal of a cell.
        max_cells: the most cells.
        min_cells: the fewest cells (unless ``max_cells`` is smaller).

    Returns:
        Cells per side (``D`` powers of two).

    Examples:
        >>> map_shape([[1.0, 4.0]], [0.0, 0.0], [4.0, 4.0], rho_max=0.5)
        (8, 2)
    """
    lo = torch.as_tensor(lower, dtype=F64).flatten()
    hi = torch.as_tensor(upper, dtype=F64).flatten()
    ls = torch.as_tensor(lengthscales, dtype=F64).reshape(-1, lo.numel()).amin(0)
    if not (rho_max > 0 and math.isfinite(rho_max)):
        raise ValueError(f"rho_max must be a positive number, got {rho_max!r}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1:
        raise ValueError(f"max_cells must be a positive integer, got {max_cells!r}")
    shape = [1] * lo.numel()
    half = (hi - lo) / 2 / ls
    if isinstance(min_cells, bool) or not isinstance(min_cells, int) or min_cells < 1:
        raise ValueError(f"min_cells must be a positive integer, got {min_cells!r}")
    while (float(torch.linalg.vector_norm(half)) > rho_max or math.prod(shape) < min_cells) and math.prod(
        shape
    ) * 2 <= max_cells:
        d = int(torch.argmax(half))
        shape[d] *= 2
        half[d] /= 2
    return tuple(shape)


def proven_sigma_map(
    train_x: Tensor,
    kernel,
    regularization: float,
    lower,
    upper,
    *,
    shape: Sequence[int],
    tol: float = 0.1,
    order: int = 4,
    samples: int = 8,
    max_boxes: int = 1 << 21,
    max_seconds: float = math.inf,
    seed: int = 0,
    progress: bool = False,
) -> SigmaMap:
    """Proven upper bounds of ``sigma_lambda`` on every cell of a grid of the box (module docstring).

    Args:
        train_x: ``(N, D)`` training inputs (float64; CPU or CUDA, the work follows them).
        kernel: an :class:`~isps_torch.bounds.kernels.SEKernel` or
            :class:`~isps_torch.bounds.kernels.SEPolyKernel` (Taylor bound), or any kernel with the metric
            bound's methods.
        regularization: ``lambda > 0`` in ``K + lambda I``.
        lower, upper: the box (``D`` entries each).
        shape: cells per side (``D`` positive integers; :func:`map_shape`).
        tol: a cell is done when its bound is at most ``(1 + tol)`` times its lower estimate.
        order: the Taylor order.
        samples: random points per cell evaluated for its lower estimate (beside its centre).
        max_boxes: the box budget over all cells, shared evenly (the parts of cells still open when a chunk's share
            is spent keep their bounds).
        max_seconds: a wall-time budget, spent like ``max_boxes``.
        seed: seeds the random points.
        progress: a progress bar over the cells.

    Returns:
        A :class:`SigmaMap`.
    """
    start = time.perf_counter()
    lo, hi = _check_inputs(train_x, kernel, regularization, lower, upper, tol, max_boxes)
    shape = tuple(int(s) for s in shape)
    if len(shape) != lo.numel() or any(s < 1 for s in shape):
        raise ValueError(f"shape must hold D = {lo.numel()} positive integers, got {shape}")
    bound = "taylor" if isinstance(kernel, (SEKernel, SEPolyKernel)) else "metric"
    fac = _Factor(train_x, kernel, regularization)
    dev = train_x.device
    sides = torch.tensor(shape, dtype=F64, device=dev)
    width = (hi - lo) / sides
    index = torch.cartesian_prod(*[torch.arange(s, device=dev) for s in shape]).reshape(-1, len(shape))
    centres = lo + (index.to(F64) + 0.5) * width
    gen = torch.Generator(device="cpu").manual_seed(seed)
    state = {"boxes": 0, "expansions": 0, "deadline": start + max_seconds, "budget": max_boxes, "open": False}
    ub_all, lb_all = [], []
    total = centres.shape[0]
    with progress_bar(total=total, disable=not progress, desc="sigma map (cells)", leave=False) as bar:
        for k in range(0, total, CELL_CHUNK):
            c = centres[k : k + CELL_CHUNK]
            # each chunk its share of the budget: every cell is refined alike
            state["budget"] = state["boxes"] + max(2 * c.shape[0], (max_boxes * c.shape[0]) // total)
            ev = _evaluator(fac, kernel, bound, order, lo, hi)
            ub, lb = _cells(ev, fac, c, width, gen, samples, tol, state)
            state["expansions"] += ev.expansions
            ub_all.append(ub)
            lb_all.append(lb)
            bar.update(c.shape[0])
    return SigmaMap(
        lower=tuple(lo.tolist()), upper=tuple(hi.tolist()),
        upper_bounds=torch.cat(ub_all).reshape(shape).cpu(), lower_bounds=torch.cat(lb_all).reshape(shape).cpu(),
        boxes=state["boxes"], expansions=state["expansions"], seconds=time.perf_counter() - start,
        converged=not state["open"], tolerance=float(tol), regularization=float(regularization), order=int(order),
    )  # fmt: skip


def _cells(ev, fac: _Factor, centres: Tensor, width: Tensor, gen, samples: int, tol: float, state: dict):
    """Bound one chunk of cells (module docstring); returns their upper bounds and lower estimates."""
    m, dim = centres.shape
    half = (width / 2).expand(m, dim).clone()
    out = ev.new(centres, half)
    state["boxes"] += m
    lower = out["sigma"].clone()
    if samples > 0:
        u = torch.rand(m, samples, dim, generator=gen, dtype=F64).to(centres.device) * 2 - 1
        pts = (centres.unsqueeze(1) + u * half.unsqueeze(1)).reshape(-1, dim)
        lower = torch.maximum(lower, fac.std(pts).view(m, samples).amax(-1))
    cell_ub = torch.full((m,), -math.inf, dtype=F64, device=centres.device)
    cell = torch.arange(m, device=centres.device)
    boxes = {"c": centres, "w": half, **{key: out[key] for key in ("ub", "score", "eid", "shat", "rem")}}
    while True:
        tau = (1.0 + tol) * lower[cell]
        done = boxes["ub"] <= tau
        cell_ub.scatter_reduce_(0, cell[done], boxes["ub"][done], "amax")
        boxes = {key: val[~done] for key, val in boxes.items()}
        cell = cell[~done]
        count = cell.numel()
        if count == 0:
            break
        if state["boxes"] + 2 * count > state["budget"] or time.perf_counter() > state["deadline"]:
            cell_ub.scatter_reduce_(0, cell, boxes["ub"], "amax")
            state["open"] = True
            break
        kids = _bisect(boxes, torch.arange(count, device=cell.device))
        if ev.can_inherit:
            part = ev.inherit(kids["c"], kids["w"], kids["eid"])
        else:
            part = ev.new(kids["c"], kids["w"])
        state["boxes"] += 2 * count
        # a part is never looser than its parent's bound (both are proven on it)
        ub = torch.minimum(part["ub"], boxes["ub"].repeat(2))
        boxes = {
            "c": kids["c"],
            "w": kids["w"],
            "ub": ub,
            **{key: part[key] for key in ("score", "eid", "shat", "rem")},
        }
        cell = cell.repeat(2)
    return cell_ub, lower
