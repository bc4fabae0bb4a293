"""Bounds ``L_{psi_j xi_k} >= sup_X ||d psi_j / d xi_k||_2`` on the virtual controls' Jacobians
(Theory: Theorem 4.1 in our notation).

Theorem 4.1 needs, for ``j = 1..h-1`` and ``k = 1..j``,

.. math::
    L_{\\psi_j\\xi_k} \\ge \\sup_{x \\in X} \\big\\| \\partial\\psi_j / \\partial\\xi_k (x) \\big\\|_2

(the spectral norm of an ``n x n`` block, Theory: the setting). The supremum is estimated, not
proved: a dense sample of
``X`` (a scrambled Sobol sequence plus the corners of the box), then projected gradient ascent on the spectral
norm from the best sampled points of each block, and finally a stated relative margin,
``L = (1 + margin) * max found``. The Jacobians are exact (autograd through the controller's recursion),
batched over all points at once.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .backstepping import BacksteppingController

Table = tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class PsiLipschitz:
    """Estimated bounds on ``||d psi_j / d xi_k||_2`` over the box ``X``.

    Attributes:
        L: ``L[j-1][k-1]``, ``j = 1..h-1``, ``k = 1..j``: the bound the theorem uses, ``(1 + margin) * raw``.
        raw: the largest spectral norm found (sampling and ascent), without margin.
        sampled: the largest spectral norm over the dense sample alone (before ascent).
        argmax: ``argmax[j-1][k-1]``: the state ``x`` (length ``d``) where ``raw`` was found.
        margin: the relative margin applied (``L = (1 + margin) raw``).
        h: number of subsystems of the controller.
        n: dimension of each subsystem.
        samples: number of sampled states (Sobol points plus corners).
        ascent_steps: projected gradient-ascent steps per start.
        ascent_starts: starts per block.
        seed: seed of the Sobol scrambling and of the corner subsample.
        nonfinite: number of sampled states where some Jacobian entry was not finite (their blocks are +inf).
    """

    L: Table
    raw: Table
    sampled: Table
    argmax: tuple[tuple[tuple[float, ...], ...], ...]
    margin: float
    h: int
    n: int
    samples: int
    ascent_steps: int
    ascent_starts: int
    seed: int
    nonfinite: int = 0

    @property
    def rows(self) -> int:
        """Number of virtual controls covered (``h - 1`` for a complete estimate)."""
        return len(self.L)

    def _check(self, j: int, k: int) -> None:
        if not 1 <= j <= self.rows:
            raise IndexError(f"psi index j must be in 1..{self.rows}, got {j}")
        if not 1 <= k <= j:
            raise IndexError(
                f"xi index k must be in 1..j = 1..{j}, got {k} (psi_j depends on xi_1..xi_j only)"
            )

    def value(self, j: int, k: int) -> float:
        """``L_{psi_j xi_k}`` (1-based ``j``, ``k``), margin included."""
        self._check(j, k)
        return self.L[j - 1][k - 1]

    def raw_value(self, j: int, k: int) -> float:
        """The largest ``||d psi_j / d xi_k||_2`` found, without margin."""
        self._check(j, k)
        return self.raw[j - 1][k - 1]

    def where(self, j: int, k: int) -> tuple[float, ...]:
        """The state where :meth:`raw_value` was found."""
        self._check(j, k)
        return self.argmax[j - 1][k - 1]

    def row_sum(self, j: int) -> float:
        """``sum_{k <= j} L_{psi_j xi_k}``: what stage ``j + 1``'s gain condition adds to its threshold."""
        if not 1 <= j <= self.rows:
            raise IndexError(f"psi index j must be in 1..{self.rows}, got {j}")
        return float(math.fsum(self.L[j - 1]))

    def to_dict(self) -> dict:
        """Strict-JSON-safe values (non-finite numbers become ``None``)."""

        def clean(t: object) -> object:
            if isinstance(t, (tuple, list)):
                return [clean(v) for v in t]
            if isinstance(t, float) and not math.isfinite(t):
                return None
            return t

        return {
            "L": clean(self.L),
            "raw": clean(self.raw),
            "sampled": clean(self.sampled),
            "argmax": clean(self.argmax),
            "margin": self.margin,
            "h": self.h,
            "n": self.n,
            "samples": self.samples,
            "ascent_steps": self.ascent_steps,
            "ascent_starts": self.ascent_starts,
            "seed": self.seed,
            "nonfinite": self.nonfinite,
        }

    @staticmethod
    def from_rows(rows: Sequence[PsiLipschitz]) -> PsiLipschitz:
        """Concatenate single-row estimates ``[row 1, row 2, ...]`` (as :func:`auto_gains` produces them)."""
        if not rows:
            raise ValueError("from_rows needs at least one estimate")
        first = rows[0]
        return PsiLipschitz(
            L=tuple(r for e in rows for r in e.L),
            raw=tuple(r for e in rows for r in e.raw),
            sampled=tuple(r for e in rows for r in e.sampled),
            argmax=tuple(r for e in rows for r in e.argmax),
            margin=first.margin,
            h=first.h,
            n=first.n,
            samples=first.samples,
            ascent_steps=first.ascent_steps,
            ascent_starts=first.ascent_starts,
            seed=first.seed,
            nonfinite=sum(e.nonfinite for e in rows),
        )


