"""Shape aliases and the default dtype used across the package (written in docstrings as ``(..., d)`` etc.):
shared infrastructure (:mod:`isps_torch.utils`), not part of the user API.

Conventions (docs/theory.md, The setting): float64 by default, batch-first shapes, Euclidean norms.

* ``h`` — number of subsystems, ``n`` — dimension of each, ``d = h * n`` — state dimension.
* A state is ``(..., d)``; ``nu_i = xi_{1..i}`` is ``x[..., : i * n]``; ``xi_i`` is ``x[..., (i-1)*n : i*n]``.
* Subsystem indices are **1-based** in every public function, as in the paper.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

DEFAULT_DTYPE = torch.float64

#: ``f(x) -> y``, batched over leading dimensions.
BatchedFn = Callable[[Tensor], Tensor]
#: ``F(t, x) -> dx/dt``.
VectorField = Callable[[float | Tensor, Tensor], Tensor]

__all__ = ["DEFAULT_DTYPE", "BatchedFn", "VectorField", "Tensor"]
