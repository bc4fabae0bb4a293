"""Correlated outputs: the multitask exact GP of one unknown subsystem (intrinsic coregionalization model).

Beside the ``n`` independent outputs of :class:`~isps_torch.gp.model.BatchedExactGP` (SPEC §5), the ``n``
outputs ``f_{i,1..n}`` of a vector drift may share what they learn: the ICM prior

.. math::
    \\operatorname{cov}\\big(f_{i,j}(x), f_{i,t}(x')\\big) = B_{jt}\\, k(x, x'),\\qquad
    k(x, x') = \\exp\\Big(-\\sum_{d=1}^{D}\\frac{(x_d - x'_d)^2}{2 l_d^2}\\Big),

one ARD SE kernel ``k`` shared by all outputs and a task covariance ``B`` (``n x n``, symmetric positive
semi-definite, ``B_jj = sigma_{k,j}^2`` the prior variance of output ``j``). The measurement model is that of
Assumption 3.3 (SPEC §4): ``y_{i,j} = f_{i,j}(nu_i) + w_j`` with independent ``w_j ~ N(0, rho_{f,j}^2)``, so
the noise covariance of the stacked targets is ``Sigma = diag(rho_f^2) ⊗ I_N``: per-output noise only, no
global noise and no inter-task noise correlation. In GPyTorch that is
``MultitaskKernel(RBFKernel(ard_num_dims=D), num_tasks=n, rank=r)`` with
``MultitaskGaussianLikelihood(num_tasks=n, rank=0, has_global_noise=False, has_task_noise=True)`` and the
noise floor :data:`~isps_torch.gp.model.NOISE_VARIANCE_FLOOR` (not GPyTorch's default ``1e-4``, SPEC §12).

Posterior (stacked task-major, ``A = B ⊗ K + Sigma`` ``(nN x nN)``, ``alpha = A^{-1} vec(y)`` reshaped
``(n, N)``):

.. math::
    \\mu_j(x) = \\sum_t B_{jt}\\, k(x, X)\\,\\alpha_t = k(x, X)\\,\\beta_j,\\quad \\beta = B\\alpha,\\qquad
    \\rho_j^2(x) = B_{jj} - c_j(x)^\\top A^{-1} c_j(x),\\quad c_j(x) = B_{:,j} \\otimes k(X, x).

``mu_j`` has exactly the form of an independent SE posterior mean with the shared kernel, unit signal
variance and weights ``beta_j``, so :class:`MultitaskPosterior` evaluates it with the same
:class:`~isps_torch.gp.posterior.SEKernelMean` as :class:`~isps_torch.gp.ExactPosterior`: the cached GEMM
fast path and the closed-form jets (``mean_jet``, ``mean_jet_partial``) of the controller's Taylor path serve
the multitask mean unchanged, at the cost of the independent model. Everything is an exact float64 Cholesky
of ``A`` (jitter only where it fails, recorded), never CG/Lanczos.

What it can gain: with every output observed at every input (isotopic data, as the data sources of SPEC §4
produce) and the same noise for all outputs, ``B = Q Lambda Q^T`` decouples the posterior into independent GPs of
the rotated outputs ``Q^T y`` with the shared kernel (tested), and the transfer between outputs vanishes with the
noise (Bonilla, Chai & Williams, *Multi-task Gaussian process prediction*, NIPS 2007); the gain is then through
the shared hyperparameters only (README, "Correlated outputs").

For ``n = 1`` both kinds are the same model: :func:`fit_multitask_gp` says so (:class:`MultitaskWarning`)
and returns the independent :class:`~isps_torch.gp.DriftGP`.

Bounds: ``rho_bar`` (:func:`~isps_torch.bounds.max_posterior_std`), the Monte Carlo bound and its inverse
apply unchanged (they need ``rho_j(x)`` and ``mu``). The RKHS bound (Lemma 3.2) and the deterministic bound
(Lemmas 3.4–3.5) are stated for a scalar kernel per output; they are not generalised here
(:data:`UNAVAILABLE_BOUNDS_NOTE`).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar

import gpytorch
import numpy as np
import torch
from gpytorch.constraints import GreaterThan
from torch import Tensor

from .._progress import progress_bar as tqdm
from ._checks import prepare_training_data
from ._linalg import (
    RELATIVE_JITTERS,
    CholeskyError,
    refined_cholesky_solve,
    robust_cholesky,
    se_kernel,
    se_kernel_train,
)
from .drift import _MULTITASK_FILE_FORMAT, DriftGP, _DriftGPBase
from .fit import _box, _check_fit_options, _run_restart, fit_gp
from .model import (
    LENGTHSCALE_FLOOR,
    NOISE_VARIANCE_FLOOR,
    GPHyperparameters,
    exact_gpytorch_settings,
)
from .posterior import SEKernelMean, _is_wrapped
from .results import FitResult, ModelFittingError, RestartRecord

#: The values of ``gp.kind``.
GP_KINDS = ("independent", "multitask")
#: ``format`` tag of a saved :class:`MultitaskDriftGP` (``DriftGP.load`` dispatches on it).
MULTITASK_FILE_FORMAT = _MULTITASK_FILE_FORMAT
MULTITASK_FILE_VERSION = 1
#: Bound of each entry of the correlation factor parameters ``a`` (``||u_j|| <= 100/sqrt(1 + 100^2)``: the
#: fitted correlation matrix keeps at least ``1e-4`` of each output's variance on its own).
_FACTOR_BOUND = 100.0
#: Why the RKHS and deterministic bounds are not reported for ``gp.kind = multitask`` (written to metrics.json).
UNAVAILABLE_BOUNDS_NOTE = (
    "not available for gp.kind = multitask: Lemma 3.2 (RKHS, via the information gain of a scalar kernel) and "
    "Lemmas 3.4-3.5 (deterministic, via y^T (K + sigma^2 I)^{-1} y and the kernel-gradient sup of one output) "
    "are stated for one scalar kernel per output; for the ICM kernel B ⊗ k they would need the vector-valued "
    "RKHS of that kernel (its norm couples the outputs through B^{-1}), which is not derived here, so no number "
    "is reported rather than a wrong one. rho_bar, the Monte Carlo bound and its inverse are unchanged."
)


class MultitaskWarning(UserWarning):
    """A multitask request that is served otherwise (``n = 1``: the multitask GP is the independent one)."""


# ====================================================================== hyperparameters
@dataclass(frozen=True)
class MultitaskHyperparameters:
    """Hyperparameters of the ICM GP of one subsystem: ``B ⊗ k`` with one shared ARD SE kernel.

    Args:
        task_covariance: ``B``, ``n`` rows of ``n`` numbers: symmetric (to ``1e-12`` relative) positive
            semi-definite with a positive diagonal; ``B_jj = sigma_{k,j}^2`` is output ``j``'s prior variance.
        lengthscales: ``(l_1, ..., l_D)``, shared by all outputs.
        noise_std: ``(rho_{f,1}, ..., rho_{f,n})``, the independent measurement-noise std of each output.
        task_rank: the rank ``r`` of the correlation factor it was fitted with (informational; ``None``: given).

    Example:
        >>> hp = MultitaskHyperparameters(task_covariance=((4.0, 1.0), (1.0, 1.0)), lengthscales=(0.5, 2.0),
        ...                               noise_std=(0.01, 0.01))
        >>> hp.signal_std, round(float(hp.task_correlation()[0, 1]), 3)
        ((2.0, 1.0), 0.5)
    """

    task_covariance: tuple[tuple[float, ...], ...]
    lengthscales: tuple[float, ...]
    noise_std: tuple[float, ...]
    task_rank: int | None = None

    def __post_init__(self) -> None:
        b = self.task_covariance
        if isinstance(b, Tensor):
            b = b.detach().cpu().tolist()
        try:
            rows = [tuple(float(v) for v in row) for row in b]
        except TypeError as exc:
            raise ValueError(
                f"MultitaskHyperparameters.task_covariance must be n rows of n numbers, got {b!r}"
            ) from exc
        n = len(rows)
        if n == 0 or any(len(r) != n for r in rows):
            raise ValueError(
                f"MultitaskHyperparameters.task_covariance must be square (n x n), got row lengths "
                f"{[len(r) for r in rows]}"
            )
        arr = np.array(rows, dtype=np.float64)
        if not np.isfinite(arr).all():
            raise ValueError("MultitaskHyperparameters.task_covariance has non-finite entries")
        scale = float(np.abs(arr).max())
        if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * scale):
            raise ValueError("MultitaskHyperparameters.task_covariance must be symmetric")
        arr = 0.5 * (arr + arr.T)
        diag = np.diag(arr)
        if not (diag > 0).all():
            raise ValueError(
                f"MultitaskHyperparameters.task_covariance must have a positive diagonal (prior variances), "
                f"got {diag.tolist()}"
            )
        lam_min = float(np.linalg.eigvalsh(arr).min())
        if lam_min < -1e-10 * float(diag.max()):
            raise ValueError(
                f"MultitaskHyperparameters.task_covariance must be positive semi-definite (smallest "
                f"eigenvalue {lam_min:.3g})"
            )
        ls = _positive_tuple(self.lengthscales, "lengthscales")
        noise = _positive_tuple(self.noise_std, "noise_std")
        if len(noise) == 1 and n > 1:
            noise = noise * n
        if len(noise) != n:
            raise ValueError(
                f"MultitaskHyperparameters.noise_std must have n = {n} entries, got {len(noise)}"
            )
        if self.task_rank is not None and not (1 <= int(self.task_rank) <= n):
            raise ValueError(f"MultitaskHyperparameters.task_rank must be in [1, {n}], got {self.task_rank}")
        object.__setattr__(self, "task_covariance", tuple(tuple(float(v) for v in r) for r in arr))
        object.__setattr__(self, "lengthscales", ls)
        object.__setattr__(self, "noise_std", noise)
        object.__setattr__(self, "task_rank", None if self.task_rank is None else int(self.task_rank))

    # ------------------------------------------------------------------ sizes
    @property
    def num_outputs(self) -> int:
        """``n``."""
        return len(self.task_covariance)

    @property
    def input_dim(self) -> int:
        """``D``."""
        return len(self.lengthscales)

    @property
    def signal_std(self) -> tuple[float, ...]:
        """``sqrt(B_jj)``: each output's prior std."""
        return tuple(math.sqrt(self.task_covariance[j][j]) for j in range(self.num_outputs))

    # ------------------------------------------------------------------ tensors
    def task_covariance_tensor(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``B`` ``(n, n)``."""
        return torch.tensor(self.task_covariance, dtype=dtype, device=device)

    def task_correlation(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``C = S^{-1} B S^{-1}``, ``S = diag(sqrt(B_jj))``: the prior correlation of the outputs."""
        b = self.task_covariance_tensor(dtype, device)
        s = b.diagonal().sqrt()
        return b / (s[:, None] * s[None, :])

    def lengthscale_tensor(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``l`` ``(D,)``."""
        return torch.tensor(self.lengthscales, dtype=dtype, device=device)

    def noise_variance(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``rho_f^2`` ``(n,)``."""
        return torch.tensor(self.noise_std, dtype=dtype, device=device) ** 2

    def marginal(self) -> GPHyperparameters:
        """Each output's marginal GP as :class:`GPHyperparameters` (``sigma_k = sqrt(B_jj)``, the shared
        lengthscales in every row): the independent model that ignores the correlations (``n = 1``: the same
        model)."""
        return GPHyperparameters(self.signal_std, (self.lengthscales,) * self.num_outputs, self.noise_std)

    @classmethod
    def from_independent(cls, hp: GPHyperparameters) -> MultitaskHyperparameters:
        """``B = diag(sigma_k^2)``: the multitask form of independent outputs (needs shared lengthscales)."""
        rows = {tuple(r) for r in hp.lengthscales}
        if len(rows) != 1:
            raise ValueError(
                "a multitask GP shares one kernel between its outputs: the independent hyperparameters have "
                f"different lengthscales per output {list(hp.lengthscales)}"
            )
        n = hp.num_outputs
        b = [[hp.signal_std[j] ** 2 if j == t else 0.0 for t in range(n)] for j in range(n)]
        return cls(task_covariance=b, lengthscales=hp.lengthscales[0], noise_std=hp.noise_std)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain lists and numbers (JSON/YAML friendly); ``from_dict(to_dict())`` round-trips exactly."""
        return {
            "task_covariance": [list(r) for r in self.task_covariance],
            "lengthscales": list(self.lengthscales),
            "noise_std": list(self.noise_std),
            "task_rank": self.task_rank,
            "signal_std": list(self.signal_std),  # derived (sqrt of the diagonal of B), for reading only
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MultitaskHyperparameters:
        """Build from a mapping with ``task_covariance``, ``lengthscales``, ``noise_std`` (``task_rank``,
        ``signal_std`` optional; a given ``signal_std`` must match ``sqrt(diag B)``)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"multitask GP hyperparameters must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"task_covariance", "lengthscales", "noise_std", "task_rank", "signal_std"}
        if unknown:
            raise ValueError(f"unknown multitask GP hyperparameter key(s) {sorted(unknown)}")
        missing = [k for k in ("task_covariance", "lengthscales", "noise_std") if k not in data]
        if missing:
            raise ValueError(f"multitask GP hyperparameters: missing {missing}")
        hp = cls(
            task_covariance=data["task_covariance"],
            lengthscales=data["lengthscales"],
            noise_std=data["noise_std"],
            task_rank=data.get("task_rank"),
        )
        given = data.get("signal_std")
        if given is not None and not np.allclose(np.asarray(given, dtype=float), hp.signal_std, rtol=1e-12):
            raise ValueError(
                "multitask GP hyperparameters: signal_std does not match sqrt(diag task_covariance)"
            )
        return hp


def _positive_tuple(value: Any, name: str) -> tuple[float, ...]:
    if isinstance(value, Tensor):
        value = value.detach().flatten().tolist()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value,)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"MultitaskHyperparameters.{name} must be a sequence of numbers, got {value!r}"
        ) from exc
    if not out:
        raise ValueError(f"MultitaskHyperparameters.{name} must not be empty")
    for k, v in enumerate(out):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"MultitaskHyperparameters.{name}[{k}] must be positive and finite, got {v}")
    return out


