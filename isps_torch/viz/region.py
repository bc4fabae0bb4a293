"""Figures and TensorBoard summaries of the certified invariant region (docs/theory.md, The certified invariant region).

* :func:`plot_region_slices`: 2-D slices of the box ``X`` through ``x*`` for a few coordinate pairs
  (:func:`slice_pairs`, sensible for ``d`` up to 9), the region's boundary ``||phi(x) - zeta*|| = r`` drawn from
  a grid of ``||phi(x) - zeta*||`` on the slice (filled where the slice meets ``R``), and projected
  trajectories from region pairs and from other pairs.
* :func:`plot_region_distance`: ``||zeta(t) - zeta*||`` of the region pairs against the absolute bound
  ``sqrt(e^{-k_a t} ||eps0||^2 + W^2 (1 - e^{-k_a t}) / k_a)``, with ``r_inf``, the radius and ``r_X``.
* :func:`log_region_tensorboard`: the radii and counts as scalars, and the absolute bound beside the region
  pairs' ``||zeta - zeta*||`` envelope over simulated time.

Like :mod:`isps_torch.viz.figures`, each figure is drawn on its own Agg canvas and saved as a PNG.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .figures import _new_figure, _np, _save

__all__ = ["slice_pairs", "plot_region_slices", "plot_region_distance", "log_region_tensorboard"]


def slice_pairs(h: int, n: int, *, max_panels: int = 4) -> list[tuple[int, int]]:
    """Coordinate pairs ``(i, j)`` (0-based) for the slices: for ``n = 1`` consecutive states
    ``(xi_k, xi_{k+1})`` (the chain's couplings; all three pairs when ``d = 3``); for ``n > 1`` each
    component's ``(xi_1[k], xi_2[k])`` (position against velocity for a mechanical system) and then
    ``(xi_1[1], xi_1[2])``; at most ``max_panels``."""
    d = h * n
    if d < 2:
        return []
    if d == 3:
        return [(0, 1), (0, 2), (1, 2)][:max_panels]
    out: list[tuple[int, int]] = []
    if n == 1:
        out = [(k, k + 1) for k in range(d - 1)]
    else:
        out = [(k, n + k) for k in range(n)] + [(0, 1)]
        if h > 2:
            out += [(n + k, 2 * n + k) for k in range(n)]
    return out[:max_panels]


def _names(h: int, n: int) -> list[str]:
    return [f"xi_{i}" + (f"[{j + 1}]" if n > 1 else "") for i in range(1, h + 1) for j in range(n)]


def plot_region_slices(
    region,
    path: str | os.PathLike,
    *,
    region_trajectories: Any = None,
    other_trajectories: Any = None,
    pairs: Sequence[tuple[int, int]] | None = None,
    resolution: int = 121,
    state_names: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Slices of ``X`` through ``x*`` with the region ``R`` and projected trajectories.

    Args:
        region: a :class:`~isps_torch.certify.region.CertifiedRegion` with its controller attached.
        path: the PNG to write.
        region_trajectories, other_trajectories: ``(T, K, d)`` states of trajectories started in ``R`` and
            elsewhere (NaN rows are skipped), projected on each slice.
        pairs: the coordinate pairs (default :func:`slice_pairs`).
        resolution: grid points per axis of each slice.
    """
    ctrl = region.controller
    h, n = ctrl.h, ctrl.n
    d = h * n
    names = list(state_names) if state_names is not None else _names(h, n)
    pairs = list(pairs) if pairs is not None else slice_pairs(h, n)
    lo, hi = np.array(region.lower), np.array(region.upper)
    x_star = np.array(region.x_star)
    ncols = max(1, len(pairs))
    fig, axes = _new_figure(1, ncols, figsize=(4.6 * ncols, 4.2), sharex=False)
    axes = np.atleast_1d(axes).ravel()
    trajs = [
        (_np(region_trajectories, "region_trajectories") if region_trajectories is not None else None,
         "tab:blue", "from R"),
        (_np(other_trajectories, "other_trajectories") if other_trajectories is not None else None,
         "tab:gray", "from elsewhere in X"),
    ]  # fmt: skip
    zs = torch.tensor(region.zeta_star, dtype=torch.float64)
    for ax, (i, j) in zip(axes, pairs, strict=False):
        gi = np.linspace(lo[i], hi[i], resolution)
        gj = np.linspace(lo[j], hi[j], resolution)
        mi, mj = np.meshgrid(gi, gj, indexing="xy")
        grid = np.tile(x_star, (mi.size, 1))
        grid[:, i] = mi.ravel()
        grid[:, j] = mj.ravel()
        x = torch.tensor(grid, dtype=torch.float64, device=ctrl.gains.device)
        with torch.no_grad():
            dist = torch.linalg.vector_norm(ctrl.transform(x).cpu() - zs, dim=-1).numpy().reshape(mi.shape)
        dist = np.where(np.isfinite(dist), dist, np.nan)
        if region.radius is not None and np.nanmin(dist) <= region.radius:
            ax.contourf(mi, mj, dist, levels=[0.0, region.radius], colors=["tab:green"], alpha=0.25)
            ax.contour(mi, mj, dist, levels=[region.radius], colors=["tab:green"], linewidths=1.5)
        if (
            region.r_inf is not None
            and math.isfinite(region.r_inf)
            and 0 < region.r_inf
            and np.nanmin(dist) <= region.r_inf
        ):
            ax.contour(
                mi, mj, dist, levels=[region.r_inf], colors=["tab:orange"], linewidths=1.0, linestyles="--"
            )
        for arr, color, label in trajs:
            if arr is None or arr.size == 0:
                continue
            for k in range(arr.shape[1]):
                seg = arr[:, k]
                good = np.isfinite(seg).all(axis=-1)
                if good.any():
                    ax.plot(seg[good, i], seg[good, j], color=color, lw=0.8, alpha=0.8,
                            label=label if k == 0 else None)  # fmt: skip
                    ax.plot(seg[good, i][:1], seg[good, j][:1], "o", color=color, ms=2.5)
        ax.plot([x_star[i]], [x_star[j]], "k*", ms=9, label="x*")
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        others = [c for c in range(d) if c not in (i, j)]
        ax.set_title("slice through x*" + (f" ({', '.join(names[c] for c in others[:3])} = x*)" if others else ""),
                     fontsize=8)  # fmt: skip
    handles, labels = axes[0].get_legend_handles_labels()
    extra = [
        ("tab:green", f"R: ||phi - zeta*|| <= {region.radius:.3g}" if region.radius is not None else "no R")
    ]
    if region.r_inf is not None and math.isfinite(region.r_inf) and region.r_inf > 0:
        extra.append(("tab:orange", f"r_inf = {region.r_inf:.3g}"))
    from matplotlib.lines import Line2D

    handles += [Line2D([0], [0], color=c) for c, _ in extra]
    labels += [t for _, t in extra]
    if handles:
        fig.legend(
            handles, labels, loc="outside lower center", ncol=min(5, len(labels)), fontsize=8, frameon=False
        )
    fig.suptitle(title or "certified invariant region R: slices of X through x*", fontsize=10)
    return _save(fig, path)


def plot_region_distance(
    t: Any,
    distance: Any,
    region,
    path: str | os.PathLike,
    *,
    max_lines: int = 40,
    title: str | None = None,
) -> Path:
    """``||zeta(t) - zeta*||`` of region pairs' trajectories against the absolute bound (docs/theory.md, The certified invariant region).

    Args:
        t: ``(T,)`` times.
        distance: ``(T, K)`` ``||phi(xi(t)) - zeta*||`` of ``K`` trajectories started in ``R``.
        region: the :class:`~isps_torch.certify.region.CertifiedRegion`.
        max_lines: how many trajectories are drawn individually (the envelope covers all).
    """
    tt = _np(t, "t").reshape(-1)
    dist = _np(distance, "distance")
    if dist.ndim == 1:
        dist = dist[:, None]
    if dist.shape[0] != tt.shape[0]:
        raise ValueError(f"distance must be (T, K) with T = {tt.shape[0]}, got {dist.shape}")
    fig, ax = _new_figure(1, 1, figsize=(7.5, 4.4))
    ax = np.atleast_1d(ax).ravel()[0]
    k = dist.shape[1]
    if k:
        for c in np.linspace(0, k - 1, min(k, max_lines)).astype(int):
            ax.plot(tt, dist[:, c], color="tab:blue", lw=0.5, alpha=0.35)
        with np.errstate(all="ignore"):
            finite = np.where(np.isfinite(dist), dist, np.nan)
            env = np.nanmax(finite, axis=1) if np.isfinite(finite).any() else np.full(tt.shape, np.nan)
        ax.plot(tt, env, color="tab:blue", lw=1.8, label=f"max over {k} trajectories from R")
        e0 = float(np.nanmax(finite[0])) if np.isfinite(finite[0]).any() else 0.0
        bound = region.bound(torch.tensor([e0], dtype=torch.float64), torch.tensor(tt)).numpy()[:, 0]
        ax.plot(tt, bound, color="tab:red", lw=1.5, ls="--", label=f"absolute bound from ||eps0|| = {e0:.3g}")
    for value, color, label in (
        (region.radius, "tab:green", "radius r"),
        (region.r_inf, "tab:orange", "r_inf = W / sqrt(k_a)"),
        (region.r_X_bound if region.r_X_bound is not None else region.r_X_sampled, "k", "r_X (lower bound)"
         if region.r_X_bound is not None else "r_X (sampled estimate)"),
    ):  # fmt: skip
        if value is not None and math.isfinite(value):
            ax.axhline(value, color=color, lw=1.0, ls=":", label=f"{label} = {value:.3g}")
    ax.set_xlabel("t")
    ax.set_ylabel("||zeta(t) - zeta*||")
    ax.set_xlim(tt[0], tt[-1])
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title or "region pairs: distance to the equilibrium against the absolute bound", fontsize=10)
    return _save(fig, path)


