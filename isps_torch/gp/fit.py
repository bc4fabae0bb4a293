"""Hyperparameters by maximising the exact marginal log likelihood with L-BFGS-B (paper §6, SPEC §5).

For each output ``j`` of subsystem ``i`` (independent GPs, so the objective separates over ``j``):

.. math::
    \\log p(y_j \\mid X, \\theta_j) = -\\tfrac12 y_j^\\top (K_j + \\rho_{f,j}^2 I)^{-1} y_j
        - \\sum_k \\log L_{j,kk} - \\tfrac N2 \\log 2\\pi,\\qquad L_j L_j^\\top = K_j + \\rho_{f,j}^2 I,

always by an exact float64 Cholesky (never CG/Lanczos, whatever ``N``), maximised over
``theta_j = (log sigma_k, log l_1..l_D[, log rho_f])`` by ``scipy.optimize.minimize(method="L-BFGS-B")`` with
gradients from torch autograd, from several initial points; the best end point is kept per output.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch
from scipy.optimize import minimize
from torch import Tensor

from .._progress import progress_bar as tqdm
from ._checks import prepare_training_data
from ._linalg import RELATIVE_JITTERS, CholeskyError, robust_cholesky, se_kernel
from .drift import DriftGP
from .model import (
    LENGTHSCALE_FLOOR,
    NOISE_VARIANCE_FLOOR,
    SIGNAL_VARIANCE_FLOOR,
    GPHyperparameters,
    exact_gpytorch_settings,
)
from .results import FitResult, ModelFittingError, RestartRecord, RestartStatus

_LOG_2PI = math.log(2.0 * math.pi)
#: Upper bound of the fitted signal std, relative to ``max|y|`` (see :func:`_box`).
SIGNAL_STD_CAP = 10.0

#: Relative margin kept above each constraint's floor (its inverse transform is -inf exactly at the floor).
_FLOOR_MARGIN = 1.0 + 1e-6


def _log_marginal_likelihood(
    train_x: Tensor,
    y: Tensor,
    center: Tensor,
    sv: Tensor,
    ls: Tensor,
    nv: Tensor,
    relative_jitters: tuple[float, ...],
) -> tuple[Tensor, Tensor]:
    """Per-output exact log marginal likelihood ``(n,)`` and the jitter used ``(n,)``; ``y`` is
    ``(n, N, 1)``."""
    num = train_x.shape[0]
    k = se_kernel(train_x, train_x, ls, sv, center)
    k = k + nv[:, None, None] * torch.eye(num, dtype=train_x.dtype, device=train_x.device)
    L, jitter = robust_cholesky(k, relative_jitters=relative_jitters)
    alpha = torch.cholesky_solve(y, L)
    quad = (y * alpha).sum((-1, -2))
    logdet = torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * quad - logdet - 0.5 * num * _LOG_2PI, jitter


def log_marginal_likelihood(
    train_x: Tensor,
    train_y: Tensor,
    hyperparameters: GPHyperparameters,
    *,
    relative_jitters: Sequence[float] = RELATIVE_JITTERS,
) -> tuple[float, ...]:
    """The exact log marginal likelihood ``log p(y_j | X, theta_j)`` of each output at ``hyperparameters``
    (float64 Cholesky, jitter only if it fails)."""
    train_x, train_y = prepare_training_data(train_x, train_y)
    kw = {"dtype": train_x.dtype, "device": train_x.device}
    with torch.no_grad():
        mll, _ = _log_marginal_likelihood(
            train_x,
            train_y.transpose(0, 1).unsqueeze(-1),
            train_x.mean(0),
            hyperparameters.signal_variance(**kw),
            hyperparameters.lengthscale_tensor(**kw),
            hyperparameters.noise_variance(**kw),
            tuple(relative_jitters),
        )
    return tuple(mll.tolist())


class _Objective:
    """``theta -> (-mll / N, gradient)`` of one output for scipy, with bookkeeping.

    ``theta = (log sigma_k, log l_1..l_D[, log rho_f])`` (log-std space); ``noise_var`` ``None`` learns the
    noise.
    """

    def __init__(
        self, train_x: Tensor, y: Tensor, noise_var: float | None, relative_jitters: tuple[float, ...]
    ):
        self.x = train_x
        self.y = y.reshape(1, -1, 1)  # (1, N, 1)
        self.center = train_x.mean(0)
        self.dim = train_x.shape[1]
        self.learn_noise = noise_var is None
        self.noise_var = (
            None
            if noise_var is None
            else torch.tensor([noise_var], dtype=train_x.dtype, device=train_x.device)
        )
        self.relative_jitters = relative_jitters
        self.evaluations = 0
        self.max_jitter = 0.0

    def log_marginal_likelihood(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        sv = torch.exp(2.0 * theta[:1])
        ls = torch.exp(theta[1 : 1 + self.dim]).unsqueeze(0)
        nv = torch.exp(2.0 * theta[-1:]) if self.learn_noise else self.noise_var
        mll, jitter = _log_marginal_likelihood(self.x, self.y, self.center, sv, ls, nv, self.relative_jitters)
        return mll[0], jitter[0]

    def __call__(self, theta_np: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        theta = torch.tensor(theta_np, dtype=self.x.dtype, device=self.x.device, requires_grad=True)
        mll, jitter = self.log_marginal_likelihood(theta)
        loss = -mll / self.x.shape[0]
        (grad,) = torch.autograd.grad(loss, theta)
        self.max_jitter = max(self.max_jitter, float(jitter.detach()))
        value = float(loss.detach())
        grad_np = grad.detach().cpu().numpy().astype(np.float64)
        if not (math.isfinite(value) and np.isfinite(grad_np).all()):
            raise FloatingPointError(
                f"non-finite marginal likelihood or gradient at theta={theta_np.tolist()}"
            )
        return value, grad_np


@dataclass(frozen=True)
class _Box:
    """L-BFGS-B bounds (log-std space) and the data-driven initial point of one output."""

    log_signal: tuple[float, float]
    log_lengthscales: tuple[tuple[float, float], ...]
    log_noise: tuple[float, float]
    default: np.ndarray  # (1 + D + 1,): log sigma_k, log l, log rho_f (continuation start)


def _box(train_x: Tensor, y: np.ndarray) -> _Box:
    """Bounds and default start of one output ``y`` ``(N,)``.

    Lower bounds are the model's constraints (:data:`SIGNAL_VARIANCE_FLOOR`, :data:`LENGTHSCALE_FLOOR`,
    :data:`NOISE_VARIANCE_FLOOR`) with a tiny margin; upper bounds are data-scaled caps: signal std
    ``<= 10 max|y|``, lengthscale ``<= 1e5 range_d``, noise std ``<= 10 max|y|``. Default: ``sigma_k = std(y)``,
    ``l_d = range_d / 2``, ``rho_f = 0.3 std(y)``.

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


