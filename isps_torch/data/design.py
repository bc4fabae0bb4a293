"""Data design: where to measure so that ``rho_bar`` is small for a given ``N`` (``docs/theory.md``, "Data design").

Every error bound is ``ē_i = ||eta_i|| ||rho_bar_i||`` with ``rho_bar_i`` the largest posterior std over the box
``N_i`` (paper §3.2, Lemmas 3.2 and 3.4), and the posterior variance

.. math::
    \\rho_{i,j}^2(x) = k_j(x, x) - k_j(x, X)^\\top (K_j(X, X) + \\rho_f^2 I)^{-1} k_j(X, x)

does **not depend on the targets** ``y``: with fixed hyperparameters, the inputs that make it small can be chosen
before anything is measured. Three designs of ``count`` inputs in a box:

* :func:`grid_design` — the largest tensor grid with at most ``count`` points whose per-dimension counts differ
  by at most one (at least 2 per dimension, so both faces of every dimension are in the grid);
* :func:`sobol_design` — a scrambled, seeded Sobol set (:class:`torch.quasirandom.SobolEngine`);
* :func:`greedy_variance_design` — the greedy maximum-variance design: each next input is the argmax of the
  current posterior variance **summed over the outputs**, ``sum_j rho_j^2(x)`` (the trace of the posterior
  covariance of ``f_i(x)``). Summed, not maximized: the sum is smooth where the outputs' maxima cross, it
  favours points that reduce the variance of every output at once, and ``sum_j rho_j^2(x) <= ||rho_bar||^2``
  pointwise, so driving its maximum down drives the reported ``||rho_bar_i||`` down.

The greedy maximization runs over a candidate set (scrambled Sobol points of the box, points on its faces and
edges, its corners — the variance is often largest on the boundary, far from the data), then, when
``ascent_steps > 0``, refines the best few candidates by projected gradient ascent (Adam in box-scaled
coordinates, as :func:`max_posterior_std`, with the gradient from a bordered inverse). The ascent is off by
default: on both case studies it moved ``||rho_bar||`` by less than the seed-to-seed spread (manipulator
0.033-0.036, maglev ``f_3`` 0.00454-0.00458 with and without) and made the design cost 2.5-3.5x more, above one
GP fit at ``N = 400``.
The Cholesky factor ``L`` of ``K + rho_f^2 I`` is never refactorized: adding the point ``x*`` appends the row

.. math::
    \\ell = L^{-1} k(X, x^*),\\qquad d = \\sqrt{k(x^*, x^*) + \\rho_f^2 - \\|\\ell\\|^2},

and the candidates' ``V = L^{-1} K(X, C)`` (whose column norms give their variances) gain the row
``(k(x^*, C) - \\ell^\\top V) / d``, so each candidate's variance drops by that row squared: ``O(n N M)`` per
point for ``M`` candidates, ``O(n M N^2)`` for the whole design.

The design's own variance values are maxima over its candidates and ascent: after the design, ``rho_bar`` is
still computed as the global maximum over the box by :func:`~isps_torch.bounds.rho_bar.max_posterior_std`.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from ..gp.linalg import RELATIVE_JITTERS, robust_cholesky, se_kernel, se_kernel_train
from ..gp.model import GPHyperparameters
from ..gp.posterior import ExactPosterior
from ..utils.progress import progress_bar as tqdm

__all__ = [
    "MAX_CORNERS",
    "MAX_EDGE_CANDIDATES",
    "Design",
    "DesignError",
    "DesignSettings",
    "design_candidates",
    "greedy_variance_design",
    "grid_counts",
    "grid_design",
    "posterior_from_design",
    "sobol_design",
]

#: Corners are added to the candidates when ``2^D`` is at most this (as in ``max_posterior_std``).
MAX_CORNERS = 4096
#: Edge points are added when ``D 2^(D-1) * edge_points`` is at most this.
MAX_EDGE_CANDIDATES = 8192


class DesignError(ValueError):
    """An impossible design request (an empty box, a count too small for a grid, wrong shapes)."""


@dataclass(frozen=True)
class DesignSettings:
    """Options of the designed data sources (config section ``data.design``; ``docs/theory.md``, "Data design").

    Attributes:
        pilot: greedy with fitted hyperparameters: size of the pilot Sobol set that is measured and fitted
            first; default a quarter of ``samples`` (at least 2).
        batches: greedy with fitted hyperparameters: the remaining points are added in this many batches, with
            a refit (:func:`~isps_torch.gp.fit_gp`) before each.
        candidates: interior Sobol candidates of the greedy design (default ``max(4096, 8 N)``).
        face_points, edge_points: candidates per face and per edge of the box.
        ascent_steps, top_k, lr: projected ascent from the ``top_k`` best candidates per point (off by
            default: measured on both case studies, it moved ``||rho_bar||`` by less than the seed-to-seed
            spread at 2.5-3.5x the design's time).
        restarts, max_iter, learn_noise: the refits' :func:`~isps_torch.gp.fit_gp` options (a run takes them
            from its ``gp`` section).
    """

    pilot: int | None = None
    batches: int = 4
    candidates: int | None = None
    face_points: int = 256
    edge_points: int = 8
    ascent_steps: int = 0
    top_k: int = 2
    lr: float = 0.05
    restarts: int = 3
    max_iter: int = 200
    learn_noise: bool = False

    def __post_init__(self) -> None:
        for name in ("batches", "top_k", "restarts", "max_iter"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise DesignError(f"data.design.{name} must be an integer >= 1, got {v!r}")
        for name in ("face_points", "edge_points", "ascent_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise DesignError(f"data.design.{name} must be an integer >= 0, got {v!r}")
        for name, least in (("pilot", 2), ("candidates", 1)):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < least):
                raise DesignError(f"data.design.{name} must be an integer >= {least} or None, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise DesignError(f"data.design.lr must be positive, got {self.lr!r}")

    def greedy_kwargs(self) -> dict:
        """The keyword arguments of :func:`greedy_variance_design`."""
        return {
            "candidates": self.candidates,
            "face_points": self.face_points,
            "edge_points": self.edge_points,
            "ascent_steps": self.ascent_steps,
            "top_k": self.top_k,
            "lr": self.lr,
        }


@dataclass(frozen=True)
class Design:
    """Designed inputs in a box.

    Attributes:
        points: ``(count, D)`` the designed inputs, in the order they were chosen (greedy) or generated.
        method: ``"grid" | "sobol" | "greedy_variance"``.
        lower, upper: the box.
        variance: greedy only: ``(count,)`` the summed posterior variance ``sum_j rho_j^2`` at each chosen
            point just before it was added (non-increasing up to the ascent's gains); ``None`` otherwise.
        max_variance_after: greedy only: the largest summed variance over the candidates (and the last
            ascent) once every point is in: a lower estimate of ``max_x sum_j rho_j^2(x)`` (for the global
            ``rho_bar`` use :func:`~isps_torch.bounds.rho_bar.max_posterior_std`); ``None`` otherwise.
        grid_counts: grid only: points per dimension.
        candidates: greedy only: the number of candidates (Sobol, face, edge and corner points).
        ascent_steps, top_k: greedy only: the ascent settings.
        prior_points: greedy only: how many given inputs (e.g. a pilot set) the design started from.
        duration_s: wall time of the design.
    """

    points: Tensor
    method: str
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    duration_s: float
    variance: Tensor | None = None
    max_variance_after: float | None = None
    grid_counts: tuple[int, ...] | None = None
    candidates: int = 0
    ascent_steps: int = 0
    top_k: int = 0
    prior_points: int = 0

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    def summary(self) -> dict:
        """JSON-friendly description (no tensors)."""
        out = {
            "method": self.method,
            "count": self.count,
            "duration_s": float(self.duration_s),
        }
        if self.grid_counts is not None:
            out["grid_counts"] = list(self.grid_counts)
        if self.method == "greedy_variance":
            out.update(
                candidates=self.candidates,
                ascent_steps=self.ascent_steps,
                top_k=self.top_k,
                prior_points=self.prior_points,
                max_variance_after=self.max_variance_after,
            )
        return out


# ---------------------------------------------------------------------------------------------- helpers
def _box(lower, upper, dtype, device) -> tuple[Tensor, Tensor]:
    lo = torch.as_tensor(lower, dtype=dtype, device=device).flatten()
    hi = torch.as_tensor(upper, dtype=dtype, device=device).flatten()
    if lo.numel() != hi.numel() or lo.numel() == 0:
        raise DesignError(
            f"the box needs lower and upper of equal length >= 1, got {lo.numel()} and {hi.numel()}"
        )
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all() and (hi > lo).all()):
        raise DesignError(
            f"the box must be finite with upper > lower: lower {lo.tolist()} upper {hi.tolist()}"
        )
    return lo, hi


def _sobol(dim: int, count: int, seed: int, dtype, device) -> Tensor:
    """``count`` scrambled Sobol points of ``[0, 1]^dim`` (``(count, 0)`` for ``dim = 0``)."""
    if dim == 0 or count == 0:
        return torch.zeros(count, dim, dtype=dtype, device=device)
    engine = torch.quasirandom.SobolEngine(dim, scramble=True, seed=int(seed))
    return engine.draw(count, dtype=torch.float64).to(dtype=dtype, device=device)


def grid_counts(dim: int, count: int, *, key: str = "samples", weights=None) -> tuple[int, ...]:
    """Points per dimension of the largest tensor grid with at most ``count`` points whose per-dimension counts
    differ by at most one and are at least 2 (both faces of every dimension).

    The dimensions that get the extra point are those of largest ``weights`` (e.g. box side over lengthscale),
    else the first ones.

    Raises:
        DesignError: ``count < 2^dim``; the message names ``key``.
    """
    if dim < 1:
        raise DesignError(f"a grid needs at least one dimension, got {dim}")
    if count < 2**dim:
        raise DesignError(
            f"{key} = {count} is too small for a grid in {dim} dimension(s): a tensor grid that includes both "
            f"faces of every dimension needs at least 2^{dim} = {2**dim} points"
        )
    m = max(2, int(math.floor(count ** (1.0 / dim))))
    while (m + 1) ** dim <= count:  # floating-point root: fix up
        m += 1
    while m**dim > count:
        m -= 1
    extra = 0
    while extra < dim and m ** (dim - extra - 1) * (m + 1) ** (extra + 1) <= count:
        extra += 1
    order = list(range(dim))
    if weights is not None:
        w = [float(v) for v in weights]
        order = sorted(order, key=lambda k: -w[k])
    counts = [m] * dim
    for k in order[:extra]:
        counts[k] = m + 1
    return tuple(counts)


def grid_design(
    lower,
    upper,
    count: int,
    *,
    weights=None,
    key: str = "samples",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Design:
    """The largest tensor grid of the box with at most ``count`` points, faces included (:func:`grid_counts`).

    The actual number of points (``Design.count``, ``<= count``) is the product of ``Design.grid_counts``.

    Args:
        lower, upper: the box, ``(d,)`` each.
        count: the largest number of points.
        weights: per-axis weights for the counts (e.g. inverse lengthscales); ``None``: equal.
        key: the name of ``count`` in error messages (e.g. the config key).
        dtype, device: of the points.

    Examples:
        >>> d = grid_design([0.0, 0.0], [1.0, 2.0], 10)
        >>> d.grid_counts, d.count, float(d.points[:, 1].max())
        ((3, 3), 9, 2.0)
    """
    t0 = time.perf_counter()
    lo, hi = _box(lower, upper, dtype, device)
    counts = grid_counts(lo.numel(), int(count), key=key, weights=weights)
    axes = [
        torch.linspace(float(lo[k]), float(hi[k]), c, dtype=dtype, device=device)
        for k, c in enumerate(counts)
    ]
    points = torch.cartesian_prod(*axes).reshape(-1, lo.numel())
    return Design(
        points=points,
        method="grid",
        lower=tuple(lo.tolist()),
        upper=tuple(hi.tolist()),
        duration_s=time.perf_counter() - t0,
        grid_counts=counts,
    )


def sobol_design(
    lower,
    upper,
    count: int,
    *,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Design:
    """``count`` scrambled Sobol points of the box (:class:`torch.quasirandom.SobolEngine`, ``seed``); the same
    seed gives the same points.

    Args:
        lower, upper: the box, ``(d,)`` each.
        count: the number of points.
        seed: the scrambling seed.
        dtype, device: of the points.

    Returns:
        The :class:`Design`.
    """
    t0 = time.perf_counter()
    lo, hi = _box(lower, upper, dtype, device)
    if count < 1:
        raise DesignError(f"count must be >= 1, got {count}")
    u = _sobol(lo.numel(), int(count), seed, dtype, device)
    return Design(
        points=lo + u * (hi - lo),
        method="sobol",
        lower=tuple(lo.tolist()),
        upper=tuple(hi.tolist()),
        duration_s=time.perf_counter() - t0,
    )


def design_candidates(
    lower,
    upper,
    *,
    interior: int = 4096,
    face_points: int = 256,
    edge_points: int = 8,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Candidate inputs of the greedy design, ``(M, D)``: ``interior`` scrambled Sobol points of the box,
    ``face_points`` Sobol points on each of its ``2D`` faces, ``edge_points`` equispaced interior points on each
    of its ``D 2^(D-1)`` edges (when at most :data:`MAX_EDGE_CANDIDATES` in all) and its ``2^D`` corners (when
    ``2^D <= MAX_CORNERS``)."""
    lo, hi = _box(lower, upper, dtype, device)
    dim = lo.numel()
    parts = [_sobol(dim, interior, seed, dtype, device)]
    if face_points > 0:
        for k in range(dim):
            face = _sobol(dim - 1, face_points if dim > 1 else 1, seed + 1 + k, dtype, device)
            for side in (0.0, 1.0):
                col = torch.full((face.shape[0], 1), side, dtype=dtype, device=device)
                parts.append(torch.cat([face[:, :k], col, face[:, k:]], dim=1))
    n_edges = dim * 2 ** (dim - 1)
    if dim > 1 and edge_points > 0 and n_edges * edge_points <= MAX_EDGE_CANDIDATES:
        t = torch.linspace(0.0, 1.0, edge_points + 2, dtype=dtype, device=device)[1:-1]
        for k in range(dim):
            for corner in itertools.product((0.0, 1.0), repeat=dim - 1):
                fixed = torch.tensor(corner, dtype=dtype, device=device).expand(t.numel(), dim - 1)
                parts.append(torch.cat([fixed[:, :k], t[:, None], fixed[:, k:]], dim=1))
    if 2**dim <= MAX_CORNERS:
        parts.append(
            torch.tensor(list(itertools.product((0.0, 1.0), repeat=dim)), dtype=dtype, device=device)
        )
    u = torch.cat(parts)
    return lo + u * (hi - lo)


def _kernel_tensors(kernel, dtype, device) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """``(lengthscales (n, D), signal variance (n,), noise variance (n,), prior inputs or None)``."""
    if isinstance(kernel, ExactPosterior):
        kw = {"dtype": dtype, "device": device}
        noise = (kernel.noise_variance + kernel.jitter).to(**kw)
        return kernel.lengthscales.to(**kw), kernel.signal_variance.to(**kw), noise, kernel.train_x.to(**kw)
    if isinstance(kernel, GPHyperparameters):
        kw = {"dtype": dtype, "device": device}
        return (
            kernel.lengthscale_tensor(**kw),
            kernel.signal_variance(**kw),
            kernel.noise_variance(**kw),
            None,
        )
    raise TypeError(f"kernel must be a GPHyperparameters or an ExactPosterior, got {type(kernel).__name__}")


def _summed_variance(p: Tensor, x: Tensor, L: Tensor, ls: Tensor, sv: Tensor, center: Tensor) -> Tensor:
    """``sum_j rho_j^2(p)`` ``(k,)`` from the Cholesky factor: ``sigma_j^2 - ||L_j^{-1} k_j(X, p)||^2``."""
    if x.shape[0] == 0:
        return sv.sum().expand(p.shape[0]).clone()
    kc = se_kernel(p, x, ls, sv, center)  # (n, k, N)
    v = torch.linalg.solve_triangular(L, kc.transpose(-1, -2), upper=False)  # (n, N, k)
    return (sv[:, None] - (v * v).sum(-2)).sum(0)


def _summed_variance_gradient(
    p: Tensor, z: Tensor, hz: Tensor, a_inv: Tensor, ls: Tensor, sv: Tensor, center: Tensor
) -> Tensor:
    """``grad_p sum_j rho_j^2(p)`` ``(k, D)`` in closed form,
    ``2 sum_m w_jm k_j(p, X_m) (p - X_m) / l_j^2`` with ``w_j = (K_j + rho_f^2 I)^{-1} k_j(X, p)``.

    ``z = (X - c) / l_j`` ``(n, N, D)`` and ``hz = -||z||^2 / 2`` ``(n, N)`` are the scaled inputs; ``w`` comes
    from the bordered inverse ``a_inv`` (one GEMM, no triangular solve): it only steers the ascent, whose end
    points are evaluated with the Cholesky factor (:func:`_summed_variance`)."""
    if z.shape[1] == 0:
        return torch.zeros_like(p)
    zp = (p - center) / ls.unsqueeze(-2)  # (n, k, D)
    expo = zp @ z.transpose(-1, -2) + hz.unsqueeze(-2) - 0.5 * (zp * zp).sum(-1, keepdim=True)
    kc = sv[:, None, None] * torch.exp(expo.clamp_max_(0.0))  # (n, k, N)
    a = (kc @ a_inv) * kc  # w * k, a_inv symmetric
    grad = (a.sum(-1, keepdim=True) * zp - a @ z) / ls.unsqueeze(-2)  # (n, k, D)
    return 2.0 * grad.sum(0)


def _prior_inputs(x0: Tensor | None, prior_inputs: Tensor | None, dim: int, dtype, device) -> Tensor:
    """The inputs the design conditions on: a posterior's own, then ``prior_inputs`` (``(N0, D)``)."""
    priors = [t for t in (x0, prior_inputs) if t is not None]
    for t in priors:
        if t.dim() != 2 or t.shape[1] != dim:
            raise DesignError(f"prior inputs must have shape (N0, {dim}), got {tuple(t.shape)}")
    if not priors:
        return torch.zeros(0, dim, dtype=dtype, device=device)
    return torch.cat([torch.as_tensor(t, dtype=dtype, device=device) for t in priors])


class _GreedyState:
    """The growing factors of the greedy design over candidates ``C`` ``(M, D)``: ``X`` ``(total, D)``,
    ``L`` ``(n, total, total)``, ``V = L^{-1} K(X, C)`` ``(n, total, M)`` and the candidates' variances; with
    the ascent, also the inverse ``(K + rho_f^2 I)^{-1}``, bordered point by point, for its gradients."""

    def __init__(
        self, kernel, cand: Tensor, x_prior: Tensor, count: int, *, use_inverse: bool, jitters
    ) -> None:
        ls, sv, nv, _ = kernel
        self.ls, self.sv, self.nv, self.cand = ls, sv, nv, cand
        n, dim = ls.shape
        m, n0 = cand.shape[0], x_prior.shape[0]
        total = n0 + count
        dtype, device = cand.dtype, cand.device
        self.n, self.n0, self.use_inverse = n, n0, use_inverse
        self.center = None  # set by the caller (the box centre)
        self.x_buf = torch.zeros(total, dim, dtype=dtype, device=device)
        self.L_buf = torch.zeros(n, total, total, dtype=dtype, device=device)
        self.V_buf = torch.zeros(n, total, m, dtype=dtype, device=device)
        self.A_buf = torch.zeros(n, total, total, dtype=dtype, device=device) if use_inverse else None
        self.z_buf = torch.zeros(n, total, dim, dtype=dtype, device=device)  # (X - c) / l_j
        self.hz_buf = torch.zeros(n, total, dtype=dtype, device=device)  # -||z||^2 / 2
        self.jitters = tuple(jitters)
        self.x_prior = x_prior

    def condition_on_prior(self, center: Tensor) -> None:
        """Factor the prior inputs' kernel matrix and start the candidates' variances from it."""
        self.center = center
        ls, sv, n0, cand, x_prior = self.ls, self.sv, self.n0, self.cand, self.x_prior
        with torch.no_grad():
            self.var_c = sv[:, None].expand(self.n, cand.shape[0]).clone()  # (n, M): per-output variances
            if n0 > 0:
                self.x_buf[:n0] = x_prior
                self.z_buf[:, :n0] = (x_prior - center) / ls.unsqueeze(-2)
                self.hz_buf[:, :n0] = -0.5 * (self.z_buf[:, :n0] ** 2).sum(-1)
                k0 = se_kernel_train(x_prior, ls, sv) + self.nv[:, None, None] * torch.eye(
                    n0, dtype=cand.dtype, device=cand.device
                )
                L0, jit = robust_cholesky(k0, relative_jitters=self.jitters)
                self.L_buf[:, :n0, :n0] = L0
                V0 = torch.linalg.solve_triangular(L0, se_kernel(x_prior, cand, ls, sv, center), upper=False)
                self.V_buf[:, :n0] = V0
                if self.use_inverse:
                    self.A_buf[:, :n0, :n0] = torch.cholesky_inverse(L0)
                self.var_c = self.var_c - (V0 * V0).sum(-2)
                self.nv = (
                    self.nv + jit
                )  # the factor is that of K + (rho_f^2 + jitter) I: keep appending to it

    def ascend(self, N: int, score: Tensor, lo: Tensor, width: Tensor, *, steps: int, top_k: int, lr: float):
        """Projected Adam from the ``top_k`` best candidates: ``(best value, its point)``."""
        ls, sv, center = self.ls, self.sv, self.center
        top = score.topk(min(top_k, self.cand.shape[0])).indices
        u = ((self.cand[top] - lo) / width).clone()
        m1 = torch.zeros_like(u)
        m2 = torch.zeros_like(u)
        b1, b2, eps = 0.9, 0.999, 1e-8
        a_inv = self.A_buf[:, :N, :N]
        for step in range(steps):
            step_lr = lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * step / steps)))
            g = _summed_variance_gradient(
                lo + u * width, self.z_buf[:, :N], self.hz_buf[:, :N], a_inv, ls, sv, center
            )
            g = g * width  # d/du
            m1.mul_(b1).add_(g, alpha=1 - b1)
            m2.mul_(b2).addcmul_(g, g, value=1 - b2)
            mh = m1 / (1 - b1 ** (step + 1))
            vh = m2 / (1 - b2 ** (step + 1))
            u = (u + step_lr * mh / (vh.sqrt() + eps)).clamp_(0.0, 1.0)
        p = lo + u * width
        val = _summed_variance(p, self.x_buf[:N], self.L_buf[:, :N, :N], ls, sv, center)
        vmax, imax = val.max(0)
        return float(vmax), p[imax].clone()

    def append(self, N: int, point: Tensor, best_idx: Tensor | None) -> None:
        """Add ``point`` as input ``N``: one bordered row of ``L`` (and of the inverse), ``V`` and the variances.
        ``best_idx``: the candidate it is (its row of ``V`` is then exactly ``L^{-1} k(X, c)``), or ``None``."""
        ls, sv, nv, center, cand, n = self.ls, self.sv, self.nv, self.center, self.cand, self.n
        L, X = self.L_buf[:, :N, :N], self.x_buf[:N]
        with torch.no_grad():
            # the new row of L: l = L^{-1} k(X, x*), d^2 = k(x*, x*) + rho_f^2 - ||l||^2
            if best_idx is not None:
                ell = self.V_buf[:, :N, best_idx]  # (n, N)
                var_new = self.var_c[:, best_idx]
            else:
                if N > 0:
                    kx = se_kernel(point[None], X, ls, sv, center)  # (n, 1, N)
                    ell = torch.linalg.solve_triangular(L, kx.transpose(-1, -2), upper=False)[..., 0]
                else:
                    ell = torch.zeros(n, 0, dtype=cand.dtype, device=cand.device)
                var_new = sv - (ell * ell).sum(-1)
            schur = nv + var_new.clamp_min(0.0)  # (n,): d^2, the Schur complement of the bordered matrix
            diag = schur.sqrt()
            self.L_buf[:, N, :N] = ell
            self.L_buf[:, N, N] = diag
            if (
                self.use_inverse
            ):  # bordered inverse: [[A^-1 + q q^T / s, -q / s], [-q^T / s, 1 / s]], q = A^-1 b
                A_buf = self.A_buf
                if N > 0:
                    b = se_kernel(point[None], X, ls, sv, center)[:, 0]  # (n, N)
                    q = (A_buf[:, :N, :N] @ b.unsqueeze(-1)).squeeze(-1)
                    A_buf[:, :N, :N] += (q.unsqueeze(-1) * q.unsqueeze(-2)) / schur[:, None, None]
                    A_buf[:, N, :N] = -q / schur[:, None]
                    A_buf[:, :N, N] = -q / schur[:, None]
                A_buf[:, N, N] = 1.0 / schur
            self.x_buf[N] = point
            self.z_buf[:, N] = (point - center) / ls
            self.hz_buf[:, N] = -0.5 * (self.z_buf[:, N] ** 2).sum(-1)
            kc = se_kernel(point[None], cand, ls, sv, center)[:, 0]  # (n, M)
            if N > 0:
                kc = kc - (ell.unsqueeze(-2) @ self.V_buf[:, :N]).squeeze(-2)
            row = kc / diag[:, None]
            self.V_buf[:, N] = row
            self.var_c = self.var_c - row * row

    def choose(
        self, count: int, lo: Tensor, hi: Tensor, *, ascent_steps: int, top_k: int, lr: float, progress
    ):
        """Add ``count`` points, each the best candidate or, with the ascent, the best point it finds;
        returns ``(count,)`` the summed variance of each just before it was added."""
        cand, n0, width = self.cand, self.n0, hi - lo
        (n, dim), m = self.ls.shape, cand.shape[0]
        chosen_var = torch.zeros(count, dtype=cand.dtype, device=cand.device)
        bar = tqdm(
            total=count, desc=f"greedy design (D={dim}, n={n}, M={m})", disable=not progress, leave=False
        )
        for t in range(count):
            N = n0 + t
            with torch.no_grad():
                score = self.var_c.sum(0)  # (M,)
                best_val, best_idx = score.max(0)
                best_val = float(best_val)
                point = cand[best_idx].clone()
            from_candidate = True
            if ascent_steps > 0 and N > 0:
                vmax, p = self.ascend(N, score, lo, width, steps=ascent_steps, top_k=top_k, lr=lr)
                if vmax > best_val:
                    best_val, point, from_candidate = vmax, p, False
            self.append(N, point, best_idx if from_candidate else None)
            chosen_var[t] = best_val
            bar.update(1)
            if progress and (t % 16 == 0 or t == count - 1):
                bar.set_postfix(max_var=f"{best_val:.3g}")
        bar.close()
        return chosen_var


