"""Model-error bounds (paper Lemmas 3.2, 3.4, 3.5 and §6).

* :func:`max_posterior_std` — ``rho_bar_{i,j} = max_{N_i} rho_{i,j}`` and ``||rho_bar_i||``.
* :func:`monte_carlo_probability`, :func:`monte_carlo_inverse`, :func:`clopper_pearson` — what the paper used.
* :func:`greedy_information_gain`, :func:`rkhs_eta` — Lemma 3.2.
* :func:`kernel_gradient_sup`, :func:`rkhs_norm_bound`, :func:`estimate_holder_constant`,
  :func:`deterministic_eta` — Lemmas 3.4–3.5.
* :func:`uniform_error_bound` — bounds at every state of the box from data and stated assumptions (energy or
  sub-Gaussian), with :func:`proven_sigma_bar`, a proven sup of the posterior std (branch and bound), and
  :func:`proven_sigma_map`, proven bounds of it on every cell of a grid; the kernels they take, :class:`SEKernel`
  and :class:`SEPolyKernel`.
"""

from . import sigma_bar, sigma_map, uniform
from .deterministic import (
    DeterministicBoundError,
    HolderEstimate,
    deterministic_eta,
    estimate_holder_constant,
    kernel_gradient_sup,
    rkhs_norm_bound,
)
from .kernels import PolynomialDriftWarning, SEKernel, SEPolyKernel, polynomial_drift_warning
from .monte_carlo import (
    MonteCarloError,
    MonteCarloInverse,
    MonteCarloResult,
    clopper_pearson,
    monte_carlo_inverse,
    monte_carlo_probability,
    required_successes,
)
from .rho_bar import RhoBar, max_posterior_std
from .rkhs import InformationGain, greedy_information_gain, rkhs_eta
from .sigma_bar import (
    SigmaBar,
    SigmaBarSet,
    directional_derivative_variance,
    posterior_sigma_bar,
    proven_sigma_bar,
    taylor_remainder_bound,
)
from .sigma_map import SigmaMap, map_shape, proven_sigma_map
from .uniform import *  # noqa: F403  (its __all__: the names of the uniform bounds, listed there once)

__all__ = [
    "RhoBar",
    "max_posterior_std",
    "MonteCarloResult",
    "MonteCarloInverse",
    "MonteCarloError",
    "clopper_pearson",
    "monte_carlo_probability",
    "monte_carlo_inverse",
    "required_successes",
    "InformationGain",
    "greedy_information_gain",
    "rkhs_eta",
    "DeterministicBoundError",
    "HolderEstimate",
    "kernel_gradient_sup",
    "rkhs_norm_bound",
    "estimate_holder_constant",
    "deterministic_eta",
    "SEKernel",
    "SEPolyKernel",
    "PolynomialDriftWarning",
    "polynomial_drift_warning",
    *sigma_bar.__all__,  # the sup of the posterior std, listed once in its module
    *sigma_map.__all__,  # its bounds per cell of a grid
    *uniform.__all__,  # the uniform bounds' public names, listed once in their module
]
