"""Figures of trajectories, closeness and the δ-ISpS bounds (paper figures 1–4, and a Monte Carlo version).

Every function draws on its own :class:`matplotlib.figure.Figure` with the Agg canvas (no ``pyplot``, no
global backend switch, nothing left open), saves a PNG and returns its path. Inputs may be numpy arrays or
torch tensors. Values that a log axis cannot show (``≤ 0``, NaN, ±inf) are masked explicitly, so no warning
is raised and a bad trajectory never hides the others.

Shapes: ``t`` is ``(T,)``; one pair's closeness ``d(t) = ‖φ(ξ(t)) - φ(ξ'(t))‖`` is ``(T,)``; many pairs'
closeness and bounds are ``(T, P)``; ``mask`` is ``(P,)`` bool (``True`` = valid pair, e.g. status ok).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = [
    "plot_states",
    "plot_closeness",
    "plot_envelope",
    "plot_violations",
    "closeness_ratio",
    "max_ratio_per_pair",
]

_PAPER_STYLE = {"color": "tab:red", "linestyle": "--"}
_CORRECTED_STYLE = {"color": "tab:green", "linestyle": "-."}
_DPI = 120


# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------


def _np(x: Any, name: str) -> np.ndarray:
    """A float64 numpy copy of a numpy array / torch tensor / sequence."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    try:
        return np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: cannot convert {type(x).__name__} to a float array") from exc


def _np_opt(x: Any, name: str, shape: tuple[int, ...]) -> np.ndarray | None:
    if x is None:
        return None
    arr = _np(x, name)
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


def _mask_arg(mask: Any, p: int) -> np.ndarray:
    if mask is None:
        return np.ones(p, dtype=bool)
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    m = np.asarray(mask)
    if m.shape != (p,):
        raise ValueError(f"mask has shape {m.shape}, expected ({p},)")
    return m.astype(bool)


def _positive(a: np.ndarray) -> np.ndarray:
    """Copy of ``a`` with every value a log axis cannot show (``≤ 0``, NaN, ±inf) set to NaN."""
    out = np.array(a, dtype=np.float64)
    out[~(np.isfinite(out) & (out > 0))] = np.nan
    return out


def _has_positive(*arrays: np.ndarray | None) -> bool:
    return any(a is not None and bool(np.any(np.isfinite(a) & (a > 0))) for a in arrays)


def _set_log_y(ax, *arrays: np.ndarray | None) -> None:
    """Log y axis when some value is positive; otherwise a linear axis with a note (no warning)."""
    if _has_positive(*arrays):
        ax.set_yscale("log")
    else:
        ax.text(
            0.5, 0.5, "no positive finite values to show", transform=ax.transAxes, ha="center", va="center"
        )