def psi_jacobians(
    controller: BacksteppingController,
    x: Tensor,
    rows: Sequence[int] | None = None,
    *,
    create_graph: bool = False,
) -> dict[int, Tensor]:
    """Exact Jacobians ``d psi_j / d nu_j`` at states ``x`` ``(B, d)``: ``{j: (B, n, j*n)}``.

    One reverse pass per output coordinate of ``psi_j`` (a loop over at most ``(h-1) n`` coordinates, never
    over the batch: the states are independent, so the gradient of the batch sum is the per-state gradient).

    Args:
        controller: the backstepping controller.
        x: states ``(B, d)``.
        rows: which ``j`` (1-based, default all ``1..h-1``).
        create_graph: keep the graph (to differentiate the Jacobians again, as the ascent does).
    """
    h, n = controller.h, controller.n
    rows = list(range(1, h)) if rows is None else sorted({int(j) for j in rows})
    if any(not 1 <= j <= h - 1 for j in rows):
        raise ValueError(f"rows must lie in 1..h-1 = 1..{h - 1}, got {rows}")
    if not rows:
        return {}
    with torch.enable_grad():
        xw = x if (create_graph and x.requires_grad) else x.detach().requires_grad_(True)
        psis = controller.virtual_controls(xw, count=max(rows))
        out: dict[int, Tensor] = {}
        for j in rows:
            cols = []
            for r in range(n):
                target = psis[j - 1][..., r]
                if target.requires_grad:
                    (g,) = torch.autograd.grad(
                        target.sum(), xw, retain_graph=True, create_graph=create_graph, allow_unused=True
                    )
                else:
                    g = None
                cols.append(torch.zeros_like(xw) if g is None else g)
            jac = torch.stack(cols, dim=-2)[..., : j * n]
            out[j] = jac if create_graph else jac.detach()
    return out


def _block_norms(jac: Tensor, j: int, n: int) -> Tensor:
    """Spectral norms ``(B, j)`` of the blocks ``d psi_j / d xi_k`` (``k <= j``) of ``jac`` ``(B, n, jn)``."""
    blocks = jac.reshape(jac.shape[:-1] + (j, n)).movedim(-2, -3)  # (B, j, n, n)
    if n == 1:
        return blocks.abs().reshape(blocks.shape[:-2])
    return torch.linalg.matrix_norm(blocks, ord=2)


def _design_points(lo: Tensor, hi: Tensor, samples: int, seed: int, max_corners: int) -> Tensor:
    d = lo.numel()
    sobol = torch.quasirandom.SobolEngine(dimension=d, scramble=True, seed=seed)
    u = sobol.draw(samples, dtype=torch.float64)
    if d <= int(math.log2(max(max_corners, 1))):
        corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=d)), dtype=torch.float64)
    else:
        gen = torch.Generator().manual_seed(seed)
        corners = torch.randint(0, 2, (max_corners, d), generator=gen).to(torch.float64)
    u = torch.cat([u, corners], dim=0)
    return lo.cpu() + (hi - lo).cpu() * u