# ====================================================================== the joint matrix
def joint_matrix(k: Tensor, task_covariance: Tensor, noise_variance: Tensor) -> Tensor:
    """``A = B ⊗ K + diag(rho_f^2) ⊗ I_N`` ``(nN, nN)``, task-major (index ``t N + k``); ``k`` ``(N, N)``."""
    num = k.shape[-1]
    a = torch.kron(task_covariance, k)
    return a + torch.diag_embed(noise_variance.repeat_interleave(num))


def _stack_targets(train_y: Tensor) -> Tensor:
    """``(N, n) -> (nN,)`` task-major: ``vec(y) = [y_{:,1}; ...; y_{:,n}]``."""
    return train_y.transpose(0, 1).reshape(-1)


# ====================================================================== the exported posterior
class MultitaskPosterior(torch.nn.Module):
    """The exact ICM posterior of one subsystem as a differentiable torch module (no GPyTorch at evaluation).

    Buffers: ``train_x`` ``(N, D)``; ``lengthscales`` ``(D,)``; ``task_covariance`` ``B`` ``(n, n)``;
    ``noise_variance`` ``rho_f^2`` ``(n,)``; ``jitter`` ``()`` (0 unless the plain Cholesky failed; then ``A``
    is ``B ⊗ K + Sigma + jitter I``); ``alpha`` ``(n, N)`` ``= A^{-1} vec(y)``; ``joint_cholesky`` ``(nN, nN)``,
    the lower factor of ``A`` (named so that code written for the independent ``ExactPosterior.cholesky``
    ``(n, N, N)`` cannot take it by mistake).

    The mean ``mu_j(x) = k(x, X) (B alpha)_j`` is an :class:`~isps_torch.gp.posterior.SEKernelMean` (the fast
    cached GEMM path, the differentiable path, ``mean_jet``/``mean_jet_partial``); ``variance`` is the
    diagonal of the ``n x n`` posterior covariance (:meth:`covariance`), clamped at 0 with negative round-off
    counted in :attr:`negative_variance_count`. It has the interface of ``ExactPosterior`` that
    :func:`~isps_torch.bounds.max_posterior_std`, the Monte Carlo bound and the controller use (``train_x``,
    ``input_dim``, ``num_outputs``, ``mean``, ``variance``, ``std``, ``mean_jet``), but deliberately no
    ``signal_variance``/``cholesky``: the RKHS and deterministic bounds do not apply to it.

    Example:
        >>> import torch
        >>> x = torch.rand(30, 2, dtype=torch.float64)
        >>> y = torch.stack([torch.sin(3 * x[:, 0]), torch.sin(3 * x[:, 0]) + x[:, 1]], -1)
        >>> hp = MultitaskHyperparameters(((1.0, 0.8), (0.8, 1.0)), (0.5, 0.5), (0.01, 0.01))
        >>> post = MultitaskPosterior.from_data(x, y, hp)
        >>> post.mean(x[:4]).shape, post.variance(x[:4]).shape, post.covariance(x[:4]).shape
        (torch.Size([4, 2]), torch.Size([4, 2]), torch.Size([4, 2, 2]))
    """

    train_x: Tensor
    lengthscales: Tensor
    task_covariance: Tensor
    noise_variance: Tensor
    jitter: Tensor
    alpha: Tensor
    joint_cholesky: Tensor

    def __init__(
        self,
        train_x: Tensor,
        lengthscales: Tensor,
        task_covariance: Tensor,
        noise_variance: Tensor,
        alpha: Tensor,
        joint_cholesky: Tensor,
        jitter: Tensor | float = 0.0,
    ) -> None:
        super().__init__()
        num, dim = train_x.shape
        n = task_covariance.shape[0]
        jitter = torch.as_tensor(jitter, dtype=train_x.dtype).reshape(())
        expected = {
            "lengthscales": (lengthscales, (dim,)),
            "task_covariance": (task_covariance, (n, n)),
            "noise_variance": (noise_variance, (n,)),
            "alpha": (alpha, (n, num)),
            "joint_cholesky": (joint_cholesky, (n * num, n * num)),
        }
        for name, (t, shape) in expected.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"MultitaskPosterior.{name} must have shape {shape}, got {tuple(t.shape)}")
        dtype = train_x.dtype
        self.register_buffer("train_x", train_x.detach().clone())
        self.register_buffer("lengthscales", lengthscales.detach().to(dtype).clone())
        self.register_buffer("task_covariance", task_covariance.detach().to(dtype).clone())
        self.register_buffer("noise_variance", noise_variance.detach().to(dtype).clone())
        self.register_buffer("jitter", jitter.detach().to(dtype=dtype, device=train_x.device).clone())
        self.register_buffer("alpha", alpha.detach().to(dtype).clone())
        self.register_buffer("joint_cholesky", joint_cholesky.detach().to(dtype).clone())
        center = self.train_x.mean(0) if num > 0 else torch.zeros(dim, dtype=dtype)
        self.register_buffer("center", center, persistent=False)
        # mu_j = k(x, X) beta_j: an independent-form SE mean with the shared kernel and unit signal variance
        self.mean_model = SEKernelMean(
            self.train_x,
            self.task_covariance @ self.alpha,
            self.lengthscales.expand(n, dim),
            torch.ones(n, dtype=dtype, device=train_x.device),
        )
        self.negative_variance_count = 0
        self.count_negative = True

    # ------------------------------------------------------------------ constructor
    @classmethod
    def from_data(
        cls,
        train_x: Tensor,
        train_y: Tensor,
        hyperparameters: MultitaskHyperparameters,
        *,
        relative_jitters: Sequence[float] = RELATIVE_JITTERS,
    ) -> MultitaskPosterior:
        """Posterior of the ICM GP with ``hyperparameters`` given ``train_x`` ``(N, D)``, ``train_y`` ``(N, n)``.

        ``K`` from coordinate differences (:func:`~isps_torch.gp._linalg.se_kernel_train`), a float64 Cholesky
        of ``A = B ⊗ K + Sigma`` (a jitter ``r * mean(diag A)`` only if it fails, recorded), ``alpha`` refined
        iteratively (:func:`~isps_torch.gp._linalg.refined_cholesky_solve`).

        Raises:
            CholeskyError: when no allowed jitter makes ``A`` numerically positive definite.
            ValueError: hyperparameters of the wrong size.
        """
        if train_y.dim() == 1:
            train_y = train_y.unsqueeze(-1)
        n, dim = train_y.shape[-1], train_x.shape[-1]
        if hyperparameters.num_outputs != n or hyperparameters.input_dim != dim:
            raise ValueError(
                f"multitask hyperparameters are for n={hyperparameters.num_outputs}, "
                f"D={hyperparameters.input_dim}; the data have n={n}, D={dim}"
            )
        kw = {"dtype": train_x.dtype, "device": train_x.device}
        ls = hyperparameters.lengthscale_tensor(**kw)
        b = hyperparameters.task_covariance_tensor(**kw)
        nv = hyperparameters.noise_variance(**kw)
        with torch.no_grad():
            k = se_kernel_train(train_x, ls.unsqueeze(0), torch.ones(1, **kw))[0]
            a = joint_matrix(k, b, nv).unsqueeze(0)
            L, jitter = robust_cholesky(a, relative_jitters=tuple(relative_jitters))
            a = a + jitter[:, None, None] * torch.eye(a.shape[-1], **kw)  # the matrix L factorizes
            y = _stack_targets(train_y.to(train_x.dtype)).reshape(1, -1, 1)
            alpha = refined_cholesky_solve(a, L, y).reshape(n, -1)
        return cls(train_x, ls, b, nv, alpha, L[0], jitter[0])

    # ------------------------------------------------------------------ sizes
    @property
    def num_outputs(self) -> int:
        """``n``."""
        return self.task_covariance.shape[0]

    @property
    def input_dim(self) -> int:
        """``D``."""
        return self.train_x.shape[-1]

    @property
    def num_train(self) -> int:
        """``N``."""
        return self.train_x.shape[0]

    def mean_roundoff(self) -> Tensor:
        """``(n,)`` the float64 round-off scale of ``mu_j``: ``eps * sum_t |B_jt| ||alpha_t||_1`` (the terms of
        ``beta_j = sum_t B_jt alpha_t`` and of ``k(x, X) beta_j``; cf. ``ExactPosterior.mean_roundoff``)."""
        eps = torch.finfo(self.alpha.dtype).eps
        return eps * (self.task_covariance.abs() @ self.alpha.abs().sum(-1))

    # ------------------------------------------------------------------ the mean (the shared SE machinery)
    def mean(self, x: Tensor) -> Tensor:
        """``mu(x)`` ``(..., n)`` for ``x`` ``(..., D)``; differentiable to any order (fast path when no
        derivative can be wanted)."""
        return self.mean_model.mean(x)

    def forward(self, x: Tensor) -> Tensor:
        """Same as :meth:`mean`: the module is the drift model ``mu_i`` the controller uses."""
        return self.mean_model.mean(x)

    def mean_jet(self, derivatives: Sequence[Tensor]) -> list[Tensor]:
        """Closed-form derivatives of ``mu`` along a curve (:meth:`SEKernelMean.mean_jet`)."""
        return self.mean_model.mean_jet(derivatives)

    def mean_jet_partial(self, derivatives: Sequence[Tensor]):
        """See :meth:`SEKernelMean.mean_jet_partial`."""
        return self.mean_model.mean_jet_partial(derivatives)

    # ------------------------------------------------------------------ variance
    def _solved_cross(self, x: Tensor) -> tuple[Tensor, torch.Size]:
        """``V = L^{-1} [c_1(x), ..., c_n(x)]`` ``(nN, n, M)`` with ``c_j(x_m) = B_{:,j} ⊗ k(X, x_m)``."""
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"expected inputs nu of shape (..., {self.input_dim}), got {tuple(x.shape)}")
        batch = x.shape[:-1]
        xf = x.to(self.train_x.dtype).reshape(-1, self.input_dim)
        n, num, m = self.num_outputs, self.num_train, xf.shape[0]
        one = torch.ones(1, dtype=xf.dtype, device=xf.device)
        kt = se_kernel(self.train_x, xf, self.lengthscales.unsqueeze(0), one, self.center)[0]  # (N, M)
        c = self.task_covariance[:, None, :, None] * kt[None, :, None, :]  # (n_t, N, n_j, M)
        v = torch.linalg.solve_triangular(self.joint_cholesky, c.reshape(n * num, n * m), upper=False)
        return v.reshape(n * num, n, m), batch

    def covariance(self, x: Tensor) -> Tensor:
        """The ``n x n`` posterior covariance of ``f_i(x)`` at each point, ``(..., n, n)``:
        ``B - C(x)^T A^{-1} C(x)`` (not clamped)."""
        v, batch = self._solved_cross(x)
        cov = self.task_covariance.unsqueeze(0) - torch.einsum("kjm,ktm->mjt", v, v)
        return cov.reshape(*batch, self.num_outputs, self.num_outputs)

    def variance(self, x: Tensor) -> Tensor:
        """``rho_j^2(x)`` ``(..., n)``: the diagonal of :meth:`covariance`, ``B_jj - ||L^{-1} c_j(x)||^2``;
        negative round-off is clamped to 0 and counted in :attr:`negative_variance_count`."""
        v, batch = self._solved_cross(x)
        var = self.task_covariance.diagonal().unsqueeze(-1) - (v * v).sum(0)  # (n, M)
        if self.count_negative and not _is_wrapped(var):
            self.negative_variance_count += int((var < 0).sum())
        var = var.clamp_min(0.0)
        return var.transpose(0, 1).reshape(*batch, self.num_outputs)

    def std(self, x: Tensor) -> Tensor:
        """``rho_j(x)`` ``(..., n)``."""
        return self.variance(x).sqrt()

    def reset_negative_variance_count(self) -> None:
        self.negative_variance_count = 0

    def hyperparameters(self) -> MultitaskHyperparameters:
        """The hyperparameters held in the buffers (noise without the jitter)."""
        return MultitaskHyperparameters(
            task_covariance=self.task_covariance.tolist(),
            lengthscales=self.lengthscales.tolist(),
            noise_std=self.noise_variance.sqrt().tolist(),
        )

    def extra_repr(self) -> str:
        return f"n={self.num_outputs}, D={self.input_dim}, N={self.num_train}, jitter={float(self.jitter):g}"


