"""The input a run certifies and simulates for: ``v_hat(t)`` and the input deviation (``docs/theory.md``).

Read by the certify stage (the region and the certified set are computed for this input), by the simulate
stage (the common input of every pair) and by the shard workers; it depends on the config alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from ..config import SimConfig
from .common import F64


def region_inputs(cfg) -> tuple[list[float], float, float]:
    """``(v_hat_0, Delta, Delta_pairs)`` the region is computed for (``docs/theory.md``, the certified
    region).

    ``v_hat_0`` is ``sim.v_hat`` (its ``constant``, the mean of a sinusoidal input); ``Delta`` the largest
    ``||v_hat(t) - v_hat_0||`` it must allow: ``||amplitude||`` of a time-varying input plus ``Delta_pairs``,
    the largest ``||Delta||`` of ``region_input`` and ``certified_input`` pairs (``region.input_deviation``;
    default 0.1 when ``sim.families`` has one of them, else 0).
    """
    vc = cfg.sim.v_hat
    if isinstance(vc, list):
        v0, amp = list(vc), 0.0
    else:
        v0 = list(vc.constant)
        amp = 0.0
        if vc.amplitude is not None and vc.frequency > 0:
            amp = math.sqrt(math.fsum(a * a for a in vc.amplitude))
    pairs_dev = cfg.region.input_deviation
    if pairs_dev is None:
        pairs_dev = 0.1 if {"region_input", "certified_input"} & set(cfg.sim.families) else 0.0
    return [float(v) for v in v0], float(amp + pairs_dev), float(pairs_dev)


def v_hat_function(sc: SimConfig, device) -> tuple[Callable[[Tensor], Tensor], bool]:
    """``v_hat(t)`` (n,) from ``sim.v_hat``, and whether it varies in time."""
    vc = sc.v_hat
    if isinstance(vc, list):
        const = torch.tensor(vc, dtype=F64, device=device)
        return (lambda t: const), False
    const = torch.tensor(vc.constant, dtype=F64, device=device)
    if vc.amplitude is None or vc.frequency == 0:
        return (lambda t: const), False
    amp = torch.tensor(vc.amplitude, dtype=F64, device=device)
    w, ph = 2 * math.pi * vc.frequency, vc.phase

    def v(t):
        return const + amp * torch.sin(w * torch.as_tensor(t, dtype=F64, device=device) + ph)

    return v, True
