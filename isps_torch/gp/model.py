"""The GPyTorch models of both GP kinds of one unknown subsystem (paper §3.2), kept for checks and tooling.

The numbers the controller and the bounds use come from the exported posteriors
(:mod:`isps_torch.gp.posterior`); these models carry the same hyperparameters, so that GPyTorch's own
prediction can be compared with them (to ``~1e-10``, tested for both kinds).

* :class:`BatchedExactGP` — the independent kind: for subsystem ``i`` with inputs ``nu_i`` ``(N, D)``,
  ``D = i*n``, and targets ``(N, n)``, the ``n`` outputs ``f_{i,1..n}`` are ``n`` independent GPs, one
  :class:`~gpytorch.models.ExactGP` with ``batch_shape=[n]``: zero mean,
  ``ScaleKernel(RBFKernel(ard_num_dims=D))`` and a :class:`~gpytorch.likelihoods.GaussianLikelihood` with
  ``batch_shape=[n]``:

  .. math::
      k_{i,j}(x, x') = \\sigma_{k,j}^2 \\exp\\Big(-\\sum_{d=1}^{D} \\frac{(x_d - x'_d)^2}{2 l_{j,d}^2}\\Big),
      \\qquad y_{i,j} = f_{i,j}(x) + w,\\; w \\sim \\mathcal N(0, \\rho_f^2).

* :class:`MultitaskExactGP` — the multitask (ICM) kind, ``B ⊗ k`` (:mod:`isps_torch.gp.multitask`).

GPyTorch's default noise constraint is ``noise variance >= 1e-4`` (``rho_f >= 0.01``, exactly the paper's
value); here it is :data:`NOISE_VARIANCE_FLOOR` ``= 1e-10`` on purpose, so that ``rho_f = 0.01`` and much
smaller work. Above ``max_cholesky_size`` (800) GPyTorch silently switches to CG/Lanczos, and ``fast_pred_var``
can give negative variances: neither belongs on a certificate path, hence :func:`exact_gpytorch_settings`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from torch import Tensor

from .hyperparameters import PAPER_HYPERPARAMETERS, GPHyperparameters, MultitaskHyperparameters

__all__ = [
    "NOISE_VARIANCE_FLOOR",
    "LENGTHSCALE_FLOOR",
    "SIGNAL_VARIANCE_FLOOR",
    "exact_gpytorch_settings",
    "make_likelihood",
    "make_multitask_likelihood",
    "BatchedExactGP",
    "MultitaskExactGP",
    # defined in .hyperparameters, importable from here as before
    "GPHyperparameters",
    "PAPER_HYPERPARAMETERS",
]

#: Lower bound of the likelihood's noise variance ``rho_f^2`` (GPyTorch's default would be 1e-4).
NOISE_VARIANCE_FLOOR = 1e-10
#: Lower bound of each lengthscale ``l_{j,d}``.
LENGTHSCALE_FLOOR = 1e-6
#: Lower bound of the signal variance ``sigma_k^2``.
SIGNAL_VARIANCE_FLOOR = 1e-12


@contextlib.contextmanager
def exact_gpytorch_settings() -> Iterator[None]:
    """GPyTorch settings under which every solve and log-det is an exact Cholesky, whatever ``N``.

    ``max_cholesky_size(10**9)`` keeps GPyTorch off CG/Lanczos (it switches above 800 by default) and
    ``fast_computations`` / ``fast_pred_var`` are off.
    """
    with (
        gpytorch.settings.max_cholesky_size(10**9),
        gpytorch.settings.fast_computations(covar_root_decomposition=False, log_prob=False, solves=False),
        gpytorch.settings.fast_pred_var(False),
        gpytorch.settings.fast_pred_samples(False),
    ):
        yield


def _check_training_data(train_x: Tensor, train_y: Tensor) -> None:
    if train_x.dim() != 2 or train_y.dim() != 2 or train_x.shape[0] != train_y.shape[0]:
        raise ValueError(
            f"train_x must be (N, D) and train_y (N, n); got {tuple(train_x.shape)}, {tuple(train_y.shape)}"
        )


def _check_sizes(hyperparameters, model) -> None:
    """``hyperparameters`` (either kind) are for the model's ``n`` outputs and ``D`` inputs."""
    if hyperparameters.num_outputs != model.num_outputs or hyperparameters.input_dim != model.input_dim:
        raise ValueError(
            f"hyperparameters for n={hyperparameters.num_outputs}, D={hyperparameters.input_dim} do not "
            f"fit a model with n={model.num_outputs}, D={model.input_dim}"
        )


