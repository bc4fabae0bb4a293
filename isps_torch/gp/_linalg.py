"""Private linear algebra for the exact GP path: the SE kernel and a Cholesky with a recorded jitter.

Everything here is plain torch, float64 by default, and differentiable by autograd and ``torch.func``.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

#: Jitter schedule, relative to the mean diagonal of the matrix: tried in order after a plain Cholesky fails.
RELATIVE_JITTERS: tuple[float, ...] = (1e-14, 1e-13, 1e-12, 1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6)


class CholeskyError(RuntimeError):
    """``K + sigma^2 I`` is not numerically positive definite even with the largest jitter allowed."""


def scaled_sqdist(z1: Tensor, z2: Tensor) -> Tensor:
    """Squared distances ``||z1_a - z2_b||^2`` of already scaled inputs,
    ``(..., A, D), (..., B, D) -> (..., A, B)``.

    The GEMM form ``||a||^2 + ||b||^2 - 2 a^T b`` (memory ``A*B``, not ``A*B*D``) clamped at 0. The clamp is
    applied *straight-through*: the value is clamped, the derivatives are those of the unclamped expression,
    which are exact (``d/da = 2(a - b)``, ``d^2/da^2 = 2I``). A plain ``clamp_min`` would zero the gradient
    and the Hessian exactly at (or within round-off of) a training input. Callers centre the inputs first so
    that ``||a||`` and ``||b||`` stay small and the cancellation error (about ``eps * (||a||^2 + ||b||^2)``)
    stays negligible.
    """
    r2 = (z1 * z1).sum(-1, keepdim=True) + (z2 * z2).sum(-1).unsqueeze(-2) - 2.0 * (z1 @ z2.transpose(-1, -2))
    return r2 + (r2.clamp_min(0.0) - r2).detach()


def se_kernel(
    x1: Tensor, x2: Tensor, lengthscales: Tensor, signal_variance: Tensor, center: Tensor | None = None
) -> Tensor:
    """Batched ARD squared-exponential kernel ``sigma_k^2 exp(-sum_d (x_d - x'_d)^2 / (2 l_d^2))``.

    Args:
        x1: ``(A, D)`` inputs.
        x2: ``(B, D)`` inputs.
        lengthscales: ``(n, D)``, one row per output.
        signal_variance: ``(n,)``.
        center: optional ``(D,)`` subtracted from both inputs (distances unchanged, precision better).

    Returns:
        ``(n, A, B)``.
    """
    if center is not None:
        x1 = x1 - center
        x2 = x2 - center
    ls = lengthscales.unsqueeze(-2)  # (n, 1, D)
    r2 = scaled_sqdist(x1 / ls, x2 / ls)
    return signal_variance[:, None, None] * torch.exp(-0.5 * r2)


def robust_cholesky(
    a: Tensor, *, relative_jitters: tuple[float, ...] = RELATIVE_JITTERS
) -> tuple[Tensor, Tensor]:
    """Cholesky factor of a batch of SPD matrices ``(n, N, N)``, adding diagonal jitter only where it fails.

    Each batch member is tried first as it is; where that fails, ``jitter = r * mean(diag)`` for ``r`` in
    ``relative_jitters`` in order. The jitter actually added is returned (0 where none was needed) so that it
    can be recorded: the factor is then that of ``a + jitter I``.

    Returns:
        ``(L, jitter)`` with ``L`` ``(n, N, N)`` lower triangular and ``jitter`` ``(n,)``.

    Raises:
        CholeskyError: when the largest jitter is not enough for some batch member (which are named).
    """
    if not torch.isfinite(a).all():
        raise CholeskyError("the kernel matrix K + sigma^2 I has non-finite entries")
    L, info = torch.linalg.cholesky_ex(a)
    jitter = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
    failed = info > 0
    if not bool(failed.any()):
        return L, jitter
    scale = a.diagonal(dim1=-2, dim2=-1).mean(-1).abs().detach()
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    for r in relative_jitters:
        idx = failed.nonzero().flatten()
        j = r * scale[idx]
        Lj, infoj = torch.linalg.cholesky_ex(a[idx] + j[:, None, None] * eye)
        ok = infoj == 0
        L = L.clone()
        L[idx[ok]] = Lj[ok]
        jitter[idx[ok]] = j[ok]
        failed[idx[ok]] = False
        if not bool(failed.any()):
            return L, jitter
    bad = failed.nonzero().flatten().tolist()
    tried = (
        f"even with jitter {relative_jitters[-1]:g} * mean(diag)"
        if relative_jitters
        else "and no jitter is allowed"
    )
    raise CholeskyError(
        f"K + sigma^2 I is not positive definite for output(s) {bad} {tried}; the inputs are "
        "(near-)duplicated and the noise is too small"
    )


def sha256_of_tensors(*tensors: Tensor) -> str:
    """SHA-256 of the shapes, dtypes and float64 bytes of ``tensors`` (CPU, contiguous)."""
    h = hashlib.sha256()
    for t in tensors:
        t = t.detach().to("cpu").contiguous()
        h.update(f"{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()
