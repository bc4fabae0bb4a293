"""Result objects of GP fitting, both kinds (frozen dataclasses), and the fitting error.

:class:`FitResult` (independent kind) and :class:`MultitaskFitResult` record what
:func:`~isps_torch.gp.fit.fit_gp` / :func:`~isps_torch.gp.fit.fit_multitask_gp` did, one :class:`RestartRecord`
per L-BFGS-B restart; :class:`ModelFittingError` is raised when every restart failed (no model is built).
They hold plain Python values only, so that ``to_dict`` is safe for JSON and ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

from .hyperparameters import GPHyperparameters, MultitaskHyperparameters


class RestartStatus(str, enum.Enum):
    """Outcome of one L-BFGS-B restart (values are plain strings, so they save and print as such)."""

    CONVERGED = "converged"
    MAX_ITER = "max_iter"  # stopped at max_iter; the point is finite and usable
    ABNORMAL = "abnormal"  # L-BFGS-B stopped otherwise (e.g. line search); the point is finite and usable
    FAILED = "failed"  # raised, or ended at a non-finite point: not usable


@dataclass(frozen=True)
class RestartRecord:
    """One L-BFGS-B restart of a fit: of one output for :func:`~isps_torch.gp.fit.fit_gp` (outputs are fitted
    independently), of the joint objective for :func:`~isps_torch.gp.fit.fit_multitask_gp` (``output = -1``).

    Attributes:
        index: restart number (0 is the data-driven initial point).
        output: the output ``j`` (0-based); ``-1`` for the joint objective of the multitask kind.
        init: ``"data-driven"`` or ``"sampled"``.
        status: a :class:`RestartStatus` value.
        message: the optimizer's message, or why the restart failed.
        mll: exact log marginal likelihood of this output at the end point, ``None`` when failed.
        iterations, evaluations: L-BFGS-B iterations and objective evaluations.
        max_jitter: the largest Cholesky jitter any evaluation of this restart needed.
        duration_s: wall time.
    """

    index: int
    output: int
    init: str
    status: str
    message: str
    mll: float | None
    iterations: int = 0
    evaluations: int = 0
    max_jitter: float = 0.0
    duration_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status != RestartStatus.FAILED.value


@dataclass(frozen=True)
class FitResult:
    """What :func:`~isps_torch.gp.fit.fit_gp` did.

    Attributes:
        method: ``"lbfgsb"`` (maximised the exact marginal log likelihood) or ``"fixed"`` (given
            hyperparameters).
        hyperparameters: the hyperparameters in use.
        mll: total exact log marginal likelihood ``sum_j log p(y_j | X, theta_j)`` at them.
        mll_per_output: the same per output ``j``.
        best_restart: per output, the restart whose end point was kept (outputs are independent, so each
            output takes its own best restart); ``()`` for ``"fixed"``.
        restarts: one :class:`RestartRecord` per restart and output (``()`` for ``"fixed"``).
        jitter: per output, the diagonal jitter the final Cholesky of ``K + rho_f^2 I`` needed (0: none).
        learn_noise: whether the noise std was a free hyperparameter.
        num_train: ``N``.
        duration_s: wall time of the whole fit.
    """

    method: str
    hyperparameters: GPHyperparameters
    mll: float
    mll_per_output: tuple[float, ...]
    jitter: tuple[float, ...]
    learn_noise: bool
    num_train: int
    duration_s: float
    best_restart: tuple[int, ...] = ()
    restarts: tuple[RestartRecord, ...] = field(default_factory=tuple)

    #: the class of :attr:`hyperparameters` (:meth:`from_dict` reads them with its ``from_dict``)
    hyperparameters_class: ClassVar[type] = GPHyperparameters

    def to_dict(self) -> dict[str, Any]:
        """Plain Python types only (safe for ``torch.load(weights_only=True)`` and JSON)."""
        d = asdict(self)
        d["hyperparameters"] = self.hyperparameters.to_dict()
        d["restarts"] = [asdict(r) for r in self.restarts]
        for key in ("mll_per_output", "jitter", "best_restart"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FitResult:
        return cls(**cls._fields_from_dict(d))

    @classmethod
    def _fields_from_dict(cls, d: dict[str, Any]) -> dict[str, Any]:
        """The constructor's keyword arguments from :meth:`to_dict`'s output (a subclass adds its own)."""
        return {
            "method": str(d["method"]),
            "hyperparameters": cls.hyperparameters_class.from_dict(d["hyperparameters"]),
            "mll": float(d["mll"]),
            "mll_per_output": tuple(float(v) for v in d["mll_per_output"]),
            "jitter": tuple(float(v) for v in d["jitter"]),
            "learn_noise": bool(d["learn_noise"]),
            "num_train": int(d["num_train"]),
            "duration_s": float(d["duration_s"]),
            "best_restart": tuple(int(v) for v in d.get("best_restart", ())),
            "restarts": tuple(RestartRecord(**r) for r in d.get("restarts", ())),
        }


@dataclass(frozen=True)
class MultitaskFitResult(FitResult):
    """:class:`~isps_torch.gp.FitResult` of a multitask fit: ``hyperparameters`` is a
    :class:`MultitaskHyperparameters`; the objective is joint, so ``mll_per_output`` has one entry (the joint
    MLL), each :class:`RestartRecord` has ``output = -1`` and ``best_restart`` one entry; ``jitter`` repeats
    the joint jitter per output; ``task_rank`` is ``r``.

    Attributes:
        method, hyperparameters, mll, mll_per_output, jitter, learn_noise, num_train, duration_s, best_restart,
            restarts: as in :class:`~isps_torch.gp.FitResult`.
        task_rank: the rank ``r`` of the task-correlation factor.
        kind: ``"multitask"``.
    """

    task_rank: int = 0
    kind: str = "multitask"

    hyperparameters_class: ClassVar[type] = MultitaskHyperparameters

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["task_rank"], d["kind"] = int(self.task_rank), self.kind
        return d

    @classmethod
    def _fields_from_dict(cls, d: dict[str, Any]) -> dict[str, Any]:
        return {**super()._fields_from_dict(d), "task_rank": int(d.get("task_rank", 0))}


class ModelFittingError(RuntimeError):
    """Every restart of the marginal-likelihood maximisation failed (for some output); no model was built.

    Attributes:
        restarts: the :class:`RestartRecord` of each failed restart (their ``message`` says why).
    """

    def __init__(self, message: str, restarts: tuple[RestartRecord, ...] = ()) -> None:
        super().__init__(message)
        self.restarts = restarts
