"""Training data for the unknown drifts (paper Assumption 3.3 and the text after it; SPEC §4).

Every source yields measured triples ``(x, dx/dt, u)``; :func:`build_dataset` subtracts the known terms
``b_i xi_{i+1}`` (and ``G u`` for the last subsystem) so that the targets are ``y_i = f_i(nu_i) + w``.

Sources:

* ``uniform`` — states uniform in ``X`` with the true vector field (the case studies' default);
* ``trajectory`` — short zero-input trajectories from random initial states, the derivative taken by a forward
  finite difference over the sampling time ``tau``. This is the paper's wording; it adds an ``O(tau)`` bias
  (the difference quotient is ``f + (tau/2) df/dt + O(tau^2)``), which the GP sees as part of the noise;
* ``file`` — user measurements in ``.npz`` (arrays ``states`` (N,d), ``derivatives`` (N,d), optional ``inputs``
  (N,n)) or ``.csv`` (columns: d states, d derivatives, then optionally n inputs; one optional header row).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .sim.rk4 import rk4_step
from .systems.base import StrictFeedbackSystem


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
        source: ``"uniform" | "trajectory" | "file"``.
        noise_std: the measurement noise ``rho_f`` that was added (0 for file data: already in the data).
        states: ``(N, d)`` the measured states (for reference and storage).
    """

    subsystems: dict[int, SubsystemData]
    source: str
    noise_std: float
    states: Tensor
    meta: dict = field(default_factory=dict)

    def __getitem__(self, i: int) -> SubsystemData:
        return self.subsystems[i]

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``dataset.npz`` (SPEC §11): ``inputs_<i>`` and ``targets_<i>``, 1-based."""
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
            raise DataError(f"{label} has non-finite values in row(s) {bad[:10].tolist()}")
    y = derivatives - system.known_terms(states, inputs)
    if noise_std > 0:
        y = y + noise_std * torch.randn(y.shape, generator=generator, dtype=y.dtype)
    subsystems = {
        i: SubsystemData(i, system.nu(states, i).clone(), system.xi(y, i).clone())
        for i in range(1, system.h + 1)
        if system.unknown[i - 1]
    }
    return DriftDataset(subsystems=subsystems, source=source, noise_std=float(noise_std), states=states)


def uniform_dataset(
    system: StrictFeedbackSystem, samples: int, *, noise_std: float, generator: torch.Generator | None = None
) -> DriftDataset:
    """Source (a): states uniform in ``X``, derivatives from the true vector field (with ``u = 0``)."""
    if samples < 1:
        raise DataError(f"samples must be >= 1, got {samples}")
    x = system.sample_uniform(samples, generator=generator)
    u = torch.zeros(samples, system.n, dtype=system.dtype)
    with torch.no_grad():
        dx = system.vector_field(x, u)
    if not torch.isfinite(dx).all():
        raise DataError(f"the true vector field of {system.name!r} is not finite at some sampled states")
    return build_dataset(system, x, dx, u, noise_std=noise_std, generator=generator, source="uniform")


def trajectory_dataset(
    system: StrictFeedbackSystem,
    samples: int,
    *,
    noise_std: float,
    tau: float = 1e-3,
    points_per_trajectory: int = 5,
    substeps: int = 10,
    generator: torch.Generator | None = None,
) -> DriftDataset:
    """Source (b): short ``u = 0`` trajectories from random initial states in ``X``.

    Each trajectory is integrated with RK4 (``substeps`` steps per sampling time ``tau``) and gives
    ``points_per_trajectory`` samples ``(x(t_k), (x(t_k + tau) - x(t_k)) / tau)``. The forward difference has
    an ``O(tau)`` bias. Samples whose states left ``X`` are dropped; trajectories are drawn until ``samples``
    points are collected.
    """
    if samples < 1:
        raise DataError(f"samples must be >= 1, got {samples}")
    if not (tau > 0 and np.isfinite(tau)):
        raise DataError(f"tau must be positive, got {tau}")
    if points_per_trajectory < 1 or substeps < 1:
        raise DataError("points_per_trajectory and substeps must be >= 1")
    zero_u = None

    def field_(t, x):
        return system.vector_field(x, zero_u.expand(x.shape[0], -1))

    xs, dxs = [], []
    collected = 0
    for _ in range(100):  # bounded retries: a system that leaves X at once has no usable data
        need = samples - collected
        if need <= 0:
            break
        m = -(-need // points_per_trajectory) + 1
        x = system.sample_uniform(m, generator=generator)
        zero_u = torch.zeros(1, system.n, dtype=system.dtype)
        traj = [x]
        with torch.no_grad():
            for _k in range(points_per_trajectory):
                for _s in range(substeps):
                    x = rk4_step(field_, 0.0, x, tau / substeps)
                traj.append(x)
        traj = torch.stack(traj)  # (P+1, m, d)
        start, end = traj[:-1].reshape(-1, system.d), traj[1:].reshape(-1, system.d)
        # inputs must lie in N_i (where the GP bounds are claimed); the end point only enters the quotient
        ok = system.contains(start) & torch.isfinite(end).all(-1)
        xs.append(start[ok])
        dxs.append(((end - start) / tau)[ok])
        collected += int(ok.sum())
    if collected < samples:
        raise DataError(
            f"trajectory source collected only {collected} of {samples} samples inside X for {system.name!r}"
        )
    x = torch.cat(xs)[:samples]
    dx = torch.cat(dxs)[:samples]
    ds = build_dataset(
        system,
        x,
        dx,
        torch.zeros(samples, system.n, dtype=system.dtype),
        noise_std=noise_std,
        generator=generator,
        source="trajectory",
    )
    ds.meta["tau"] = tau
    return ds


def load_measurements(path: str | Path, system: StrictFeedbackSystem) -> tuple[Tensor, Tensor, Tensor]:
    """Read ``(states, derivatives, inputs)`` from a ``.npz`` or ``.csv`` file, validating shapes and values."""
    path = Path(path)
    d, n = system.d, system.n
    if not path.is_file():
        raise DataError(f"data file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:  # noqa: BLE001 - any unreadable file is a DataError naming it
            raise DataError(f"cannot read {str(path)!r} as .npz: {exc}") from exc
        for key in ("states", "derivatives"):
            if key not in arrays:
                raise DataError(f"{str(path)!r} lacks the array {key!r} (has {sorted(arrays)})")
        states, derivs = arrays["states"], arrays["derivatives"]
        inputs = arrays.get("inputs")
        if states.ndim != 2 or states.shape[1] != d:
            raise DataError(f"{str(path)!r}: states must have shape (N, {d}), got {states.shape}")
        if derivs.shape != states.shape:
            raise DataError(f"{str(path)!r}: derivatives must have shape {states.shape}, got {derivs.shape}")
        if inputs is None:
            inputs = np.zeros((states.shape[0], n))
        elif inputs.shape != (states.shape[0], n):
            raise DataError(
                f"{str(path)!r}: inputs must have shape ({states.shape[0]}, {n}), got {inputs.shape}"
            )
        table = np.concatenate([states, derivs, inputs], axis=1).astype(np.float64)
    elif suffix == ".csv":
        lines = path.read_text().splitlines()
        rows = []
        for lineno, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            cells = [c.strip() for c in line.split(",")]
            try:
                values = [float(c) for c in cells]
            except ValueError:
                if not rows and lineno == 1:
                    continue  # one header row
                raise DataError(f"{str(path)!r} line {lineno}: not a number in {line!r}") from None
            if len(values) not in (2 * d, 2 * d + n):
                raise DataError(
                    f"{str(path)!r} line {lineno}: expected {2 * d} columns (states, derivatives) or "
                    f"{2 * d + n} (with inputs) for d={d}, n={n}; got {len(values)}"
                )
            if rows and len(values) != len(rows[0]):
                raise DataError(
                    f"{str(path)!r} line {lineno}: {len(values)} columns, earlier rows had {len(rows[0])}"
                )
            rows.append(values)
        if not rows:
            raise DataError(f"{str(path)!r} holds no data rows")
        table = np.asarray(rows, dtype=np.float64)
        if table.shape[1] == 2 * d:
            table = np.concatenate([table, np.zeros((table.shape[0], n))], axis=1)
    else:
        raise DataError(f"data file {str(path)!r}: unknown type {suffix!r} (use .npz or .csv)")
    bad = np.nonzero(~np.isfinite(table).all(axis=1))[0]
    if bad.size:
        raise DataError(
            f"{str(path)!r}: non-finite values in data row(s) {(bad[:10] + 1).tolist()} (1-based)"
        )
    t = torch.as_tensor(table, dtype=system.dtype)
    return t[:, :d], t[:, d : 2 * d], t[:, 2 * d :]


def file_dataset(
    system: StrictFeedbackSystem, path: str | Path, *, samples: int | None = None
) -> DriftDataset:
    """Source (c): user measurements from a file; no noise is added (it is in the data)."""
    states, derivs, inputs = load_measurements(path, system)
    if samples is not None:
        states, derivs, inputs = states[:samples], derivs[:samples], inputs[:samples]
    ds = build_dataset(system, states, derivs, inputs, noise_std=0.0, source="file")
    ds.meta["path"] = str(path)
    return ds


def collect_data(
    system: StrictFeedbackSystem,
    *,
    source: str = "uniform",
    samples: int | None = None,
    noise_std: float = 0.01,
    path: str | Path | None = None,
    tau: float = 1e-3,
    generator: torch.Generator | None = None,
) -> DriftDataset:
    """Dispatch to one of the three sources (SPEC §4).

    ``samples`` defaults to 200 for the simulated sources and to every row for a file (a smaller ``samples``
    keeps the file's first rows).
    """
    if source != "file" and samples is None:
        samples = 200
    if source == "uniform":
        return uniform_dataset(system, samples, noise_std=noise_std, generator=generator)
    if source == "trajectory":
        return trajectory_dataset(system, samples, noise_std=noise_std, tau=tau, generator=generator)
    if source == "file":
        if path is None:
            raise DataError("data.source 'file' needs data.path")
        return file_dataset(system, path, samples=samples)
    raise DataError(f"unknown data source {source!r} (use 'uniform', 'trajectory' or 'file')")