def _greedy_inputs(kernel, lower, upper, count, prior_inputs, ascent_steps, top_k, dtype, device):
    """The checked inputs of :func:`greedy_variance_design`: ``(lo, hi, kernel tensors, prior inputs)``."""
    device = torch.device(device) if device is not None else None
    lo, hi = _box(lower, upper, dtype, device)
    kernel_t = _kernel_tensors(kernel, dtype, lo.device)
    dim = kernel_t[0].shape[1]
    if lo.numel() != dim:
        raise DesignError(f"the box has {lo.numel()} dimensions, the kernel's lengthscales {dim}")
    if not isinstance(count, int) or count < 1:
        raise DesignError(f"count must be a positive integer, got {count!r}")
    if ascent_steps < 0 or top_k < 1:
        raise DesignError(f"ascent_steps must be >= 0 and top_k >= 1, got {ascent_steps}, {top_k}")
    return lo, hi, kernel_t, _prior_inputs(kernel_t[3], prior_inputs, dim, dtype, lo.device)


def greedy_variance_design(
    kernel: GPHyperparameters | ExactPosterior,
    lower,
    upper,
    count: int,
    *,
    prior_inputs: Tensor | None = None,
    candidates: int | None = None,
    face_points: int = 256,
    edge_points: int = 8,
    ascent_steps: int = 0,
    top_k: int = 2,
    lr: float = 0.05,
    seed: int = 0,
    relative_jitters: tuple[float, ...] = RELATIVE_JITTERS,
    progress: bool = False,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Design:
    """Greedy maximum-variance design of ``count`` new inputs in a box (module docstring; ``docs/theory.md``, "Data design").

    Step ``t`` adds ``argmax_x sum_j rho_j^2(x | X_{<t})``: the best candidate, then ``ascent_steps`` of projected
    Adam from the ``top_k`` best candidates (the best point found is kept). ``L`` and the candidates' variances
    are updated by one appended row per point, never refactorized. The targets are not needed (the variance
    does not depend on them).

    Args:
        kernel: the hyperparameters of the ``n`` outputs (``GPHyperparameters``: ``signal_std``,
            ``lengthscales`` ``(n, D)``, ``noise_std``), or an :class:`~isps_torch.gp.ExactPosterior` (its
            hyperparameters, its recorded jitter added to the noise, and its training inputs as prior inputs).
        lower, upper: the box (``D`` entries each).
        count: how many inputs to add.
        prior_inputs: ``(N0, D)`` inputs already measured (e.g. a pilot set); the design conditions on them
            (appended after an ``ExactPosterior``'s own inputs).
        candidates: interior Sobol candidates; default ``max(4096, 8 count)``.
        face_points, edge_points: candidates per face and per edge (:func:`design_candidates`).
        ascent_steps: projected Adam steps per point (0, the default: candidates only; then each chosen point
            is exactly the candidate maximum). On the case studies the ascent did not lower ``||rho_bar||``
            beyond the seed-to-seed spread and tripled the design's time.
        top_k: candidates refined per point.
        lr: Adam step in box-scaled coordinates, cosine-decayed to ``lr / 100``.
        seed: Sobol scrambling seed of the candidates.
        relative_jitters: jitters for the Cholesky of the prior inputs' kernel matrix (:func:`robust_cholesky`).
        progress: a tqdm bar over the points.
        dtype, device: of every tensor (float64 by default; CUDA works).

    Returns:
        A :class:`Design` with ``points`` ``(count, D)`` and, per point, the summed variance just before it
        was added.

    Examples:
        >>> hp = GPHyperparameters(signal_std=(1.0,), lengthscales=((0.2,),), noise_std=(0.01,))
        >>> d = greedy_variance_design(hp, [0.0], [1.0], 5, candidates=256, ascent_steps=0)
        >>> d.points.shape, bool((d.variance[1:] <= d.variance[:-1] + 1e-12).all())
        (torch.Size([5, 1]), True)
    """
    t0 = time.perf_counter()
    lo, hi, kernel_t, x_prior = _greedy_inputs(
        kernel, lower, upper, count, prior_inputs, ascent_steps, top_k, dtype, device
    )
    n0 = x_prior.shape[0]
    cand = design_candidates(
        lo,
        hi,
        interior=max(4096, 8 * count) if candidates is None else int(candidates),
        face_points=face_points,
        edge_points=edge_points,
        seed=seed,
        dtype=dtype,
        device=lo.device,
    )
    m = cand.shape[0]
    state = _GreedyState(
        kernel_t, cand, x_prior, count, use_inverse=ascent_steps > 0, jitters=relative_jitters
    )
    state.condition_on_prior(0.5 * (lo + hi))
    chosen_var = state.choose(count, lo, hi, ascent_steps=ascent_steps, top_k=top_k, lr=lr, progress=progress)
    return Design(
        points=state.x_buf[n0:].clone(),
        method="greedy_variance",
        lower=tuple(lo.tolist()),
        upper=tuple(hi.tolist()),
        duration_s=time.perf_counter() - t0,
        variance=chosen_var,
        max_variance_after=float(state.var_c.clamp_min(0.0).sum(0).max()),
        candidates=int(m),
        ascent_steps=int(ascent_steps),
        top_k=int(top_k),
        prior_points=int(n0),
    )


def posterior_from_design(
    design: Design, hyperparameters: GPHyperparameters, targets: Tensor | None = None
) -> ExactPosterior:
    """The exact posterior with ``hyperparameters`` at the designed inputs (zero targets by default: the
    variance, and so ``rho_bar``, does not depend on them)."""
    if targets is None:
        targets = torch.zeros(design.count, hyperparameters.num_outputs, dtype=design.points.dtype)
    return ExactPosterior.from_data(design.points, targets, hyperparameters)