# ====================================================================== the GPyTorch model (checks, tooling)
def make_multitask_likelihood(
    num_tasks: int, *, dtype: torch.dtype = torch.float64
) -> gpytorch.likelihoods.MultitaskGaussianLikelihood:
    """The likelihood of the measurement model: independent per-output noise ``diag(rho_f^2) ⊗ I`` only
    (``rank=0``, ``has_global_noise=False``, ``has_task_noise=True``), floor
    :data:`~isps_torch.gp.model.NOISE_VARIANCE_FLOOR` (GPyTorch's default would be ``1e-4``)."""
    lik = gpytorch.likelihoods.MultitaskGaussianLikelihood(
        num_tasks=num_tasks,
        rank=0,
        has_global_noise=False,
        has_task_noise=True,
        noise_constraint=GreaterThan(NOISE_VARIANCE_FLOOR),
    )
    return lik.to(dtype)


class MultitaskExactGP(gpytorch.models.ExactGP):
    """The ICM GP in GPyTorch: ``MultitaskKernel(RBFKernel(ard_num_dims=D), num_tasks=n, rank=n)`` (``B`` is
    written exactly as ``W W^T + diag(v)``), zero mean, :func:`make_multitask_likelihood`.

    Args:
        train_x: ``(N, D)``.
        train_y: ``(N, n)``.
    """

    def __init__(self, train_x: Tensor, train_y: Tensor, likelihood=None):
        if train_x.dim() != 2 or train_y.dim() != 2 or train_x.shape[0] != train_y.shape[0]:
            raise ValueError(
                f"train_x must be (N, D) and train_y (N, n); got {tuple(train_x.shape)}, {tuple(train_y.shape)}"
            )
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
        if hp.num_outputs != self.num_outputs or hp.input_dim != self.input_dim:
            raise ValueError(
                f"hyperparameters for n={hp.num_outputs}, D={hp.input_dim} do not fit a model with "
                f"n={self.num_outputs}, D={self.input_dim}"
            )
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


