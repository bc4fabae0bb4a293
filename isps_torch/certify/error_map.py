"""A map of model-error bounds over a dyadic grid of ``X`` (``docs/theory.md``, "Local model-error bounds", *Along
each tube*): per learned subsystem ``i`` and per cell ``c`` of the finest grid an upper bound ``ē_i(c)`` of
``‖f_i(x) - μ_i(x)‖`` at every ``x ∈ c``, and for any box ``S`` the bound ``max_{c ∩ S ≠ ∅} ē_i(c)`` — sound, since
every point of ``S`` lies in one of those cells (a bound *at each point*, so the maximum over the cells bounds the
error over their union).

The cells of subsystem ``i`` live on its own inputs, the first ``i n`` coordinates of ``x`` (``f_i`` depends on
``ξ_1..ξ_i``). A box is looked up exactly, the largest of the cells it meets, in a sparse table of range maxima
(per side the maxima over windows of ``2^k`` cells; two windows cover any range, so ``2^D`` reads per box). Where
the cell values come from is the caller's (:func:`~isps_torch.bounds.sigma_map.proven_sigma_map` with ``η``: ``ē_i(c) = ‖(η_ij sup_c σ_ij)_j‖``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

F64 = torch.float64

__all__ = ["ErrorBoundMap"]

#: Boxes are widened by this much of a finest cell when located: the normalisation's round-off can move a face by
#: an ulp, and a face on a cell boundary must see both cells.
_SLACK = 1e-7


class ErrorBoundMap:
    """Model-error bounds per cell of a dyadic grid of ``X`` (module docstring).

    Args:
        lower, upper: the box ``X`` (``d`` entries each).
        n: the block size (subsystem ``i``'s cells are over the first ``i n`` coordinates).
        cells: per subsystem ``i`` the bounds ``ē_i`` over each cell of a grid of its inputs, a tensor with ``i n``
            sides, or ``None`` where ``f_i`` is known (bound 0).
        global_bounds: per subsystem the bound over ``X`` (``None`` where known): every looked-up bound is capped
            by it.

    Examples:
        >>> import torch
        >>> cells = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)  # h = 1, n = 2, L = 1
        >>> emap = ErrorBoundMap([0.0, 0.0], [2.0, 2.0], 2, [cells], [5.0])
        >>> emap.bounds(torch.tensor([[0.1, 0.1], [0.5, 1.5]]), torch.tensor([[0.9, 0.9], [1.5, 1.6]])).tolist()
        [[1.0], [4.0]]
    """

    def __init__(
        self,
        lower: Sequence[float] | Tensor,
        upper: Sequence[float] | Tensor,
        n: int,
        cells: Sequence[Tensor | None],
        global_bounds: Sequence[float | None],
    ) -> None:
        self.lower = torch.as_tensor(lower, dtype=F64).flatten().cpu()
        self.upper = torch.as_tensor(upper, dtype=F64).flatten().cpu()
        d = self.lower.numel()
        if n < 1 or d % n or self.upper.numel() != d or not bool((self.upper > self.lower).all()):
            raise ValueError(f"lower and upper must hold d = h n entries with lower < upper (n = {n})")
        h = d // n
        if len(cells) != h or len(global_bounds) != h:
            raise ValueError(
                f"cells and global_bounds must hold h = {h} entries, got {len(cells)}, {len(global_bounds)}"
            )
        self.n, self.h, self.d = n, h, d
        self.cells: list[Tensor | None] = []
        self.pyramids: list[Tensor | None] = []
        for i, (c, g) in enumerate(zip(cells, global_bounds, strict=True), start=1):
            if c is None:
                self.cells.append(None)
                self.pyramids.append(None)
                continue
            c = torch.as_tensor(c, dtype=F64).cpu()
            D = i * n
            if c.dim() != D or c.numel() == 0:
                raise ValueError(
                    f"cells[{i - 1}] must have D = {D} sides (the inputs of f_{i}), none empty, got {tuple(c.shape)}"
                )
            if not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
                raise ValueError(f"cells[{i - 1}] must hold finite bounds >= 0")
            if g is not None:
                c = torch.minimum(c, torch.tensor(float(g), dtype=F64))
            self.cells.append(c)
            self.pyramids.append(_sparse_table(c))
        self.global_bounds = tuple(None if g is None else float(g) for g in global_bounds)

    def bounds(self, lower: Tensor, upper: Tensor) -> Tensor:
        """``ē_i`` over each box ``[lower_m, upper_m]`` ``(M, d)`` (clipped to ``X``): ``(M, h)``, ``0`` where
        ``f_i`` is known. A box outside ``X`` is looked up over its part in ``X``."""
        dev = lower.device
        lo = torch.maximum(lower.to(F64), self.lower.to(dev))
        hi = torch.minimum(upper.to(F64), self.upper.to(dev))
        out = torch.zeros(lo.shape[0], self.h, dtype=F64, device=dev)
        for i, pyr in enumerate(self.pyramids):
            if pyr is None:
                continue
            D = (i + 1) * self.n
            out[:, i] = _lookup(pyr, self.lower[:D].to(dev), self.upper[:D].to(dev), lo[:, :D], hi[:, :D])
        return out

    def to_dict(self) -> dict:
        """Plain Python values (strict JSON): the box, ``n``, the global bounds and each subsystem's cells
        (``{"shape", "values"}`` row-major, or ``None``); :meth:`from_dict` rebuilds the map exactly."""
        return {
            "lower": self.lower.tolist(),
            "upper": self.upper.tolist(),
            "n": self.n,
            "global_bounds": list(self.global_bounds),
            "cells": [
                None if c is None else {"shape": list(c.shape), "values": c.flatten().tolist()}
                for c in self.cells
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> ErrorBoundMap:
        """The map of :meth:`to_dict`."""
        cells = [
            None if c is None else torch.tensor(c["values"], dtype=F64).reshape(c["shape"])
            for c in data["cells"]
        ]
        return cls(data["lower"], data["upper"], int(data["n"]), cells, data["global_bounds"])

    def summary(self) -> dict:
        """Per learned subsystem (1-based keys) its grid and the range of its cells' bounds."""
        return {
            str(i): {
                "shape": list(c.shape),
                "min": float(c.min()),
                "median": float(c.median()),
                "max": float(c.max()),
            }
            for i, c in enumerate(self.cells, start=1)
            if c is not None
        }


