"""The exact log marginal likelihoods of both GP kinds, and the objectives that L-BFGS-B minimises.

Independent kind, per output ``j`` of subsystem ``i`` (the objective separates over ``j``):

.. math::
    \\log p(y_j \\mid X, \\theta_j) = -\\tfrac12 y_j^\\top (K_j + \\rho_{f,j}^2 I)^{-1} y_j
        - \\sum_k \\log L_{j,kk} - \\tfrac N2 \\log 2\\pi,\\qquad L_j L_j^\\top = K_j + \\rho_{f,j}^2 I;

multitask (ICM) kind, jointly over the stacked targets ``vec(y)`` with ``A = B ⊗ K + diag(rho_f^2) ⊗ I``:
``log p(vec y) = -vec(y)^T A^{-1} vec(y) / 2 - sum log diag L - nN log(2 pi) / 2``, ``L L^T = A``.

Always by an exact float64 Cholesky (never CG/Lanczos, whatever ``N``), a jitter only where it fails. The
objectives (:class:`_Objective`, :class:`_MultitaskObjective`) map the log-parameter vector ``theta`` of
:mod:`isps_torch.gp.search` to ``(-mll / size, gradient)`` for ``scipy.optimize.minimize``, with gradients
from torch autograd.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ._checks import prepare_training_data
from .hyperparameters import GPHyperparameters, MultitaskHyperparameters
from .linalg import RELATIVE_JITTERS, joint_matrix, robust_cholesky, se_kernel, se_kernel_train, stack_targets

__all__ = ["log_marginal_likelihood", "multitask_log_marginal_likelihood"]

_LOG_2PI = math.log(2.0 * math.pi)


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
    (float64 Cholesky, jitter only if it fails).

    Args:
        train_x: inputs ``(N, D)``.
        train_y: targets ``(N, n)``.
        hyperparameters: the :class:`~isps_torch.gp.GPHyperparameters` of the ``n`` outputs.
        relative_jitters: the jitters tried in turn when the Cholesky factorization fails.

    Returns:
        One value per output.
    """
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


def _correlation(a: Tensor, n: int, rank: int) -> Tensor:
    """``C = U U^T + diag(1 - ||u_j||^2)`` with ``u_j = a_j / sqrt(1 + ||a_j||^2)``: a correlation matrix
    (unit diagonal, positive definite) for any ``a`` ``(n * rank,)``; ``a = 0`` gives ``C = I``."""
    a = a.reshape(n, rank)
    sq = (a * a).sum(-1)
    u = a / torch.sqrt(1.0 + sq).unsqueeze(-1)
    return u @ u.T + torch.diag_embed(1.0 / (1.0 + sq))


def _task_covariance(log_signal: Tensor, a: Tensor, n: int, rank: int) -> Tensor:
    """``B = S C S``, ``S = diag(sigma_k)``."""
    s = torch.exp(log_signal)
    return s[:, None] * _correlation(a, n, rank) * s[None, :]


