"""Correlated outputs: the multitask exact GP of one unknown subsystem (intrinsic coregionalization model).

Beside the ``n`` independent outputs of :class:`~isps_torch.gp.model.BatchedExactGP` (paper §3.2), the ``n``
outputs ``f_{i,1..n}`` of a vector drift may share what they learn: the ICM prior

.. math::
    \\operatorname{cov}\\big(f_{i,j}(x), f_{i,t}(x')\\big) = B_{jt}\\, k(x, x'),\\qquad
    k(x, x') = \\exp\\Big(-\\sum_{d=1}^{D}\\frac{(x_d - x'_d)^2}{2 l_d^2}\\Big),

one ARD SE kernel ``k`` shared by all outputs and a task covariance ``B`` (``n x n``, symmetric positive
semi-definite, ``B_jj = sigma_{k,j}^2`` the prior variance of output ``j``). The measurement model is that of
the paper's Assumption 3.3: ``y_{i,j} = f_{i,j}(nu_i) + w_j`` with independent ``w_j ~ N(0, rho_{f,j}^2)``, so
the noise covariance of the stacked targets is ``Sigma = diag(rho_f^2) ⊗ I_N``: per-output noise only, no
global noise and no inter-task noise correlation. In GPyTorch that is
``MultitaskKernel(RBFKernel(ard_num_dims=D), num_tasks=n, rank=r)`` with
``MultitaskGaussianLikelihood(num_tasks=n, rank=0, has_global_noise=False, has_task_noise=True)`` and the
noise floor :data:`~isps_torch.gp.model.NOISE_VARIANCE_FLOOR` (not GPyTorch's default ``1e-4``, which
would floor ``rho_f`` at 0.01, and its ``MultitaskGaussianLikelihood`` adds a global noise unless told not to).

Posterior (stacked task-major, ``A = B ⊗ K + Sigma`` ``(nN x nN)``, ``alpha = A^{-1} vec(y)`` reshaped
``(n, N)``):

.. math::
    \\mu_j(x) = \\sum_t B_{jt}\\, k(x, X)\\,\\alpha_t = k(x, X)\\,\\beta_j,\\quad \\beta = B\\alpha,\\qquad
    \\rho_j^2(x) = B_{jj} - c_j(x)^\\top A^{-1} c_j(x),\\quad c_j(x) = B_{:,j} \\otimes k(X, x).

``mu_j`` has exactly the form of an independent SE posterior mean with the shared kernel, unit signal
variance and weights ``beta_j``, so :class:`MultitaskPosterior` evaluates it with the same
:class:`~isps_torch.gp.kernel_mean.SEKernelMean` as :class:`~isps_torch.gp.ExactPosterior`: the cached GEMM
fast path and the closed-form jets (``mean_jet``, ``mean_jet_partial``) of the controller's Taylor path serve
the multitask mean unchanged, at the cost of the independent model. Everything is an exact float64 Cholesky
of ``A`` (jitter only where it fails, recorded), never CG/Lanczos.

What it can gain: with every output observed at every input (isotopic data, as the data sources of
:mod:`isps_torch.data` produce) and the same noise for all outputs, ``B = Q Lambda Q^T`` decouples the
posterior into independent GPs of the rotated outputs ``Q^T y`` with the shared kernel (tested), and the
transfer between outputs vanishes with the noise (Bonilla, Chai & Williams, *Multi-task Gaussian process
prediction*, NIPS 2007); the gain is then through the shared hyperparameters only (README, "Correlated
outputs").

The pieces live in the modules of their role, shared with the independent kind (this module re-exports
them): :class:`MultitaskHyperparameters` (:mod:`~isps_torch.gp.hyperparameters`), :class:`MultitaskPosterior`
(:mod:`~isps_torch.gp.posterior`), :class:`MultitaskExactGP` (:mod:`~isps_torch.gp.model`),
:class:`MultitaskFitResult` (:mod:`~isps_torch.gp.results`), :class:`MultitaskDriftGP` and the registry
:data:`GP_KINDS` (:mod:`~isps_torch.gp.drift`), the joint likelihood (:mod:`~isps_torch.gp.mll`), its search
(:class:`~isps_torch.gp.search.MultitaskFit`) and :func:`fit_multitask_gp` (:mod:`~isps_torch.gp.fit`).

For ``n = 1`` both kinds are the same model: :func:`fit_multitask_gp` says so (:class:`MultitaskWarning`)
and returns the independent :class:`~isps_torch.gp.DriftGP`.

Bounds: ``rho_bar`` (:func:`~isps_torch.bounds.max_posterior_std`), the Monte Carlo bound and its inverse
apply unchanged (they need ``rho_j(x)`` and ``mu``). The RKHS bound (Lemma 3.2) and the deterministic bound
(Lemmas 3.4–3.5) are stated for a scalar kernel per output; they are not generalised here
(:data:`UNAVAILABLE_BOUNDS_NOTE`).
"""

from __future__ import annotations

from .drift import (
    GP_KINDS,
    MULTITASK_FILE_FORMAT,
    MULTITASK_FILE_VERSION,
    MultitaskDriftGP,
    MultitaskWarning,
    load_drift_gp,
)
from .fit import fit_drift_gp, fit_multitask_gp
from .hyperparameters import MultitaskHyperparameters, validate_task_rank
from .linalg import joint_matrix
from .mll import multitask_log_marginal_likelihood
from .model import MultitaskExactGP, make_multitask_likelihood
from .posterior import MultitaskPosterior
from .results import MultitaskFitResult

#: Why the RKHS and deterministic bounds are not reported for ``gp.kind = multitask`` (written to metrics.json).
UNAVAILABLE_BOUNDS_NOTE = (
    "not available for gp.kind = multitask: Lemma 3.2 (RKHS, via the information gain of a scalar kernel) and "
    "Lemmas 3.4-3.5 (deterministic, via y^T (K + sigma^2 I)^{-1} y and the kernel-gradient sup of one output) "
    "are stated for one scalar kernel per output; for the ICM kernel B ⊗ k they would need the vector-valued "
    "RKHS of that kernel (its norm couples the outputs through B^{-1}), which is not derived here, so no number "
    "is reported rather than a wrong one. rho_bar, the Monte Carlo bound and its inverse are unchanged."
)

__all__ = [
    "GP_KINDS",
    "UNAVAILABLE_BOUNDS_NOTE",
    "MULTITASK_FILE_FORMAT",
    "MULTITASK_FILE_VERSION",
    "MultitaskWarning",
    "MultitaskHyperparameters",
    "MultitaskPosterior",
    "MultitaskExactGP",
    "MultitaskFitResult",
    "MultitaskDriftGP",
    "make_multitask_likelihood",
    "joint_matrix",
    "fit_multitask_gp",
    "fit_drift_gp",
    "multitask_log_marginal_likelihood",
    "load_drift_gp",
    "validate_task_rank",
]