def _legend(ax) -> None:
    """A legend when something is labelled (an empty legend would warn)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small")


def _finite_scalar(c: Any) -> float | None:
    if c is None:
        return None
    try:
        v = float(c)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _reduce_cols(a: np.ndarray, how: str, q: float | None = None) -> np.ndarray:
    """Per-row (per-time) reduction over columns (pairs) ignoring non-finite values; NaN where none is finite.

    Written without ``np.nan*`` so that an all-NaN row gives NaN silently (no RuntimeWarning).
    """
    finite = np.isfinite(a)
    rows = finite.any(axis=1)
    out = np.full(a.shape[0], np.nan)
    if not rows.any():
        return out
    sub = np.where(finite[rows], a[rows], np.nan)
    if how == "max":
        out[rows] = np.where(finite[rows], sub, -np.inf).max(axis=1)
    elif how == "min":
        out[rows] = np.where(finite[rows], sub, np.inf).min(axis=1)
    elif how == "quantile":
        out[rows] = np.nanquantile(sub, q, axis=1)  # every row has a finite value: no warning
    else:  # pragma: no cover - internal
        raise ValueError(how)
    return out


def closeness_ratio(closeness: Any, bound: Any) -> np.ndarray:
    """Elementwise ``closeness / bound``: ``≤ 1`` where the bound holds.

    An infinite bound (no certificate) gives ratio 0 for a finite closeness; a zero bound gives ``+inf`` for a
    positive closeness and NaN for a zero one; non-finite closeness gives NaN. No warnings are raised.

    Args:
        closeness: ``(T, ...)`` closeness.
        bound: same shape, the bound on it.

    Returns:
        float64 array of the same shape.
    """
    c = _np(closeness, "closeness")
    b = _np(bound, "bound")
    c, b = np.broadcast_arrays(c, b)
    out = np.full(c.shape, np.nan)
    ok = np.isfinite(c) & ~np.isnan(b)
    pos = ok & (b > 0) & np.isfinite(b)
    out[pos] = c[pos] / b[pos]
    out[ok & np.isposinf(b)] = 0.0
    zero = ok & (b <= 0)
    out[zero & (np.abs(c) > 0)] = np.inf
    return out


def max_ratio_per_pair(closeness: Any, bound: Any) -> np.ndarray:
    """Per pair, the maximum over time of ``closeness / bound`` (see :func:`closeness_ratio`).

    ``> 1`` means the bound is exceeded at some time. A pair with no defined ratio at any time gives NaN.

    Args:
        closeness: ``(T, P)`` closeness.
        bound: ``(T, P)`` bound.

    Returns:
        ``(P,)`` float64 array.
    """
    r = closeness_ratio(closeness, bound)
    if r.ndim == 1:
        r = r[:, None]
    defined = ~np.isnan(r)
    out = np.full(r.shape[1], np.nan)
    cols = defined.any(axis=0)
    out[cols] = np.where(defined[:, cols], r[:, cols], -np.inf).max(axis=0)
    return out


def _new_figure(nrows: int, ncols: int = 1, *, figsize: tuple[float, float], sharex: bool = True):
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, format="png", dpi=_DPI)
    finally:
        fig.clear()  # the figure is not registered with pyplot: clearing releases it
    return path


def _check_t(t: Any) -> np.ndarray:
    tt = _np(t, "t")
    if tt.ndim != 1:
        raise ValueError(f"t must be 1-D (T,), got shape {tt.shape}")
    return tt


def _set_time_axis(ax, tt: np.ndarray) -> None:
    finite = tt[np.isfinite(tt)]
    if finite.size > 1 and finite.max() > finite.min():
        ax.set_xlim(finite.min(), finite.max())
    ax.set_xlabel("time $t$")


# ----------------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------------


def plot_states(
    t: Any,
    states: Any,
    path: str | os.PathLike,
    *,
    labels: Sequence[str] | None = None,
    state_names: Sequence[str] | None = None,
    title: str | None = None,
    pair_labels: Sequence[str] = ("x", "x'"),
) -> Path:
    """Both trajectories of one pair, one subplot per state coordinate (paper figures 1 and 3).

    Args:
        t: ``(T,)`` times.
        states: ``(T, 2, d)`` states of the pair ``(ξ(t), ξ'(t))``; a single trajectory ``(T, d)`` is
            accepted.
        path: PNG file to write (parent folders are created).
        labels: optional y-axis labels per coordinate, with units (e.g. ``"ξ1 position"``); default
            ``state_names``.
        state_names: short coordinate names (default ``ξ_1 … ξ_d`` in mathtext), used in the legend.
        title: figure title.
        pair_labels: names of the two trajectories in the legend.

    Returns:
        The path written.
    """
    tt = _check_t(t)
    x = _np(states, "states")
    if x.ndim == 2:
        x = x[:, None, :]
    if x.ndim != 3 or x.shape[0] != tt.shape[0] or x.shape[1] not in (1, 2):
        raise ValueError(f"states must be (T, 2, d) with T = {tt.shape[0]}, got shape {x.shape}")
    x = np.where(np.isfinite(x), x, np.nan)  # a diverged trajectory ends where it stops being finite
    d = x.shape[2]
    names = list(state_names) if state_names is not None else [rf"$\xi_{{{k + 1}}}$" for k in range(d)]
    ylabels = list(labels) if labels is not None else names
    if len(names) != d or len(ylabels) != d:
        raise ValueError(f"state_names/labels need {d} entries")
    if len(pair_labels) < x.shape[1]:
        raise ValueError("pair_labels needs one entry per trajectory")

    fig, axes = _new_figure(d, figsize=(7.0, 1.9 * d + 0.8))
    styles = [{"color": "tab:blue", "linestyle": "-"}, {"color": "tab:orange", "linestyle": "--"}]
    for k in range(d):
        ax = axes[k, 0]
        for j in range(x.shape[1]):
            ax.plot(tt, x[:, j, k], label=f"{names[k]} of {pair_labels[j]}", linewidth=1.4, **styles[j])
        ax.set_ylabel(ylabels[k])
        ax.grid(True, alpha=0.3)
        _legend(ax)
    _set_time_axis(axes[-1, 0], tt)
    fig.suptitle(title or "State trajectories of the pair")
    return _save(fig, path)


def plot_closeness(
    t: Any,
    closeness: Any,
    path: str | os.PathLike,
    *,
    bound_paper: Any = None,
    bound_corrected: Any = None,
    title: str | None = None,
    c_paper: float | None = None,
    c_corrected: float | None = None,
) -> Path:
    """One pair's closeness ``d(t)`` against the two δ-ISpS bounds, log y axis (paper figures 2 and 4).

    Args:
        t: ``(T,)`` times.
        closeness: ``(T,)`` closeness ``‖φ(ξ(t)) - φ(ξ'(t))‖``.
        path: PNG file to write.
        bound_paper: ``(T,)`` the paper's printed bound (docs/theory.md, The two errors in the final bound; not a valid bound).
        bound_corrected: ``(T,)`` the corrected bound ``√(e^{-kt} d0² + (‖Δυ̂‖² + c̃)(1 - e^{-kt})/k)``.
        title: figure title.
        c_paper: the paper's asymptotic level, drawn as a horizontal line (skipped if ``None``/inf/``≤ 0``).
        c_corrected: the corrected asymptotic level ``c = √(c̃/k)`` (same rules).

    Returns:
        The path written.
    """
    tt = _check_t(t)
    c = _np(closeness, "closeness")
    if c.shape != tt.shape:
        raise ValueError(f"closeness must have shape {tt.shape}, got {c.shape}")
    bp = _np_opt(bound_paper, "bound_paper", tt.shape)
    bc = _np_opt(bound_corrected, "bound_corrected", tt.shape)

    fig, axes = _new_figure(1, figsize=(7.0, 4.2))
    ax = axes[0, 0]
    ax.plot(tt, _positive(c), color="tab:blue", linewidth=1.6, label=r"closeness $d(t)$")
    if bp is not None:
        ax.plot(tt, _positive(bp), linewidth=1.3, label="paper bound (as printed)", **_PAPER_STYLE)
    if bc is not None:
        ax.plot(tt, _positive(bc), linewidth=1.3, label="corrected bound", **_CORRECTED_STYLE)
    levels = []
    for value, name, style in [
        (c_paper, "paper", _PAPER_STYLE),
        (c_corrected, "corrected", _CORRECTED_STYLE),
    ]:
        v = _finite_scalar(value)
        if v is not None:
            ax.axhline(v, color=style["color"], linestyle=":", linewidth=1.0, label=f"$c$ {name} = {v:.3g}")
            levels.append(np.array([v]))
    _set_log_y(ax, c, bp, bc, *levels)
    n_bad = int(np.sum(~(np.isfinite(c) & (c > 0))))
    _set_time_axis(ax, tt)
    ax.set_ylabel(r"$\|\varphi(\xi) - \varphi(\xi')\|$")
    if n_bad:
        ax.text(
            0.01,
            0.01,
            f"{n_bad} non-positive/non-finite values not shown",
            transform=ax.transAxes,
            fontsize="x-small",
            color="0.4",
        )
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    ax.set_title(title or "Closeness of one pair and the δ-ISpS bounds")
    return _save(fig, path)


def _check_tp(tt: np.ndarray, a: Any, name: str) -> np.ndarray:
    arr = _np(a, name)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] != tt.shape[0]:
        raise ValueError(f"{name} must be (T, P) with T = {tt.shape[0]}, got shape {arr.shape}")
    return arr


def plot_envelope(
    t: Any,
    closeness: Any,
    path: str | os.PathLike,
    *,
    bound_paper: Any = None,
    bound_corrected: Any = None,
    mask: Any = None,
    title: str | None = None,
) -> Path:
    """Closeness of many pairs over time: median, max and a 5–95 % band, against the bounds' envelopes.

    Top panel (log y): the per-time median, maximum and 5–95 % quantile band of closeness over the valid
    pairs, and the per-time minimum over those pairs of each bound. Bottom panel (log y): the per-time
    maximum over pairs of ``closeness / bound`` for each bound, with the line 1 — below it the bound holds
    for every pair at that time.

    Args:
        t: ``(T,)`` times.
        closeness: ``(T, P)`` closeness of ``P`` pairs.
        path: PNG file to write.
        bound_paper: ``(T, P)`` the paper's bound per pair.
        bound_corrected: ``(T, P)`` the corrected bound per pair.
        mask: ``(P,)`` bool, the valid pairs (e.g. status ok); default all.
        title: figure title.

    Returns:
        The path written.
    """
    tt = _check_t(t)
    c = _check_tp(tt, closeness, "closeness")
    shape = c.shape
    bp = None if bound_paper is None else _check_tp(tt, bound_paper, "bound_paper")
    bc = None if bound_corrected is None else _check_tp(tt, bound_corrected, "bound_corrected")
    for b, name in [(bp, "bound_paper"), (bc, "bound_corrected")]:
        if b is not None and b.shape != shape:
            raise ValueError(f"{name} has shape {b.shape}, closeness {shape}")
    m = _mask_arg(mask, shape[1])
    n_valid = int(m.sum())
    cv = c[:, m]
    has_bounds = bp is not None or bc is not None

    fig, axes = _new_figure(2 if has_bounds else 1, figsize=(7.5, 7.0 if has_bounds else 4.2))
    ax = axes[0, 0]
    if n_valid:
        med = _reduce_cols(cv, "quantile", 0.5)
        mx = _reduce_cols(cv, "max")
        lo, hi = _reduce_cols(cv, "quantile", 0.05), _reduce_cols(cv, "quantile", 0.95)
        band_lo, band_hi = _positive(lo), _positive(hi)
        pos = np.isfinite(cv) & (cv > 0)
        if pos.any():  # a 5 % quantile of 0 (identical pairs) sits at the bottom of the log axis
            band_lo = np.where(np.isnan(band_lo) & ~np.isnan(band_hi), cv[pos].min(), band_lo)
        ax.fill_between(
            tt, band_lo, band_hi, color="tab:blue", alpha=0.2, linewidth=0, label="closeness 5–95 %"
        )
        ax.plot(tt, _positive(med), color="tab:blue", linewidth=1.6, label="closeness median")
        ax.plot(tt, _positive(mx), color="navy", linewidth=1.2, label="closeness max")
    else:
        med = mx = hi = None
        ax.text(0.5, 0.8, "no valid pairs", transform=ax.transAxes, ha="center", va="center")
    envelopes = []
    for b, name, style in [(bp, "paper", _PAPER_STYLE), (bc, "corrected", _CORRECTED_STYLE)]:
        if b is not None and n_valid:
            env = _reduce_cols(b[:, m], "min")
            envelopes.append(env)
            ax.plot(tt, _positive(env), linewidth=1.3, label=f"{name} bound, min over pairs", **style)
    _set_log_y(ax, med, mx, hi, *envelopes)
    ax.set_ylabel("closeness")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    ax.set_title(f"{n_valid} valid of {shape[1]} pairs")

    if has_bounds:
        ax2 = axes[1, 0]
        ratios = []
        for b, name, style in [(bp, "paper", _PAPER_STYLE), (bc, "corrected", _CORRECTED_STYLE)]:
            if b is None or not n_valid:
                continue
            r = _reduce_cols(closeness_ratio(cv, b[:, m]), "max")
            ratios.append(r)
            ax2.plot(tt, _positive(r), linewidth=1.3, label=f"max closeness / {name} bound", **style)
        ax2.axhline(1.0, color="black", linewidth=1.0, label="ratio = 1 (bound holds below)")
        _set_log_y(ax2, np.ones(1), *ratios)
        ax2.set_ylabel("closeness / bound, max over pairs")
        _set_time_axis(ax2, tt)
        ax2.grid(True, which="both", alpha=0.3)
        _legend(ax2)
    else:
        _set_time_axis(ax, tt)
    fig.suptitle(title or "Closeness over all simulated pairs against the δ-ISpS bounds")
    return _save(fig, path)


def plot_violations(
    t: Any,
    closeness: Any,
    bound_paper: Any,
    bound_corrected: Any,
    path: str | os.PathLike,
    *,
    d0: Any = None,
    mask: Any = None,
    rtol: float = 1e-9,
    title: str | None = None,
) -> Path:
    """Where each bound is exceeded: initial closeness ``d0`` against ``max_t closeness/bound`` per pair.

    One scatter per bound on log–log axes, the line ``y = 1`` (above it the pair violates the bound at some
    time), and the number of violating pairs (``ratio > 1 + rtol``) in the legend. Pairs whose ratio is 0
    (an infinite bound: no certificate) or whose ``d0 ≤ 0`` cannot sit on log axes; they are counted in a
    note.

    Args:
        t: ``(T,)`` times.
        closeness: ``(T, P)`` closeness.
        bound_paper: ``(T, P)`` the paper's bound (or ``None`` to skip).
        bound_corrected: ``(T, P)`` the corrected bound (or ``None`` to skip).
        path: PNG file to write.
        d0: ``(P,)`` initial closeness (default ``closeness[0]``).
        mask: ``(P,)`` bool, valid pairs (default all).
        rtol: round-off allowance: a pair counts as a violation when its max ratio exceeds ``1 + rtol``.
        title: figure title.

    Returns:
        The path written.
    """
    tt = _check_t(t)
    c = _check_tp(tt, closeness, "closeness")
    p = c.shape[1]
    m = _mask_arg(mask, p)
    d0a = c[0].copy() if d0 is None else _np(d0, "d0").reshape(-1)
    if d0a.shape != (p,):
        raise ValueError(f"d0 must have shape ({p},), got {d0a.shape}")
    n_valid = int(m.sum())

    fig, axes = _new_figure(1, figsize=(7.0, 4.8), sharex=False)
    ax = axes[0, 0]
    plotted_x: list[np.ndarray] = []
    plotted_y: list[np.ndarray] = []
    hidden = 0
    specs = [
        (bound_paper, "paper bound", "tab:red", "x"),
        (bound_corrected, "corrected bound", "tab:green", "o"),
    ]
    for bound, name, color, marker in specs:
        if bound is None:
            continue
        b = _check_tp(tt, bound, name)
        if b.shape != c.shape:
            raise ValueError(f"{name} has shape {b.shape}, closeness {c.shape}")
        rmax = max_ratio_per_pair(c[:, m], b[:, m])
        n_viol = int(np.sum(rmax > 1.0 + rtol))
        x, y = d0a[m], np.where(np.isposinf(rmax), np.nan, rmax)
        show = np.isfinite(x) & (x > 0) & np.isfinite(y) & (y > 0)
        hidden += int(np.sum(~show))
        colors = {"facecolors": "none", "edgecolors": color} if marker == "o" else {"c": color}
        ax.scatter(
            x[show],
            y[show],
            s=16,
            marker=marker,
            alpha=0.6,
            label=f"{name}: {n_viol} of {n_valid} pairs exceed",
            **colors,
        )
        plotted_x.append(x[show])
        plotted_y.append(y[show])
    ax.axhline(1.0, color="black", linewidth=1.0, label="ratio = 1")
    xs = np.concatenate(plotted_x) if plotted_x else np.empty(0)
    ys = np.concatenate(plotted_y) if plotted_y else np.empty(0)
    if xs.size:
        ax.set_xscale("log")
    _set_log_y(ax, ys, np.ones(1))
    if hidden:
        ax.text(
            0.01,
            0.01,
            f"{hidden} points not shown (ratio 0 or inf, d0 ≤ 0, or non-finite)",
            transform=ax.transAxes,
            fontsize="x-small",
            color="0.4",
        )
    ax.set_xlabel(r"initial closeness $d_0 = \|\varphi(\xi(0)) - \varphi(\xi'(0))\|$")
    ax.set_ylabel(r"$\max_t\ d(t) / \mathrm{bound}(t)$")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    ax.set_title(title or "Bound violations per pair (above 1: the bound is exceeded)")
    return _save(fig, path)