def _sparse_table(cells: Tensor) -> Tensor:
    """The ``D``-dimensional sparse table of range maxima: shape ``(K_1, n_1, …, K_D, n_D)``, entry
    ``[k_1, i_1, …]`` the largest cell of ``∏_d [i_d, i_d + 2^{k_d})`` (``K_d = ⌊log2 n_d⌋ + 1``; entries whose
    window passes the grid's end are never read)."""
    t = cells
    for d, n in enumerate(cells.shape):
        axis = 2 * d  # side d's cells, after the (level, cells) axes of the sides before it
        out, cur, k = [t], t, 1
        while 2**k <= n:
            h = 2 ** (k - 1)
            shifted = torch.cat([cur.narrow(axis, h, n - h), cur.narrow(axis, n - h, h)], dim=axis)
            cur = torch.maximum(cur, shifted)
            out.append(cur)
            k += 1
        t = torch.stack(out, dim=axis)
    return t


def _lookup(table: Tensor, xlo: Tensor, xhi: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """The largest cell over each box: the cells ``[a_d, b_d]`` it meets per side, covered by two windows of
    length ``2^k`` (``k = ⌊log2(b - a + 1)⌋``) each, read from the sparse table (``2^D`` entries per box)."""
    table = table.to(lo.device)
    M, D = lo.shape
    sides = torch.tensor([table.shape[2 * d + 1] for d in range(D)], device=lo.device)
    width = xhi - xlo
    u_lo = ((lo - xlo) / width).clamp(0.0, 1.0)
    u_hi = ((hi - xlo) / width).clamp(0.0, 1.0)
    scale = sides.to(F64)
    a = torch.minimum(torch.floor(u_lo * scale - _SLACK).clamp_min(0).to(torch.int64), sides - 1)
    b = torch.minimum(torch.floor(u_hi * scale + _SLACK).clamp_min(0).to(torch.int64), sides - 1)
    length = (b - a + 1).clamp_min(1)
    k = torch.floor(torch.log2(length.to(F64)) + 1e-9).to(torch.int64)
    k = torch.where(2 ** (k + 1) <= length, k + 1, k)  # exact floor(log2) despite the float log
    k = torch.where(2**k > length, k - 1, k)
    second = b - 2**k + 1
    corners = torch.cartesian_prod(*([torch.tensor([0, 1], device=lo.device)] * D)).view(1, -1, D)
    start = torch.where(corners.bool(), second.unsqueeze(1), a.unsqueeze(1))  # (M, 2^D, D)
    # flat index into (K_1, n_1, ..., K_D, n_D), row-major
    dims = list(table.shape)
    strides = [1] * len(dims)
    for j in range(len(dims) - 2, -1, -1):
        strides[j] = strides[j + 1] * dims[j + 1]
    lin = torch.zeros(M, corners.shape[1], dtype=torch.int64, device=lo.device)
    for d in range(D):
        lin += k[:, d].unsqueeze(1) * strides[2 * d] + start[..., d] * strides[2 * d + 1]
    return table.flatten()[lin].amax(-1)
