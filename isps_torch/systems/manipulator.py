"""Two-link planar manipulator (paper §6.2): ``xi_1 = (theta_1, theta_2)``, ``xi_2 = (dtheta_1, dtheta_2)``.

.. math::
    \\dot\\xi_1 = \\xi_2,\\qquad \\dot\\xi_2 = M(\\xi_1)^{-1}(-H(\\xi_1,\\xi_2) - c(\\xi_1)) + M(\\xi_1)^{-1}\\tau

``f_1 = 0`` (known), ``b_1 = 1``, ``G = M(xi_1)^{-1}`` (known), ``f_2 = M^{-1}(-H - c)`` (unknown).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ._linalg import small_inv, small_solve
from .base import StrictFeedbackSystem


def inertia_matrix(theta: Tensor, *, mass: float = 1.0, length: float = 1.0) -> Tensor:
    """``M(xi_1)`` ``(..., 2, 2)`` for joint angles ``theta`` ``(..., 2)``.

    Args:
        theta: ``(..., 2)`` joint angles.
        mass, length: ``m``, ``l``.
    """
    c2 = torch.cos(theta[..., 1])
    m11 = 5.0 / 3.0 + c2
    m12 = 1.0 / 3.0 + 0.5 * c2
    m22 = torch.full_like(c2, 1.0 / 3.0)
    row1 = torch.stack([m11, m12], dim=-1)
    row2 = torch.stack([m12, m22], dim=-1)
    return mass * length**2 * torch.stack([row1, row2], dim=-2)


def coriolis_vector(theta: Tensor, dtheta: Tensor, *, mass: float = 1.0, length: float = 1.0) -> Tensor:
    """``H(xi_1, xi_2)`` ``(..., 2)``.

    Args:
        theta, dtheta: ``(..., 2)`` joint angles and velocities.
        mass, length: the links' ``m`` and ``l``.
    """
    s2 = torch.sin(theta[..., 1])
    w1, w2 = dtheta[..., 0], dtheta[..., 1]
    return mass * length**2 * s2.unsqueeze(-1) * torch.stack([-0.5 * w2**2 - w1 * w2, 0.5 * w1**2], dim=-1)


def gravity_vector(theta: Tensor, *, mass: float = 1.0, length: float = 1.0, gravity: float = 9.81) -> Tensor:
    """``c(xi_1)`` ``(..., 2)``.

    Args:
        theta: ``(..., 2)`` joint angles.
        mass, length, gravity: ``m``, ``l``, ``a_g``.
    """
    c1 = torch.cos(theta[..., 0])
    c12 = torch.cos(theta[..., 0] + theta[..., 1])
    return mass * gravity * length * torch.stack([1.5 * c1 + 0.5 * c12, 0.5 * c12], dim=-1)


def manipulator_system(
    *,
    mass: float = 1.0,
    length: float = 1.0,
    gravity: float = 9.81,
    lower: Sequence[float] = (-3.0, -3.0, -0.1, -0.1),
    upper: Sequence[float] = (3.0, 3.0, 0.1, 0.1),
    name: str = "manipulator",
) -> StrictFeedbackSystem:
    """The two-link manipulator with link mass ``m``, length ``l`` and gravity ``a_g`` (paper §5 defaults).

    Args:
        mass, length, gravity: ``m``, ``l``, ``a_g``.
        lower, upper: the box ``X``.
        name: the system's name.

    Returns:
        The :class:`StrictFeedbackSystem`.
    """
    for label, v in (("mass", mass), ("length", length)):
        if not v > 0:
            raise ValueError(f"manipulator {label} must be positive, got {v}")
    kw = {"mass": mass, "length": length}

    def f1(nu1: Tensor) -> Tensor:
        return torch.zeros_like(nu1)

    def f2(nu2: Tensor) -> Tensor:
        theta, dtheta = nu2[..., :2], nu2[..., 2:4]
        rhs = -coriolis_vector(theta, dtheta, **kw) - gravity_vector(theta, gravity=gravity, **kw)
        return small_solve(inertia_matrix(theta, **kw), rhs)

    def gain(x: Tensor) -> Tensor:
        return small_inv(inertia_matrix(x[..., :2], **kw))

    return StrictFeedbackSystem(
        n=2,
        couplings=[1.0],
        input_gain=gain,
        drifts=[f1, f2],
        unknown=[False, True],
        lower=list(lower),
        upper=list(upper),
        name=name,
    )
