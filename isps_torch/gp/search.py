"""What L-BFGS-B searches when a GP of either kind is fitted: parameter vectors, bounds, start points.

A fit maximises the exact marginal likelihood (:mod:`isps_torch.gp.mll`) over log-parameters ``theta`` in a box,
from several start points (paper §6: L-BFGS-B with restarts). What differs between the two kinds is gathered
in one class per kind, :class:`IndependentFit` and :class:`MultitaskFit`, with the same interface; the
restarts themselves (:mod:`isps_torch.gp.optimize`) are written once for both.

* independent: ``n`` separate searches, one per output ``j``,
  ``theta_j = (log sigma_{k,j}, log l_{j,1..D}[, log rho_{f,j}])``;
* multitask (ICM): one joint search,
  ``theta = (log sigma_{k,1..n}, log l_1..l_D, a (n * rank)[, log rho_{f,1..n}])`` with ``B = S C(a) S``
  (:func:`~isps_torch.gp.mll._correlation`).

Bounds (:func:`_box`): the model's floors with a tiny margin below, data-scaled caps above (the signal cap
:data:`SIGNAL_STD_CAP` is explained there). Restart 0 starts at a data-driven point, the others at random
multiples of it (``10^U(-1, 1)`` per entry; ``a ~ N(0, 1)`` for the correlation factor).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .hyperparameters import GPHyperparameters, MultitaskHyperparameters
from .linalg import RELATIVE_JITTERS
from .mll import (
    _MultitaskObjective,
    _Objective,
    _task_covariance,
    log_marginal_likelihood,
    multitask_log_marginal_likelihood,
)
from .model import LENGTHSCALE_FLOOR, NOISE_VARIANCE_FLOOR, SIGNAL_VARIANCE_FLOOR
from .results import RestartRecord

__all__ = ["SIGNAL_STD_CAP", "Search", "IndependentFit", "MultitaskFit"]

#: Upper bound of the fitted signal std, relative to ``max|y|`` (see :func:`_box`).
SIGNAL_STD_CAP = 10.0
#: Relative margin kept above each constraint's floor (its inverse transform is -inf exactly at the floor).
_FLOOR_MARGIN = 1.0 + 1e-6
#: Bound of each entry of the correlation factor parameters ``a`` (``||u_j|| <= 100/sqrt(1 + 100^2)``: the
#: fitted correlation matrix keeps at least ``1e-4`` of each output's variance on its own).
_FACTOR_BOUND = 100.0

Bounds = list[tuple[float, float]]


@dataclass(frozen=True)
class Search:
    """One L-BFGS-B search of a marginal likelihood: its objective, box and start points.

    Attributes:
        output: the output ``j`` it fits (independent kind), ``-1`` for a joint search (multitask kind).
        make_objective: ``noise_var -> objective`` (``theta -> (loss, gradient)``, with ``evaluations``,
            ``max_jitter`` and ``log_marginal_likelihood(theta)``): the noise learned (``None``: the last
            ``len(noise_bounds)`` entries of ``theta``) or fixed at ``noise_var`` (``theta`` without them).
        kernel_bounds: the box of the kernel entries of ``theta``.
        noise_bounds: the box of its log noise stds (the last entries).
        default: the data-driven start (restart 0), noise included.
        perturb: ``(theta, rng) -> None``, in place: the random start of a restart ``r > 0`` from ``default``.
    """

    output: int
    make_objective: Callable[[float | None], Any]
    kernel_bounds: Bounds
    noise_bounds: Bounds
    default: np.ndarray
    perturb: Callable[[np.ndarray, np.random.Generator], None]

    def initial_point(self, r: int, rng: np.random.Generator) -> np.ndarray:
        """Restart ``r``'s start: ``default`` (``r = 0``) or its perturbation, clipped to the box."""
        theta = self.default.copy()
        if r > 0:
            self.perturb(theta, rng)
        bounds = [*self.kernel_bounds, *self.noise_bounds]
        lo = np.array([b[0] for b in bounds])
        hi = np.array([b[1] for b in bounds])
        return np.clip(theta, lo, hi)


