"""The RKHS (probabilistic) error bound of Lemma 3.2 (paper §3.2).

.. math::
    \\eta_{i,j} = B_{i,j} + \\sigma \\sqrt{2(\\gamma_{i,j} + 1 + \\ln(n h / \\varepsilon))},

where ``gamma_{i,j}`` is the maximum information gain of ``N`` noisy observations of ``f_{i,j}`` (Remark 3.3),

.. math::
    \\gamma = \\max_{A \\subset \\mathcal D,\\ |A| = N} \\tfrac12 \\log\\det(I + \\sigma^{-2} K_A).

The maximum over a continuous domain is not computable; :func:`greedy_information_gain` maximises greedily
over a finite *candidate set*. The objective is monotone submodular, so the greedy value ``g`` satisfies
``g <= gamma_C <= e/(e-1) g`` where ``gamma_C`` is the maximum *over that candidate set* (Nemhauser et al.,
1978).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gp.linalg import se_kernel
from ..gp.model import GPHyperparameters
from ..gp.posterior import ExactPosterior

KernelFn = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class InformationGain:
    """Greedy estimate of the maximum information gain ``gamma`` over a candidate set.

    Attributes:
        greedy_value: ``1/2 log det(I + sigma^-2 K_A)`` for the greedy set ``A`` (a lower bound on
            ``gamma_C``).
        upper_estimate: ``e/(e-1) * greedy_value``, an upper bound on ``gamma_C`` (submodularity).
        budget: ``|A|`` (repeated points allowed: each is another noisy observation).
        num_candidates: size of the candidate set.
        noise_var: ``sigma^2``.
        selected: indices of the chosen candidates, in order.
        gains: the increment ``1/2 log(1 + sigma^-2 s_t^2)`` of each step (non-increasing).
        scope: says that ``gamma_C`` is the maximum over this candidate set, not over the continuous domain.
    """

    greedy_value: float
    upper_estimate: float
    budget: int
    num_candidates: int
    noise_var: float
    selected: tuple[int, ...]
    gains: tuple[float, ...]
    scope: str


def _resolve_kernel(kernel, output: int | None) -> tuple[KernelFn, float | None]:
    if isinstance(kernel, ExactPosterior):
        j = 0 if output is None and kernel.num_outputs == 1 else output
        if j is None:
            raise ValueError(f"the posterior has n = {kernel.num_outputs} outputs: give output=j")
        ls, sv = kernel.lengthscales[j : j + 1], kernel.signal_variance[j : j + 1]
        return (lambda a, b: se_kernel(a, b, ls, sv)[0]), float(kernel.noise_variance[j])
    if isinstance(kernel, GPHyperparameters):
        j = 0 if output is None and kernel.num_outputs == 1 else output
        if j is None:
            raise ValueError(f"the hyperparameters have n = {kernel.num_outputs} outputs: give output=j")
        ls = kernel.lengthscale_tensor()[j : j + 1]
        sv = kernel.signal_variance()[j : j + 1]
        return (lambda a, b: se_kernel(a, b, ls.to(a), sv.to(a))[0]), kernel.noise_std[j] ** 2
    if callable(kernel):
        return kernel, None
    raise TypeError(
        "kernel must be a callable k(A, B) -> (|A|, |B|), an ExactPosterior or GPHyperparameters, "
        f"got {kernel!r}"
    )


def greedy_information_gain(
    kernel: KernelFn | ExactPosterior | GPHyperparameters,
    candidates: Tensor,
    *,
    budget: int,
    noise_var: float | None = None,
    output: int | None = None,
    chunk: int = 1024,
) -> InformationGain:
    """Greedy maximisation of ``1/2 log det(I + sigma^-2 K_A)``, ``|A| = budget``, over ``candidates`` (Lemma
    3.2's ``gamma``; Remark 3.3).

    Each step adds the candidate with the largest posterior variance ``s_t^2`` given the points chosen so far
    (the largest marginal gain ``1/2 log(1 + s_t^2 / sigma^2)``); the posterior variances of all candidates
    are updated by a rank-one (pivoted-Cholesky) step, so the cost is ``O(C budget^2)`` time and
    ``O(C budget)`` memory, with one kernel column per step.

    Args:
        kernel: ``k(A, B) -> (|A|, |B|)``, or an :class:`ExactPosterior` / :class:`GPHyperparameters` whose SE
            kernel of output ``output`` is used (then ``noise_var`` defaults to its ``rho_f^2``).
        candidates: ``(C, D)`` candidate inputs.
        budget: ``|A|``, typically the number of data points ``N``.
        noise_var: ``sigma^2``.
        output: which output's kernel (required when there are several).
        chunk: batch size for the kernel diagonal.

    Returns:
        An :class:`InformationGain` (greedy value, ``e/(e-1)`` upper estimate, the chosen points).
    """
    fn, default_noise = _resolve_kernel(kernel, output)
    noise_var = default_noise if noise_var is None else float(noise_var)
    if noise_var is None or not (math.isfinite(noise_var) and noise_var > 0):
        raise ValueError(f"noise_var must be positive and finite, got {noise_var}")
    if candidates.dim() != 2 or candidates.shape[0] < 1:
        raise ValueError(f"candidates must be (C, D) with C >= 1, got {tuple(candidates.shape)}")
    if not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive integer, got {budget!r}")
    x = candidates
    num = x.shape[0]
    with torch.no_grad():
        var = torch.cat(
            [torch.diagonal(fn(x[k : k + chunk], x[k : k + chunk])) for k in range(0, num, chunk)]
        ).to(torch.float64)
        factors = torch.zeros(budget, num, dtype=torch.float64, device=x.device)
        selected: list[int] = []
        gains: list[float] = []
        for t in range(budget):
            s = int(torch.argmax(var))
            vs = float(var[s].clamp_min(0.0))
            gains.append(0.5 * math.log1p(vs / noise_var))
            selected.append(s)
            col = fn(x, x[s : s + 1])[:, 0].to(torch.float64)
            if t > 0:
                col = col - factors[:t].T @ factors[:t, s]
            c = col / math.sqrt(noise_var + vs)
            factors[t] = c
            var = (var - c * c).clamp_min(0.0)
    value = float(sum(gains))
    return InformationGain(
        greedy_value=value,
        upper_estimate=value * math.e / (math.e - 1.0),
        budget=budget,
        num_candidates=num,
        noise_var=noise_var,
        selected=tuple(selected),
        gains=tuple(gains),
        scope=f"over this candidate set of {num} points (not the continuous domain)",
    )


def rkhs_eta(B: float, sigma: float, gamma: float, n: int, h: int, eps: float) -> float:
    """``eta_{i,j} = B + sigma sqrt(2 (gamma + 1 + ln(n h / eps)))`` (Lemma 3.2).

    Args:
        B: an upper bound of the RKHS norm ``||f_{i,j}||_k`` (e.g.
            :func:`~isps_torch.bounds.rkhs_norm_bound`).
        sigma: the sub-Gaussian constant of the noise (``rho_f`` for Gaussian noise).
        gamma: the maximum information gain (use :attr:`InformationGain.upper_estimate`).
        n, h: subsystem dimension and number of subsystems (the union bound over ``n h`` outputs).
        eps: total failure probability ``epsilon`` in ``(0, 1)``; the bound holds for all outputs jointly with
            probability ``>= 1 - eps``.
    """
    for label, v in (("B", B), ("sigma", sigma), ("gamma", gamma)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{label} must be finite and >= 0, got {v}")
    if not (isinstance(n, int) and isinstance(h, int) and n >= 1 and h >= 1):
        raise ValueError(f"n and h must be positive integers, got n={n!r}, h={h!r}")
    if not (0.0 < eps < 1.0):
        raise ValueError(f"eps must be in (0, 1), got {eps}")
    return float(B + sigma * math.sqrt(2.0 * (gamma + 1.0 + math.log(n * h / eps))))
