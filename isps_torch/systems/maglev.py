"""Magnetic levitation (paper §6.1, parameters of paper §5).

.. math::
    \\dot\\xi_1 = \\xi_2 / M,\\quad \\dot\\xi_2 = \\xi_3/(2\\alpha) - M g,\\quad
    \\dot\\xi_3 = -(2R/\\alpha)(1-\\xi_1)\\xi_3 + 2\\sqrt{\\xi_3}\\,\\upsilon

In strict-feedback form (h = 3, n = 1): ``b_1 = 1/M``, ``b_2 = 1/(2 alpha)``, ``f_1 = 0`` (known),
``f_2 = -M g`` and ``f_3 = -(2R/alpha)(1 - xi_1) xi_3`` (unknown), ``G = 2 sqrt(xi_3)``.
``sqrt(xi_3)`` needs ``xi_3 > 0``: there the gain is NaN (a trajectory status, never a silent value), and the
square root is taken of a safe branch so that gradients stay finite where the masked branch is not taken.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .base import StrictFeedbackSystem


def maglev_system(
    *,
    mass: float = 1.0,
    gravity: float = 9.81,
    resistance: float = 1.0,
    alpha: float = 0.5,
    lower: Sequence[float] = (0.0, -6.0, 0.0),
    upper: Sequence[float] = (4.0, 6.0, 18.0),
    name: str = "maglev",
) -> StrictFeedbackSystem:
    """The magnetic levitation system with parameters ``M``, ``g``, ``R``, ``alpha`` (paper §5 defaults).

    Args:
        mass, gravity, resistance, alpha: ``M``, ``g``, ``R``, ``alpha``.
        lower, upper: the box ``X``.
        name: the system's name.

    Returns:
        The :class:`StrictFeedbackSystem`.
    """
    for label, v in (("mass", mass), ("alpha", alpha)):
        if not v > 0:
            raise ValueError(f"maglev {label} must be positive, got {v}")

    def f1(nu1: Tensor) -> Tensor:
        return torch.zeros_like(nu1[..., :1])

    def f2(nu2: Tensor) -> Tensor:
        return torch.full_like(nu2[..., :1], -mass * gravity)

    def f3(nu3: Tensor) -> Tensor:
        return -(2.0 * resistance / alpha) * (1.0 - nu3[..., 0:1]) * nu3[..., 2:3]

    def gain(x: Tensor) -> Tensor:
        x3 = x[..., 2]
        positive = x3 > 0
        safe = torch.where(positive, x3, torch.ones_like(x3))
        return torch.where(positive, 2.0 * torch.sqrt(safe), torch.full_like(x3, float("nan")))

    return StrictFeedbackSystem(
        n=1,
        couplings=[1.0 / mass, 1.0 / (2.0 * alpha)],
        input_gain=gain,
        drifts=[f1, f2, f3],
        unknown=[False, True, True],
        lower=list(lower),
        upper=list(upper),
        name=name,
    )


def maglev_equilibrium(
    v_hat: float, gains: Sequence[float], *, mass: float = 1.0, gravity: float = 9.81, alpha: float = 0.5
) -> Tensor:
    """Equilibrium of the exact-model closed loop under constant ``v_hat`` when ``b_1 = b_2 = 1``:
    ``xi_1 = v_hat / (l1 + l3 (1 + l1 l2))``, ``xi_2 = 0``, ``xi_3 = 2 alpha M g`` (paper §5).

    Args:
        v_hat: the constant input ``v_hat``.
        gains: ``[l1, l2, l3]``.
        mass, gravity, alpha: the system's ``M``, ``g``, ``alpha``.

    Returns:
        ``(3,)`` the equilibrium ``xi*``.
    """
    l1, l2, l3 = gains
    return torch.tensor(
        [v_hat / (l1 + l3 * (1 + l1 * l2)), 0.0, 2 * alpha * mass * gravity], dtype=torch.float64
    )
