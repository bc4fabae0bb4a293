"""The paper's manipulator numbers in kind: paper hyperparameters, 400 uniform samples, rho_bar and the Monte
Carlo probability of the preset bound 0.19 (paper §6.2: ||rho_bar|| = 0.366, interval [0.9803, 0.9822])."""

from __future__ import annotations

import torch

from isps_torch.bounds import max_posterior_std, monte_carlo_probability
from isps_torch.gp import PAPER_HYPERPARAMETERS, fit_gp
from isps_torch.systems import manipulator_system


def test_manipulator_paper_hyperparameters_rho_bar_and_probability(capsys):
    system = manipulator_system()
    g = torch.Generator().manual_seed(0)
    x = system.sample_uniform(400, generator=g)
    targets = system.drift(2, x) + 0.01 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    model = fit_gp(
        system.nu(x, 2), targets, hyperparameters=PAPER_HYPERPARAMETERS["manipulator_f2"], progress=False
    )
    assert model.jitter == (0.0, 0.0)

    lower, upper = system.subsystem_box(2)
    rb = max_posterior_std(model.posterior, lower, upper, starts=4096, seed=0)
    mc = monte_carlo_probability(
        system, {2: model.posterior}, {2: 0.19}, samples=20000, confidence=1 - 1e-10, seed=1
    )
    with capsys.disabled():
        print(
            f"\nmanipulator (paper hyperparameters, N=400): ||rho_bar|| = {rb.norm:.4g} "
            f"(rho_bar = {tuple(round(v, 4) for v in rb.rho_bar)}, at {rb.argmax}); "
            f"P(||f_2 - mu_2|| <= 0.19) in [{mc.lower:.4f}, {mc.upper:.4f}] "
            f"(k = {mc.successes}/{mc.samples}, max error {mc.max_error[2]:.3g}); "
            "paper: 0.366 and [0.9803, 0.9822]"
        )
    # In kind: rho_bar of order 0.1-1 (the max is at the box's edges, far from data, so it depends on where
    # the 400 samples fell), and the bound 0.19 holding on about 97-98 % of the box.
    assert 0.1 < rb.norm < 5.0
    assert all(rb.rho_bar[j] >= rb.best_start[j] for j in range(2))
    assert 0.95 < mc.lower < mc.upper < 0.995
    assert mc.upper - mc.lower < 0.02  # M = 2e4 at delta = 1e-10 (the paper used 25^4)
