"""Classic fixed-step fourth-order Runge–Kutta, batched over any leading shape (Concepts: simulation).

The solver is kept apart from the vector field and from the save grid (as in diffrax/torchdiffeq): the vector
field is any ``F(t, x) -> dx/dt`` on ``(..., d)`` tensors; the grid is ``t0 + k*dt``; what is stored is chosen
by ``save_every`` (decimation, always keeping ``t0`` and ``t_final``) and ``observe`` (a reduction of the state,
e.g. the closeness of a pair, so that 10,000 pairs x 2,000 steps fit in memory).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..utils.types import VectorField


class TimeGridError(ValueError):
    """A horizon that the step does not divide, or a non-positive step/horizon."""


def num_steps(t_final: float, dt: float, t0: float = 0.0, *, rtol: float = 1e-9) -> int:
    """Number of RK4 steps from ``t0`` to ``t_final``; an error unless ``dt`` divides the horizon.

    Args:
        t_final: the end time.
        dt: the step.
        t0: the start time.
        rtol: the relative tolerance on ``(t_final - t0) / dt`` being an integer.

    Returns:
        The number of steps.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise TimeGridError(f"the step dt must be positive and finite, got {dt}")
    horizon = t_final - t0
    if not (math.isfinite(horizon) and horizon > 0):
        raise TimeGridError(f"the horizon t_final - t0 must be positive and finite, got {horizon}")
    k = round(horizon / dt)
    if k < 1 or abs(k * dt - horizon) > rtol * max(1.0, abs(horizon)):
        raise TimeGridError(
            f"the step dt = {dt} does not divide the horizon {horizon} (t_final = {t_final}, t0 = {t0}): "
            f"{horizon / dt:.12g} steps"
        )
    return int(k)


def save_indices(steps: int, save_every: int | None) -> list[int]:
    """Step indices stored for a grid of ``steps`` steps: every ``save_every``-th, always ``0`` and ``steps``.

    ``save_every=None`` stores only the endpoints.

    Args:
        steps: the number of steps.
        save_every: the stride (``None``: endpoints only).

    Returns:
        The indices, increasing.
    """
    if save_every is None:
        return [0, steps]
    if save_every < 1:
        raise ValueError(f"save_every must be >= 1, got {save_every}")
    idx = list(range(0, steps + 1, save_every))
    if idx[-1] != steps:
        idx.append(steps)
    return idx


def rk4_step(func: VectorField, t: float | Tensor, x: Tensor, dt: float) -> Tensor:
    """One classic RK4 step of ``dx/dt = func(t, x)`` from ``(t, x)`` over ``dt``.

    The stage times ``t, t + dt/2, t + dt`` are passed to ``func`` as given (Python floats on the integrators'
    grids, so that a time-varying input sees exact stage times).

    Args:
        func: the vector field ``func(t, x)``.
        t: the time.
        x: ``(..., d)`` the state.
        dt: the step.

    Returns:
        The state after the step, ``(..., d)``.
    """
    half = 0.5 * dt
    # fused ``x + a*k`` (one kernel each) and in-place accumulation into a fresh tensor: 7 elementwise
    # passes per step instead of 13, and autograd-safe (``add`` saves nothing for backward)
    k1 = func(t, x)
    k2 = func(t + half, torch.add(x, k1, alpha=half))
    k3 = func(t + half, torch.add(x, k2, alpha=half))
    k4 = func(t + dt, torch.add(x, k3, alpha=dt))
    acc = torch.add(k1, k2, alpha=2.0)
    acc.add_(k3, alpha=2.0).add_(k4)
    return torch.add(x, acc, alpha=dt / 6.0)


@dataclass(frozen=True)
class RK4Solution:
    """States (or observations) on the saved grid.

    Attributes:
        t: ``(T,)`` saved times (includes ``t0`` and ``t_final``).
        y: ``(T, ...)``: the state ``(T, ..., d)`` or what ``observe`` returned at each saved time.
        steps: number of RK4 steps taken.
    """

    t: Tensor
    y: Tensor
    steps: int


class RK4:
    """Fixed-grid classic RK4 (order 4), with keyword-only options.

    Examples:
        >>> import torch
        >>> sol = RK4().integrate(lambda t, x: -x, torch.ones(3, 1, dtype=torch.float64), t_final=1.0, dt=0.01)
        >>> import math
        >>> float((sol.y[-1] - math.exp(-1.0)).abs().max()) < 1e-9
        True
    """

    order = 4

    def integrate(
        self,
        func: VectorField,
        x0: Tensor,
        *,
        t_final: float,
        dt: float,
        t0: float = 0.0,
        save_every: int | None = 1,
        observe: Callable[[Tensor, Tensor], Tensor] | None = None,
    ) -> RK4Solution:
        steps = num_steps(t_final, dt, t0)
        idx = save_indices(steps, save_every)
        times = [t0 + k * dt for k in idx]

        def observed(k: int, x: Tensor) -> Tensor:
            return observe(torch.as_tensor(times[k], dtype=x.dtype), x) if observe is not None else x

        # the saved grid is written into one preallocated tensor (no list + stack: that would hold every
        # saved state twice at the end, which is what bounds memory at 10,000 pairs)
        first = observed(0, x0)
        out = first.new_empty((len(idx), *first.shape))
        out[0] = first
        x, j = x0, 1
        for k in range(steps):
            x = rk4_step(func, t0 + k * dt, x, dt)
            if j < len(idx) and idx[j] == k + 1:
                out[j] = observed(j, x)
                j += 1
        return RK4Solution(t=torch.tensor(times, dtype=x0.dtype, device=x0.device), y=out, steps=steps)


def odeint_rk4(
    func: VectorField,
    x0: Tensor,
    *,
    t_final: float,
    dt: float,
    t0: float = 0.0,
    save_every: int | None = 1,
    observe: Callable[[Tensor, Tensor], Tensor] | None = None,
) -> RK4Solution:
    """Integrate ``dx/dt = func(t, x)`` from ``x0`` ``(..., d)`` with classic RK4 on the grid ``t0 + k*dt``.

    Args:
        func: the vector field, batched over leading dims.
        x0: initial states ``(..., d)``.
        t_final: end time; ``dt`` must divide ``t_final - t0`` (else :class:`TimeGridError`).
        dt: the fixed step.
        save_every: store every ``save_every``-th step (``1``: all; ``None``: only the endpoints).
        observe: if given, store ``observe(t, x)`` instead of ``x`` (a reduction that saves memory).
        t0: start time.
    """
    return RK4().integrate(func, x0, t_final=t_final, dt=dt, t0=t0, save_every=save_every, observe=observe)