def make_likelihood(
    num_outputs: int, *, dtype: torch.dtype = torch.float64
) -> gpytorch.likelihoods.GaussianLikelihood:
    """A batched :class:`~gpytorch.likelihoods.GaussianLikelihood` whose noise constraint is
    ``GreaterThan(NOISE_VARIANCE_FLOOR)`` (admits ``rho_f = 0.01`` and far smaller).

    Args:
        num_outputs: ``n``, the batch of independent outputs.
        dtype: the likelihood's dtype.

    Returns:
        The likelihood.
    """
    lik = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([num_outputs]), noise_constraint=GreaterThan(NOISE_VARIANCE_FLOOR)
    )
    return lik.to(dtype)


def make_multitask_likelihood(
    num_tasks: int, *, dtype: torch.dtype = torch.float64
) -> gpytorch.likelihoods.MultitaskGaussianLikelihood:
    """The likelihood of the measurement model: independent per-output noise ``diag(rho_f^2) ⊗ I`` only
    (``rank=0``, ``has_global_noise=False``, ``has_task_noise=True``), floor
    :data:`NOISE_VARIANCE_FLOOR` (GPyTorch's default would be ``1e-4``)."""
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(
        num_tasks=num_tasks,
        rank=0,
        has_global_noise=False,
        has_task_noise=True,
        noise_constraint=GreaterThan(NOISE_VARIANCE_FLOOR),
    )
    return lik.to(dtype)


class BatchedExactGP(gpytorch.models.ExactGP):
    """``n`` independent exact GPs in one GPyTorch model (``batch_shape=[n]``), zero mean, ARD SE kernel.

    Args:
        train_x: ``(N, D)`` inputs ``nu_i`` (shared by the ``n`` outputs; stored expanded to ``(n, N, D)``).
        train_y: ``(N, n)`` targets.
        likelihood: a :class:`~gpytorch.likelihoods.GaussianLikelihood` with ``batch_shape=[n]``; by default
            one from :func:`make_likelihood` (noise floor :data:`NOISE_VARIANCE_FLOOR`).

    ``model(x)`` in eval mode, for ``x`` ``(M, D)`` or ``(n, M, D)``, is the latent posterior of
    (mean_i)/(variance_i) with mean ``(n, M)``.
    """

    def __init__(
        self,
        train_x: Tensor,
        train_y: Tensor,
        likelihood: gpytorch.likelihoods.GaussianLikelihood | None = None,
    ):
        _check_training_data(train_x, train_y)
        n = train_y.shape[-1]
        num, dim = train_x.shape
        likelihood = likelihood if likelihood is not None else make_likelihood(n, dtype=train_x.dtype)
        super().__init__(
            train_x.expand(n, num, dim).contiguous(), train_y.transpose(0, 1).contiguous(), likelihood
        )
        self.num_outputs = n
        self.input_dim = dim
        batch = torch.Size([n])
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(
                ard_num_dims=dim, batch_shape=batch, lengthscale_constraint=GreaterThan(LENGTHSCALE_FLOOR)
            ),
            batch_shape=batch,
            outputscale_constraint=GreaterThan(SIGNAL_VARIANCE_FLOOR),
        )
        self.to(train_x)

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def set_hyperparameters(
        self, hyperparameters: GPHyperparameters, *, extra_noise: Tensor | None = None
    ) -> None:
        """Write ``hyperparameters`` into the modules (``extra_noise`` ``(n,)``, e.g. a Cholesky jitter, is
        added to the likelihood's noise variance)."""
        _check_sizes(hyperparameters, self)
        ref = self.train_inputs[0]
        kw = {"dtype": ref.dtype, "device": ref.device}
        noise = hyperparameters.noise_variance(**kw)
        if bool((noise < NOISE_VARIANCE_FLOOR).any()):
            raise ValueError(
                f"noise_std {list(hyperparameters.noise_std)} is below the likelihood's floor "
                f"sqrt(NOISE_VARIANCE_FLOOR) = {NOISE_VARIANCE_FLOOR**0.5:g}"
            )
        if extra_noise is not None:
            noise = noise + extra_noise.to(**kw)
        # GreaterThan is strict: a value within round-off of the floor is nudged up by 1e-6 relative
        # (GPyTorch's copy only; the exported posterior keeps the exact value).
        noise = noise.clamp_min(NOISE_VARIANCE_FLOOR * (1.0 + 1e-6))
        self.covar_module.outputscale = hyperparameters.signal_variance(**kw)
        self.covar_module.base_kernel.lengthscale = hyperparameters.lengthscale_tensor(**kw).unsqueeze(-2)
        self.likelihood.noise = noise.unsqueeze(-1)

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """GPyTorch's own latent predictive mean and variance, ``(M, n)`` each, under
        :func:`exact_gpytorch_settings` (for checks; the controller uses
        :class:`~isps_torch.gp.posterior.ExactPosterior`)."""
        self.eval()
        xb = x.reshape(-1, self.input_dim).to(self.train_inputs[0]).expand(self.num_outputs, -1, -1)
        with torch.no_grad(), exact_gpytorch_settings():
            post = self(xb)
            return post.mean.transpose(0, 1).contiguous(), post.variance.transpose(0, 1).contiguous()


