"""The exported exact posterior: ``mu_i`` and ``rho_i`` of paper eqs (mean_i), (variance_i) as plain torch
ops.

.. math::
    \\mu_{i,j}(x) = \\bar k_{i,j}(x)^\\top (K_{i,j} + \\rho_f^2 I)^{-1} y_{i,j} = \\bar k_{i,j}(x)^\\top
    \\alpha_j, \\qquad
    \\rho_{i,j}^2(x) = k_{i,j}(x, x) - \\bar k_{i,j}(x)^\\top (K_{i,j} + \\rho_f^2 I)^{-1} \\bar k_{i,j}(x).

GPyTorch's prediction goes through linear_operator's custom ``autograd.Function`` s, which ``torch.func``
cannot transform (SPEC §12). :class:`ExactPosterior` holds ``alpha`` and the Cholesky factor as buffers and
evaluates the formulas with ordinary differentiable torch ops, so autograd and ``torch.func`` (``jvp``,
``jacrev``, ``hessian``, ``vmap``) differentiate it to any order. Moving it with ``.to(device)`` moves every
buffer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ._linalg import RELATIVE_JITTERS, robust_cholesky, se_kernel
from .model import BatchedExactGP, GPHyperparameters

try:  # private but stable: lets the negative-variance counter skip tensors traced by torch.func
    from torch._C._functorch import is_functorch_wrapped_tensor as _is_wrapped
except ImportError:  # pragma: no cover - older/newer torch

    def _is_wrapped(t: Tensor) -> bool:
        return False


class ExactPosterior(torch.nn.Module):
    """The exact GP posterior of one subsystem, ``n`` outputs, as a differentiable torch module.

    Buffers: ``train_x`` ``(N, D)``; ``alpha`` ``(n, N)`` ``= (K + rho_f^2 I)^{-1} y``; ``cholesky``
    ``(n, N, N)``, the lower Cholesky factor of ``K + (rho_f^2 + jitter) I``; ``lengthscales`` ``(n, D)``;
    ``signal_variance`` ``(n,)`` (``sigma_k^2``); ``noise_variance`` ``(n,)`` (``rho_f^2``); ``jitter``
    ``(n,)`` (0 unless the plain Cholesky failed; then ``alpha`` and the variance use
    ``K + (rho_f^2 + jitter) I``).

    Args:
        train_x, alpha, cholesky, lengthscales, signal_variance, noise_variance, jitter: the buffers above.
            Build one with :meth:`from_data` or :meth:`from_gpytorch` rather than by hand.

    Attributes:
        negative_variance_count: how many variance entries came out negative from round-off and were clamped
            to 0 (not counted inside ``torch.func`` transforms, nor when ``count_negative`` is False).

    Example:
        >>> import torch
        >>> from isps_torch.gp import ExactPosterior, GPHyperparameters
        >>> x = torch.rand(20, 2, dtype=torch.float64); y = torch.sin(x).sum(-1, keepdim=True)
        >>> hp = GPHyperparameters(signal_std=(1.0,), lengthscales=((0.5, 0.5),), noise_std=(0.01,))
        >>> post = ExactPosterior.from_data(x, y, hp)
        >>> post.mean(x[:3]).shape, post.variance(torch.rand(4, 5, 2, dtype=torch.float64)).shape
        (torch.Size([3, 1]), torch.Size([4, 5, 1]))
    """

    train_x: Tensor
    alpha: Tensor
    cholesky: Tensor
    lengthscales: Tensor
    signal_variance: Tensor
    noise_variance: Tensor
    jitter: Tensor

    def __init__(
        self,
        train_x: Tensor,
        alpha: Tensor,
        cholesky: Tensor,
        lengthscales: Tensor,
        signal_variance: Tensor,
        noise_variance: Tensor,
        jitter: Tensor | None = None,
    ) -> None:
        super().__init__()
        num, dim = train_x.shape
        n = alpha.shape[0]
        expected = {
            "alpha": (alpha, (n, num)),
            "cholesky": (cholesky, (n, num, num)),
            "lengthscales": (lengthscales, (n, dim)),
            "signal_variance": (signal_variance, (n,)),
            "noise_variance": (noise_variance, (n,)),
        }
        if jitter is None:
            jitter = torch.zeros_like(signal_variance)
        expected["jitter"] = (jitter, (n,))
        for name, (t, shape) in expected.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"ExactPosterior.{name} must have shape {shape}, got {tuple(t.shape)}")
        dtype = train_x.dtype
        self.register_buffer("train_x", train_x.detach().clone())
        self.register_buffer("alpha", alpha.detach().to(dtype).clone())
        self.register_buffer("cholesky", cholesky.detach().to(dtype).clone())
        self.register_buffer("lengthscales", lengthscales.detach().to(dtype).clone())
        self.register_buffer("signal_variance", signal_variance.detach().to(dtype).clone())
        self.register_buffer("noise_variance", noise_variance.detach().to(dtype).clone())
        self.register_buffer("jitter", jitter.detach().to(dtype).clone())
        # Derived, not saved: centring keeps the GEMM form of the squared distance precise.
        center = self.train_x.mean(0) if num > 0 else torch.zeros(dim, dtype=dtype)
        self.register_buffer("center", center, persistent=False)
        self.negative_variance_count = 0
        self.count_negative = True

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_data(
        cls,
        train_x: Tensor,
        train_y: Tensor,
        hyperparameters: GPHyperparameters,
        *,
        relative_jitters: Sequence[float] = RELATIVE_JITTERS,
    ) -> ExactPosterior:
        """Posterior of the GP with ``hyperparameters`` given data ``train_x`` ``(N, D)``, ``train_y``
        ``(N, n)``.

        Cholesky of ``K + rho_f^2 I`` in the inputs' dtype (float64 by default); a jitter is added only if
        that fails (``relative_jitters`` times the mean diagonal, tried in order; ``()`` forbids any) and is
        recorded in :attr:`jitter`.

        Raises:
            CholeskyError: when no allowed jitter makes ``K + rho_f^2 I`` numerically positive definite.
        """
        if train_y.dim() == 1:
            train_y = train_y.unsqueeze(-1)
        kw = {"dtype": train_x.dtype, "device": train_x.device}
        ls = hyperparameters.lengthscale_tensor(**kw)
        sv = hyperparameters.signal_variance(**kw)
        nv = hyperparameters.noise_variance(**kw)
        if ls.shape != (train_y.shape[-1], train_x.shape[-1]):
            raise ValueError(
                f"hyperparameters are for n={hyperparameters.num_outputs}, D={hyperparameters.input_dim}; "
                f"the data have n={train_y.shape[-1]}, D={train_x.shape[-1]}"
            )
        center = train_x.mean(0)
        with torch.no_grad():
            k = se_kernel(train_x, train_x, ls, sv, center)
            eye = torch.eye(train_x.shape[0], **kw)
            L, jitter = robust_cholesky(k + nv[:, None, None] * eye, relative_jitters=tuple(relative_jitters))
            y = train_y.transpose(0, 1).unsqueeze(-1).to(train_x.dtype)  # (n, N, 1)
            alpha = torch.cholesky_solve(y, L).squeeze(-1)
        return cls(train_x, alpha, L, ls, sv, nv, jitter)

    @classmethod
    def from_gpytorch(cls, model: BatchedExactGP) -> ExactPosterior:
        """Export the posterior of a trained :class:`~isps_torch.gp.model.BatchedExactGP` (its current
        hyperparameters and training data; the likelihood's noise is taken as ``rho_f^2``)."""
        train_x = model.train_inputs[0][0]
        train_y = model.train_targets.transpose(0, 1)
        with torch.no_grad():
            hp = GPHyperparameters(
                signal_std=model.covar_module.outputscale.sqrt().tolist(),
                lengthscales=model.covar_module.base_kernel.lengthscale.squeeze(-2).tolist(),
                noise_std=model.likelihood.noise.squeeze(-1).sqrt().tolist(),
            )
        return cls.from_data(train_x, train_y, hp)

    # ------------------------------------------------------------------ sizes
    @property
    def num_outputs(self) -> int:
        """``n``."""
        return self.alpha.shape[0]

    @property
    def input_dim(self) -> int:
        """``D``."""
        return self.train_x.shape[-1]

    @property
    def num_train(self) -> int:
        """``N``."""
        return self.train_x.shape[0]

    # ------------------------------------------------------------------ evaluation
    def _flatten(self, x: Tensor) -> tuple[Tensor, torch.Size]:
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"expected inputs nu of shape (..., {self.input_dim}), got {tuple(x.shape)}")
        batch = x.shape[:-1]
        return x.to(self.train_x.dtype).reshape(-1, self.input_dim), batch

    def cross_covariance(self, x: Tensor) -> Tensor:
        """``k_bar`` for every output: ``k_j(x_m, X_k)``, ``(n, M, N)`` for ``x`` ``(M, D)``."""
        return se_kernel(x, self.train_x, self.lengthscales, self.signal_variance, self.center)

    def mean(self, x: Tensor) -> Tensor:
        """``mu_i(x)`` (eq. (mean_i)) for ``x`` ``(..., D)``, returning ``(..., n)``; differentiable to any
        order."""
        xf, batch = self._flatten(x)
        k = self.cross_covariance(xf)  # (n, M, N)
        mu = (k @ self.alpha.unsqueeze(-1)).squeeze(-1)  # (n, M)
        return mu.transpose(0, 1).reshape(*batch, self.num_outputs)

    def variance(self, x: Tensor) -> Tensor:
        """``rho_i^2(x)`` (eq. (variance_i)) for ``x`` ``(..., D)``, returning ``(..., n)``.

        Computed as ``sigma_k^2 - ||L^{-1} k_bar||^2`` with the stored Cholesky factor; negative round-off is
        clamped to 0 and counted in :attr:`negative_variance_count`.
        """
        xf, batch = self._flatten(x)
        k = self.cross_covariance(xf)  # (n, M, N)
        v = torch.linalg.solve_triangular(self.cholesky, k.transpose(-1, -2), upper=False)  # (n, N, M)
        var = self.signal_variance.unsqueeze(-1) - (v * v).sum(-2)  # (n, M)
        if self.count_negative and not _is_wrapped(var):
            self.negative_variance_count += int((var < 0).sum())
        var = var.clamp_min(0.0)
        return var.transpose(0, 1).reshape(*batch, self.num_outputs)

    def std(self, x: Tensor) -> Tensor:
        """``rho_i(x)``, the posterior std ``(..., n)`` (the square root of :meth:`variance`)."""
        return self.variance(x).sqrt()

    def forward(self, x: Tensor) -> Tensor:
        """Same as :meth:`mean`: the module is the drift model ``mu_i`` the controller uses."""
        return self.mean(x)

    def reset_negative_variance_count(self) -> None:
        self.negative_variance_count = 0

    def hyperparameters(self) -> GPHyperparameters:
        """The hyperparameters held in the buffers (noise without the jitter)."""
        return GPHyperparameters(
            signal_std=self.signal_variance.sqrt().tolist(),
            lengthscales=self.lengthscales.tolist(),
            noise_std=self.noise_variance.sqrt().tolist(),
        )

    def extra_repr(self) -> str:
        return f"n={self.num_outputs}, D={self.input_dim}, N={self.num_train}, jitter={self.jitter.tolist()}"
