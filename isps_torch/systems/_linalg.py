"""Batched solves and inverses of small matrices (``n <= 2`` in closed form).

LAPACK's batched ``solve``/``inv`` pay a per-matrix call: for the ``2 x 2`` inertia matrix of the manipulator at
``B = 2,000`` states they were a quarter of a closed-loop field evaluation. For ``n = 1`` and ``n = 2`` the
closed forms (Cramer's rule, forward stable for ``n = 2``) cost a few elementwise passes; larger ``n`` goes to
``torch.linalg``. A singular matrix gives ``inf``/``nan`` rows (which the simulation marks ``non_finite``)
rather than an exception for the whole batch.
"""

from __future__ import annotations

import torch
from torch import Tensor


def small_solve(a: Tensor, b: Tensor) -> Tensor:
    """``x`` with ``a x = b`` for ``a`` ``(..., n, n)`` and ``b`` ``(..., n)`` (broadcast)."""
    n = a.shape[-1]
    if n == 1:
        return b / a[..., 0, :]
    if n == 2:
        a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
        b1, b2 = b[..., 0], b[..., 1]
        det = a11 * a22 - a12 * a21
        return torch.stack([(a22 * b1 - a12 * b2) / det, (a11 * b2 - a21 * b1) / det], dim=-1)
    return torch.linalg.solve(a, b.unsqueeze(-1)).squeeze(-1)


def small_inv(a: Tensor) -> Tensor:
    """``a^{-1}`` for ``a`` ``(..., n, n)``."""
    n = a.shape[-1]
    if n == 1:
        return 1.0 / a
    if n == 2:
        a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
        det = a11 * a22 - a12 * a21
        row1 = torch.stack([a22, -a12], dim=-1)
        row2 = torch.stack([-a21, a11], dim=-1)
        return torch.stack([row1, row2], dim=-2) / det[..., None, None]
    return torch.linalg.inv(a)
