"""Checks and conversions of GP training data (float64 by default: posterior variances near the data are
~1e-8, which float32 cannot resolve)."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor


class Float32InputWarning(UserWarning):
    """float32 training data were converted to float64 (the case studies need float64: in float32 the posterior
    variances near the data go negative)."""


def prepare_training_data(train_x: Tensor, train_y: Tensor) -> tuple[Tensor, Tensor]:
    """Check and convert training data to float64 ``(N, D)``, ``(N, n)`` (``(N,)`` targets become ``(N, 1)``).

    Warns with :class:`Float32InputWarning` when given float32 (or lower precision) data.

    Args:
        train_x: inputs ``(N, D)``.
        train_y: targets ``(N, n)`` or ``(N,)``.

    Returns:
        ``(train_x, train_y)`` as float64 ``(N, D)``, ``(N, n)``.

    Raises:
        ValueError: on wrong shapes, no data, or non-finite values.
    """
    train_x = torch.as_tensor(train_x)
    train_y = torch.as_tensor(train_y)
    if train_y.dim() == 1:
        train_y = train_y.unsqueeze(-1)
    if train_x.dim() != 2 or train_y.dim() != 2:
        raise ValueError(
            f"train_x must be (N, D) and train_y (N, n); got {tuple(train_x.shape)} and "
            f"{tuple(train_y.shape)}"
        )
    if train_x.shape[0] != train_y.shape[0]:
        raise ValueError(f"train_x has {train_x.shape[0]} rows but train_y has {train_y.shape[0]}")
    if train_x.shape[0] == 0 or train_x.shape[1] == 0 or train_y.shape[1] == 0:
        raise ValueError(
            f"empty training data: train_x {tuple(train_x.shape)}, train_y {tuple(train_y.shape)}"
        )
    low = [
        name
        for name, t in (("train_x", train_x), ("train_y", train_y))
        if t.is_floating_point() and t.dtype != torch.float64
    ]
    if low:
        warnings.warn(
            f"{' and '.join(low)} converted to float64 "
            f"(was {train_x.dtype if 'train_x' in low else train_y.dtype}); "
            "posterior variances ~1e-8 need float64",
            Float32InputWarning,
            stacklevel=3,
        )
    train_x = train_x.to(torch.float64)
    train_y = train_y.to(dtype=torch.float64, device=train_x.device)
    for name, t in (("train_x", train_x), ("train_y", train_y)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name} has non-finite values")
    return train_x.contiguous(), train_y.contiguous()