def _initial_point(r: int, box: _Box, rng: np.random.Generator) -> np.ndarray:
    """Restart 0: the data-driven default; others: ``sigma_k``, each ``l_d`` and ``rho_f`` multiplied by
    ``10^U(-1, 1)`` (independently), clipped to the box."""
    theta = box.default.copy()
    if r > 0:
        theta += rng.uniform(-1.0, 1.0, size=theta.shape) * math.log(10.0)
    lo = np.array([box.log_signal[0], *(b[0] for b in box.log_lengthscales), box.log_noise[0]])
    hi = np.array([box.log_signal[1], *(b[1] for b in box.log_lengthscales), box.log_noise[1]])
    return np.clip(theta, lo, hi)


def _lbfgsb_with_continuation(
    make_objective: Callable[[float | None], Any],
    theta0: np.ndarray,
    kernel_bounds: list[tuple[float, float]],
    noise_bounds: list[tuple[float, float]],
    noise_std: float | None,
    max_iter: int,
) -> tuple[np.ndarray, float, RestartStatus, str, int, int, float]:
    """One L-BFGS-B restart of a marginal likelihood whose parameter vector ends with ``k = len(noise_bounds)``
    log noise stds (shared by the independent fit, one output at a time, and the multitask fit).

    ``make_objective(noise_var)`` returns the objective (``theta -> (loss, gradient)`` with ``evaluations``,
    ``max_jitter`` and ``log_marginal_likelihood(theta) -> (mll, jitter)``) with the noise learned
    (``noise_var=None``: ``theta`` includes the noise) or fixed at ``noise_var`` (``theta`` excludes it).
    With a fixed ``noise_std``, first a continuation stage with the noise free but bounded below by
    ``noise_std`` (from the large start ``0.3 std(y)``: it keeps L-BFGS-B out of the "white noise" basin
    ``l -> 0`` that a tiny fixed noise makes attractive), then L-BFGS-B with the noise fixed at ``noise_std``.

    Returns ``(theta, mll, status, message, iterations, evaluations, max_jitter)``; ``theta`` excludes the
    noise when it is fixed.
    """
    k = len(noise_bounds)
    evaluations = iterations = 0
    max_jit = 0.0
    if noise_std is None:
        objective = make_objective(None)
        bounds = [*kernel_bounds, *noise_bounds]
        start = theta0
    else:
        low = math.log(noise_std)
        theta0 = theta0.copy()
        theta0[-k:] = [min(max(t, low), b[1]) for t, b in zip(theta0[-k:], noise_bounds, strict=True)]
        stage1 = make_objective(None)
        res1 = minimize(
            stage1,
            theta0,
            jac=True,
            method="L-BFGS-B",
            bounds=[*kernel_bounds, *((low, max(low, b[1])) for b in noise_bounds)],
            options={"maxiter": int(max_iter)},
        )
        evaluations, iterations, max_jit = stage1.evaluations, int(getattr(res1, "nit", 0)), stage1.max_jitter
        objective = make_objective(noise_std**2)
        bounds = kernel_bounds
        start = np.asarray(res1.x, dtype=np.float64)[:-k]
        if not np.isfinite(start).all():
            raise FloatingPointError("the continuation stage returned non-finite hyperparameters")
    res = minimize(
        objective, start, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": int(max_iter)}
    )
    theta = np.asarray(res.x, dtype=np.float64)
    if not np.isfinite(theta).all():
        raise FloatingPointError("L-BFGS-B returned non-finite hyperparameters")
    with torch.no_grad():
        ref = objective.x  # the training inputs: dtype and device of theta
        mll, jit = objective.log_marginal_likelihood(
            torch.as_tensor(theta, dtype=ref.dtype, device=ref.device)
        )
    mll_f = float(mll)
    if not math.isfinite(mll_f):
        raise FloatingPointError("non-finite marginal likelihood at the end point")
    status = {0: RestartStatus.CONVERGED, 1: RestartStatus.MAX_ITER}.get(
        int(res.status), RestartStatus.ABNORMAL
    )
    return (
        theta,
        mll_f,
        status,
        str(res.message),
        iterations + int(getattr(res, "nit", 0)),
        evaluations + objective.evaluations,
        max(max_jit, objective.max_jitter, float(jit)),
    )


