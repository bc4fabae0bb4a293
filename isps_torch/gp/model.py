"""The batched exact GP of one unknown subsystem and its hyperparameters (paper §3.2, SPEC §5).

For subsystem ``i`` with inputs ``nu_i`` ``(N, D)``, ``D = i*n``, and targets ``(N, n)``, the ``n`` outputs
``f_{i,1..n}`` are ``n`` independent GPs, one GPyTorch :class:`~gpytorch.models.ExactGP` with
``batch_shape=[n]``: zero mean, ``ScaleKernel(RBFKernel(ard_num_dims=D))`` and a
:class:`~gpytorch.likelihoods.GaussianLikelihood`
with ``batch_shape=[n]``:

.. math::
    k_{i,j}(x, x') = \\sigma_{k,j}^2 \\exp\\Big(-\\sum_{d=1}^{D} \\frac{(x_d - x'_d)^2}{2 l_{j,d}^2}\\Big),
    \\qquad y_{i,j} = f_{i,j}(x) + w,\\; w \\sim \\mathcal N(0, \\rho_f^2).

GPyTorch's default noise constraint is ``noise variance >= 1e-4`` (``rho_f >= 0.01``, exactly the paper's
value); here it is :data:`NOISE_VARIANCE_FLOOR` ``= 1e-10`` on purpose, so that ``rho_f = 0.01`` and much
smaller work.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gpytorch
import torch
from gpytorch.constraints import GreaterThan
from torch import Tensor

#: Lower bound of the likelihood's noise variance ``rho_f^2`` (GPyTorch's default would be 1e-4).
NOISE_VARIANCE_FLOOR = 1e-10
#: Lower bound of each lengthscale ``l_{j,d}``.
LENGTHSCALE_FLOOR = 1e-6
#: Lower bound of the signal variance ``sigma_k^2``.
SIGNAL_VARIANCE_FLOOR = 1e-12


@contextlib.contextmanager
def exact_gpytorch_settings() -> Iterator[None]:
    """GPyTorch settings under which every solve and log-det is an exact Cholesky, whatever ``N`` (SPEC §5,
    §12).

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


def _as_positive_tuple(value: Any, name: str) -> tuple[float, ...]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value,)
    if isinstance(value, Tensor):
        value = value.detach().flatten().tolist()
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"GPHyperparameters.{name} must be a sequence of numbers, got {value!r}") from exc
    if not out:
        raise ValueError(f"GPHyperparameters.{name} must not be empty")
    for k, v in enumerate(out):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"GPHyperparameters.{name}[{k}] must be positive and finite, got {v}")
    return out