# ====================================================================== fit result
@dataclass(frozen=True)
class MultitaskFitResult(FitResult):
    """:class:`~isps_torch.gp.FitResult` of a multitask fit: ``hyperparameters`` is a
    :class:`MultitaskHyperparameters`; the objective is joint, so ``mll_per_output`` has one entry (the joint
    MLL), each :class:`RestartRecord` has ``output = -1`` and ``best_restart`` one entry; ``jitter`` repeats
    the joint jitter per output; ``task_rank`` is ``r``."""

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


# ====================================================================== the drift model
_POSTERIOR_BUFFERS = (
    "train_x",
    "lengthscales",
    "task_covariance",
    "noise_variance",
    "alpha",
    "joint_cholesky",
    "jitter",
)


class MultitaskDriftGP(_DriftGPBase):
    """The multitask (ICM) GP model of one unknown drift ``f_i``, with the interface of
    :class:`~isps_torch.gp.DriftGP` (``.posterior``, ``.fit_result``, ``.train_x``, ``.train_y``, ``.save``,
    ``.load``, ``.mean``/``.variance``/``.std``, ``mean_jet``, ``predict_gpytorch``), so that the pipeline
    takes either: both derive from the same base (:class:`~isps_torch.gp.drift._DriftGPBase`), which builds
    the posterior from ``posterior_class`` and reads and writes the file. It is not a ``DriftGP``
    (``isinstance`` says which models have the scalar kernel per output that the RKHS and deterministic
    bounds need).

    Args:
        train_x: ``(N, D)`` inputs ``nu_i``.
        train_y: ``(N, n)`` targets ``y_i``.
        hyperparameters: a :class:`MultitaskHyperparameters`, used exactly.
        fit_result: how they were obtained.
        relative_jitters: allowed Cholesky jitters relative to the mean diagonal (``()`` forbids any).

    Attributes:
        posterior: the :class:`MultitaskPosterior`.
        model: the GPyTorch :class:`MultitaskExactGP` with the same hyperparameters (its task noises include
            the jitter).
        kind: ``"multitask"``.
    """

    kind = "multitask"
    posterior_class = MultitaskPosterior
    hyperparameters_class = MultitaskHyperparameters
    fit_result_class = MultitaskFitResult
    file_format = MULTITASK_FILE_FORMAT
    file_version = MULTITASK_FILE_VERSION
    posterior_buffers = _POSTERIOR_BUFFERS

    hyperparameters: MultitaskHyperparameters
    posterior: MultitaskPosterior
    model: MultitaskExactGP

    def _make_model(self) -> MultitaskExactGP:
        model = MultitaskExactGP(self.train_x, self.train_y)
        model.set_hyperparameters(self.hyperparameters, extra_noise=float(self.posterior.jitter))
        return model

    @staticmethod
    def _hyperparameter_buffers(posterior: MultitaskPosterior, hp: MultitaskHyperparameters):
        return (
            (posterior.task_covariance, posterior.lengthscales, posterior.noise_variance),
            (hp.task_covariance_tensor(), hp.lengthscale_tensor(), hp.noise_variance()),
        )

    @property
    def jitter(self) -> tuple[float, ...]:
        """The joint Cholesky's jitter, repeated per output (0: none)."""
        return (float(self.posterior.jitter),) * self.num_outputs

    def predict_gpytorch(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """GPyTorch's latent predictive ``(mean, variance)``, ``(M, n)`` each (exact Cholesky path)."""
        mean, var, _ = self.model.predict(x)
        return mean, var


def load_drift_gp(path: str | os.PathLike, *, map_location: torch.device | str = "cpu"):
    """Load a saved GP of either kind (:class:`~isps_torch.gp.DriftGP` or :class:`MultitaskDriftGP`); the
    file's format tag decides (``DriftGP.load`` does the same)."""
    return DriftGP.load(path, map_location=map_location)


# ====================================================================== fitting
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


class _MultitaskObjective:
    """``theta -> (-mll / (nN), gradient)`` of the joint ICM marginal likelihood for scipy.

    ``theta = (log sigma_{k,1..n}, log l_1..l_D, a (n * rank)[, log rho_{f,1..n}])``; ``B = S C(a) S``
    (:func:`_correlation`). ``log p(y) = -y^T A^{-1} y / 2 - sum log diag L - nN log(2 pi) / 2``, ``L L^T = A``.
    """

    def __init__(self, train_x: Tensor, train_y: Tensor, rank: int, noise_var: float | None, jitters):
        self.x = train_x
        self.n, self.rank = train_y.shape[1], rank
        self.y = _stack_targets(train_y).reshape(1, -1, 1)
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
        y = _stack_targets(train_y).reshape(1, -1, 1)
        alpha = torch.cholesky_solve(y, L)
        mll = -0.5 * (y * alpha).sum() - torch.log(L.diagonal(dim1=-2, dim2=-1)).sum()
        mll = mll - 0.5 * y.shape[1] * math.log(2.0 * math.pi)
    return float(mll)


def validate_task_rank(task_rank: int | None, n: int, *, key: str = "gp.task_rank") -> int:
    """``task_rank`` (``None``: full, ``n``) checked to be an integer in ``[1, n]``."""
    if task_rank is None:
        return n
    if (
        isinstance(task_rank, bool)
        or not isinstance(task_rank, (int, np.integer))
        or not 1 <= int(task_rank) <= n
    ):
        raise ValueError(
            f"{key} must be an integer between 1 and n = {n} (the number of outputs), got {task_rank!r}"
        )
    return int(task_rank)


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
    :func:`~isps_torch.gp.fit_gp`: float64 Cholesky only, restarts, the same continuation for a fixed noise,
    the signal cap ``sigma_{k,j} <= 10 max|y_j|`` and the floors) and return a :class:`MultitaskDriftGP`.

    Parametrisation: ``B = S C S`` with ``S = diag(sigma_{k,j})`` (each boxed like the independent signal std)
    and the correlation ``C = U U^T + diag(1 - ||u_j||^2)``, ``U`` ``(n, task_rank)`` (:func:`_correlation`;
    ``task_rank`` is GPyTorch's ``IndexKernel`` rank: ``C`` is the rank-``r`` factor plus a diagonal, so ``B``
    itself stays positive definite). One shared lengthscale vector. Noise: ``rho_{f,j} = noise_std`` for every
    output, or per output free when ``learn_noise`` (floor ``sqrt(NOISE_VARIANCE_FLOOR)``); never a global
    or inter-task noise term. Restart 0 starts at the data-driven point (``sigma_{k,j} = std(y_j)``,
    ``l_d = range_d/2``, ``C`` from the targets' correlation, :func:`_initial_factor`); the others at
    ``10^U(-1,1)`` multiples of it and ``a ~ N(0, 1)``.

    For ``n = 1`` the multitask GP is the independent GP: a :class:`MultitaskWarning` says so and the
    independent :func:`~isps_torch.gp.fit_gp` result (a :class:`~isps_torch.gp.DriftGP`) is returned.

    Raises:
        ModelFittingError: every restart failed (their messages say why); nothing half-fitted is returned.
        ValueError: invalid data, ``task_rank`` outside ``[1, n]``, hyperparameters of the wrong size.
        CholeskyError: fixed hyperparameters with which ``A`` is not positive definite.
    """
    start = time.perf_counter()
    train_x, train_y = prepare_training_data(train_x, train_y)
    jitter = tuple(float(j) for j in jitter)
    n, dim, num = train_y.shape[1], train_x.shape[1], train_x.shape[0]
    rank = validate_task_rank(task_rank, n)
    if n == 1:
        warnings.warn(
            "gp.kind = multitask with n = 1 output: a multitask GP of one output is the independent GP; "
            "fitting the independent model",
            MultitaskWarning,
            stacklevel=2,
        )
        return fit_gp(
            train_x,
            train_y,
            hyperparameters=hyperparameters.marginal() if hyperparameters is not None else None,
            noise_std=noise_std,
            learn_noise=learn_noise,
            restarts=restarts,
            max_iter=max_iter,
            seed=seed,
            progress=progress,
            jitter=jitter,
        )
    with exact_gpytorch_settings():
        if hyperparameters is not None:
            model = MultitaskDriftGP(train_x, train_y, hyperparameters, relative_jitters=jitter)
            mll = multitask_log_marginal_likelihood(
                train_x, train_y, hyperparameters, relative_jitters=jitter
            )
            model.fit_result = MultitaskFitResult(
                method="fixed",
                hyperparameters=hyperparameters,
                mll=mll,
                mll_per_output=(mll,),
                jitter=model.jitter,
                learn_noise=False,
                num_train=num,
                duration_s=time.perf_counter() - start,
                task_rank=hyperparameters.task_rank or n,
            )
            return model
        _check_fit_options(restarts, noise_std, learn_noise)
        rng = np.random.default_rng(seed)
        y_np = train_y.cpu().numpy()
        boxes = [_box(train_x, y_np[:, j]) for j in range(n)]  # per output: signal cap, noise box
        signal_bounds = [b.log_signal for b in boxes]
        ls_bounds = list(boxes[0].log_lengthscales)  # from the inputs only: the same for every output
        factor_bounds = [(-_FACTOR_BOUND, _FACTOR_BOUND)] * (n * rank)
        noise_bounds = [b.log_noise for b in boxes]
        lo = np.array([b[0] for b in [*signal_bounds, *ls_bounds, *factor_bounds, *noise_bounds]])
        hi = np.array([b[1] for b in [*signal_bounds, *ls_bounds, *factor_bounds, *noise_bounds]])
        default = np.concatenate(
            [
                [b.default[0] for b in boxes],
                boxes[0].default[1 : 1 + dim],
                _initial_factor(y_np, rank),
                [b.default[-1] for b in boxes],
            ]
        )
        objective = partial(_MultitaskObjective, train_x, train_y, rank, jitters=jitter)
        records: list[RestartRecord] = []
        best: tuple[float, int, np.ndarray] | None = None
        bar = tqdm(
            total=restarts,
            desc=f"fit_multitask_gp (N={num}, D={dim}, n={n}, rank={rank})",
            disable=not progress,
            leave=False,
        )
        for r in range(restarts):
            init = "data-driven" if r == 0 else "sampled"
            theta0 = default.copy()
            if r > 0:
                k_pos = n + dim
                theta0[:k_pos] += rng.uniform(-1.0, 1.0, size=k_pos) * math.log(10.0)
                theta0[k_pos : k_pos + n * rank] = rng.standard_normal(n * rank)
                theta0[k_pos + n * rank :] += rng.uniform(-1.0, 1.0, size=n) * math.log(10.0)
            theta0 = np.clip(theta0, lo, hi)
            record, theta = _run_restart(
                objective,
                theta0,
                [*signal_bounds, *ls_bounds, *factor_bounds],
                noise_bounds,
                None if learn_noise else noise_std,
                max_iter,
                index=r,
                output=-1,
                init=init,
            )
            records.append(record)
            if theta is not None:
                if best is None or record.mll > best[0]:
                    best = (record.mll, r, theta)
                bar.set_postfix(mll=f"{record.mll:.5g}")
            bar.update(1)
        bar.close()
        if best is None:
            reasons = "; ".join(f"restart {rec.index} ({rec.init}): {rec.message}" for rec in records)
            raise ModelFittingError(
                f"every L-BFGS-B restart of the multitask GP failed; no model was built: {reasons}",
                tuple(records),
            )
        theta_t = torch.as_tensor(best[2], dtype=train_x.dtype)
        b = _task_covariance(theta_t[:n], theta_t[n + dim : n + dim + n * rank], n, rank)
        ls = torch.exp(theta_t[n : n + dim])
        noise = torch.exp(theta_t[n + dim + n * rank :]).tolist() if learn_noise else [float(noise_std)] * n
        hp = MultitaskHyperparameters(
            task_covariance=b.tolist(), lengthscales=ls.tolist(), noise_std=noise, task_rank=rank
        )
        try:
            model = MultitaskDriftGP(train_x, train_y, hp, relative_jitters=jitter)
        except CholeskyError as exc:  # pragma: no cover - the restart factorised this matrix already
            raise ModelFittingError(
                f"the best hyperparameters give a singular joint matrix: {exc}", tuple(records)
            ) from exc
        mll_final = multitask_log_marginal_likelihood(train_x, train_y, hp, relative_jitters=jitter)
        model.fit_result = MultitaskFitResult(
            method="lbfgsb",
            hyperparameters=hp,
            mll=mll_final,
            mll_per_output=(mll_final,),
            jitter=model.jitter,
            learn_noise=bool(learn_noise),
            num_train=num,
            duration_s=time.perf_counter() - start,
            best_restart=(int(best[1]),),
            restarts=tuple(records),
            task_rank=rank,
        )
        return model


def fit_drift_gp(
    train_x: Tensor,
    train_y: Tensor,
    *,
    kind: str = "independent",
    task_rank: int | None = None,
    hyperparameters: GPHyperparameters | MultitaskHyperparameters | None = None,
    **kwargs: Any,
) -> DriftGP | MultitaskDriftGP:
    """:func:`~isps_torch.gp.fit_gp` (``kind="independent"``) or :func:`fit_multitask_gp`
    (``kind="multitask"``) with the same keyword arguments (``noise_std``, ``learn_noise``, ``restarts``,
    ``max_iter``, ``seed``, ``progress``, ``jitter``). Independent ``hyperparameters`` given to the multitask
    kind are converted with :meth:`MultitaskHyperparameters.from_independent` (``B`` diagonal: the same GP)."""
    if kind not in GP_KINDS:
        raise ValueError(f"gp.kind must be one of {list(GP_KINDS)}, got {kind!r}")
    if kind == "independent":
        if task_rank is not None:
            raise ValueError("gp.task_rank applies to gp.kind = multitask only")
        if isinstance(hyperparameters, MultitaskHyperparameters):
            raise ValueError("multitask hyperparameters given with gp.kind = independent")
        return fit_gp(train_x, train_y, hyperparameters=hyperparameters, **kwargs)
    if isinstance(hyperparameters, GPHyperparameters):
        if hyperparameters.num_outputs == 1:
            return _one_output(train_x, train_y, hyperparameters, kwargs)
        hyperparameters = MultitaskHyperparameters.from_independent(hyperparameters)
    return fit_multitask_gp(train_x, train_y, task_rank=task_rank, hyperparameters=hyperparameters, **kwargs)


def _one_output(train_x, train_y, hp: GPHyperparameters, kwargs) -> DriftGP:
    warnings.warn(
        "gp.kind = multitask with n = 1 output: a multitask GP of one output is the independent GP; "
        "using the independent model",
        MultitaskWarning,
        stacklevel=3,
    )
    return fit_gp(train_x, train_y, hyperparameters=hp, **kwargs)


__all__ = [
    "GP_KINDS",
    "UNAVAILABLE_BOUNDS_NOTE",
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
