"""Fitting the GP of one unknown subsystem: the public entry points, one per kind and one by name.

* :func:`fit_gp` — the independent kind (paper §3.2, hyperparameters as in §6) →
  :class:`~isps_torch.gp.DriftGP`;
* :func:`fit_multitask_gp` — the multitask (ICM) kind → :class:`~isps_torch.gp.MultitaskDriftGP`;
* :func:`fit_drift_gp` — the kind by name (config ``gp.kind``), through the registry
  :data:`~isps_torch.gp.drift.GP_KINDS`.

All three maximise the exact marginal log likelihood (:mod:`isps_torch.gp.mll`) with L-BFGS-B from several
initial points (:mod:`isps_torch.gp.search`), the same restart, continuation and rollback procedure for both
kinds (:mod:`isps_torch.gp.optimize`), or take fixed hyperparameters as given.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import Tensor

from .drift import DriftGP, MultitaskDriftGP, kind_of
from .hyperparameters import GPHyperparameters, MultitaskHyperparameters
from .linalg import RELATIVE_JITTERS
from .mll import log_marginal_likelihood, multitask_log_marginal_likelihood
from .search import SIGNAL_STD_CAP

__all__ = [
    "fit_gp",
    "fit_multitask_gp",
    "fit_drift_gp",
    # defined in .mll and .search, importable from here as before
    "log_marginal_likelihood",
    "multitask_log_marginal_likelihood",
    "SIGNAL_STD_CAP",
]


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
    return DriftGP.fit(
        train_x,
        train_y,
        hyperparameters=hyperparameters,
        noise_std=noise_std,
        learn_noise=learn_noise,
        restarts=restarts,
        max_iter=max_iter,
        seed=seed,
        progress=progress,
        jitter=jitter,
    )


def fit_multitask_gp(
    train_x: Tensor,
    train_y: Tensor,
    *,
    task_rank: int | None = None,
    hyperparameters: MultitaskHyperparameters | None = None,
    noise_std: float = 0.01,
    learn_noise: bool = False,
    restarts: int = 5,
    max_iter: int = 500,
    seed: int = 0,
    progress: bool = True,
    jitter: Sequence[float] = RELATIVE_JITTERS,
) -> MultitaskDriftGP | DriftGP:
    """Fit the ICM exact GP of one subsystem by L-BFGS-B on the exact joint marginal likelihood (as
    :func:`fit_gp`: float64 Cholesky only, restarts, the same continuation for a fixed noise, the signal cap
    ``sigma_{k,j} <= 10 max|y_j|`` and the floors) and return a :class:`~isps_torch.gp.MultitaskDriftGP`.

    Parametrisation (:class:`~isps_torch.gp.search.MultitaskFit`): ``B = S C S`` with ``S = diag(sigma_{k,j})``
    (each boxed like the independent signal std) and the correlation ``C = U U^T + diag(1 - ||u_j||^2)``, ``U``
    ``(n, task_rank)`` (``task_rank`` is GPyTorch's ``IndexKernel`` rank: ``C`` is the rank-``r`` factor plus a
    diagonal, so ``B`` itself stays positive definite). One shared lengthscale vector. Noise:
    ``rho_{f,j} = noise_std`` for every output, or per output free when ``learn_noise`` (floor
    ``sqrt(NOISE_VARIANCE_FLOOR)``); never a global or inter-task noise term. Restart 0 starts at the
    data-driven point (``sigma_{k,j} = std(y_j)``, ``l_d = range_d/2``, ``C`` from the targets' correlation);
    the others at ``10^U(-1,1)`` multiples of it and ``a ~ N(0, 1)``.

    For ``n = 1`` the multitask GP is the independent GP: a :class:`~isps_torch.gp.MultitaskWarning` says so
    and the independent :func:`fit_gp` result (a :class:`~isps_torch.gp.DriftGP`) is returned.

    Args:
        train_x, train_y: as for :func:`fit_gp`.
        task_rank: the rank ``r`` of the correlation factor, an integer in ``[1, n]`` (``None``: ``n``, full).
        hyperparameters: when given, no fitting: they are used exactly (independent ones are converted with
            :meth:`~isps_torch.gp.MultitaskHyperparameters.from_independent`).
        noise_std, learn_noise, restarts, max_iter, seed, progress, jitter: as for :func:`fit_gp` (one joint
            search, so ``restarts`` L-BFGS-B runs in all).

    Returns:
        A :class:`~isps_torch.gp.MultitaskDriftGP` whose ``.fit_result`` is a
        :class:`~isps_torch.gp.MultitaskFitResult` (``n = 1``: the :class:`~isps_torch.gp.DriftGP` of
        :func:`fit_gp`).

    Raises:
        ModelFittingError: every restart failed (their messages say why); nothing half-fitted is returned.
        ValueError: invalid data, ``task_rank`` outside ``[1, n]``, hyperparameters of the wrong size.
        CholeskyError: fixed hyperparameters with which ``A`` is not positive definite.
    """
    return MultitaskDriftGP.fit(
        train_x,
        train_y,
        task_rank=task_rank,
        hyperparameters=hyperparameters,
        noise_std=noise_std,
        learn_noise=learn_noise,
        restarts=restarts,
        max_iter=max_iter,
        seed=seed,
        progress=progress,
        jitter=jitter,
    )


def fit_drift_gp(
    train_x: Tensor,
    train_y: Tensor,
    *,
    kind: str = "independent",
    task_rank: int | None = None,
    hyperparameters: GPHyperparameters | MultitaskHyperparameters | None = None,
    **kwargs: Any,
) -> DriftGP | MultitaskDriftGP:
    """:func:`fit_gp` (``kind="independent"``) or :func:`fit_multitask_gp` (``kind="multitask"``): the kind is
    looked up by name in :data:`~isps_torch.gp.drift.GP_KINDS` and fitted with the same keyword arguments.

    Args:
        train_x, train_y: as for :func:`fit_gp`.
        kind: a name of :data:`~isps_torch.gp.drift.GP_KINDS` (config ``gp.kind``).
        task_rank: the multitask kind's task rank (an error for the independent kind).
        hyperparameters: fixed hyperparameters of the kind; independent ones given to the multitask kind are
            converted with :meth:`~isps_torch.gp.MultitaskHyperparameters.from_independent` (``B`` diagonal:
            the same GP).
        **kwargs: ``noise_std``, ``learn_noise``, ``restarts``, ``max_iter``, ``seed``, ``progress``,
            ``jitter`` (see :func:`fit_gp`).

    Returns:
        The fitted model of that kind.

    Raises:
        ValueError: an unknown ``kind``, or arguments that belong to the other kind.

    Examples:
        >>> import torch
        >>> from isps_torch.gp import GPHyperparameters, fit_drift_gp
        >>> x = torch.rand(20, 2, dtype=torch.float64); y = torch.stack([x.sin().sum(-1), x.cos().sum(-1)], -1)
        >>> hp = GPHyperparameters((1.0, 1.0), ((0.5, 0.5),) * 2, (0.01, 0.01))
        >>> type(fit_drift_gp(x, y, kind="multitask", hyperparameters=hp, progress=False)).__name__
        'MultitaskDriftGP'
    """
    return kind_of(kind).fit(train_x, train_y, task_rank=task_rank, hyperparameters=hyperparameters, **kwargs)
