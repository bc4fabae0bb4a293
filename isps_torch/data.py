"""Training data for the unknown drifts (paper Assumption 3.3 and the text after it; paper Assumption 3.3).

Every source yields measured triples ``(x, dx/dt, u)``; :func:`build_dataset` subtracts the known terms
``b_i xi_{i+1}`` (and ``G u`` for the last subsystem) so that the targets are ``y_i = f_i(nu_i) + w``.

Sources:

* ``uniform`` — states uniform in ``X`` with the true vector field (the case studies' default);
* ``trajectory`` — short zero-input trajectories from random initial states, the derivative taken by a forward
  finite difference over the sampling time ``tau``. This is the paper's wording; it adds an ``O(tau)`` bias
  (the difference quotient is ``f + (tau/2) df/dt + O(tau^2)``), which the GP sees as part of the noise;
* ``file`` — user measurements in ``.npz`` (arrays ``states`` (N,d), ``derivatives`` (N,d), optional ``inputs``
  (N,n)) or ``.csv`` (columns: d states, d derivatives, then optionally n inputs; one optional header row that
  names them ``x1..xd, dx1..dxd, u1..un``, in any order). States must lie in ``X``; see
  :func:`load_measurements` for every check.

Designed sources (Theory: data design, :mod:`isps_torch.design`), same measurement model as ``uniform``
(``y_i = f_i(nu_i) + w``, the known terms subtracted from the true vector field at ``u = 0``):

* ``sobol`` — states from one scrambled, seeded Sobol set of ``X`` (shared by every subsystem, like ``uniform``;
  its projection on ``nu_i`` is a Sobol set of ``N_i``);
* ``grid`` — for each unknown subsystem, the largest tensor grid of ``N_i`` with at most ``samples`` points,
  faces included (:func:`~isps_torch.design.grid_design`; the actual ``N`` per subsystem is in
  ``meta["design"]``);
* ``greedy_variance`` — for each unknown subsystem, the greedy maximum-variance inputs of ``N_i``
  (:func:`~isps_torch.design.greedy_variance_design`): directly with fixed hyperparameters; otherwise from a
  pilot Sobol set that is measured and fitted (:func:`~isps_torch.gp.fit_gp`), then in batches with a refit
  between batches.

The designed sources choose ``nu_i`` per subsystem; the rest of each measured state (``xi_{i+1..h}``, which does
not enter ``y_i``) is the centre of ``X``. ``DriftDataset.states`` then holds the states of the last unknown
subsystem.
"""

from __future__ import annotations

import hashlib
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .design import DesignError, DesignSettings, greedy_variance_design, grid_design, sobol_design
from .gp.model import GPHyperparameters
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


#: The largest magnitude of a value in a data file: far beyond any measurement, and far below where the GP's
#: float64 arithmetic overflows (squares, and quadratic forms ``y^T (K + sigma^2 I)^-1 y`` with ``sigma`` down to
#: 1e-6, reach ``1.8e308`` from values near ``1e150``).
MAX_DATA_MAGNITUDE = 1e100

_HEADER_NAME = re.compile(r"^(dxi|dx|xi|x|u)_?(\d+)$", re.IGNORECASE)


def _data_label(path: Path) -> str:
    return f"data.path {str(path)!r}"


def _row(k: int, lines: list[int] | None) -> str:
    """Data row ``k`` (0-based index) as errors name it: 1-based, the header not counted, and its CSV line."""
    return f"data row {k + 1}" + (f", line {lines[k]}" if lines is not None else "")


def _state_name(j: int, n: int) -> str:
    return f"xi_{j // n + 1}" + (f"[{j % n + 1}]" if n > 1 else "")


def _column_names(d: int, n: int) -> list[str]:
    return (
        [f"x{k}" for k in range(1, d + 1)]
        + [f"dx{k}" for k in range(1, d + 1)]
        + [f"u{k}" for k in range(1, n + 1)]
    )


