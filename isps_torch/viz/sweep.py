"""Sweep figures: a run's headline metrics against one numeric axis, seeds as spread (How-to: sweeps)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["plot_sweep_axis", "SWEEP_PANELS"]

#: (column of the flattened headline, panel title); a rho_bar_<i> panel is added per unknown subsystem.
SWEEP_PANELS = [
    ("k", "k (decay rate)"),
    ("c_corrected", "c (corrected)"),
    ("mc_lower", "Monte Carlo lower limit"),
    ("violations_corrected", "pairs over the corrected bound"),
    ("region_radius", "certified region radius"),
    ("wall_s", "run wall time [s]"),
]


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _plot_panel(
    ax, col: str, key: str, values, metrics, groups: dict[tuple, list[int]], group_keys
) -> list[float]:
    """One metric ``col`` against ``key``: per group a median line, a min–max band and every run as a dot.
    Returns every value drawn."""
    import numpy as np

    ys_all: list[float] = []
    for g, idx in groups.items():
        label = ", ".join(f"{k}={s}" for k, s in zip(group_keys, g, strict=True)) or None
        by_x: dict[float, list[float]] = {}
        for i in idx:
            y = _num(metrics[i].get(col))
            if y is not None:
                by_x.setdefault(float(values[i][key]), []).append(y)
        if not by_x:
            continue
        xs = sorted(by_x)
        med = [float(np.median(by_x[x])) for x in xs]
        (line,) = ax.plot(xs, med, marker="o", ms=3, label=label)
        if any(len(by_x[x]) > 1 for x in xs):
            ax.fill_between(
                xs, [min(by_x[x]) for x in xs], [max(by_x[x]) for x in xs], alpha=0.2, color=line.get_color()
            )
        for x in xs:
            ax.scatter([x] * len(by_x[x]), by_x[x], s=8, color=line.get_color(), alpha=0.6)
            ys_all += by_x[x]
    return ys_all


def plot_sweep_axis(
    key: str,
    values: Sequence[Mapping[str, Any]],
    metrics: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    other_axes: Sequence[str] = (),
    seed_key: str = "seed",
) -> Path:
    """One panel per headline metric against the axis ``key``; one line per combination of the other axes.

    Runs that differ only in ``seed_key`` are the spread: the line goes through their median, the band spans
    their min and max, and every run is a dot. Panels without a finite value (e.g. ``region_radius`` when no
    run has a region) are left out. A positive metric spanning more than a decade gets a log scale, and so does
    an axis of positive values spanning more than two.

    Args:
        key: the axis (a config key path) on the x axis.
        values: per run, its axis values ``{key: value}``.
        metrics: per run, the flattened headline metrics (columns as in ``sweep.csv``).
        path: the PNG to write (its folder is created).
        other_axes: the sweep's other axis keys: each combination of them (but the seed) is a line.
        seed_key: the axis treated as spread.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    panels = list(SWEEP_PANELS)
    cols = sorted({c for m in metrics for c in m if c.startswith("rho_bar_")})
    panels[2:2] = [(c, c.replace("rho_bar_", "rho_bar of f_")) for c in cols]
    panels = [(c, t) for c, t in panels if any(_num(m.get(c)) is not None for m in metrics)]
    group_keys = [k for k in other_axes if k != seed_key and k != key]
    groups: dict[tuple, list[int]] = {}
    for i, v in enumerate(values):
        groups.setdefault(tuple(repr(v.get(k)) for k in group_keys), []).append(i)
    ncol = min(3, max(1, len(panels)))
    nrow = max(1, math.ceil(len(panels) / ncol))
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    xs_all = [float(v[key]) for v in values]
    logx = min(xs_all) > 0 and max(xs_all) / min(xs_all) > 100
    for ax, (col, title) in zip(axs.flat, panels, strict=False):
        ys_all = _plot_panel(ax, col, key, values, metrics, groups, group_keys)
        pos = [y for y in ys_all if y > 0]
        if pos and len(pos) == len(ys_all) and max(pos) / min(pos) > 10:
            ax.set_yscale("log")
        if logx:
            ax.set_xscale("log")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(key, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    for ax in list(axs.flat)[len(panels) :]:
        ax.axis("off")
    handles, labels = axs.flat[0].get_legend_handles_labels()
    if labels and any(labels):
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=7, frameon=False)
    spread = f"; spread over {seed_key}" if seed_key in other_axes and seed_key != key else ""
    fig.suptitle(f"sweep over {key} ({len(values)} complete runs{spread})", fontsize=10)
    # fixed margins: tight_layout measures every tick label, which costs seconds per figure
    fig.subplots_adjust(
        left=0.08,
        right=0.98,
        top=0.9,
        bottom=0.16 if labels and any(labels) else 0.1,
        hspace=0.55,
        wspace=0.3,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
