"""Training-data containers for the unknown drifts (paper Assumption 3.3): one :class:`SubsystemData` per unknown
``f_i`` and the :class:`DriftDataset` of a system, built from measured triples by :func:`build_dataset`.

Every source yields measured triples ``(x, dx/dt, u)``; :func:`build_dataset` subtracts the known terms
``b_i xi_{i+1}`` (and ``G u`` for the last subsystem) so that the targets are ``y_i = f_i(nu_i) + w``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..systems.base import StrictFeedbackSystem


class DataError(ValueError):
    """Malformed or unusable training data (wrong shape, NaN rows, unknown file type)."""


@dataclass(frozen=True)
class SubsystemData:
    """Training data ``D_i = {(nu_i^(k), y_i^(k))}`` for one unknown subsystem ``i`` (1-based).

    Attributes:
        index: the subsystem ``i``.
        inputs: ``(N, i*n)`` — ``nu_i``.
        targets: ``(N, n)`` — ``y_i = f_i(nu_i) + w``.
    """

    index: int
    inputs: Tensor
    targets: Tensor

    @property
    def size(self) -> int:
        return int(self.inputs.shape[0])

    def sha256(self) -> str:
        h = hashlib.sha256()
        for t in (self.inputs, self.targets):
            h.update(np.ascontiguousarray(t.detach().cpu().numpy()).tobytes())
        return h.hexdigest()


@dataclass(frozen=True)
class DriftDataset:
    """Per-subsystem datasets for every unknown ``f_i`` of a system.

    Attributes:
        subsystems: ``{i: SubsystemData}`` for each unknown ``i``.
        source: ``"uniform" | "trajectory" | "file" | "sobol" | "grid" | "greedy_variance"``.
        noise_std: the measurement noise ``rho_f`` that was added (0 for file data: already in the data).
        states: ``(N, d)`` the measured states (for reference and storage).
        meta: what the source records besides: ``tau`` (trajectory), ``path`` (file), ``design`` (the designed
            sources' summaries per subsystem); may be empty.
    """

    subsystems: dict[int, SubsystemData]
    source: str
    noise_std: float
    states: Tensor
    meta: dict = field(default_factory=dict)

    def __getitem__(self, i: int) -> SubsystemData:
        return self.subsystems[i]

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``dataset.npz`` (Run folder reference): ``inputs_<i>`` and ``targets_<i>``,
        1-based."""
        out: dict[str, np.ndarray] = {}
        for i, sub in sorted(self.subsystems.items()):
            out[f"inputs_{i}"] = sub.inputs.detach().cpu().numpy()
            out[f"targets_{i}"] = sub.targets.detach().cpu().numpy()
        return out


def build_dataset(
    system: StrictFeedbackSystem,
    states: Tensor,
    derivatives: Tensor,
    inputs: Tensor | None = None,
    *,
    noise_std: float = 0.0,
    generator: torch.Generator | None = None,
    source: str = "custom",
) -> DriftDataset:
    """Subtract the known terms from measured derivatives and add noise ``N(0, noise_std^2)``.

    ``y_i = dxi_i/dt - b_i xi_{i+1}`` (``i < h``) and ``y_h = dxi_h/dt - G(nu_h) u``, for each unknown ``i``.

    Args:
        system: the plant (couplings, input gain, unknown subsystems).
        states: ``(N, d)`` measured states ``xi``.
        derivatives: ``(N, d)`` measured ``dxi/dt``.
        inputs: ``(N, m)`` the inputs ``u`` applied (needed when the last subsystem is unknown).
        noise_std: the standard deviation of the added noise (``0``: none).
        generator: the noise's random stream.
        source: the name recorded in the dataset (``DriftDataset.source``).

    Returns:
        The :class:`DriftDataset` of the unknown subsystems.
    """
    d, n = system.d, system.n
    states = torch.as_tensor(states, dtype=system.dtype)
    derivatives = torch.as_tensor(derivatives, dtype=system.dtype)
    if states.dim() != 2 or states.shape[1] != d:
        raise DataError(f"states must have shape (N, d={d}), got {tuple(states.shape)}")
    if derivatives.shape != states.shape:
        raise DataError(f"derivatives must have shape {tuple(states.shape)}, got {tuple(derivatives.shape)}")
    if inputs is None:
        inputs = torch.zeros(states.shape[0], n, dtype=system.dtype)
    inputs = torch.as_tensor(inputs, dtype=system.dtype)
    if inputs.shape != (states.shape[0], n):
        raise DataError(f"inputs must have shape (N={states.shape[0]}, n={n}), got {tuple(inputs.shape)}")
    if not (noise_std >= 0 and np.isfinite(noise_std)):
        raise DataError(f"noise_std must be finite and >= 0, got {noise_std}")
    for label, t in (("states", states), ("derivatives", derivatives), ("inputs", inputs)):
        bad = (~torch.isfinite(t)).any(dim=-1).nonzero().flatten()
        if bad.numel():
            raise DataError(f"{label} has non-finite values in row(s) {(bad[:10] + 1).tolist()} (1-based)")
    y = derivatives - system.known_terms(states, inputs)
    if noise_std > 0:
        y = y + noise_std * torch.randn(y.shape, generator=generator, dtype=y.dtype)
    subsystems = {
        i: SubsystemData(i, system.nu(states, i).clone(), system.xi(y, i).clone())
        for i in range(1, system.h + 1)
        if system.unknown[i - 1]
    }
    return DriftDataset(subsystems=subsystems, source=source, noise_std=float(noise_std), states=states)