@dataclass(frozen=True)
class _Box:
    """L-BFGS-B bounds (log-std space) and the data-driven initial point of one output."""

    log_signal: tuple[float, float]
    log_lengthscales: tuple[tuple[float, float], ...]
    log_noise: tuple[float, float]
    default: np.ndarray  # (1 + D + 1,): log sigma_k, log l, log rho_f (continuation start)


def _box(train_x: Tensor, y: np.ndarray) -> _Box:
    """Bounds and default start of one output ``y`` ``(N,)``.

    Lower bounds are the model's constraints (:data:`~isps_torch.gp.model.SIGNAL_VARIANCE_FLOOR`,
    :data:`~isps_torch.gp.model.LENGTHSCALE_FLOOR`, :data:`~isps_torch.gp.model.NOISE_VARIANCE_FLOOR`) with a
    tiny margin; upper bounds are data-scaled caps: signal std ``<= 10 max|y|``, lengthscale
    ``<= 1e5 range_d``, noise std ``<= 10 max|y|``. Default: ``sigma_k = std(y)``, ``l_d = range_d / 2``,
    ``rho_f = 0.3 std(y)``.

    Why the signal cap is tight: on smooth, nearly polynomial targets (the maglev ``f_3``) the marginal
    likelihood keeps rising along the SE kernel's "flat limit" ``sigma_k, l -> inf``, where ``K`` is
    numerically singular and ``mu`` is a sum of huge terms of both signs. With the former cap ``1e3 max|y|``
    the fitted ``sigma_k`` was ``~400 max|y|`` and the float64 round-off in ``mu_3`` (``eps sigma_k^2
    ||alpha||_1``) ``~1e-2``, as large as the model error itself; at ``10 max|y|`` it is ``~1e-5`` and the
    error ``|f_3 - mu_3|`` on ``1e5`` samples is unchanged (max ``2.4e-2`` either way). A prior std ten times the
    largest target is still a weak prior. A long lengthscale alone (an input the target ignores) does not
    harm the conditioning, so that cap stays wide.
    """
    x = train_x.cpu().numpy()
    x_range = x.max(0) - x.min(0)
    x_range = np.where(x_range > 1e-12, x_range, 1.0)  # a constant input dimension: any scale
    y_scale = max(float(np.abs(y).max()), 1e-6)
    y_std = max(float(y.std()), 1e-6 * y_scale)
    sig = (0.5 * math.log(SIGNAL_VARIANCE_FLOOR * _FLOOR_MARGIN), math.log(SIGNAL_STD_CAP * y_scale))
    ls = tuple((math.log(LENGTHSCALE_FLOOR * _FLOOR_MARGIN), math.log(1e5 * r)) for r in x_range)
    noise = (0.5 * math.log(NOISE_VARIANCE_FLOOR * _FLOOR_MARGIN), math.log(10.0 * y_scale))
    default = np.concatenate([[math.log(y_std)], np.log(x_range / 2.0), [math.log(0.3 * y_std)]])
    return _Box(sig, ls, noise, default)


def _scale_by_powers_of_ten(theta: np.ndarray, rng: np.random.Generator) -> None:
    """Every entry (a log std or log lengthscale) plus ``U(-1, 1) log 10``: each value times ``10^U(-1, 1)``."""
    theta += rng.uniform(-1.0, 1.0, size=theta.shape) * math.log(10.0)


def _initial_factor(y: np.ndarray, rank: int) -> np.ndarray:
    """The data-driven start of the correlation parameters ``a`` ``(n * rank,)``: ``U = 0.9 Q_r Lambda_r^{1/2}``
    from the top ``r`` eigenpairs of the targets' correlation matrix (``C ~ 0.81 corr(y) + 0.19 I`` at full
    rank). Not ``a = 0``: ``C`` is even in ``a``, so ``a = 0`` is a stationary point from which L-BFGS-B would
    never learn a correlation."""
    n = y.shape[1]
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = np.corrcoef(y, rowvar=False) if y.shape[0] > 1 else np.eye(n)
    corr = np.nan_to_num(np.atleast_2d(corr), nan=0.0)
    np.fill_diagonal(corr, 1.0)
    lam, q = np.linalg.eigh(corr)
    order = np.argsort(lam)[::-1][:rank]
    u = 0.9 * q[:, order] * np.sqrt(np.clip(lam[order], 0.0, None))[None, :]
    sq = np.minimum((u * u).sum(-1, keepdims=True), 0.99)
    return (u / np.sqrt(1.0 - sq)).reshape(-1)


