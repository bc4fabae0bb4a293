"""Extended-precision references for the exact GP path (tests and ``benchmarks/``, not the hot path).

NumPy's ``longdouble`` is x87 80-bit on x86 (64-bit mantissa, about 2,000 times float64's precision); on
platforms where it is plain float64 (``np.finfo(np.longdouble).eps > 1e-18``) these are no reference.
"""

from __future__ import annotations

import numpy as np
from torch import Tensor

LD = np.longdouble


def longdouble_kernel(x1: np.ndarray, x2: np.ndarray, ell: np.ndarray, sv) -> np.ndarray:
    """``sigma_k^2 exp(-||(x1_a - x2_b) / l||^2 / 2)`` ``(A, B)`` in extended precision, from differences."""
    d = (x1.astype(LD)[:, None, :] - x2.astype(LD)[None]) / ell.astype(LD)
    return LD(sv) * np.exp(-0.5 * (d * d).sum(-1))


def longdouble_cholesky_solve(a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``a^{-1} y`` for an SPD ``a`` ``(N, N)`` through a column Cholesky, all in extended precision."""
    a, y = a.astype(LD), y.astype(LD)
    num = a.shape[0]
    L = np.zeros_like(a)
    for c in range(num):
        L[c, c] = np.sqrt(a[c, c] - L[c, :c] @ L[c, :c])
        L[c + 1 :, c] = (a[c + 1 :, c] - L[c + 1 :, :c] @ L[c, :c]) / L[c, c]
    z = np.zeros(num, dtype=LD)
    for i in range(num):
        z[i] = (y[i] - L[i, :i] @ z[:i]) / L[i, i]
    out = np.zeros(num, dtype=LD)
    for i in reversed(range(num)):
        out[i] = (z[i] - L[i + 1 :, i] @ out[i + 1 :]) / L[i, i]
    return out


def longdouble_posterior_mean(posterior, train_y: Tensor, x: Tensor) -> np.ndarray:
    """(mean_i) of an :class:`~isps_torch.gp.ExactPosterior`'s data and hyperparameters (its noise plus any
    recorded jitter) at ``x`` ``(M, D)``: kernel, Cholesky, both solves and the sum in extended precision.
    Returns ``(M, n)``."""
    X, q = posterior.train_x.cpu().numpy(), x.detach().cpu().numpy()
    Y = train_y.detach().cpu().numpy()
    out = []
    for j in range(posterior.num_outputs):
        ell, sv = posterior.lengthscales[j].cpu().numpy(), float(posterior.signal_variance[j])
        nv = LD(float(posterior.noise_variance[j])) + LD(float(posterior.jitter[j]))
        a = longdouble_kernel(X, X, ell, sv) + nv * np.eye(X.shape[0], dtype=LD)
        out.append(longdouble_kernel(q, X, ell, sv) @ longdouble_cholesky_solve(a, Y[:, j]))
    return np.stack(out, -1)
