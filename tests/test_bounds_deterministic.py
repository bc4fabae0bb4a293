"""Lemmas 3.4–3.5: kernel gradient sup (closed form vs brute force), B, Hölder constant, eta_tilde."""

from __future__ import annotations

import math

import pytest
import torch

from isps_torch.bounds import (
    DeterministicBoundError,
    deterministic_eta,
    estimate_holder_constant,
    kernel_gradient_sup,
    rkhs_norm_bound,
)
from isps_torch.gp import ExactPosterior, GPHyperparameters

DT = torch.float64


def _brute_force_grad_sup(signal_var, ls, lower, upper, points=401):
    """max over differences d in [-w, w]^D (a grid, D <= 2) of sigma^2 exp(-|d/l|^2/2) |d / l^2|."""
    ls = torch.tensor(ls, dtype=DT)
    w = torch.tensor(upper, dtype=DT) - torch.tensor(lower, dtype=DT)
    axes = [torch.linspace(-float(wd), float(wd), points, dtype=DT) for wd in w]
    d = torch.cartesian_prod(*axes).reshape(-1, len(axes))
    val = signal_var * torch.exp(-0.5 * ((d / ls) ** 2).sum(-1)) * (d / ls**2).norm(dim=-1)
    return float(val.max())


@pytest.mark.parametrize(
    ("signal_var", "ls", "lower", "upper"),
    [
        (2.0, [0.5], [0.0], [3.0]),  # isotropic, big box: sigma^2 / (l sqrt(e))
        (2.0, [0.5], [0.0], [0.2]),  # small box: at the corner
        (1.0, [0.3, 2.0], [0.0, 0.0], [1.0, 1.0]),
        (1.0, [0.3, 0.35], [0.0, 0.0], [0.2, 1.0]),  # smallest lengthscale capped by its side
        (3.0, [1.0, 1.0], [-1.0, -1.0], [1.0, 1.0]),
    ],
)
def test_kernel_gradient_sup_closed_form_matches_brute_force(signal_var, ls, lower, upper):
    closed = kernel_gradient_sup(signal_var, ls, lower, upper)
    brute = _brute_force_grad_sup(signal_var, ls, lower, upper, points=801 if len(ls) == 1 else 401)
    assert closed >= brute * (1 - 1e-12)
    assert closed == pytest.approx(brute, rel=2e-3)


def test_kernel_gradient_sup_isotropic_value():
    assert kernel_gradient_sup(4.0, [2.0], [0.0], [100.0]) == pytest.approx(4.0 / (2.0 * math.sqrt(math.e)))


def test_rkhs_norm_bound():
    assert rkhs_norm_bound(3.0, 2.0) == pytest.approx(3.0 / 2.0)
    with pytest.raises(ValueError):
        rkhs_norm_bound(1.0, 0.0)


def test_holder_constant_of_known_functions():
    # |sqrt(a) - sqrt(b)| <= sqrt(|a - b|), with equality at (0, b): L = 1 (the box corners include 0).
    est = estimate_holder_constant(lambda x: x.clamp_min(0).sqrt(), [0.0], [1.0], samples=300, seed=0)
    assert est.constants[0] == pytest.approx(1.0, rel=1e-12)
    # f(x) = 3 x on [0, 1]: |f(a) - f(b)| / sqrt|a - b| = 3 sqrt|a - b| <= 3, attained at the corners.
    est = estimate_holder_constant(lambda x: 3.0 * x, [0.0], [1.0], samples=50, seed=1)
    assert est.constants[0] == pytest.approx(3.0, rel=1e-12)
    assert sorted(est.argmax[0]) == [(0.0,), (1.0,)]
    # vector-valued: one constant per output
    est = estimate_holder_constant(
        lambda x: torch.cat([x[..., :1], 2 * x[..., 1:]], -1), [0, 0], [1, 1], samples=64
    )
    assert len(est.constants) == 2 and est.constants[1] > est.constants[0]
    assert est.pairs == est.samples * (est.samples - 1) // 2


def _post():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(30, 1, generator=g, dtype=DT)
    y = torch.cat([torch.sin(4 * x), torch.cos(3 * x)], -1)
    hp = GPHyperparameters((1.0, 1.2), ((0.3,), (0.4,)), (0.1, 0.1))
    return ExactPosterior.from_data(x, y, hp), y


def test_deterministic_eta_matches_the_formula():
    post, y = _post()
    B = [5.0, 6.0]
    etas = deterministic_eta(B, y.T.contiguous(), post.cholesky)
    for j in range(2):
        kxx = post.cholesky[j] @ post.cholesky[j].T
        quad = float(y[:, j] @ torch.linalg.solve(kxx, y[:, j]))
        assert etas[j] == pytest.approx(math.sqrt(B[j] ** 2 - quad + 30), rel=1e-10)
    single = deterministic_eta(5.0, y[:, 0], post.cholesky[0], N=30)
    assert single == pytest.approx(etas[0])
    with pytest.raises(ValueError, match="N = 29"):
        deterministic_eta(5.0, y[:, 0], post.cholesky[0], N=29)


def test_negative_radicand_is_an_error_that_says_so():
    post, y = _post()
    big = 100.0 * y  # data energy y^T (K + s^2 I)^-1 y far above B^2 + N
    with pytest.raises(DeterministicBoundError, match="negative radicand"):
        deterministic_eta([1.0, 1.0], big.T.contiguous(), post.cholesky)