def _run_restart(
    make_objective: Callable[[float | None], Any],
    theta0: np.ndarray,
    kernel_bounds: list[tuple[float, float]],
    noise_bounds: list[tuple[float, float]],
    noise_std: float | None,
    max_iter: int,
    *,
    index: int,
    output: int,
    init: str,
) -> tuple[RestartRecord, np.ndarray | None]:
    """One restart (:func:`_lbfgsb_with_continuation`, same arguments) as a :class:`RestartRecord`: shared by
    :func:`fit_gp` (one output at a time, ``make_objective`` an :class:`_Objective`) and the multitask fit
    (the joint objective, ``output = -1``).

    A restart that raises (a Cholesky with no allowed jitter, a non-finite point, ...) is recorded as
    :attr:`RestartStatus.FAILED` with the reason, not raised.

    Returns:
        ``(record, theta)``: ``theta`` is the end point (without the noise when it is fixed), ``None`` when the
        restart failed; the record's ``mll`` is its log marginal likelihood.
    """
    t0 = time.perf_counter()
    try:
        theta, mll, status, message, nit, nfev, max_jit = _lbfgsb_with_continuation(
            make_objective, theta0, kernel_bounds, noise_bounds, noise_std, max_iter
        )
    except (CholeskyError, FloatingPointError, ValueError, RuntimeError, ArithmeticError) as exc:
        record = RestartRecord(
            index=index,
            output=output,
            init=init,
            status=RestartStatus.FAILED.value,
            message=f"{type(exc).__name__}: {exc}",
            mll=None,
            duration_s=time.perf_counter() - t0,
        )
        return record, None
    record = RestartRecord(
        index=index,
        output=output,
        init=init,
        status=status.value,
        message=message,
        mll=mll,
        iterations=nit,
        evaluations=nfev,
        max_jitter=max_jit,
        duration_s=time.perf_counter() - t0,
    )
    return record, theta