class IndependentFit:
    """How the independent kind is fitted: one search per output (the marginal likelihood separates).

    Args:
        train_x: ``(N, D)`` float64 inputs.
        train_y: ``(N, n)`` float64 targets.
        rank: unused (the multitask kind's task rank); ``None``.
        jitter: the Cholesky jitters allowed (relative to the mean diagonal).
    """

    #: ``K + rho_f^2 I`` in the error raised when the best end point cannot be factorised.
    matrix_name = "K + sigma^2 I"

    def __init__(
        self,
        train_x: Tensor,
        train_y: Tensor,
        *,
        rank: int | None = None,
        jitter: Sequence[float] = RELATIVE_JITTERS,
    ) -> None:
        self.train_x, self.train_y, self.jitter = train_x, train_y, tuple(jitter)
        self.num, self.dim = train_x.shape
        self.n = train_y.shape[1]
        y_np = train_y.cpu().numpy()
        self.boxes = [_box(train_x, y_np[:, j]) for j in range(self.n)]

    @property
    def label(self) -> str:
        """The progress bar's title."""
        return f"fit_gp (N={self.num}, D={self.dim}, n={self.n})"

    def searches(self) -> list[Search]:
        """One :class:`Search` per output ``j``."""
        return [
            Search(
                output=j,
                make_objective=partial(
                    _Objective, self.train_x, self.train_y[:, j], relative_jitters=self.jitter
                ),
                kernel_bounds=[box.log_signal, *box.log_lengthscales],
                noise_bounds=[box.log_noise],
                default=box.default,
                perturb=_scale_by_powers_of_ten,
            )
            for j, box in enumerate(self.boxes)
        ]

    def hyperparameters(
        self, thetas: Sequence[np.ndarray], *, learn_noise: bool, noise_std: float
    ) -> GPHyperparameters:
        """The hyperparameters at the searches' end points ``thetas`` (one per output)."""
        signal, lengthscales, noise = [], [], []
        for theta in thetas:
            signal.append(float(np.exp(theta[0])))
            lengthscales.append(tuple(float(v) for v in np.exp(theta[1 : 1 + self.dim])))
            noise.append(float(np.exp(theta[-1])) if learn_noise else float(noise_std))
        return GPHyperparameters(
            signal_std=tuple(signal), lengthscales=tuple(lengthscales), noise_std=tuple(noise)
        )

    @staticmethod
    def failure_message(missing: list[int], records: Sequence[RestartRecord]) -> str:
        """Why no model was built: every restart of the outputs ``missing`` failed."""
        reasons = "; ".join(
            f"restart {rec.index} ({rec.init}), output {rec.output}: {rec.message}"
            for rec in records
            if rec.output in missing
        )
        return f"every L-BFGS-B restart failed for output(s) {missing}; no model was built: {reasons}"

    @staticmethod
    def log_marginal_likelihood(
        train_x: Tensor, train_y: Tensor, hyperparameters: GPHyperparameters, *, relative_jitters
    ) -> tuple[float, ...]:
        """Per output (:func:`~isps_torch.gp.mll.log_marginal_likelihood`)."""
        return log_marginal_likelihood(train_x, train_y, hyperparameters, relative_jitters=relative_jitters)

    @staticmethod
    def result_fields(hyperparameters: GPHyperparameters, n: int) -> dict[str, Any]:
        """Fields of the fit result beyond :class:`~isps_torch.gp.results.FitResult`'s: none."""
        return {}


