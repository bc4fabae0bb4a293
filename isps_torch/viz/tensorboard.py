"""TensorBoard logging of a run: closeness against the bounds over time, the certificate, GP fits, figures.

A thin layer over :class:`torch.utils.tensorboard.SummaryWriter` that knows the package's quantities. Curves
over *simulated* time are written as scalars whose ``step`` is the index into the given time grid ``t``
(decimated to at most ``max_points`` points, always keeping the first and last) and whose ``walltime`` is
``walltime_origin + t[step]`` — so TensorBoard's *Relative* time axis shows the simulated time ``t`` itself —
and the tag ``time/t`` holds ``t`` against the same steps.

Examples:
    >>> with TensorBoardLogger(run.tensorboard_dir) as tb:  # doctest: +SKIP
    ...     tb.log_closeness(t, d, bound_paper, bound_corrected, mask=status == "ok")
    ...     tb.log_certificate({"lambda_1": 1.5}, {"k": 0.8, "c_corrected": 0.01})
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .figures import _reduce_cols, closeness_ratio

__all__ = ["TensorBoardLogger", "decimation_indices"]


def decimation_indices(num: int, max_points: int) -> np.ndarray:
    """At most ``max_points`` increasing indices into ``range(num)``, evenly spread, with ``0`` and ``num-1``.

    Args:
        num: length of the grid.
        max_points: maximum number of indices (``≥ 2``, or ``≥ 1`` when ``num == 1``).
    """
    if num <= 0:
        return np.zeros(0, dtype=np.int64)
    if max_points < 1 or (num > 1 and max_points < 2):
        raise ValueError(f"max_points must be >= 2, got {max_points}")
    if num <= max_points:
        return np.arange(num, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, num - 1, max_points)).astype(np.int64))


def _np(x: Any) -> np.ndarray:
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    return np.array(x, dtype=np.float64)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        if isinstance(value, np.ndarray):
            value = value.item() if value.size == 1 else value.tolist()
        if isinstance(value, Mapping):
            out.update(_flatten(value, prefix=f"{name}/"))
        elif isinstance(value, (list, tuple)) and all(
            isinstance(v, (int, float, np.number, bool, np.bool_)) or v is None for v in value
        ):
            for i, v in enumerate(value):
                out[f"{name}/{i}"] = v
        else:
            out[name] = value
    return out


def _hparam_value(value: Any) -> int | float | str | bool:
    """A value ``add_hparams`` accepts: numbers and bools as is, ``None`` and non-finite numbers as text."""
    if value is None:
        return "None"
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else str(v)
    if isinstance(value, str):
        return value
    return str(value)


def _metric_value(value: Any) -> float | None:
    """A finite float for an hparams metric, or ``None`` (dropped)."""
    if isinstance(value, (bool, np.bool_)):
        return float(bool(value))
    if isinstance(value, (int, float, np.integer, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return None


class TensorBoardLogger:
    """TensorBoard event files for one run (a context manager that closes the writer, on error too).

    Args:
        log_dir: the log directory (e.g. ``RunFolder.tensorboard_dir``); created if missing.
        walltime_origin: wall time (seconds since the epoch) that simulated time ``t = 0`` is mapped to;
            default: the time of construction.
        flush_secs: how often the writer flushes to disk.

    Attributes:
        log_dir: the log directory.
        writer: the underlying ``SummaryWriter``.
    """

    def __init__(
        self,
        log_dir: str | os.PathLike,
        *,
        walltime_origin: float | None = None,
        flush_secs: int = 30,
    ) -> None:
        from torch.utils.tensorboard import SummaryWriter  # lazy: tensorboard is slow to import

        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(log_dir=str(self.log_dir), flush_secs=flush_secs)
        self.walltime_origin = time.time() if walltime_origin is None else float(walltime_origin)
        self._times_logged: set = set()
        self._closed = False

    # -- life cycle -----------------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def flush(self) -> None:
        """Write pending events to disk."""
        if not self._closed:
            self.writer.flush()

    def close(self) -> None:
        """Flush and close the writer (idempotent)."""
        if not self._closed:
            self._closed = True
            self.writer.flush()
            self.writer.close()

    def __enter__(self) -> TensorBoardLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.close()
        return False

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"TensorBoardLogger for {self.log_dir} is closed")

    # -- closeness over simulated time ----------------------------------------------------------------------
    def _scalar_series(self, tag: str, t: np.ndarray, values: np.ndarray, idx: np.ndarray) -> int:
        """Write finite ``values[idx]`` at steps ``idx``; returns how many points were written."""
        written = 0
        for i in idx:
            v = float(values[i])
            if math.isfinite(v):
                self.writer.add_scalar(
                    tag, v, global_step=int(i), walltime=self.walltime_origin + float(t[i])
                )
                written += 1
        return written

    def _log_time(self, t: np.ndarray, idx: np.ndarray) -> None:
        # once per grid: several series (pairs, prefixes) share the same time axis
        key = (len(t), float(t[0]), float(t[-1]), len(idx))
        if key in self._times_logged:
            return
        self._times_logged.add(key)
        self._scalar_series("time/t", t, t, idx)

    @staticmethod
    def _as_tp(name: str, a: Any, T: int) -> np.ndarray:
        arr = _np(a)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[0] != T:
            raise ValueError(f"{name} must be (T, P) with T = {T}, got shape {arr.shape}")
        return arr

    def log_closeness(
        self,
        t: Any,
        closeness: Any,
        bound_paper: Any,
        bound_corrected: Any,
        mask: Any = None,
        max_points: int = 500,
        *,
        prefix: str = "",
    ) -> dict[str, int]:
        """Summaries over pairs of closeness and the bounds against simulated time.

        Tags (each over at most ``max_points`` steps of a decimated grid; non-finite values are skipped):
        ``closeness/median``, ``closeness/max``, ``bound/paper_min``, ``bound/corrected_min`` (min over
        pairs), ``ratio/paper_max``, ``ratio/corrected_max`` (max over pairs of closeness/bound: ``≤ 1`` where
        the bound holds), plus ``time/t``.

        Args:
            t: ``(T,)`` times.
            closeness: ``(T, P)`` closeness of ``P`` pairs.
            bound_paper: ``(T, P)`` the paper's bound (``None`` to skip its tags).
            bound_corrected: ``(T, P)`` the corrected bound (``None`` to skip its tags).
            mask: ``(P,)`` bool, the valid pairs (default all).
            max_points: maximum number of time points per tag.
            prefix: prepended to every tag but ``time/t`` (e.g. ``"near/"`` to log one pair family).

        Returns:
            The number of points written per tag (keys without the prefix).
        """
        self._check_open()
        tt = _np(t).reshape(-1)
        T = tt.shape[0]
        c = self._as_tp("closeness", closeness, T)
        if mask is None:
            m = np.ones(c.shape[1], dtype=bool)
        else:
            torch = sys.modules.get("torch")
            if torch is not None and isinstance(mask, torch.Tensor):
                mask = mask.detach().cpu().numpy()
            m = np.asarray(mask, dtype=bool).reshape(-1)
            if m.shape != (c.shape[1],):
                raise ValueError(f"mask has shape {m.shape}, expected ({c.shape[1]},)")
        cv = c[:, m]
        idx = decimation_indices(T, max_points)
        counts: dict[str, int] = {}
        if cv.shape[1] == 0:
            return counts
        self._log_time(tt, idx)
        counts["closeness/median"] = self._scalar_series(
            f"{prefix}closeness/median", tt, _reduce_cols(cv, "quantile", 0.5), idx
        )
        counts["closeness/max"] = self._scalar_series(
            f"{prefix}closeness/max", tt, _reduce_cols(cv, "max"), idx
        )
        for name, bound in [("paper", bound_paper), ("corrected", bound_corrected)]:
            if bound is None:
                continue
            b = self._as_tp(f"bound_{name}", bound, T)
            if b.shape != c.shape:
                raise ValueError(f"bound_{name} has shape {b.shape}, closeness {c.shape}")
            bv = b[:, m]
            counts[f"bound/{name}_min"] = self._scalar_series(
                f"{prefix}bound/{name}_min", tt, _reduce_cols(bv, "min"), idx
            )
            ratio = _reduce_cols(closeness_ratio(cv, bv), "max")
            counts[f"ratio/{name}_max"] = self._scalar_series(f"{prefix}ratio/{name}_max", tt, ratio, idx)
        return counts

    def log_pair(
        self,
        k: int,
        t: Any,
        closeness: Any,
        bound_paper: Any = None,
        bound_corrected: Any = None,
        max_points: int = 500,
    ) -> dict[str, int]:
        """One pair's closeness and bounds over simulated time, tags ``pair_<k>/{closeness,bound_paper,...}``.

        Args:
            k: the pair's index (e.g. its column in ``closeness.npz``).
            t: ``(T,)`` times.
            closeness: ``(T,)`` closeness.
            bound_paper: ``(T,)`` the paper's bound (optional).
            bound_corrected: ``(T,)`` the corrected bound (optional).
            max_points: maximum number of time points per tag.

        Returns:
            The number of points written per tag.
        """
        self._check_open()
        tt = _np(t).reshape(-1)
        idx = decimation_indices(tt.shape[0], max_points)
        counts: dict[str, int] = {}
        for name, values in [
            ("closeness", closeness),
            ("bound_paper", bound_paper),
            ("bound_corrected", bound_corrected),
        ]:
            if values is None:
                continue
            v = _np(values).reshape(-1)
            if v.shape != tt.shape:
                raise ValueError(f"{name} must have shape {tt.shape}, got {v.shape}")
            counts[f"pair_{k}/{name}"] = self._scalar_series(f"pair_{k}/{name}", tt, v, idx)
        return counts

    # -- certificate, fits, histograms, figures -------------------------------------------------------------
    def log_certificate(self, hparams: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
        """The run's settings and certificate in TensorBoard's HParams dashboard, in this same log directory.

        Nested mappings are flattened with ``/`` and numeric lists become ``name/<i>``. For hparams, ``None``
        and non-finite values are written as text (``"None"``, ``"inf"``) and other objects as ``str``;
        metrics that are not finite numbers (``None``, NaN, inf, text) are dropped, bools become 0/1. Metric
        tags are prefixed ``certificate/`` so they do not collide with the curves. A markdown table of both is
        also written as text under ``certificate``.

        Args:
            hparams: e.g. gains, kernel hyperparameters, sample counts, dt.
            metrics: e.g. ``k``, ``c_tilde``, ``c_corrected``, violation counts.
        """
        self._check_open()
        hp = {k: _hparam_value(v) for k, v in _flatten(hparams).items()}
        met: dict[str, float] = {}
        for key, value in _flatten(metrics).items():
            v = _metric_value(value)
            if v is not None:
                met[f"certificate/{key}"] = v
        # run_name="." keeps the hparams events in this log directory (not a timestamped sub-run).
        self.writer.add_hparams(hp, met, run_name=".")
        lines = ["| name | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in hp.items()]
        lines += [f"| {k} | {v:.6g} |" for k, v in met.items()]
        self.writer.add_text("certificate", "\n".join(lines), global_step=0)

    def log_fit_losses(
        self, subsystem: int, losses: Sequence[float] | Iterable[float], *, restart: int | None = None
    ) -> int:
        """The GP fit's negative marginal log likelihood per iteration, tag ``gp_fit/f<i>/neg_mll``.

        Args:
            subsystem: the 1-based subsystem index ``i``.
            losses: one loss per optimizer iteration (non-finite values are skipped).
            restart: with several restarts, their index: tag ``gp_fit/f<i>/restart_<r>/neg_mll``.

        Returns:
            The number of points written.
        """
        self._check_open()
        tag = (
            f"gp_fit/f{subsystem}/neg_mll"
            if restart is None
            else f"gp_fit/f{subsystem}/restart_{restart}/neg_mll"
        )
        written = 0
        for step, loss in enumerate(_np(list(losses)).reshape(-1)):
            if math.isfinite(float(loss)):
                self.writer.add_scalar(tag, float(loss), global_step=step)
                written += 1
        return written

    def log_histogram(self, tag: str, values: Any, step: int = 0) -> int:
        """A histogram of the finite entries of ``values`` (skipped when there are none).

        Returns:
            The number of finite values used.
        """
        self._check_open()
        v = _np(values).reshape(-1)
        v = v[np.isfinite(v)]
        if v.size:
            self.writer.add_histogram(tag, v, global_step=step)
        return int(v.size)

    def log_figure(self, tag: str, png_path: str | os.PathLike, step: int = 0) -> None:
        """A saved PNG figure as an image (alpha composited onto white, ``HWC`` uint8)."""
        self._check_open()
        import matplotlib.image as mpimg

        img = np.asarray(mpimg.imread(os.fspath(png_path)))
        if img.dtype.kind == "f":
            img = np.clip(img, 0.0, 1.0)
        else:
            img = img.astype(np.float64) / float(np.iinfo(img.dtype).max)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.shape[2] == 4:
            alpha = img[:, :, 3:4]
            img = img[:, :, :3] * alpha + (1.0 - alpha)
        elif img.shape[2] == 2:  # grey + alpha
            alpha = img[:, :, 1:2]
            img = np.repeat(img[:, :, :1] * alpha + (1.0 - alpha), 3, axis=2)
        img8 = np.round(img * 255.0).astype(np.uint8)
        self.writer.add_image(tag, img8, global_step=step, dataformats="HWC")