def _check_fit_options(restarts: Any, noise_std: float, learn_noise: bool) -> None:
    """The options of an L-BFGS-B fit (:func:`fit_gp`, the multitask fit): ``restarts >= 1``, a positive
    finite ``noise_std``, at or above the noise floor when fixed."""
    if not isinstance(restarts, int) or restarts < 1:
        raise ValueError(f"restarts must be a positive integer, got {restarts!r}")
    if not (math.isfinite(noise_std) and noise_std > 0):
        raise ValueError(f"noise_std must be positive and finite, got {noise_std}")
    if not learn_noise and noise_std**2 < NOISE_VARIANCE_FLOOR:
        raise ValueError(f"noise_std={noise_std:g} is below the noise floor sqrt({NOISE_VARIANCE_FLOOR:g})")


def fit_gp(
    train_x: Tensor,
    train_y: Tensor,
    *,
    hyperparameters: GPHyperparameters | None = None,
    noise_std: float = 0.01,
    learn_noise: bool = False,
    restarts: int = 5,
    max_iter: int = 500,
    seed: int = 0,
    progress: bool = True,
    jitter: Sequence[float] = RELATIVE_JITTERS,
) -> DriftGP:
    """Fit the batched exact GP of one subsystem (paper §3.2, hyperparameters as in §6) and return a
    :class:`DriftGP`.

    Args:
        train_x: ``(N, D)`` inputs ``nu_i`` (float32 is converted to float64 with a
            :class:`Float32InputWarning`).
        train_y: ``(N, n)`` targets ``y_i = f_i(nu_i) + w``.
        hyperparameters: when given, no fitting: they are used exactly (``noise_std``/``learn_noise``
            ignored).
        noise_std: ``rho_f``, fixed (unless ``learn_noise``).
        learn_noise: make ``rho_f`` (per output) a free hyperparameter, floor ``sqrt(NOISE_VARIANCE_FLOOR)``.
        restarts: L-BFGS-B runs per output: the first from a data-driven point (``sigma_k = std(y_j)``,
            ``l_d = range_d / 2``, ``rho_f = 0.3 std(y_j)``), the others from points sampled around it
            (``seed``). With a fixed noise, each run first optimises with the noise free but ``>= noise_std``
            (a continuation from the large start noise), then with the noise fixed: a tiny fixed noise
            otherwise often traps L-BFGS-B in the "white noise" optimum ``l -> 0``.
        max_iter: L-BFGS-B iteration limit per run (and per stage).
        seed: seed of the sampled initial points.
        progress: show a tqdm bar over the restarts.
        jitter: Cholesky jitters allowed, relative to the mean diagonal, tried in order when a Cholesky fails
            (duplicated inputs with tiny noise); ``()`` forbids any. The jitter used is recorded.

    Returns:
        A :class:`DriftGP`; ``.fit_result`` is a :class:`FitResult` (MLL, per-restart records, jitter,
        duration).
        Outputs are independent GPs with separate objectives: each is optimised on its own and keeps its best
        restart.

    Raises:
        ModelFittingError: every restart failed for some output (the message gives each reason). The objective
            is a pure function of the parameter vector and the model is built only from the final values, so
            nothing half-fitted is left behind.
        ValueError: invalid data or hyperparameters of the wrong size.
        CholeskyError: fixed hyperparameters with which ``K + rho_f^2 I`` is not positive definite.
    """
    start = time.perf_counter()
    train_x, train_y = prepare_training_data(train_x, train_y)
    jitter = tuple(float(j) for j in jitter)
    n, dim, num = train_y.shape[1], train_x.shape[1], train_x.shape[0]
    with exact_gpytorch_settings():
        if hyperparameters is not None:
            if hyperparameters.num_outputs != n or hyperparameters.input_dim != dim:
                raise ValueError(
                    f"hyperparameters are for n={hyperparameters.num_outputs}, "
                    f"D={hyperparameters.input_dim}; the data have n={n}, D={dim}"
                )
            model = DriftGP(train_x, train_y, hyperparameters, relative_jitters=jitter)
            mll = log_marginal_likelihood(train_x, train_y, hyperparameters, relative_jitters=jitter)
            model.fit_result = FitResult(
                method="fixed",
                hyperparameters=hyperparameters,
                mll=float(sum(mll)),
                mll_per_output=mll,
                jitter=model.jitter,
                learn_noise=False,
                num_train=num,
                duration_s=time.perf_counter() - start,
            )
            return model

        _check_fit_options(restarts, noise_std, learn_noise)
        rng = np.random.default_rng(seed)
        y_np = train_y.cpu().numpy()
        boxes = [_box(train_x, y_np[:, j]) for j in range(n)]
        records: list[RestartRecord] = []
        best: list[tuple[float, int, np.ndarray] | None] = [None] * n
        bar = tqdm(
            total=restarts * n, desc=f"fit_gp (N={num}, D={dim}, n={n})", disable=not progress, leave=False
        )
        for r in range(restarts):
            init = "data-driven" if r == 0 else "sampled"
            for j in range(n):
                theta0 = _initial_point(r, boxes[j], rng)
                record, theta = _run_restart(
                    partial(_Objective, train_x, train_y[:, j], relative_jitters=jitter),
                    theta0,
                    [boxes[j].log_signal, *boxes[j].log_lengthscales],
                    [boxes[j].log_noise],
                    None if learn_noise else noise_std,
                    max_iter,
                    index=r,
                    output=j,
                    init=init,
                )
                records.append(record)
                if theta is not None:
                    if best[j] is None or record.mll > best[j][0]:
                        best[j] = (record.mll, r, theta)
                    bar.set_postfix(output=j, mll=f"{record.mll:.5g}")
                bar.update(1)
        bar.close()
        missing = [j for j in range(n) if best[j] is None]
        if missing:
            reasons = "; ".join(
                f"restart {rec.index} ({rec.init}), output {rec.output}: {rec.message}"
                for rec in records
                if rec.output in missing
            )
            raise ModelFittingError(
                f"every L-BFGS-B restart failed for output(s) {missing}; no model was built: {reasons}",
                tuple(records),
            )

        signal, lengthscales, noise = [], [], []
        for j in range(n):
            theta = best[j][2]
            signal.append(float(np.exp(theta[0])))
            lengthscales.append(tuple(float(v) for v in np.exp(theta[1 : 1 + dim])))
            noise.append(float(np.exp(theta[-1])) if learn_noise else float(noise_std))
        hp = GPHyperparameters(
            signal_std=tuple(signal), lengthscales=tuple(lengthscales), noise_std=tuple(noise)
        )
        try:
            model = DriftGP(train_x, train_y, hp, relative_jitters=jitter)
        except CholeskyError as exc:  # pragma: no cover - the restart itself already factorised this matrix
            raise ModelFittingError(
                f"the best hyperparameters give a singular K + sigma^2 I: {exc}", tuple(records)
            ) from exc
        mll_final = log_marginal_likelihood(train_x, train_y, hp, relative_jitters=jitter)
        model.fit_result = FitResult(
            method="lbfgsb",
            hyperparameters=hp,
            mll=float(sum(mll_final)),
            mll_per_output=mll_final,
            jitter=model.jitter,
            learn_noise=bool(learn_noise),
            num_train=num,
            duration_s=time.perf_counter() - start,
            best_restart=tuple(int(b[1]) for b in best),
            restarts=tuple(records),
        )
        return model
