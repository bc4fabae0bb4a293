"""rho_bar: the global maximum of the posterior std over a box (Sobol starts + corners + projected ascent)."""

from __future__ import annotations

import pytest
import torch

from isps_torch.bounds import max_posterior_std
from isps_torch.gp import ExactPosterior, GPHyperparameters

DT = torch.float64


def _posterior(dim: int, n: int, num: int, seed: int, low: float = -1.0, high: float = 1.0) -> ExactPosterior:
    g = torch.Generator().manual_seed(seed)
    x = low + (high - low) * torch.rand(num, dim, generator=g, dtype=DT)
    y = torch.randn(num, n, generator=g, dtype=DT)
    hp = GPHyperparameters(
        signal_std=tuple(1.0 + j for j in range(n)),
        lengthscales=tuple(tuple(0.3 + 0.1 * j for _ in range(dim)) for j in range(n)),
        noise_std=(0.01,) * n,
    )
    return ExactPosterior.from_data(x, y, hp)


def test_matches_a_dense_grid_maximum_in_1d():
    # Data only in [-1, 0.6] inside the box [-1, 1]: the maximum is interior-to-boundary, found by ascent.
    post = _posterior(1, 2, 12, seed=0, low=-1.0, high=0.6)
    rb = max_posterior_std(post, torch.tensor([-1.0]), torch.tensor([1.0]), starts=64, seed=1)
    grid = torch.linspace(-1.0, 1.0, 40001, dtype=DT).unsqueeze(-1)
    grid_max = post.std(grid).max(0).values
    for j in range(2):
        assert rb.rho_bar[j] == pytest.approx(float(grid_max[j]), rel=1e-6)
        assert -1.0 <= rb.argmax[j][0] <= 1.0
    assert rb.norm == pytest.approx(float(torch.tensor(rb.rho_bar).norm()))
    assert all(b <= r for b, r in zip(rb.best_start, rb.rho_bar, strict=True))


def test_interior_maximum_needs_the_ascent():
    # Points on a ring: the std peaks in the hole in the middle, which few starts hit exactly.
    t = torch.linspace(0, 2 * torch.pi, 41, dtype=DT)[:-1]
    x = torch.stack([torch.cos(t), torch.sin(t)], -1) * 0.8
    post = ExactPosterior.from_data(
        x, torch.zeros(40, 1, dtype=DT), GPHyperparameters((1.0,), ((0.35, 0.35),), (0.01,))
    )
    lo, hi = torch.tensor([-0.5, -0.5], dtype=DT), torch.tensor([0.5, 0.5], dtype=DT)
    rb = max_posterior_std(post, lo, hi, starts=16, top_k=4, seed=0)
    g = torch.linspace(-0.5, 0.5, 401, dtype=DT)
    grid = torch.cartesian_prod(g, g)
    grid_max = float(post.std(grid).max())
    assert rb.rho_bar[0] >= grid_max * (1 - 1e-8)
    assert rb.rho_bar[0] >= rb.best_start[0]
    assert torch.tensor(rb.argmax[0]).abs().max() < 0.05  # the centre
    no_ascent = max_posterior_std(post, lo, hi, starts=16, ascent_steps=0, seed=0)
    assert no_ascent.rho_bar == no_ascent.best_start and no_ascent.rho_bar[0] <= rb.rho_bar[0]


def test_corners_are_included_and_argmax_is_in_the_box():
    post = _posterior(3, 2, 40, seed=2, low=-0.5, high=0.5)
    lo, hi = torch.full((3,), -2.0, dtype=DT), torch.full((3,), 2.0, dtype=DT)
    rb = max_posterior_std(post, lo, hi, starts=32, ascent_steps=50, seed=0)
    assert rb.starts == 32 + 8
    # far from the data the std is the prior std sigma_k (1 and 2 here)
    assert rb.rho_bar == pytest.approx((1.0, 2.0), rel=1e-6)
    for point in rb.argmax:
        assert all(-2.0 <= c <= 2.0 for c in point)


def test_invalid_box():
    post = _posterior(2, 1, 10, seed=3)
    with pytest.raises(ValueError, match="D = 2"):
        max_posterior_std(post, torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="empty"):
        max_posterior_std(post, torch.ones(2), torch.ones(2))