class MultitaskFit:
    """How the multitask (ICM) kind is fitted: one joint search over ``B = S C S``, the shared lengthscales and
    the noise (per output when learned).

    Args:
        train_x: ``(N, D)`` float64 inputs.
        train_y: ``(N, n)`` float64 targets, ``n >= 2``.
        rank: the rank ``r`` of the correlation factor ``U`` ``(n, r)`` (checked by
            :func:`~isps_torch.gp.hyperparameters.validate_task_rank`).
        jitter: the Cholesky jitters allowed (relative to the mean diagonal).
    """

    matrix_name = "joint matrix"

    def __init__(
        self,
        train_x: Tensor,
        train_y: Tensor,
        *,
        rank: int | None = None,
        jitter: Sequence[float] = RELATIVE_JITTERS,
    ) -> None:
        self.train_x, self.train_y, self.jitter = train_x, train_y, tuple(jitter)
        self.num, self.dim = train_x.shape
        self.n = train_y.shape[1]
        self.rank = self.n if rank is None else int(rank)
        self.y_np = train_y.cpu().numpy()
        self.boxes = [_box(train_x, self.y_np[:, j]) for j in range(self.n)]  # per output: signal and noise

    @property
    def label(self) -> str:
        """The progress bar's title."""
        return f"fit_multitask_gp (N={self.num}, D={self.dim}, n={self.n}, rank={self.rank})"

    def searches(self) -> list[Search]:
        """The one joint :class:`Search`."""
        n, dim, rank, boxes = self.n, self.dim, self.rank, self.boxes
        default = np.concatenate(
            [
                [b.default[0] for b in boxes],
                boxes[0].default[1 : 1 + dim],
                _initial_factor(self.y_np, rank),
                [b.default[-1] for b in boxes],
            ]
        )
        kernel_bounds = [
            *(b.log_signal for b in boxes),
            *boxes[0].log_lengthscales,  # from the inputs only: the same for every output
            *[(-_FACTOR_BOUND, _FACTOR_BOUND)] * (n * rank),
        ]
        search = Search(
            output=-1,
            make_objective=partial(
                _MultitaskObjective, self.train_x, self.train_y, rank, jitters=self.jitter
            ),
            kernel_bounds=kernel_bounds,
            noise_bounds=[b.log_noise for b in boxes],
            default=default,
            perturb=self._perturb,
        )
        return [search]

    def _perturb(self, theta: np.ndarray, rng: np.random.Generator) -> None:
        """Signal stds, lengthscales and noise stds times ``10^U(-1, 1)``; the correlation factor
        ``~ N(0, 1)``."""
        k_pos, nr = self.n + self.dim, self.n * self.rank
        theta[:k_pos] += rng.uniform(-1.0, 1.0, size=k_pos) * math.log(10.0)
        theta[k_pos : k_pos + nr] = rng.standard_normal(nr)
        theta[k_pos + nr :] += rng.uniform(-1.0, 1.0, size=self.n) * math.log(10.0)

    def hyperparameters(
        self, thetas: Sequence[np.ndarray], *, learn_noise: bool, noise_std: float
    ) -> MultitaskHyperparameters:
        """The hyperparameters at the joint search's end point (``thetas`` holds it alone)."""
        n, dim, rank = self.n, self.dim, self.rank
        (theta,) = thetas
        theta_t = torch.as_tensor(theta, dtype=self.train_x.dtype)
        b = _task_covariance(theta_t[:n], theta_t[n + dim : n + dim + n * rank], n, rank)
        ls = torch.exp(theta_t[n : n + dim])
        noise = torch.exp(theta_t[n + dim + n * rank :]).tolist() if learn_noise else [float(noise_std)] * n
        return MultitaskHyperparameters(
            task_covariance=b.tolist(), lengthscales=ls.tolist(), noise_std=noise, task_rank=rank
        )

    @staticmethod
    def failure_message(missing: list[int], records: Sequence[RestartRecord]) -> str:
        """Why no model was built: every restart of the joint search failed."""
        reasons = "; ".join(f"restart {rec.index} ({rec.init}): {rec.message}" for rec in records)
        return f"every L-BFGS-B restart of the multitask GP failed; no model was built: {reasons}"

    @staticmethod
    def log_marginal_likelihood(
        train_x: Tensor, train_y: Tensor, hyperparameters: MultitaskHyperparameters, *, relative_jitters
    ) -> tuple[float, ...]:
        """The joint MLL (:func:`~isps_torch.gp.mll.multitask_log_marginal_likelihood`), as a 1-tuple."""
        return (
            multitask_log_marginal_likelihood(
                train_x, train_y, hyperparameters, relative_jitters=relative_jitters
            ),
        )

    @staticmethod
    def result_fields(hyperparameters: MultitaskHyperparameters, n: int) -> dict[str, Any]:
        """``task_rank`` of :class:`~isps_torch.gp.results.MultitaskFitResult` (``n`` when not recorded)."""
        return {"task_rank": hyperparameters.task_rank or n}
