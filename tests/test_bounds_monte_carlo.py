"""Clopper–Pearson intervals and the Monte Carlo probability of the error bound, forward and inverse."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import binomtest

from isps_torch import StrictFeedbackSystem
from isps_torch.bounds import (
    MonteCarloError,
    clopper_pearson,
    monte_carlo_inverse,
    monte_carlo_probability,
    required_successes,
)

DT = torch.float64


@pytest.mark.parametrize("M", [1, 2, 25**4, 10**6])
def test_clopper_pearson_edges_match_closed_forms(M):
    delta = 1e-10
    lo0, up0 = clopper_pearson(0, M, delta=delta)
    assert lo0 == 0.0
    assert up0 == pytest.approx(1.0 - (delta / 2) ** (1.0 / M), rel=1e-12)
    loM, upM = clopper_pearson(M, M, delta=delta)
    assert upM == 1.0
    assert loM == pytest.approx((delta / 2) ** (1.0 / M), rel=1e-12)
    for v in (lo0, up0, loM, upM):
        assert math.isfinite(v) and 0.0 <= v <= 1.0
    # the confidence form gives the same up to the float rounding of 1 - delta
    lo_c, up_c = clopper_pearson(M, M, 1.0 - delta)
    assert lo_c == pytest.approx(loM, rel=1e-6) and up_c == 1.0


def test_clopper_pearson_m1_delta_1e10_exact_values():
    assert clopper_pearson(0, 1, delta=1e-10) == (0.0, pytest.approx(1.0 - 5e-11, abs=1e-16))
    lo, up = clopper_pearson(1, 1, delta=1e-10)
    assert lo == pytest.approx(5e-11, rel=1e-12) and up == 1.0


@pytest.mark.parametrize(("k", "M"), [(1, 10), (7, 10), (980, 1000), (12345, 20000)])
def test_clopper_pearson_matches_scipy_exact_interval(k, M):
    ci = binomtest(k, M).proportion_ci(confidence_level=0.99, method="exact")
    lo, up = clopper_pearson(k, M, 0.99)
    assert lo == pytest.approx(ci.low, rel=1e-10) and up == pytest.approx(ci.high, rel=1e-10)
    assert 0.0 <= lo <= k / M <= up <= 1.0


def test_clopper_pearson_rejects_bad_arguments():
    for args in [(-1, 5), (6, 5), (0, 0), (1.5, 3)]:
        with pytest.raises(MonteCarloError):
            clopper_pearson(*args, confidence=0.9)
    with pytest.raises(MonteCarloError):
        clopper_pearson(1, 5, 1.0)
    with pytest.raises(MonteCarloError, match="exactly one"):
        clopper_pearson(1, 5, 0.9, delta=0.1)


def _line_system() -> StrictFeedbackSystem:
    """h = 1, n = 1, X = [-1, 1], f_1(x) = x unknown: with mu = 0 the error is |x| and P(|x| <= b) = b."""
    return StrictFeedbackSystem(
        n=1,
        couplings=[],
        input_gain=1.0,
        drifts=[lambda nu: nu.clone()],
        unknown=[True],
        lower=[-1.0],
        upper=[1.0],
    )


def _zero(nu: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(nu[..., :1])


def test_probability_brackets_a_known_value_with_a_million_chunked_samples():
    res = monte_carlo_probability(_line_system(), {1: _zero}, {1: 0.9}, samples=10**6, confidence=1 - 1e-10)
    assert res.samples == 10**6 and res.successes == res.successes_per_subsystem[1]
    assert res.lower < 0.9 < res.upper
    assert res.upper - res.lower < 5e-3  # about 2 * 6.5 * sqrt(0.09 / 1e6)
    assert res.max_error[1] == pytest.approx(1.0, abs=1e-4)
    assert res.estimate == res.successes / res.samples


def test_grid_is_exact_and_chunk_independent():
    sysm = _line_system()
    results = [
        monte_carlo_probability(sysm, {1: _zero}, {1: 0.5}, samples=101, grid=True, chunk=c, confidence=0.95)
        for c in (1, 7, 1000)
    ]
    assert {r.successes for r in results} == {51}  # grid -1, -0.98, ..., 1: |x| <= 0.5 at 51 points
    assert all(r.grid and r.points_per_axis == 101 and r.samples == 101 for r in results)
    assert len({(r.lower, r.upper) for r in results}) == 1


def _two_unknowns() -> StrictFeedbackSystem:
    """h = 2, n = 1: f_1 = xi_1, f_2 = 2 xi_2 (both unknown), X = [0, 1]^2; with mu = 0 the joint event
    {xi_1 <= b_1} and {2 xi_2 <= b_2} has probability b_1 * b_2 / 2."""
    return StrictFeedbackSystem(
        n=1,
        couplings=[1.0],
        input_gain=1.0,
        drifts=[lambda nu: nu[..., :1].clone(), lambda nu: 2.0 * nu[..., 1:2]],
        unknown=[True, True],
        lower=[0.0, 0.0],
        upper=[1.0, 1.0],
    )


def test_the_event_is_joint_over_unknown_subsystems():
    sysm = _two_unknowns()
    res = monte_carlo_probability(
        sysm, {1: _zero, 2: _zero}, {1: 0.8, 2: 1.0}, samples=40000, confidence=0.999
    )
    assert res.successes <= min(res.successes_per_subsystem.values())
    assert res.lower < 0.8 * 0.5 < res.upper
    assert res.successes_per_subsystem[1] / res.samples == pytest.approx(0.8, abs=0.02)
    assert res.max_error[2] == pytest.approx(2.0, abs=1e-3)
    g1 = torch.Generator().manual_seed(5)
    g2 = torch.Generator().manual_seed(5)
    a = monte_carlo_probability(sysm, {1: _zero, 2: _zero}, {1: 0.8, 2: 1.0}, samples=5000, generator=g1)
    b = monte_carlo_probability(sysm, {1: _zero, 2: _zero}, {1: 0.8, 2: 1.0}, samples=5000, generator=g2)
    assert a == b


def test_models_must_match_the_unknown_subsystems():
    sysm = _two_unknowns()
    with pytest.raises(MonteCarloError, match="unknown subsystem"):
        monte_carlo_probability(sysm, {1: _zero}, {1: 0.1}, samples=10)
    with pytest.raises(MonteCarloError, match="error_bounds"):
        monte_carlo_probability(sysm, {1: _zero, 2: _zero}, {1: 0.1, 2: -1.0}, samples=10)


@pytest.mark.parametrize("target", [0.5, 0.9, 0.98])
def test_inverse_is_minimal_one_sample_fewer_fails(target):
    sysm = _two_unknowns()
    means = {1: _zero, 2: _zero}
    norms = {1: 0.5, 2: 2.0}
    conf = 1 - 1e-6
    M = 20000
    inv = monte_carlo_inverse(sysm, means, norms, target=target, samples=M, confidence=conf, seed=3)
    k = inv.required_successes
    assert clopper_pearson(k, M, conf)[0] >= target > clopper_pearson(k - 1, M, conf)[0]
    assert inv.result.lower >= target and inv.result.successes >= k
    assert inv.error_bounds == {1: inv.eta * 0.5, 2: inv.eta * 2.0}
    # the forward computation on the same samples agrees
    fwd = monte_carlo_probability(sysm, means, inv.error_bounds, samples=M, confidence=conf, seed=3)
    assert fwd == inv.result
    # minimal: the next smaller scale leaves at most k - 1 samples inside, below the target
    smaller = math.nextafter(inv.eta, 0.0)
    ratios = _ratios(sysm, norms, M, seed=3)
    below = float(ratios[ratios < inv.eta].max())
    for eta in (smaller, below):
        res = monte_carlo_probability(
            sysm, means, {1: eta * 0.5, 2: eta * 2.0}, samples=M, confidence=conf, seed=3
        )
        assert res.successes <= k - 1 and res.lower < target


def _ratios(sysm, norms, M, seed):
    x = sysm.sample_uniform(M, generator=torch.Generator().manual_seed(seed))
    e1 = sysm.drift(1, x).abs()[:, 0] / norms[1]
    e2 = sysm.drift(2, x).abs()[:, 0] / norms[2]
    return torch.maximum(e1, e2)


def test_unreachable_target_is_a_clear_error():
    with pytest.raises(MonteCarloError, match="not reachable with M = 100 samples"):
        monte_carlo_inverse(
            _line_system(), {1: _zero}, {1: 1.0}, target=0.99, samples=100, confidence=1 - 1e-10
        )
    # the message's advice is right: that many samples make k = M enough
    need = math.ceil(math.log(0.5e-10) / math.log(0.99))
    assert required_successes(need, 0.99, 1 - 1e-10) <= need
