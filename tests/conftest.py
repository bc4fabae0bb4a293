"""Shared fixtures: seeded generators; float64 everywhere; warnings are not silenced."""

from __future__ import annotations

import numpy as np
import pytest
import torch

# One intra-op thread: small ops are far slower with a thread pool on a 2-core (possibly loaded) machine.
torch.set_num_threads(1)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)
    np.random.seed(0)


def assert_allclose(actual, expected, *, atol: float = 0.0, rtol: float = 0.0, msg: str = "") -> None:
    """``torch.testing``-style check that reports the worst error and where it is."""
    a = torch.as_tensor(actual, dtype=torch.float64)
    e = torch.as_tensor(expected, dtype=torch.float64)
    assert a.shape == e.shape, f"{msg} shape {tuple(a.shape)} != {tuple(e.shape)}"
    err = (a - e).abs()
    tol = atol + rtol * e.abs()
    if not bool((err <= tol).all()):
        idx = int(torch.argmax(err - tol))
        raise AssertionError(
            f"{msg} max abs error {float(err.max()):.3e} (atol={atol}, rtol={rtol}) at flat index {idx}: "
            f"{float(a.flatten()[idx])!r} vs {float(e.flatten()[idx])!r}"
        )
