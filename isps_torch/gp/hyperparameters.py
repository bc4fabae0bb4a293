"""Hyperparameters of both GP kinds of one unknown subsystem ``f_i`` (paper §3.2; the values of §6).

* :class:`GPHyperparameters` — the independent kind: ``n`` SE kernels, one per output ``f_{i,j}``
  (``sigma_{k,j}``, ``l_j``, ``rho_{f,j}``); :data:`PAPER_HYPERPARAMETERS` holds the paper's values.
* :class:`MultitaskHyperparameters` — the multitask (ICM) kind: a task covariance ``B`` and one shared
  lengthscale vector (:mod:`isps_torch.gp.multitask`).

Both are frozen dataclasses of plain floats, validated once on construction, with ``to_dict`` / ``from_dict``
round trips that are exact (a config or a model file holds them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["GPHyperparameters", "MultitaskHyperparameters", "PAPER_HYPERPARAMETERS", "validate_task_rank"]


def _positive_tuple(value: Any, field: str) -> tuple[float, ...]:
    """``value`` (a number, a sequence of numbers or a tensor) as a non-empty tuple of positive finite floats;
    the errors name ``field`` (e.g. ``"GPHyperparameters.signal_std"``)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = (value,)
    if isinstance(value, Tensor):
        value = value.detach().flatten().tolist()
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{field} must be a sequence of numbers, got {value!r}") from exc
    if not out:
        raise ValueError(f"{field} must not be empty")
    for k, v in enumerate(out):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{field}[{k}] must be positive and finite, got {v}")
    return out


@dataclass(frozen=True)
class GPHyperparameters:
    """Hyperparameters of the ``n`` independent SE-kernel GPs of one subsystem (paper §3.2).

    Args:
        signal_std: ``(sigma_{k,1}, ..., sigma_{k,n})``, the prior std of each output (the paper's ``rho_k``).
        lengthscales: ``n`` rows of ``D`` lengthscales ``l_{j,d}``.
        noise_std: ``(rho_{f,1}, ..., rho_{f,n})``, the measurement-noise std of each output.

    All values must be positive and finite; ``lengthscales`` must have ``n`` rows of equal length ``D``.

    Examples:
        >>> hp = GPHyperparameters(signal_std=(119.0,), lengthscales=((6.0, 1.45e4, 14.3),),
        ...                        noise_std=(0.01,))
        >>> hp.num_outputs, hp.input_dim
        (1, 3)
    """

    signal_std: tuple[float, ...]
    lengthscales: tuple[tuple[float, ...], ...]
    noise_std: tuple[float, ...]

    def __post_init__(self) -> None:
        signal = _positive_tuple(self.signal_std, "GPHyperparameters.signal_std")
        noise = _positive_tuple(self.noise_std, "GPHyperparameters.noise_std")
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
        ls = tuple(_positive_tuple(r, f"GPHyperparameters.lengthscales[{j}]") for j, r in enumerate(rows))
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
        signal = _positive_tuple(data["signal_std"], "GPHyperparameters.signal_std")
        rows = data["lengthscales"]
        if isinstance(rows, Tensor):
            rows = rows.tolist()
        flat = isinstance(rows, Sequence) and all(
            isinstance(r, (int, float)) and not isinstance(r, bool) for r in rows
        )
        if flat:
            rows = [list(rows)] * len(signal)
        noise_t = _positive_tuple(noise, "GPHyperparameters.noise_std")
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
        noise = _positive_tuple(noise_std, "GPHyperparameters.noise_std")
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


@dataclass(frozen=True)
class MultitaskHyperparameters:
    """Hyperparameters of the ICM GP of one subsystem: ``B ⊗ k`` with one shared ARD SE kernel.

    Args:
        task_covariance: ``B``, ``n`` rows of ``n`` numbers: symmetric (to ``1e-12`` relative) positive
            semi-definite with a positive diagonal; ``B_jj = sigma_{k,j}^2`` is output ``j``'s prior variance.
        lengthscales: ``(l_1, ..., l_D)``, shared by all outputs.
        noise_std: ``(rho_{f,1}, ..., rho_{f,n})``, the independent measurement-noise std of each output.
        task_rank: the rank ``r`` of the correlation factor it was fitted with (informational; ``None``: given).

    Examples:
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
        ls = _positive_tuple(self.lengthscales, "MultitaskHyperparameters.lengthscales")
        noise = _positive_tuple(self.noise_std, "MultitaskHyperparameters.noise_std")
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