@dataclass(frozen=True)
class GPHyperparameters:
    """Hyperparameters of the ``n`` independent SE-kernel GPs of one subsystem (paper §3.2).

    Args:
        signal_std: ``(sigma_{k,1}, ..., sigma_{k,n})``, the prior std of each output (the paper's ``rho_k``).
        lengthscales: ``n`` rows of ``D`` lengthscales ``l_{j,d}``.
        noise_std: ``(rho_{f,1}, ..., rho_{f,n})``, the measurement-noise std of each output.

    All values must be positive and finite; ``lengthscales`` must have ``n`` rows of equal length ``D``.

    Example:
        >>> hp = GPHyperparameters(signal_std=(119.0,), lengthscales=((6.0, 1.45e4, 14.3),),
        ...                        noise_std=(0.01,))
        >>> hp.num_outputs, hp.input_dim
        (1, 3)
    """

    signal_std: tuple[float, ...]
    lengthscales: tuple[tuple[float, ...], ...]
    noise_std: tuple[float, ...]

    def __post_init__(self) -> None:
        signal = _as_positive_tuple(self.signal_std, "signal_std")
        noise = _as_positive_tuple(self.noise_std, "noise_std")
        rows = self.lengthscales
        if isinstance(rows, Tensor):
            rows = rows.detach().tolist()
        try:
            rows = list(rows)
        except TypeError as exc:
            raise ValueError(
                f"GPHyperparameters.lengthscales must be n rows of D numbers, got {rows!r}"
            ) from exc
        if rows and all(isinstance(r, (int, float)) and not isinstance(r, bool) for r in rows):
            rows = [rows]  # one flat row
        ls = tuple(_as_positive_tuple(r, f"lengthscales[{j}]") for j, r in enumerate(rows))
        if not ls:
            raise ValueError("GPHyperparameters.lengthscales must not be empty")
        n = len(signal)
        if len(ls) != n:
            raise ValueError(
                f"GPHyperparameters.lengthscales must have one row per output (n = {n} from signal_std), "
                f"got {len(ls)} rows"
            )
        dims = {len(r) for r in ls}
        if len(dims) != 1:
            raise ValueError(
                f"GPHyperparameters.lengthscales rows must all have the same length D, got {sorted(dims)}"
            )
        if len(noise) != n:
            raise ValueError(
                f"GPHyperparameters.noise_std must have n = {n} entries (from signal_std), got {len(noise)}"
            )
        object.__setattr__(self, "signal_std", signal)
        object.__setattr__(self, "lengthscales", ls)
        object.__setattr__(self, "noise_std", noise)

    # ------------------------------------------------------------------ sizes
    @property
    def num_outputs(self) -> int:
        """``n``."""
        return len(self.signal_std)

    @property
    def input_dim(self) -> int:
        """``D`` (``i*n`` for subsystem ``i``)."""
        return len(self.lengthscales[0])

    # ------------------------------------------------------------------ tensors
    def signal_variance(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``sigma_k^2`` ``(n,)``."""
        return torch.tensor(self.signal_std, dtype=dtype, device=device) ** 2

    def noise_variance(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``rho_f^2`` ``(n,)``."""
        return torch.tensor(self.noise_std, dtype=dtype, device=device) ** 2

    def lengthscale_tensor(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``l`` ``(n, D)``."""
        return torch.tensor(self.lengthscales, dtype=dtype, device=device)

    # ------------------------------------------------------------------ (de)serialisation
    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], *, noise_std: float | Sequence[float] | None = None
    ) -> GPHyperparameters:
        """Build from a mapping with keys ``signal_std``, ``lengthscales`` and ``noise_std`` (e.g. a config).

        Scalars are accepted where ``n = 1`` or a value is shared by all outputs: ``signal_std: 119`` with
        ``lengthscales: [6, 1.45e4, 14.3]``; a flat ``lengthscales`` list with ``n > 1`` outputs is shared by
        all of them, and a scalar ``noise_std`` too. ``noise_std`` may be given as the keyword instead when
        the mapping lacks it (e.g. the data's ``rho_f``).

        Raises:
            ValueError: on unknown or missing keys, or invalid values (the message names the field).
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"GP hyperparameters must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"signal_std", "lengthscales", "noise_std"}
        if unknown:
            raise ValueError(
                f"unknown GP hyperparameter key(s) {sorted(unknown)}; "
                "expected signal_std, lengthscales, noise_std"
            )
        for key in ("signal_std", "lengthscales"):
            if key not in data:
                raise ValueError(f"GP hyperparameters: missing {key!r}")
        noise = data.get("noise_std", noise_std)
        if noise is None:
            raise ValueError(
                "GP hyperparameters: missing 'noise_std' (give it in the mapping or as noise_std=)"
            )
        signal = _as_positive_tuple(data["signal_std"], "signal_std")
        rows = data["lengthscales"]
        if isinstance(rows, Tensor):
            rows = rows.tolist()
        flat = isinstance(rows, Sequence) and all(
            isinstance(r, (int, float)) and not isinstance(r, bool) for r in rows
        )
        if flat:
            rows = [list(rows)] * len(signal)
        noise_t = _as_positive_tuple(noise, "noise_std")
        if len(noise_t) == 1 and len(signal) > 1:
            noise_t = noise_t * len(signal)
        return cls(signal_std=signal, lengthscales=rows, noise_std=noise_t)

    def to_dict(self) -> dict[str, list]:
        """Plain lists of floats (JSON/YAML friendly); ``from_dict(to_dict())`` round-trips exactly."""
        return {
            "signal_std": list(self.signal_std),
            "lengthscales": [list(r) for r in self.lengthscales],
            "noise_std": list(self.noise_std),
        }

    def with_noise_std(self, noise_std: float | Sequence[float]) -> GPHyperparameters:
        """A copy with another noise std (scalar broadcast to all outputs)."""
        noise = _as_positive_tuple(noise_std, "noise_std")
        if len(noise) == 1:
            noise = noise * self.num_outputs
        return GPHyperparameters(self.signal_std, self.lengthscales, noise)


#: The paper's hyperparameters (§6): maglev ``f_3`` and the manipulator ``f_2``, both with ``rho_f = 0.01``.
PAPER_HYPERPARAMETERS: dict[str, GPHyperparameters] = {
    "maglev_f3": GPHyperparameters(
        signal_std=(119.0,), lengthscales=((6.0, 1.45e4, 14.3),), noise_std=(0.01,)
    ),
    "manipulator_f2": GPHyperparameters(
        signal_std=(178.0, 287.0),
        lengthscales=((2.11, 0.516, 190.0, 356.0), (2.28, 0.494, 142.0, 458.0)),
        noise_std=(0.01, 0.01),
    ),
}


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
        if train_x.dim() != 2 or train_y.dim() != 2 or train_x.shape[0] != train_y.shape[0]:
            raise ValueError(
                f"train_x must be (N, D) and train_y (N, n); got {tuple(train_x.shape)}, "
                f"{tuple(train_y.shape)}"
            )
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
        if hyperparameters.num_outputs != self.num_outputs or hyperparameters.input_dim != self.input_dim:
            raise ValueError(
                f"hyperparameters for n={hyperparameters.num_outputs}, D={hyperparameters.input_dim} do not "
                f"fit a model with n={self.num_outputs}, D={self.input_dim}"
            )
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
        :func:`exact_gpytorch_settings` (for checks; the controller uses :class:`ExactPosterior`)."""
        self.eval()
        xb = x.reshape(-1, self.input_dim).to(self.train_inputs[0]).expand(self.num_outputs, -1, -1)
        with torch.no_grad(), exact_gpytorch_settings():
            post = self(xb)
            return post.mean.transpose(0, 1).contiguous(), post.variance.transpose(0, 1).contiguous()


def make_likelihood(
    num_outputs: int, *, dtype: torch.dtype = torch.float64
) -> gpytorch.likelihoods.GaussianLikelihood:
    """A batched :class:`~gpytorch.likelihoods.GaussianLikelihood` whose noise constraint is
    ``GreaterThan(NOISE_VARIANCE_FLOOR)`` (admits ``rho_f = 0.01`` and far smaller)."""
    lik = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([num_outputs]), noise_constraint=GreaterThan(NOISE_VARIANCE_FLOOR)
    )
    return lik.to(dtype)
