"""A user-defined strict-feedback system, loaded by a config through ``system: {factory: ...}``.

A damped pendulum-like chain (h = 2, n = 1) with a state-dependent input gain:

    xi1' = -0.5 sin(xi1) + b xi2            (f_1 known)
    xi2' = -sin(xi1) - damping xi2 + (1.5 + 0.5 cos xi1) u   (f_2 unknown, learned by a GP)
"""

from __future__ import annotations

import torch

from isps_torch import StrictFeedbackSystem


def make_system(coupling: float = 1.0, damping: float = 0.2, half_width: float = 2.0) -> StrictFeedbackSystem:
    def f1(nu1):
        return -0.5 * torch.sin(nu1)

    def f2(nu2):
        return -torch.sin(nu2[..., :1]) - damping * nu2[..., 1:2]

    def gain(x):
        return 1.5 + 0.5 * torch.cos(x[..., 0])

    return StrictFeedbackSystem(
        n=1,
        couplings=[coupling],
        input_gain=gain,
        drifts=[f1, f2],
        unknown=[False, True],
        lower=[-half_width, -half_width],
        upper=[half_width, half_width],
        name="user_pendulum",
    )