def _columns_by_header(label: str, lineno: int, names: list[str], width: int, d: int, n: int) -> list[int]:
    """The column order (states, derivatives, inputs) that a CSV header gives, checked for length and names."""
    if len(names) != width:
        raise DataError(
            f"{label}: line {lineno}: the header has {len(names)} names but the data rows have {width} columns"
        )
    expected = _column_names(d, n)
    kinds = {"x": "x", "xi": "x", "dx": "dx", "dxi": "dx", "u": "u"}
    position: dict[str, int] = {}
    for col, raw in enumerate(names):
        m = _HEADER_NAME.match(raw.strip())
        name = f"{kinds[m.group(1).lower()]}{int(m.group(2))}" if m else None
        if name not in expected:
            raise DataError(
                f"{label}: line {lineno}: header name {raw!r} is not a column name (the columns are x1..x{d} "
                f"(states), dx1..dx{d} (derivatives) and optionally u1..u{n} (inputs), in any order)"
            )
        if name in position:
            raise DataError(f"{label}: line {lineno}: header name {raw!r} appears twice")
        position[name] = col
    wanted = expected if width == 2 * d + n else expected[: 2 * d]
    missing = [name for name in wanted if name not in position]
    if missing:
        raise DataError(f"{label}: line {lineno}: the header lacks {missing} (it has {names})")
    return [position[name] for name in wanted]