class _MultitaskObjective:
    """``theta -> (-mll / (nN), gradient)`` of the joint ICM marginal likelihood for scipy.

    ``theta = (log sigma_{k,1..n}, log l_1..l_D, a (n * rank)[, log rho_{f,1..n}])``; ``B = S C(a) S``
    (:func:`_correlation`). ``log p(y) = -y^T A^{-1} y / 2 - sum log diag L - nN log(2 pi) / 2``, ``L L^T = A``.
    """

    def __init__(self, train_x: Tensor, train_y: Tensor, rank: int, noise_var: float | None, jitters):
        self.x = train_x
        self.n, self.rank = train_y.shape[1], rank
        self.y = stack_targets(train_y).reshape(1, -1, 1)
        self.center = train_x.mean(0)
        self.dim = train_x.shape[1]
        self.noise_var = (
            None
            if noise_var is None
            else torch.full((self.n,), noise_var, dtype=train_x.dtype, device=train_x.device)
        )
        self.jitters = jitters
        self.evaluations = 0
        self.max_jitter = 0.0

    def unpack(self, theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(B, l, rho_f^2)`` from ``theta``."""
        n, d, r = self.n, self.dim, self.rank
        b = _task_covariance(theta[:n], theta[n + d : n + d + n * r], n, r)
        ls = torch.exp(theta[n : n + d])
        nv = torch.exp(2.0 * theta[n + d + n * r :]) if self.noise_var is None else self.noise_var
        return b, ls, nv

    def log_marginal_likelihood(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        b, ls, nv = self.unpack(theta)
        one = torch.ones(1, dtype=self.x.dtype, device=self.x.device)
        k = se_kernel(self.x, self.x, ls.unsqueeze(0), one, self.center)[0]
        a = joint_matrix(k, b, nv).unsqueeze(0)
        L, jitter = robust_cholesky(a, relative_jitters=self.jitters)
        alpha = torch.cholesky_solve(self.y, L)
        quad = (self.y * alpha).sum()
        logdet = torch.log(L.diagonal(dim1=-2, dim2=-1)).sum()
        total = self.y.shape[1]
        return -0.5 * quad - logdet - 0.5 * total * math.log(2.0 * math.pi), jitter[0]

    def __call__(self, theta_np: np.ndarray) -> tuple[float, np.ndarray]:
        """Value and gradient of ``-mll / (nN)``. The gradient is ``(1/2) <A^{-1} - alpha alpha^T, dA>``
        (the standard identity), taken by autograd through the cheap surrogate
        ``(1/2) [sum_{ts} B_ts <W_ts, K> + sum_t rho_t^2 tr W_tt]`` with ``W`` fixed: about three times
        faster than autograd through the ``nN x nN`` Cholesky, the same numbers to round-off."""
        self.evaluations += 1
        kw = {"dtype": self.x.dtype, "device": self.x.device}
        theta = torch.tensor(theta_np, **kw, requires_grad=True)
        n, num = self.n, self.x.shape[0]
        total = n * num
        one = torch.ones(1, **kw)
        with torch.no_grad():
            b, ls, nv = self.unpack(theta)
            k = se_kernel(self.x, self.x, ls.unsqueeze(0), one, self.center)[0]
            L, jitter = robust_cholesky(joint_matrix(k, b, nv).unsqueeze(0), relative_jitters=self.jitters)
            alpha = torch.cholesky_solve(self.y, L)[0]  # (nN, 1)
            mll = -0.5 * (self.y[0] * alpha).sum() - torch.log(L.diagonal(dim1=-2, dim2=-1)).sum()
            mll = mll - 0.5 * total * math.log(2.0 * math.pi)
            w = torch.cholesky_solve(torch.eye(total, **kw), L)[0] - alpha @ alpha.T  # A^{-1} - alpha alpha^T
            w4 = w.reshape(n, num, n, num)
            w_trace = w4.diagonal(dim1=0, dim2=2).diagonal(dim1=0, dim2=1).sum(-1)  # (n,): tr W_tt
        b, ls, nv = self.unpack(theta)
        k = se_kernel(self.x, self.x, ls.unsqueeze(0), one, self.center)[0]
        surrogate = 0.5 * ((b * torch.einsum("tisj,ij->ts", w4, k)).sum() + (nv * w_trace).sum())
        (grad,) = torch.autograd.grad(surrogate / total, theta)
        self.max_jitter = max(self.max_jitter, float(jitter[0]))
        value = float(-mll / total)
        grad_np = grad.detach().cpu().numpy().astype(np.float64)
        if not (math.isfinite(value) and np.isfinite(grad_np).all()):
            raise FloatingPointError(
                f"non-finite marginal likelihood or gradient at theta={theta_np.tolist()}"
            )
        return value, grad_np


def multitask_log_marginal_likelihood(
    train_x: Tensor,
    train_y: Tensor,
    hyperparameters: MultitaskHyperparameters,
    *,
    relative_jitters: Sequence[float] = RELATIVE_JITTERS,
) -> float:
    """The exact joint log marginal likelihood ``log p(vec y | X, B, l, rho_f)`` (float64 Cholesky of ``A``)."""
    train_x, train_y = prepare_training_data(train_x, train_y)
    kw = {"dtype": train_x.dtype, "device": train_x.device}
    with torch.no_grad():
        k = se_kernel_train(
            train_x, hyperparameters.lengthscale_tensor(**kw).unsqueeze(0), torch.ones(1, **kw)
        )[0]
        a = joint_matrix(
            k, hyperparameters.task_covariance_tensor(**kw), hyperparameters.noise_variance(**kw)
        )
        L, _ = robust_cholesky(a.unsqueeze(0), relative_jitters=tuple(relative_jitters))
        y = stack_targets(train_y).reshape(1, -1, 1)
        alpha = torch.cholesky_solve(y, L)
        mll = -0.5 * (y * alpha).sum() - torch.log(L.diagonal(dim1=-2, dim2=-1)).sum()
        mll = mll - 0.5 * y.shape[1] * math.log(2.0 * math.pi)
    return float(mll)
