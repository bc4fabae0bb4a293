"""Linear algebra of the exact GP path, shared by both GP kinds and by their users (data design, RKHS bound).

* the ARD squared-exponential kernel of paper §3.2 (:func:`se_kernel`, :func:`se_kernel_train`, and the
  squared distances :func:`scaled_sqdist`);
* a Cholesky factor that adds a diagonal jitter only where a plain one fails, and records it
  (:func:`robust_cholesky`, :data:`RELATIVE_JITTERS`, :class:`CholeskyError`), and the iteratively refined
  solve of the posterior weights (:func:`refined_cholesky_solve`);
* the joint matrix ``B ⊗ K + diag(rho_f^2) ⊗ I`` of the multitask (ICM) kind (:func:`joint_matrix`,
  :func:`stack_targets`);
* :func:`sha256_of_tensors`, the digest that model files store.

Everything here is plain torch, float64 by default, and differentiable by autograd and ``torch.func``.
"""

from __future__ import annotations

import hashlib

import torch
from torch import Tensor

__all__ = [
    "RELATIVE_JITTERS",
    "CholeskyError",
    "scaled_sqdist",
    "se_kernel",
    "se_kernel_train",
    "refined_cholesky_solve",
    "robust_cholesky",
    "joint_matrix",
    "stack_targets",
    "sha256_of_tensors",
]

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


def se_kernel_train(
    x: Tensor, lengthscales: Tensor, signal_variance: Tensor, *, max_elements: int = 1 << 23
) -> Tensor:
    """The training kernel matrix ``K(X, X)`` ``(n, N, N)`` with each squared distance summed from the
    coordinate differences, in row blocks of at most ``max_elements`` entries of ``(n, rows, N, D)``.

    This is the matrix that is factorized, and its conditioning amplifies every error in its entries: with the
    paper's manipulator kernel, ``cond(K + rho_f^2 I) ~ 5e10``. The GEMM form of :func:`scaled_sqdist` (right
    for cross-covariances, where speed matters and the error is not amplified) carries an absolute error of
    about ``eps * ||z||^2`` per entry; differences carry ``eps * |z_a - z_b|^2``. The result is exactly
    symmetric (``(a - b)^2 == (b - a)^2`` in floating point).
    """
    n, (num, dim) = lengthscales.shape[0], x.shape
    out = x.new_empty((n, num, num))
    inv_ls = (1.0 / lengthscales)[:, None, None, :]  # (n, 1, 1, D)
    rows = max(1, max_elements // max(1, n * num * dim))
    for r0 in range(0, num, rows):
        z = (x[r0 : r0 + rows, None, :] - x[None, :, :]) * inv_ls  # (n, r, N, D)
        out[:, r0 : r0 + rows] = torch.exp(-0.5 * (z * z).sum(-1))
    return out * signal_variance[:, None, None]


def refined_cholesky_solve(a: Tensor, L: Tensor, y: Tensor, *, steps: int = 3) -> Tensor:
    """``a^{-1} y`` from the Cholesky factor ``L`` of ``a``, with ``steps`` rounds of iterative refinement
    (``x += L^{-T} L^{-1} (y - a x)``), keeping per batch member the iterate of smallest residual.

    For an ill-conditioned ``a`` (``cond * eps`` near ``1e-6``) a plain Cholesky solve leaves a residual well
    above round-off; refinement brings the posterior mean ``k^T a^{-1} y`` several times closer to its
    extended-precision value (``benchmarks/run_benchmarks.py``, item 1). Shapes: ``a``, ``L`` ``(n, N, N)``,
    ``y`` ``(n, N, 1)``.
    """
    x = torch.cholesky_solve(y, L)
    r = y - a @ x
    best, best_norm = x, r.abs().amax((-2, -1))
    for _ in range(steps):
        x = x + torch.cholesky_solve(r, L)
        r = y - a @ x
        norm = r.abs().amax((-2, -1))
        better = norm < best_norm
        best = torch.where(better[:, None, None], x, best)
        best_norm = torch.minimum(norm, best_norm)
    return best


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


def joint_matrix(k: Tensor, task_covariance: Tensor, noise_variance: Tensor) -> Tensor:
    """``A = B ⊗ K + diag(rho_f^2) ⊗ I_N`` ``(nN, nN)`` of the multitask (ICM) GP, task-major (index
    ``t N + k``).

    Args:
        k: ``K`` ``(N, N)``, the shared kernel's training matrix (unit signal variance).
        task_covariance: ``B`` ``(n, n)``.
        noise_variance: ``rho_f^2`` ``(n,)``, one per output.

    Returns:
        ``(nN, nN)``.
    """
    num = k.shape[-1]
    a = torch.kron(task_covariance, k)
    return a + torch.diag_embed(noise_variance.repeat_interleave(num))


def stack_targets(train_y: Tensor) -> Tensor:
    """``(N, n) -> (nN,)`` task-major: ``vec(y) = [y_{:,1}; ...; y_{:,n}]`` (the order of
    :func:`joint_matrix`)."""
    return train_y.transpose(0, 1).reshape(-1)


def sha256_of_tensors(*tensors: Tensor) -> str:
    """SHA-256 of the shapes, dtypes and float64 bytes of ``tensors`` (CPU, contiguous)."""
    h = hashlib.sha256()
    for t in tensors:
        t = t.detach().to("cpu").contiguous()
        h.update(f"{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()
