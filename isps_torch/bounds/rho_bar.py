"""``rho_bar``: the maximum posterior std over the box (paper §3.2, after eq. (variance_i)).

.. math::
    \\bar\\rho_{i,j} = \\max_{\\nu_i \\in \\mathcal N_i} \\rho_{i,j}(\\nu_i), \\qquad
    \\|\\bar\\rho_i\\| = \\big(\\textstyle\\sum_j \\bar\\rho_{i,j}^2\\big)^{1/2}.

A global maximum over a box: the posterior variance is evaluated at many starts (a scrambled Sobol set plus
the box corners, where the variance is often largest, far from the data), and the best starts of each output
are refined by projected gradient ascent (Adam on the variance in box-scaled coordinates ``u in [0, 1]^D``,
clamped to the box after each step). The value reported is the largest variance *evaluated*, so it is a lower
estimate of the true maximum that the ascent makes tight in practice.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gp.posterior import ExactPosterior

#: Box corners are added to the starts when ``2^D`` is at most this.
MAX_CORNERS = 4096


@dataclass(frozen=True)
class RhoBar:
    """The maximum posterior std of one subsystem over its box ``N_i``.

    Attributes:
        rho_bar: ``(rho_bar_{i,1}, ..., rho_bar_{i,n})``.
        argmax: for each output, the point of ``N_i`` (``D`` coordinates) where it was found.
        norm: ``||rho_bar_i||_2``.
        best_start: for each output, the largest std among the starts (before the ascent):
            ``rho_bar - best_start`` is what the ascent added.
        starts: number of start points evaluated (Sobol points plus corners).
        ascent_steps, top_k: ascent settings used.
        lower, upper: the box.
    """

    rho_bar: tuple[float, ...]
    argmax: tuple[tuple[float, ...], ...]
    norm: float
    best_start: tuple[float, ...]
    starts: int
    ascent_steps: int
    top_k: int
    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def as_tensor(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """``rho_bar`` as a ``(n,)`` tensor."""
        return torch.tensor(self.rho_bar, dtype=dtype)


def _chunked_variance(posterior: ExactPosterior, x: Tensor, chunk: int) -> Tensor:
    return torch.cat([posterior.variance(x[k : k + chunk]) for k in range(0, x.shape[0], chunk)])


def max_posterior_std(
    posterior: ExactPosterior,
    lower: Tensor,
    upper: Tensor,
    *,
    starts: int = 4096,
    ascent_steps: int = 200,
    top_k: int = 16,
    lr: float = 0.02,
    seed: int = 0,
    chunk: int = 4096,
) -> RhoBar:
    """``rho_bar_{i,j} = max over the box of rho_{i,j}`` for every output ``j`` (paper Lemmas 3.2, 3.4, 3.5; docs/theory.md).

    Args:
        posterior: the :class:`~isps_torch.gp.posterior.ExactPosterior` of subsystem ``i``.
        lower, upper: the box ``N_i`` (``D`` entries each), e.g. ``system.subsystem_box(i)``.
        starts: scrambled Sobol points (:class:`torch.quasirandom.SobolEngine`, ``seed``); the ``2^D`` corners
            are added when ``2^D <= MAX_CORNERS``.
        ascent_steps: Adam steps of the projected ascent (0: starts only).
        top_k: how many of the best starts of each output are refined.
        lr: Adam step in box-scaled coordinates (fraction of the box side), cosine-decayed to ``lr / 100``.
        seed: Sobol scrambling seed.
        chunk: evaluation batch size (memory ``n * chunk * N``).

    Returns:
        A :class:`RhoBar`.
    """
    dtype, device = posterior.train_x.dtype, posterior.train_x.device
    lo = torch.as_tensor(lower, dtype=dtype, device=device).flatten()
    hi = torch.as_tensor(upper, dtype=dtype, device=device).flatten()
    dim, n = posterior.input_dim, posterior.num_outputs
    if lo.numel() != dim or hi.numel() != dim:
        raise ValueError(
            f"the box must have D = {dim} entries, got lower {lo.numel()} and upper {hi.numel()}"
        )
    if not bool((hi > lo).all()):
        raise ValueError(f"the box is empty: lower {lo.tolist()} upper {hi.tolist()}")
    if starts < 1 or top_k < 1 or ascent_steps < 0:
        raise ValueError("starts and top_k must be >= 1 and ascent_steps >= 0")
    width = hi - lo

    sobol = torch.quasirandom.SobolEngine(dim, scramble=True, seed=seed)
    u0 = sobol.draw(starts, dtype=torch.float64).to(dtype=dtype, device=device)
    if 2**dim <= MAX_CORNERS:
        corners = torch.tensor(list(itertools.product((0.0, 1.0), repeat=dim)), dtype=dtype, device=device)
        u0 = torch.cat([u0, corners])
    with torch.no_grad():
        var0 = _chunked_variance(posterior, lo + u0 * width, chunk)  # (S, n)
    best_var, best_idx = var0.max(0)  # (n,)
    best_u = u0[best_idx].clone()  # (n, D)
    best_start = best_var.sqrt()

    if ascent_steps > 0:
        k = min(top_k, u0.shape[0])
        top = var0.topk(k, dim=0).indices  # (k, n)
        u = u0[top.T.reshape(-1)].clone().requires_grad_(True)  # (n*k, D), rows of output j: j*k .. j*k+k-1
        rows = torch.arange(n, device=device).repeat_interleave(k)
        opt = torch.optim.Adam([u], lr=lr)
        for step in range(ascent_steps):
            for group in opt.param_groups:
                group["lr"] = lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * step / ascent_steps)))
            opt.zero_grad()
            var = posterior.variance(lo + u * width)[torch.arange(u.shape[0], device=device), rows]
            (-var.sum()).backward()
            opt.step()
            with torch.no_grad():
                u.clamp_(0.0, 1.0)
        with torch.no_grad():
            var = posterior.variance(lo + u * width)[torch.arange(u.shape[0], device=device), rows].reshape(
                n, k
            )
            v, i = var.max(1)
            better = v > best_var
            best_var = torch.where(better, v, best_var)
            cand = u.detach().reshape(n, k, dim)[torch.arange(n, device=device), i]
            best_u = torch.where(better.unsqueeze(-1), cand, best_u)

    rho_bar = best_var.clamp_min(0.0).sqrt()
    argmax = (lo + best_u * width).clamp(lo, hi)
    return RhoBar(
        rho_bar=tuple(rho_bar.tolist()),
        argmax=tuple(tuple(r) for r in argmax.tolist()),
        norm=float(torch.linalg.vector_norm(rho_bar)),
        best_start=tuple(best_start.tolist()),
        starts=int(u0.shape[0]),
        ascent_steps=int(ascent_steps),
        top_k=int(top_k),
        lower=tuple(lo.tolist()),
        upper=tuple(hi.tolist()),
    )
