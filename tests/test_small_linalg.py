"""Closed-form small solves (n <= 2) against LAPACK, with gradients, and singular rows as inf/nan."""

from __future__ import annotations

import pytest
import torch
from conftest import assert_allclose

from isps_torch.systems._linalg import small_inv, small_solve

F64 = torch.float64


@pytest.mark.parametrize("n", [1, 2, 3])
def test_small_solve_and_inverse_match_lapack(n, gen):
    a = torch.randn(7, 5, n, n, dtype=F64, generator=gen) + 3.0 * torch.eye(n, dtype=F64)
    b = torch.randn(7, 5, n, dtype=F64, generator=gen)
    assert_allclose(
        small_solve(a, b), torch.linalg.solve(a, b.unsqueeze(-1)).squeeze(-1), rtol=1e-13, atol=1e-14
    )
    assert_allclose(small_inv(a), torch.linalg.inv(a), rtol=1e-13, atol=1e-14)
    # broadcasting one matrix against a batch of right-hand sides, as torch.linalg.solve does
    assert_allclose(
        small_solve(a[0, 0], b),
        torch.linalg.solve(a[0, 0], b.unsqueeze(-1)).squeeze(-1),
        rtol=1e-13,
        atol=1e-14,
    )


@pytest.mark.parametrize("n", [1, 2])
def test_small_solve_gradients(n, gen):
    a = (torch.randn(3, n, n, dtype=F64, generator=gen) + 2.0 * torch.eye(n, dtype=F64)).requires_grad_()
    b = torch.randn(3, n, dtype=F64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(small_solve, (a, b))
    assert torch.autograd.gradcheck(small_inv, (a,))


def test_singular_rows_are_non_finite_and_others_exact():
    a = torch.tensor([[[1.0, 2.0], [2.0, 4.0]], [[2.0, 0.0], [0.0, 4.0]]], dtype=F64)
    x = small_solve(a, torch.ones(2, 2, dtype=F64))
    assert not bool(torch.isfinite(x[0]).all())
    assert x[1].tolist() == [0.5, 0.25]