def _sampled_norms(
    controller: BacksteppingController, points: Tensor, rows: list[int], chunk_size: int
) -> tuple[dict[int, Tensor], Tensor]:
    """Dense sampling: ``{j: (num, j)}`` the spectral norms of every block ``d psi_j / d xi_k`` at every point
    (``+inf`` where not finite) and ``(num,)`` which points had a non-finite norm."""
    n, num = controller.n, points.shape[0]
    norms: dict[int, list[Tensor]] = {j: [] for j in rows}
    for start in range(0, num, chunk_size):
        jac = psi_jacobians(controller, points[start : start + chunk_size], rows)
        for j in rows:
            norms[j].append(_block_norms(jac[j], j, n))
    nonfinite_mask = torch.zeros(num, dtype=torch.bool, device=points.device)
    table: dict[int, Tensor] = {}
    for j in rows:
        t = torch.cat(norms[j], dim=0)  # (num, j)
        bad = ~torch.isfinite(t)
        nonfinite_mask |= bad.any(dim=-1)
        table[j] = torch.where(bad, torch.full_like(t, math.inf), t)
    return table, nonfinite_mask


def _ascent_starts(
    table: dict[int, Tensor], points: Tensor, rows: list[int], ascent_starts: int
) -> tuple[list[Tensor], list[tuple[int, int]]]:
    """The ``ascent_starts`` best points of each block with a finite maximum, and the block ``(j, k)`` of each."""
    starts, owner = [], []
    for j in rows:
        for k in range(j):
            col = table[j][:, k]
            if not torch.isfinite(col.max()):
                continue
            top = torch.topk(col, min(ascent_starts, points.shape[0])).indices
            starts.append(points[top])
            owner.extend([(j, k)] * top.numel())
    return starts, owner