def log_region_tensorboard(
    tb,
    region_metrics: Mapping[str, Any],
    t: Any = None,
    distance: Any = None,
    region=None,
    max_points: int = 500,
) -> None:
    """Scalars ``region/<key>`` (radii, counts, volume fraction) and, with ``t``, ``distance`` ``(T, K)`` and
    the region, the series ``region/distance_max``, ``region/distance_median`` and ``region/absolute_bound``
    (the bound from the largest ``||eps0||``) over simulated time."""
    from .tensorboard import decimation_indices

    for key in ("radius", "r_inf", "r_X_bound", "r_X_sampled", "k_a", "W", "G_min_singular_value", "pairs",
                "exits", "nonfinite", "absolute_violations", "corrected_violations"):  # fmt: skip
        v = region_metrics.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)):
            tb.writer.add_scalar(f"region/{key}", float(v), global_step=0)
    vf = region_metrics.get("volume_fraction")
    if vf is not None:
        tb.writer.add_scalar("region/volume_fraction_lower", float(vf[0]), global_step=0)
        tb.writer.add_scalar("region/volume_fraction_upper", float(vf[1]), global_step=0)
    if t is None or distance is None or region is None:
        return
    tt = _np(t, "t").reshape(-1)
    dist = _np(distance, "distance")
    if dist.ndim != 2 or dist.shape[1] == 0:
        return
    with np.errstate(all="ignore"):
        finite = np.where(np.isfinite(dist), dist, np.nan)
        if not np.isfinite(finite).any():
            return
        dmax = np.nanmax(finite, axis=1)
        dmed = np.nanmedian(finite, axis=1)
    e0 = float(np.nanmax(finite[0])) if np.isfinite(finite[0]).any() else 0.0
    bound = region.bound(torch.tensor([e0], dtype=torch.float64), torch.tensor(tt)).numpy()[:, 0]
    idx = decimation_indices(tt.shape[0], max_points)
    tb._scalar_series("region/distance_max", tt, dmax, idx)
    tb._scalar_series("region/distance_median", tt, dmed, idx)
    tb._scalar_series("region/absolute_bound", tt, bound, idx)
