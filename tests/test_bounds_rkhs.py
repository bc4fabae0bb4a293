"""Lemma 3.2: greedy information gain (vs log det and brute force) and eta."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from isps_torch.bounds import greedy_information_gain, rkhs_eta
from isps_torch.gp import ExactPosterior, GPHyperparameters
from isps_torch.gp.linalg import se_kernel

DT = torch.float64
HP = GPHyperparameters(signal_std=(1.5,), lengthscales=((0.4, 0.7),), noise_std=(0.1,))


def _kernel(a, b):
    return se_kernel(a, b, HP.lengthscale_tensor(), HP.signal_variance())[0]


def _info(indices, cand, noise_var):
    x = cand[list(indices)]
    k = _kernel(x, x)
    return 0.5 * float(torch.logdet(torch.eye(len(indices), dtype=DT) + k / noise_var))


def test_greedy_value_is_the_log_det_of_the_chosen_set():
    cand = torch.rand(300, 2, generator=torch.Generator().manual_seed(0), dtype=DT)
    ig = greedy_information_gain(_kernel, cand, budget=40, noise_var=0.01)
    assert ig.greedy_value == pytest.approx(_info(ig.selected, cand, 0.01), rel=1e-9)
    assert ig.upper_estimate == pytest.approx(ig.greedy_value * math.e / (math.e - 1))
    assert all(a >= b - 1e-12 for a, b in itertools.pairwise(ig.gains)), "submodular: gains do not increase"
    assert "candidate set" in ig.scope and ig.num_candidates == 300 and ig.budget == 40


def test_greedy_brackets_the_brute_force_optimum_over_the_candidate_set():
    cand = torch.rand(9, 2, generator=torch.Generator().manual_seed(1), dtype=DT)
    budget, noise_var = 3, 0.05
    ig = greedy_information_gain(_kernel, cand, budget=budget, noise_var=noise_var)
    best = max(
        _info(c, cand, noise_var) for c in itertools.combinations_with_replacement(range(len(cand)), budget)
    )
    assert ig.greedy_value <= best + 1e-12 <= ig.upper_estimate + 1e-12


def test_repeated_points_allowed_beyond_the_candidate_count():
    cand = torch.tensor([[0.0, 0.0]], dtype=DT)
    ig = greedy_information_gain(_kernel, cand, budget=5, noise_var=0.1)
    # T noisy looks at one point: 1/2 log(1 + T sigma_k^2 / sigma^2)
    assert ig.greedy_value == pytest.approx(0.5 * math.log1p(5 * 2.25 / 0.1), rel=1e-12)
    assert ig.selected == (0,) * 5


def test_posterior_and_hyperparameters_give_the_same_kernel():
    cand = torch.rand(100, 2, generator=torch.Generator().manual_seed(2), dtype=DT)
    post = ExactPosterior.from_data(cand[:10], torch.zeros(10, 1, dtype=DT), HP)
    a = greedy_information_gain(post, cand, budget=10)
    b = greedy_information_gain(HP, cand, budget=10)
    c = greedy_information_gain(_kernel, cand, budget=10, noise_var=0.01)
    assert a.noise_var == b.noise_var == pytest.approx(0.01)
    assert a.greedy_value == pytest.approx(b.greedy_value, rel=1e-12)
    assert a.greedy_value == pytest.approx(c.greedy_value, rel=1e-12)
    with pytest.raises(ValueError, match="noise_var"):
        greedy_information_gain(_kernel, cand, budget=3)


def test_rkhs_eta_formula_and_validation():
    eta = rkhs_eta(B=2.0, sigma=0.01, gamma=30.0, n=2, h=2, eps=0.01)
    assert eta == pytest.approx(2.0 + 0.01 * math.sqrt(2 * (30.0 + 1.0 + math.log(2 * 2 / 0.01))))
    for kwargs in ({"eps": 0.0}, {"eps": 1.0}, {"sigma": -1.0}, {"gamma": float("nan")}):
        args = {"B": 1.0, "sigma": 0.1, "gamma": 1.0, "n": 1, "h": 1, "eps": 0.1, **kwargs}
        with pytest.raises(ValueError):
            rkhs_eta(**args)