def estimate_psi_lipschitz(
    controller: BacksteppingController,
    *,
    samples: int = 4096,
    ascent_steps: int = 40,
    ascent_starts: int = 4,
    margin: float = 0.05,
    seed: int = 0,
    rows: Sequence[int] | None = None,
    chunk_size: int = 4096,
    max_corners: int = 4096,
) -> PsiLipschitz:
    """Estimate ``L_{psi_j xi_k} >= sup_X ||d psi_j / d xi_k||_2`` for the controller's virtual controls.

    .. math::
        L_{\\psi_j\\xi_k} = (1 + \\text{margin})
            \\max_{x \\in S \\cup A} \\|\\partial\\psi_j/\\partial\\xi_k(x)\\|_2

    with ``S`` a scrambled Sobol sample of ``X`` plus its corners (all ``2^d`` of them, or ``max_corners``
    random ones when ``2^d`` is larger), and ``A`` the iterates of projected, normalised gradient ascent on
    the spectral norm started from the ``ascent_starts`` best points of ``S`` for each block. The estimate is
    a lower bound on the supremum made safe only by the margin: the margin is stated in the result.

    Args:
        controller: the backstepping controller (its ``system.box()`` is ``X``).
        samples: number of Sobol points.
        ascent_steps: gradient-ascent steps per start (0: sampling only).
        ascent_starts: starts per block ``(j, k)``.
        margin: relative margin, ``>= 0``.
        seed: seed of the Sobol scrambling (and of the corner subsample).
        rows: estimate only these ``psi_j`` (1-based); default all ``j = 1..h-1``.
        chunk_size: states per batched Jacobian evaluation.
        max_corners: the most corners used.

    Returns:
        A :class:`PsiLipschitz` with one row per requested ``j``.
    """
    if not isinstance(controller, BacksteppingController):
        raise TypeError(f"controller must be a BacksteppingController, got {type(controller).__name__}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite non-negative number, got {margin}")
    if samples < 1 or ascent_steps < 0 or ascent_starts < 1 or chunk_size < 1:
        raise ValueError("samples, ascent_starts and chunk_size must be >= 1 and ascent_steps >= 0")
    h, n = controller.h, controller.n
    rows = list(range(1, h)) if rows is None else sorted({int(j) for j in rows})
    if any(not 1 <= j <= h - 1 for j in rows):
        raise ValueError(f"rows must lie in 1..h-1 = 1..{h - 1}, got {rows}")
    device = controller.gains.device
    lo, hi = controller.system.box(device=device, dtype=torch.float64)
    points = _design_points(lo, hi, samples, seed, max_corners).to(device)
    num = points.shape[0]

    table, nonfinite_mask = _sampled_norms(controller, points, rows, chunk_size)

    best_val = {j: table[j].max(dim=0).values.clone() for j in rows}
    best_arg = {j: points[table[j].argmax(dim=0)].clone() for j in rows}
    sampled = {j: best_val[j].clone() for j in rows}

    # --- projected gradient ascent from the best points of each block, all starts in one batch
    if ascent_steps > 0:
        starts, owner = _ascent_starts(table, points, rows, ascent_starts)
        if starts:
            _ascend(controller, torch.cat(starts), owner, lo, hi, ascent_steps, best_val, best_arg)

    def table_of(vals: dict[int, Tensor]) -> Table:
        return tuple(tuple(float(v) for v in vals[j].tolist()) for j in rows)

    raw = table_of(best_val)
    return PsiLipschitz(
        L=tuple(tuple(v * (1.0 + margin) for v in row) for row in raw),
        raw=raw,
        sampled=table_of(sampled),
        argmax=tuple(tuple(tuple(float(c) for c in best_arg[j][k].tolist()) for k in range(j)) for j in rows),
        margin=float(margin),
        h=h,
        n=n,
        samples=num,
        ascent_steps=int(ascent_steps),
        ascent_starts=int(ascent_starts),
        seed=int(seed),
        nonfinite=int(nonfinite_mask.sum()),
    )


def _ascend(
    controller: BacksteppingController,
    x0: Tensor,
    owner: list[tuple[int, int]],
    lo: Tensor,
    hi: Tensor,
    steps: int,
    best_val: dict[int, Tensor],
    best_arg: dict[int, Tensor],
) -> None:
    """Normalised projected gradient ascent in box-scaled coordinates, updating ``best_val``/``best_arg``."""
    n = controller.n
    width = hi - lo
    y = ((x0 - lo) / width).clamp(0.0, 1.0)
    owner_j = torch.tensor([j for j, _ in owner], device=x0.device)
    owner_k = torch.tensor([k for _, k in owner], device=x0.device)
    for step in range(steps + 1):
        x = (lo + width * y).detach().requires_grad_(True)
        last = step == steps
        jac = psi_jacobians(controller, x, sorted(set(owner_j.tolist())), create_graph=not last)
        value = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        for j in jac:
            sel = owner_j == j
            norms = _block_norms(jac[j][sel], j, n)  # (m, j)
            value = value.index_put(
                (sel.nonzero().flatten(),), norms.gather(-1, owner_k[sel].unsqueeze(-1)).squeeze(-1)
            )
        v = value.detach()
        for idx, (j, k) in enumerate(owner):
            if math.isfinite(float(v[idx])) and float(v[idx]) > float(best_val[j][k]):
                best_val[j][k] = v[idx]
                best_arg[j][k] = x[idx].detach()
        if last:
            break
        if not value.requires_grad:
            break  # constant Jacobians: nothing to climb
        (g,) = torch.autograd.grad(value.sum(), x, allow_unused=True)
        if g is None:
            break
        g = torch.nan_to_num(g * width, nan=0.0, posinf=0.0, neginf=0.0)
        norm = g.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        eta = 0.05 * (0.02 ** (step / max(steps - 1, 1)))  # 0.05 -> 0.001 of the box width, geometric
        y = (y + eta * g / norm).clamp(0.0, 1.0).detach()