def _read_csv(path: Path, label: str, d: int, n: int) -> tuple[np.ndarray, list[int]]:
    """The rows of a CSV file (header checked and applied) and the file line of each row."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{label}: cannot read it as text: {exc}") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    header: tuple[int, list[str]] | None = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if header is None and not rows:
                header = (lineno, cells)  # one header row, before the data
                continue
            raise DataError(
                f"{label}: {_row(len(rows), [*lines, lineno])}: not a number in {line!r}"
            ) from None
        where = _row(len(rows), [*lines, lineno])
        if len(values) not in (2 * d, 2 * d + n):
            raise DataError(
                f"{label}: {where}: expected {2 * d} columns (states, derivatives) or {2 * d + n} (with inputs) "
                f"for d={d}, n={n}; got {len(values)}"
            )
        if rows and len(values) != len(rows[0]):
            raise DataError(f"{label}: {where}: {len(values)} columns, earlier rows had {len(rows[0])}")
        rows.append(values)
        lines.append(lineno)
    if not rows:
        raise DataError(f"{label} holds no data rows")
    table = np.asarray(rows, dtype=np.float64)
    if header is not None:
        table = table[:, _columns_by_header(label, header[0], header[1], table.shape[1], d, n)]
    if table.shape[1] == 2 * d:
        table = np.concatenate([table, np.zeros((table.shape[0], n))], axis=1)
    return table, lines


def _read_npz(path: Path, label: str, d: int, n: int) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a DataError naming it
        raise DataError(f"cannot read {label} as .npz: {exc}") from exc
    for key in ("states", "derivatives"):
        if key not in arrays:
            raise DataError(f"{label} lacks the array {key!r} (has {sorted(arrays)})")
    states, derivs = arrays["states"], arrays["derivatives"]
    inputs = arrays.get("inputs")
    if states.ndim != 2 or states.shape[1] != d:
        raise DataError(f"{label}: states must have shape (N, {d}), got {states.shape}")
    if derivs.shape != states.shape:
        raise DataError(f"{label}: derivatives must have shape {states.shape}, got {derivs.shape}")
    if inputs is None:
        inputs = np.zeros((states.shape[0], n))
    elif inputs.shape != (states.shape[0], n):
        raise DataError(f"{label}: inputs must have shape ({states.shape[0]}, {n}), got {inputs.shape}")
    try:
        return np.concatenate([states, derivs, inputs], axis=1).astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{label}: the arrays are not numbers: {exc}") from None


def _check_table(
    label: str, system: StrictFeedbackSystem, table: np.ndarray, lines: list[int] | None
) -> None:
    """Finite values, magnitudes the GP's float64 arithmetic can square, states in ``X``, finite targets.

    Rows are named the same way by every check (:func:`_row`): 1-based data rows, the header not counted.
    """
    d, n = system.d, system.n
    bad = np.nonzero(~np.isfinite(table).all(axis=1))[0]
    if bad.size:
        at = f"; line(s) {[lines[k] for k in bad[:10]]}" if lines is not None else ""
        raise DataError(f"{label}: non-finite values in data row(s) {(bad[:10] + 1).tolist()} (1-based{at})")
    names = _column_names(d, n)
    groups = ["states"] * d + ["derivatives"] * d + ["inputs"] * n
    big = np.abs(table) > MAX_DATA_MAGNITUDE
    if big.any():
        k, j = np.argwhere(big)[0]
        raise DataError(
            f"{label}: {_row(k, lines)}: {groups[j]} value {table[k, j]:.6g} (column {names[j]}) is too large for "
            f"the GP's float64 arithmetic: |value| must be at most {MAX_DATA_MAGNITUDE:.0e}, since squares and "
            "quadratic forms of larger values overflow float64"
        )
    lo, hi = system.lower.numpy(), system.upper.numpy()
    states = table[:, :d]
    below, above = states < lo, states > hi
    outside = below | above
    if outside.any():
        k, j = np.argwhere(outside)[0]
        side = f"< {lo[j]:.6g} (the lower bound)" if below[k, j] else f"> {hi[j]:.6g} (the upper bound)"
        raise DataError(
            f"{label}: {_row(k, lines)}: state {states[k].tolist()} is outside the box X: {_state_name(j, n)} = "
            f"{states[k, j]:.6g} {side}; the GP's error bounds hold on X only (widen system.lower/upper or drop "
            "the row)"
        )
    t = torch.as_tensor(table, dtype=system.dtype)
    with torch.no_grad():
        y = (t[:, d : 2 * d] - system.known_terms(t[:, :d], t[:, 2 * d :])).numpy()
    bad_y = ~np.isfinite(y) | (np.abs(y) > MAX_DATA_MAGNITUDE)
    if bad_y.any():
        k, j = np.argwhere(bad_y)[0]
        raise DataError(
            f"{label}: {_row(k, lines)}: the target y = dx/dt - (known terms b_i xi_(i+1), G u) of "
            f"{_state_name(j, n)} is {y[k, j]:.6g}: not finite or beyond {MAX_DATA_MAGNITUDE:.0e} in float64"
        )


def load_measurements(path: str | Path, system: StrictFeedbackSystem) -> tuple[Tensor, Tensor, Tensor]:
    """Read ``(states, derivatives, inputs)`` from a ``.npz`` or ``.csv`` file, validating shapes and values.

    ``.npz``: arrays ``states`` ``(N, d)``, ``derivatives`` ``(N, d)``, optional ``inputs`` ``(N, n)``. ``.csv``:
    one row per measurement with ``d`` states, ``d`` derivatives and optionally ``n`` inputs; an optional header
    row names the columns ``x1..xd``, ``dx1..dxd``, ``u1..un`` (also ``xi1``, ``dxi1``, ``x_1``), in any order:
    the columns are read by name, and a header of another length or with another name is an error.

    Every value must be finite and at most :data:`MAX_DATA_MAGNITUDE` in magnitude, every state in ``X`` (the
    GP's error bounds hold there only), and every target ``y_i`` finite. Errors name ``data.path`` and the
    first bad data row, counted from 1 without the header (and, for a CSV, its line).

    Args:
        path: the file.
        system: the plant (dimensions, box, known terms).

    Returns:
        ``(states (N, d), derivatives (N, d), inputs (N, n))`` in the system's dtype.

    Raises:
        DataError: a missing or unreadable file, a wrong shape or header, a bad value; the message names the
            file and the row.
    """
    path = Path(path)
    d, n = system.d, system.n
    label = _data_label(path)
    if not path.is_file():
        raise DataError(f"data file {str(path)!r} does not exist (data.path)")
    suffix = path.suffix.lower()
    lines: list[int] | None = None
    if suffix == ".npz":
        table = _read_npz(path, label, d, n)
    elif suffix == ".csv":
        table, lines = _read_csv(path, label, d, n)
    else:
        raise DataError(f"data file {str(path)!r}: unknown type {suffix!r} (use .npz or .csv)")
    _check_table(label, system, table, lines)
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


# ---------------------------------------------------------------------------------------------- designed data
def _seed_from(generator: torch.Generator | None) -> int:
    """A Sobol scrambling seed drawn from ``generator`` (0 without one)."""
    if generator is None:
        return 0
    return int(torch.randint(0, 2**31 - 1, (1,), generator=generator))


def _unknown(system: StrictFeedbackSystem) -> list[int]:
    return [i for i in range(1, system.h + 1) if system.unknown[i - 1]]


def measure_subsystem(
    system: StrictFeedbackSystem,
    i: int,
    nu: Tensor,
    *,
    noise_std: float,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Measure ``y_i = f_i(nu_i) + w`` at designed inputs ``nu`` ``(N, i*n)`` (Assumption 3.3).

    The measured state is ``nu`` completed by the centre of ``X`` (``xi_{i+1..h}`` do not enter ``y_i``). With
    ``u = 0`` the measured ``dxi_i/dt`` minus the known ``b_i xi_{i+1}`` is exactly ``f_i(nu_i)``, which is what
    is evaluated (the input term ``G u = 0`` is not formed: ``G`` may be undefined on a face of ``X``, as the
    maglev's ``2 sqrt(xi_3)`` at ``xi_3 = 0``); the noise ``N(0, noise_std^2)`` is drawn from ``generator``:
    the model of the ``uniform`` source. Returns ``(states (N, d), targets (N, n))``.
    """
    nu = torch.as_tensor(nu, dtype=system.dtype)
    if nu.dim() != 2 or nu.shape[1] != i * system.n:
        raise DataError(f"inputs nu_{i} must have shape (N, {i * system.n}), got {tuple(nu.shape)}")
    x = system.center().to(system.dtype).expand(nu.shape[0], -1).clone()
    x[:, : i * system.n] = nu
    with torch.no_grad():
        y = system.drift(i, x)
    if not torch.isfinite(y).all():
        raise DataError(f"the true f_{i} of {system.name!r} is not finite at some designed inputs")
    if noise_std > 0:
        y = y + noise_std * torch.randn(y.shape, generator=generator, dtype=y.dtype)
    return x, y


def sobol_dataset(
    system: StrictFeedbackSystem, samples: int, *, noise_std: float, generator: torch.Generator | None = None
) -> DriftDataset:
    """Designed source ``sobol``: ``samples`` states from one scrambled Sobol set of ``X`` (seed drawn from
    ``generator``), derivatives from the true vector field with ``u = 0``."""
    if samples < 1:
        raise DataError(f"data.samples must be >= 1, got {samples}")
    seed = _seed_from(generator)
    lo, hi = system.box()
    design = sobol_design(lo, hi, samples, seed=seed, dtype=system.dtype)
    x = design.points
    u = torch.zeros(samples, system.n, dtype=system.dtype)
    with torch.no_grad():
        dx = system.vector_field(x, u)
    if not torch.isfinite(dx).all():
        raise DataError(f"the true vector field of {system.name!r} is not finite at some Sobol states")
    ds = build_dataset(system, x, dx, u, noise_std=noise_std, generator=generator, source="sobol")
    ds.meta["design"] = {str(i): {**design.summary(), "seed": seed} for i in ds.subsystems}
    return ds


def _per_subsystem_dataset(
    system: StrictFeedbackSystem, parts: dict[int, tuple[Tensor, Tensor, dict]], source: str, noise_std: float
) -> DriftDataset:
    subsystems = {i: SubsystemData(i, system.nu(x, i).clone(), y.clone()) for i, (x, y, _) in parts.items()}
    last = max(parts)
    ds = DriftDataset(subsystems=subsystems, source=source, noise_std=float(noise_std), states=parts[last][0])
    ds.meta["design"] = {str(i): info for i, (_, _, info) in parts.items()}
    return ds


def grid_dataset(
    system: StrictFeedbackSystem,
    samples: int,
    *,
    noise_std: float,
    generator: torch.Generator | None = None,
    hyperparameters: Mapping[int, GPHyperparameters] | None = None,
) -> DriftDataset:
    """Designed source ``grid``: for each unknown ``i``, the largest tensor grid of ``N_i`` with at most
    ``samples`` points, faces included; the per-dimension counts differ by at most one, the extra points
    going to the dimensions of largest side over lengthscale when ``hyperparameters[i]`` is known (else to
    the first dimensions). The actual ``N`` is in ``meta["design"][str(i)]["count"]``.

    Raises:
        DataError: ``samples < 2^(i n)`` (names ``data.samples``).
    """
    parts = {}
    for i in _unknown(system):
        lo, hi = system.subsystem_box(i)
        weights = None
        hp = (hyperparameters or {}).get(i)
        if hp is not None:
            shortest = hp.lengthscale_tensor(dtype=system.dtype).min(0).values
            weights = ((hi - lo) / shortest).tolist()
        try:
            design = grid_design(
                lo, hi, int(samples), weights=weights, key="data.samples", dtype=system.dtype
            )
        except DesignError as exc:
            raise DataError(
                f"data.source 'grid', subsystem {i} (N_{i} has {lo.numel()} dimensions): {exc}"
            ) from None
        x, y = measure_subsystem(system, i, design.points, noise_std=noise_std, generator=generator)
        parts[i] = (x, y, design.summary())
    return _per_subsystem_dataset(system, parts, "grid", noise_std)


def greedy_variance_dataset(
    system: StrictFeedbackSystem,
    samples: int,
    *,
    noise_std: float,
    generator: torch.Generator | None = None,
    hyperparameters: Mapping[int, GPHyperparameters] | None = None,
    design: DesignSettings | None = None,
    seed: int = 0,
    progress: bool = False,
) -> DriftDataset:
    """Designed source ``greedy_variance`` (Theory: data design), per unknown subsystem ``i``:

    * with ``hyperparameters[i]`` (fixed, e.g. the paper's): :func:`~isps_torch.design.greedy_variance_design`
      of ``samples`` inputs directly (the variance needs no targets), then one measurement at each;
    * otherwise: a pilot Sobol set of ``design.pilot`` inputs (default ``samples // 4``, at least 2) is measured
      and fitted by :func:`~isps_torch.gp.fit_gp` (``design.restarts``, ``design.max_iter``,
      ``design.learn_noise``; noise std ``noise_std``); the other inputs are designed in ``design.batches``
      batches, each conditioned on everything measured so far, measured, and followed by a refit.

    ``meta["design"][str(i)]`` records the design (counts, timings, the refits' hyperparameters).
    """
    from .gp import fit_gp  # the GP package imports nothing from here; kept local for a light import

    design = design if design is not None else DesignSettings()
    if samples < 1:
        raise DataError(f"data.samples must be >= 1, got {samples}")
    parts = {}
    for i in _unknown(system):
        lo, hi = system.subsystem_box(i)
        hp = (hyperparameters or {}).get(i)
        t0 = time.perf_counter()
        cand_seed = _seed_from(generator)
        if hp is not None:
            des = greedy_variance_design(
                hp,
                lo,
                hi,
                int(samples),
                seed=cand_seed,
                progress=progress,
                dtype=system.dtype,
                **design.greedy_kwargs(),
            )
            x, y = measure_subsystem(system, i, des.points, noise_std=noise_std, generator=generator)
            info = {**des.summary(), "hyperparameters": "fixed"}
            parts[i] = (x, y, info)
            continue
        pilot = design.pilot if design.pilot is not None else max(2, samples // 4)
        if pilot > samples:
            raise DataError(f"data.design.pilot = {pilot} exceeds data.samples = {samples}")
        pilot_design = sobol_design(lo, hi, pilot, seed=cand_seed, dtype=system.dtype)
        x, y = measure_subsystem(system, i, pilot_design.points, noise_std=noise_std, generator=generator)
        remaining = samples - pilot
        batches = min(design.batches, remaining) if remaining > 0 else 0
        sizes = [remaining // batches + (1 if b < remaining % batches else 0) for b in range(batches)]
        refits = []
        design_s = fit_s = 0.0
        for b, size in enumerate(sizes):
            tf = time.perf_counter()
            gp = fit_gp(
                system.nu(x, i),
                y,
                noise_std=max(noise_std, 1e-6),
                learn_noise=design.learn_noise,
                restarts=design.restarts,
                max_iter=design.max_iter,
                seed=seed + 97 * i + b,
                progress=progress,
            )
            fit_s += time.perf_counter() - tf
            hp_b = gp.posterior.hyperparameters()
            refits.append(hp_b.to_dict())
            des = greedy_variance_design(
                gp.posterior,
                lo,
                hi,
                size,
                seed=cand_seed + 1 + b,
                progress=progress,
                dtype=system.dtype,
                **design.greedy_kwargs(),
            )
            design_s += des.duration_s
            xb, yb = measure_subsystem(system, i, des.points, noise_std=noise_std, generator=generator)
            x, y = torch.cat([x, xb]), torch.cat([y, yb])
        info = {
            "method": "greedy_variance",
            "count": int(x.shape[0]),
            "hyperparameters": "fitted",
            "pilot": int(pilot),
            "batches": sizes,
            "refits": refits,
            "design_s": design_s,
            "fit_s": fit_s,
            "duration_s": time.perf_counter() - t0,
        }
        parts[i] = (x, y, info)
    return _per_subsystem_dataset(system, parts, "greedy_variance", noise_std)


#: The values of ``data.source``.
SOURCES = ("uniform", "trajectory", "file", "sobol", "grid", "greedy_variance")
#: The designed sources (Theory: data design).
DESIGNED_SOURCES = ("sobol", "grid", "greedy_variance")


def collect_data(
    system: StrictFeedbackSystem,
    *,
    source: str = "uniform",
    samples: int | None = None,
    noise_std: float = 0.01,
    path: str | Path | None = None,
    tau: float = 1e-3,
    generator: torch.Generator | None = None,
    hyperparameters: Mapping[int, GPHyperparameters] | None = None,
    design: DesignSettings | Mapping | None = None,
    seed: int = 0,
    progress: bool = False,
) -> DriftDataset:
    """Dispatch to one of the sources (paper Assumption 3.3; Theory: data design).

    ``samples`` defaults to 200 for the simulated sources and to every row for a file (a smaller ``samples``
    keeps the file's first rows). ``hyperparameters`` (``{i: GPHyperparameters}``, fixed ones) and ``design``
    (:class:`~isps_torch.design.DesignSettings` or a mapping of its fields) are used by the designed sources
    ``grid`` (lengthscales only orient the grid) and ``greedy_variance``; ``seed`` seeds the refits of the
    latter and ``progress`` shows its bars. ``uniform``, ``trajectory`` and ``file`` ignore them.

    Args:
        system: the plant to sample.
        source: ``uniform``, ``trajectory``, ``file``, ``grid``, ``sobol`` or ``greedy_variance``.
        samples: the number of samples (see above).
        noise_std: the measurement noise added to the targets.
        path: the data file (``source='file'``).
        tau: the finite-difference step of the ``trajectory`` source.
        generator: the random stream of the samples and the noise.
        hyperparameters: ``{i: GPHyperparameters}`` for the designed sources.
        design: :class:`~isps_torch.design.DesignSettings` (or a mapping of its fields) for ``greedy_variance``.
        seed: seeds the refits of ``greedy_variance``.
        progress: show progress bars.

    Returns:
        The :class:`DriftDataset`.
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
    if source == "sobol":
        return sobol_dataset(system, samples, noise_std=noise_std, generator=generator)
    if source == "grid":
        return grid_dataset(
            system, samples, noise_std=noise_std, generator=generator, hyperparameters=hyperparameters
        )
    if source == "greedy_variance":
        if isinstance(design, Mapping):
            design = DesignSettings(**design)
        return greedy_variance_dataset(
            system,
            samples,
            noise_std=noise_std,
            generator=generator,
            hyperparameters=hyperparameters,
            design=design,
            seed=seed,
            progress=progress,
        )
    raise DataError(f"unknown data source {source!r} (use one of {', '.join(repr(s) for s in SOURCES)})")
