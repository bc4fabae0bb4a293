"""Exact Gaussian-process models of the unknown drifts ``f_i`` (paper §3.2, SPEC §5).

* :func:`fit_gp` — L-BFGS-B on the exact marginal log likelihood (or fixed hyperparameters) →
:class:`DriftGP`.
* :class:`ExactPosterior` — ``mu_i`` and ``rho_i`` of eqs (mean_i), (variance_i) as differentiable torch ops.
* :class:`GPHyperparameters` — ``sigma_k``, ``l``, ``rho_f`` per output; :data:`PAPER_HYPERPARAMETERS`.
* :func:`fit_multitask_gp` — correlated outputs (ICM, ``B ⊗ k``) → :class:`MultitaskDriftGP` with a
  :class:`MultitaskPosterior`; :func:`fit_drift_gp` picks the kind (``gp.kind``).
"""

from ._checks import Float32InputWarning, prepare_training_data
from ._linalg import RELATIVE_JITTERS, CholeskyError
from .drift import DriftGP, GPFileError
from .fit import fit_gp, log_marginal_likelihood
from .model import (
    LENGTHSCALE_FLOOR,
    NOISE_VARIANCE_FLOOR,
    PAPER_HYPERPARAMETERS,
    SIGNAL_VARIANCE_FLOOR,
    BatchedExactGP,
    GPHyperparameters,
    exact_gpytorch_settings,
    make_likelihood,
)
from .multitask import (
    GP_KINDS,
    MultitaskDriftGP,
    MultitaskExactGP,
    MultitaskFitResult,
    MultitaskHyperparameters,
    MultitaskPosterior,
    MultitaskWarning,
    fit_drift_gp,
    fit_multitask_gp,
    load_drift_gp,
)
from .posterior import ExactPosterior, SEKernelMean
from .results import FitResult, ModelFittingError, RestartRecord, RestartStatus

__all__ = [
    "fit_gp",
    "log_marginal_likelihood",
    "DriftGP",
    "ExactPosterior",
    "SEKernelMean",
    "GP_KINDS",
    "fit_multitask_gp",
    "fit_drift_gp",
    "load_drift_gp",
    "MultitaskDriftGP",
    "MultitaskExactGP",
    "MultitaskFitResult",
    "MultitaskHyperparameters",
    "MultitaskPosterior",
    "MultitaskWarning",
    "GPHyperparameters",
    "PAPER_HYPERPARAMETERS",
    "BatchedExactGP",
    "make_likelihood",
    "exact_gpytorch_settings",
    "FitResult",
    "RestartRecord",
    "RestartStatus",
    "ModelFittingError",
    "GPFileError",
    "CholeskyError",
    "Float32InputWarning",
    "prepare_training_data",
    "RELATIVE_JITTERS",
    "NOISE_VARIANCE_FLOOR",
    "LENGTHSCALE_FLOOR",
    "SIGNAL_VARIANCE_FLOOR",
]