class MultitaskExactGP(gpytorch.models.ExactGP):
    """The ICM GP in GPyTorch: ``MultitaskKernel(RBFKernel(ard_num_dims=D), num_tasks=n, rank=n)`` (``B`` is
    written exactly as ``W W^T + diag(v)``), zero mean, :func:`make_multitask_likelihood`.

    Args:
        train_x: ``(N, D)``.
        train_y: ``(N, n)``.
        likelihood: the likelihood (default :func:`make_multitask_likelihood`).
    """

    def __init__(self, train_x: Tensor, train_y: Tensor, likelihood=None):
        _check_training_data(train_x, train_y)
        n, dim = train_y.shape[-1], train_x.shape[-1]
        likelihood = (
            likelihood if likelihood is not None else make_multitask_likelihood(n, dtype=train_x.dtype)
        )
        super().__init__(train_x, train_y, likelihood)
        self.num_outputs, self.input_dim = n, dim
        self.mean_module = gpytorch.means.MultitaskMean(gpytorch.means.ZeroMean(), num_tasks=n)
        self.covar_module = gpytorch.kernels.MultitaskKernel(
            gpytorch.kernels.RBFKernel(
                ard_num_dims=dim, lengthscale_constraint=GreaterThan(LENGTHSCALE_FLOOR)
            ),
            num_tasks=n,
            rank=n,
        )
        self.to(train_x)

    def forward(self, x: Tensor) -> gpytorch.distributions.MultitaskMultivariateNormal:
        return gpytorch.distributions.MultitaskMultivariateNormal(self.mean_module(x), self.covar_module(x))

    def set_hyperparameters(self, hp: MultitaskHyperparameters, *, extra_noise: float = 0.0) -> None:
        """Write ``hp`` into the modules; ``B = W W^T + diag(v)`` with ``v = lambda_min(B)/2`` (or a tiny
        positive value when ``B`` is singular) and ``W = Q sqrt(Lambda - v)``; ``extra_noise`` (a Cholesky
        jitter) is added to every task noise."""
        _check_sizes(hp, self)
        ref = self.train_inputs[0]
        kw = {"dtype": ref.dtype, "device": ref.device}
        b = hp.task_covariance_tensor(**kw)
        lam, q = torch.linalg.eigh(b)
        v = max(0.5 * float(lam.min()), 1e-12 * float(b.diagonal().max()))
        w = q * (lam - v).clamp_min(0.0).sqrt().unsqueeze(0)
        task = self.covar_module.task_covar_module
        with torch.no_grad():
            task.covar_factor.copy_(w)
        task.var = torch.full((self.num_outputs,), v, **kw)
        self.covar_module.data_covar_module.lengthscale = hp.lengthscale_tensor(**kw).unsqueeze(0)
        noise = hp.noise_variance(**kw) + float(extra_noise)
        self.likelihood.task_noises = noise.clamp_min(NOISE_VARIANCE_FLOOR * (1.0 + 1e-6))

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """GPyTorch's latent prediction under :func:`exact_gpytorch_settings`: ``mean`` ``(M, n)``,
        ``variance`` ``(M, n)`` and the per-point covariance ``(M, n, n)`` (from the full
        :class:`~gpytorch.distributions.MultitaskMultivariateNormal`)."""
        self.eval()
        xf = x.reshape(-1, self.input_dim).to(self.train_inputs[0])
        with torch.no_grad(), exact_gpytorch_settings():
            post = self(xf)
            n, m = self.num_outputs, xf.shape[0]
            full = post.covariance_matrix  # interleaved: index m * n + j
            idx = torch.arange(m, device=xf.device)
            blocks = full.reshape(m, n, m, n)[idx, :, idx, :]
            return post.mean, post.variance, blocks
