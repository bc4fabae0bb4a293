"""The deterministic error bound of Lemmas 3.4–3.5 (paper §3.2, after Maddalena et al.; paper Lemmas 3.2–3.5).

**Lemma 3.4** turns a Hölder-1/2 constant into an RKHS-norm bound: if
``|f(n) - f(n')| <= L sqrt(||n - n'||)`` on ``N_i``, then

.. math::
    B = \\frac{L}{\\sqrt{2\\,\\|\\partial k / \\partial n\\|}},

where ``||dk/dn||`` is read here (the paper does not say) as the supremum over ``n, n'`` in the box of the
Euclidean norm of the kernel's gradient in its first argument (:func:`kernel_gradient_sup`).

**Lemma 3.5** then bounds the error with probability one, for noise bounded by ``sigma`` per sample:

.. math::
    |f_{i,j}(n) - \\mu_{i,j}(n)| \\le \\tilde\\eta_{i,j}\\, \\rho_{i,j}(n),\\qquad
    \\tilde\\eta_{i,j} = \\sqrt{B_{i,j}^2 - y_{i,j}^\\top (K_{i,j} + \\sigma^2 I)^{-1} y_{i,j} + N}.

The radicand is negative when the data's own regularised energy ``y^T (K + sigma^2 I)^{-1} y`` exceeds
``B^2 + N``: then no function of RKHS norm ``<= B`` explains the data with noise bounded by ``sigma``, i.e.
``B`` (or ``L``) is too small or the noise bound is violated. That is an error
(:class:`DeterministicBoundError`), never a NaN. The bound is deterministic but conservative (paper §6).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


class DeterministicBoundError(ValueError):
    """The radicand ``B^2 - y^T (K + sigma^2 I)^{-1} y + N`` of Lemma 3.5 is negative."""


def kernel_gradient_sup(
    signal_var: float,
    lengthscales: Sequence[float] | Tensor,
    lower: Sequence[float] | Tensor,
    upper: Sequence[float] | Tensor,
) -> float:
    """``sup_{n, n' in box} ||d k(n, n') / d n||_2`` for the ARD SE kernel, in closed form (Lemma 3.4).

    With ``s_d = (n_d - n'_d) / l_d``, ``||dk/dn|| = sigma_k^2 exp(-||s||^2 / 2) sqrt(sum_d s_d^2 / l_d^2)``
    and ``|n_d - n'_d| <= w_d = upper_d - lower_d``. For a fixed radius ``t = ||s||^2`` the second factor is
    largest when ``t`` is spent on the smallest lengthscales first (a fractional knapsack), which makes
    ``G(t) = max sum_d s_d^2 / l_d^2`` piecewise linear and concave; ``exp(-t) G(t)`` is then maximised over
    ``t`` in closed form on each linear piece (stationary point ``G(t) = G'(t)``) and at the piece ends.
    Isotropic case with a large box: ``sigma_k^2 / (l sqrt(e))``, at ``r = ||n - n'|| = l``.

    Args:
        signal_var: ``sigma_k^2``.
        lengthscales: ``(D,)``.
        lower, upper: the box (``D`` entries each).
    """
    ls = torch.as_tensor(lengthscales, dtype=torch.float64).flatten()
    lo = torch.as_tensor(lower, dtype=torch.float64).flatten()
    hi = torch.as_tensor(upper, dtype=torch.float64).flatten()
    if not (ls.numel() == lo.numel() == hi.numel()):
        raise ValueError(
            "lengthscales, lower and upper must have the same length, got "
            f"{ls.numel()}, {lo.numel()}, {hi.numel()}"
        )
    if not (math.isfinite(signal_var) and signal_var > 0) or not bool((ls > 0).all()):
        raise ValueError("signal_var and lengthscales must be positive")
    w = (hi - lo).clamp_min(0.0)
    order = torch.argsort(ls)
    slopes = (1.0 / ls[order] ** 2).tolist()  # weight per unit of t, largest first
    caps = ((w[order] / ls[order]) ** 2).tolist()  # t capacity of each dimension
    best = 0.0
    t0, g0 = 0.0, 0.0
    for b, c in zip(slopes, caps, strict=True):
        if c <= 0.0:
            continue
        t1, g1 = t0 + c, g0 + b * c
        cands = [t1]
        t_star = t0 + 1.0 - g0 / b
        if t0 < t_star < t1:
            cands.append(t_star)
        for t in cands:
            g = g0 + b * (t - t0)
            best = max(best, math.exp(-t) * g)
        t0, g0 = t1, g1
    return float(signal_var * math.sqrt(best))


def rkhs_norm_bound(L: float, grad_sup: float) -> float:
    """``B = L / sqrt(2 ||dk/dn||)`` (Lemma 3.4), with ``grad_sup`` from :func:`kernel_gradient_sup`.

    Args:
        L: a Lipschitz constant of the drift ``f_i`` on ``X``.
        grad_sup: ``sup ||dk/dn||`` of the kernel (:func:`kernel_gradient_sup`), positive.

    Returns:
        The RKHS-norm bound ``B``.
    """
    if not (math.isfinite(L) and L >= 0):
        raise ValueError(f"L must be finite and >= 0, got {L}")
    if not (math.isfinite(grad_sup) and grad_sup > 0):
        raise ValueError(f"grad_sup must be positive and finite, got {grad_sup}")
    return float(L / math.sqrt(2.0 * grad_sup))


@dataclass(frozen=True)
class HolderEstimate:
    """A sampled estimate of the constant ``L`` of ``|f(n) - f(n')| <= L sqrt(||n - n'||)``.

    Attributes:
        constants: per output ``j``, ``max |f_j(n) - f_j(n')| / sqrt(||n - n'||)`` over the sampled pairs — a
            *lower* estimate of the true constant (the sup is over all pairs); add a margin before using it.
        argmax: per output, the pair ``(n, n')`` that attains it.
        samples: points sampled; ``pairs``: pairs compared (all of them).
    """

    constants: tuple[float, ...]
    argmax: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...]
    samples: int
    pairs: int


def estimate_holder_constant(
    f: Callable[[Tensor], Tensor],
    lower: Sequence[float] | Tensor,
    upper: Sequence[float] | Tensor,
    samples: int = 2000,
    seed: int = 0,
    *,
    chunk: int = 256,
) -> HolderEstimate:
    """Estimate ``L`` of Lemma 3.4 from all pairs of ``samples`` uniform points of the box (plus its corners).

    Args:
        f: ``(..., D) -> (..., m)`` (or ``(...,)``), e.g. the true ``f_i`` of a simulator.
        lower, upper: the box ``N_i``.
        samples: uniform points (``seed``); all ``samples (samples - 1) / 2`` pairs are compared, in chunks.
        seed: random seed.
        chunk: rows per batch.
    """
    lo = torch.as_tensor(lower, dtype=torch.float64).flatten()
    hi = torch.as_tensor(upper, dtype=torch.float64).flatten()
    g = torch.Generator().manual_seed(seed)
    x = lo + (hi - lo) * torch.rand(samples, lo.numel(), generator=g, dtype=torch.float64)
    if lo.numel() <= 10:
        corners = torch.cartesian_prod(*[torch.stack([lo[d], hi[d]]) for d in range(lo.numel())]).reshape(
            -1, lo.numel()
        )
        x = torch.cat([x, corners])
    with torch.no_grad():
        y = f(x)
    if y.dim() == 1:
        y = y.unsqueeze(-1)
    m = y.shape[-1]
    best = torch.zeros(m, dtype=torch.float64)
    where = torch.zeros(m, 2, dtype=torch.long)
    total = x.shape[0]
    for start in range(0, total, chunk):
        xa, ya = x[start : start + chunk], y[start : start + chunk]
        dist = torch.cdist(xa, x)  # (c, total)
        diff = (ya.unsqueeze(1) - y.unsqueeze(0)).abs()  # (c, total, m)
        ratio = diff / dist.sqrt().unsqueeze(-1)
        ratio = torch.where((dist > 0).unsqueeze(-1), ratio, torch.zeros_like(ratio))
        flat = ratio.reshape(-1, m)
        v, idx = flat.max(0)
        better = v > best
        best = torch.where(better, v, best)
        rows, cols = idx // total + start, idx % total
        where[better] = torch.stack([rows, cols], -1)[better]
    return HolderEstimate(
        constants=tuple(best.tolist()),
        argmax=tuple((tuple(x[a].tolist()), tuple(x[b].tolist())) for a, b in where.tolist()),
        samples=int(total),
        pairs=int(total * (total - 1) // 2),
    )


def deterministic_eta(
    B: float | Sequence[float], y: Tensor, cholesky: Tensor, N: int | None = None
) -> float | tuple[float, ...]:
    """``eta_tilde = sqrt(B^2 - y^T (K + sigma^2 I)^{-1} y + N)`` (Lemma 3.5).

    Args:
        B: RKHS-norm bound(s) ``B_{i,j}`` (:func:`rkhs_norm_bound`), one per output (or one shared).
        y: targets ``(N,)`` for one output, or ``(n, N)``.
        cholesky: lower Cholesky factor of ``K + sigma^2 I``, ``(N, N)`` or ``(n, N, N)`` (e.g.
            ``ExactPosterior.cholesky``, which includes any recorded jitter).
        N: the number of data points (checked against ``y``; defaults to its length).

    Returns:
        ``eta_tilde`` (a float for one output, a tuple for ``n``).

    Raises:
        DeterministicBoundError: a negative radicand (names the output and the terms).
    """
    single = y.dim() == 1
    yb = y.reshape(1, -1) if single else y
    Lb = cholesky.unsqueeze(0) if cholesky.dim() == 2 else cholesky
    n, num = yb.shape
    if Lb.shape != (n, num, num):
        raise ValueError(
            f"cholesky must be ({num}, {num}) or ({n}, {num}, {num}), got {tuple(cholesky.shape)}"
        )
    if N is None:
        N = num
    if N != num:
        raise ValueError(f"N = {N} does not match the {num} targets")
    Bs = [float(B)] * n if isinstance(B, (int, float)) else [float(b) for b in B]
    if len(Bs) == 1 and n > 1:
        Bs = Bs * n
    if len(Bs) != n:
        raise ValueError(f"B must have one entry per output ({n}), got {len(Bs)}")
    v = torch.linalg.solve_triangular(Lb.to(torch.float64), yb.to(torch.float64).unsqueeze(-1), upper=False)
    energy = (v * v).sum((-1, -2)).tolist()  # y^T (K + sigma^2 I)^{-1} y
    out = []
    for j, (b, e) in enumerate(zip(Bs, energy, strict=True)):
        radicand = b * b - e + N
        if not radicand >= 0.0:
            raise DeterministicBoundError(
                f"Lemma 3.5: negative radicand for output {j}: B^2 - y^T (K + sigma^2 I)^-1 y + N = "
                f"{b * b:.6g} - {e:.6g} + {N} = {radicand:.6g} < 0; no function of RKHS norm <= B fits "
                "the data with noise bounded by sigma (B or L too small, or the noise bound violated)"
            )
        out.append(math.sqrt(radicand))
    return out[0] if single else tuple(out)
